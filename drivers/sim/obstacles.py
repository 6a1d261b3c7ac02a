"""Rigid obstacles on the simulated granular slope: their state and contacts.

The catalogue (shapes, masses, poses) is the rig's, in :mod:`rigspec.obstacles`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rigspec.obstacles import ObstaclePose, ObstacleShape


@dataclass
class Obstacle:
    """Mutable state of one obstacle inside the world."""

    id: int
    shape: ObstacleShape
    u: float
    v: float
    yaw: float
    z: float = 0.0
    prev: tuple[float, float] = (0.0, 0.0)  # centre before the last carry (cm)

    def pose(self) -> ObstaclePose:
        return ObstaclePose(self.id, self.shape.kind, self.u, self.v, self.yaw, self.z)


def resolve_contacts(obstacles: list[Obstacle], lo: float, hi: float, rounds: int = 8) -> None:
    """Push overlapping obstacles apart and keep them inside ``[lo + r, hi - r]`` (cm)."""
    n = len(obstacles)
    for _ in range(rounds):
        touched = False
        for a in range(n):
            oa = obstacles[a]
            for b in range(a + 1, n):
                ob = obstacles[b]
                du, dv = ob.u - oa.u, ob.v - oa.v
                dist = math.hypot(du, dv)
                gap = oa.shape.radius_cm + ob.shape.radius_cm - dist
                if gap <= 0.0:
                    continue
                touched = True
                if dist < 1e-9:  # coincident: separate across the slope
                    du, dv, dist = 1.0, 0.0, 1.0
                wa = ob.shape.mass_rel / (oa.shape.mass_rel + ob.shape.mass_rel)
                push = gap + 1e-6
                oa.u -= du / dist * push * wa
                oa.v -= dv / dist * push * wa
                ob.u += du / dist * push * (1.0 - wa)
                ob.v += dv / dist * push * (1.0 - wa)
        for o in obstacles:
            r = o.shape.radius_cm
            u = min(max(o.u, lo + r), hi - r)
            v = min(max(o.v, lo + r), hi - r)
            if u != o.u or v != o.v:
                o.u, o.v = u, v
                touched = True
        if not touched:
            return
