"""The tank and where the gantry stands over it.

The tank is square, :data:`TANK_CM` a side, of 6 mm BBs. The gantry's axes are
parallel to the slope frame's: gantry ``(x, y)`` mm is slope
``(u, v) = gantry_origin_cm + (x, y) / 10`` cm.
"""

from __future__ import annotations

from typing import Any

import numpy as np

TANK_CM = 60.0  # side of the square tank (cm)
GANTRY_ORIGIN_CM = (0.0, 0.0)  # slope (u, v) cm of gantry (0, 0) mm


def gantry_to_slope(
    origin_cm: tuple[float, float], x_mm: float, y_mm: float
) -> tuple[float, float]:
    """Slope ``(u, v)`` cm under the gantry position ``(x, y)`` mm."""
    return origin_cm[0] + x_mm / 10.0, origin_cm[1] + y_mm / 10.0


def slope_to_gantry(
    origin_cm: tuple[float, float], u_cm: float, v_cm: float
) -> tuple[float, float]:
    """Gantry position ``(x, y)`` mm above the slope point ``(u, v)`` cm."""
    return (u_cm - origin_cm[0]) * 10.0, (v_cm - origin_cm[1]) * 10.0


def gantry_to_slope_array(
    origin_cm: tuple[float, float], x_mm: Any, y_mm: Any
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gantry_to_slope` over arrays (float64, broadcast as given)."""
    x = np.asarray(x_mm, dtype=np.float64)
    y = np.asarray(y_mm, dtype=np.float64)
    return origin_cm[0] + x / 10.0, origin_cm[1] + y / 10.0


def slope_to_gantry_array(
    origin_cm: tuple[float, float], u_cm: Any, v_cm: Any
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`slope_to_gantry` over arrays (float64, broadcast as given)."""
    u = np.asarray(u_cm, dtype=np.float64)
    v = np.asarray(v_cm, dtype=np.float64)
    return (u - origin_cm[0]) * 10.0, (v - origin_cm[1]) * 10.0
