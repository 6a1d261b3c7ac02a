"""The real obstacles' catalogue: shapes, masses and poses.

Four kinds, all 3D-printed PLA as in the paper:

============================  =========================================  ==========
kind                          shape (slope frame, cm)                    mass
============================  =========================================  ==========
``hemisphere``                dome, 5.0 diameter, 2.5 tall (the trained)  1x
``star``                      five-point star prism, 6.0 tip to tip,      2x
                              2.4 inner diameter, 2.0 tall
``cuboid``                    box 4.0 x 3.0 x 2.0 (long side across at    0.5x
                              yaw 0)
``hemisphere_heavy``          the hemisphere, weighted                    4x
============================  =========================================  ==========

Masses are relative to the trained hemisphere. Each shape is a height
profile over its footprint (its top surface seen from above, which is all the depth
camera and the grain flow under it need) plus a contact radius: the radius of the
smallest circle around the footprint, so that two obstacles whose circles do not
overlap never touch. Contacts are resolved on those circles, pushing the two apart
along the line of centres in inverse proportion to their masses (the simulator's
:mod:`drivers.sim.obstacles`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

KINDS = ("hemisphere", "star", "cuboid", "hemisphere_heavy")


@dataclass(frozen=True)
class ObstacleShape:
    kind: str
    mass_rel: float  # mass relative to the trained hemisphere
    radius_cm: float  # contact radius (circumscribed circle of the footprint)
    height_cm: float

    def height_patch(self, du: np.ndarray, dv: np.ndarray, yaw: float) -> np.ndarray:
        """Top-surface height (cm above the base) at offsets ``du, dv`` (cm); NaN outside."""
        c, s = math.cos(yaw), math.sin(yaw)
        x = c * du + s * dv  # obstacle frame
        y = -s * du + c * dv
        if self.kind in ("hemisphere", "hemisphere_heavy"):
            r2 = self.radius_cm**2 - (x * x + y * y)
            return np.where(r2 >= 0.0, np.sqrt(np.maximum(r2, 0.0)), np.nan)
        if self.kind == "cuboid":
            inside = (np.abs(x) <= _CUBOID_HALF[0]) & (np.abs(y) <= _CUBOID_HALF[1])
            return np.where(inside, self.height_cm, np.nan)
        # star: inside if the radius is below the star outline at this polar angle
        rho = np.hypot(x, y)
        ang = np.mod(np.arctan2(y, x) + math.pi / 5.0, 2.0 * math.pi / 5.0) - math.pi / 5.0
        outline = _star_outline(np.abs(ang))
        return np.where(rho <= outline, self.height_cm, np.nan)


_CUBOID_HALF = (2.0, 1.5)
_STAR_OUTER = 3.0
_STAR_INNER = 1.2


def _star_outline(a: np.ndarray) -> np.ndarray:
    """Star radius at polar angle ``a`` from a tip (0 <= a <= pi/5): straight edges."""
    # tip at (R, 0), notch at r*(cos pi/5, sin pi/5); the edge is the line between them
    tip = np.array([_STAR_OUTER, 0.0])
    notch = _STAR_INNER * np.array([math.cos(math.pi / 5.0), math.sin(math.pi / 5.0)])
    e = notch - tip
    # ray (cos a, sin a) * t meets tip + e * s
    ca, sa = np.cos(a), np.sin(a)
    den = ca * e[1] - sa * e[0]
    return (tip[0] * e[1] - tip[1] * e[0]) / np.where(np.abs(den) < 1e-12, 1e-12, den)


SHAPES: dict[str, ObstacleShape] = {
    "hemisphere": ObstacleShape("hemisphere", 1.0, 2.5, 2.5),
    "star": ObstacleShape("star", 2.0, _STAR_OUTER, 2.0),
    "cuboid": ObstacleShape("cuboid", 0.5, math.hypot(*_CUBOID_HALF), 2.0),
    "hemisphere_heavy": ObstacleShape("hemisphere_heavy", 4.0, 2.5, 2.5),
}


@dataclass(frozen=True)
class ObstaclePose:
    """Ground truth of one obstacle: centre in the slope frame (cm), yaw (rad), base (cm).

    ``z_cm`` is the height of its base above the prepared (undisturbed) surface plane.
    """

    id: int
    kind: str
    u_cm: float
    v_cm: float
    yaw: float
    z_cm: float


def shape_of(kind: str) -> ObstacleShape:
    try:
        return SHAPES[kind]
    except KeyError:
        raise ValueError(f"obstacle kind must be one of {', '.join(KINDS)}, not {kind!r}") from None
