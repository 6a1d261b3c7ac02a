"""Where the legs stand: on the gantry's carriage, or fixed in the slope frame.

A leg is an ODrive axis named by its CAN node id. Gantry legs move with the carriage
(the single-leg gantry rig: node 0); fixed legs stand at slope ``(u, v)`` cm (the
quadruped: its two front legs, nodes 0 and 1, at two of the action grid's locations,
:data:`QUADRUPED_LEG_LOCATIONS`, 12 cm apart across the slope, where the dynamics model
was trained to see excavations).
"""

from __future__ import annotations

from collections.abc import Sequence

from rigspec.tank import gantry_to_slope

GANTRY_LEG_NODES = (0,)  # the gantry rig's one leg
QUADRUPED_NODES = (0, 1)  # left and right front leg
QUADRUPED_LEG_LOCATIONS = (5, 9)  # action-grid indices under the front legs' axes


def check_placement(
    gantry_nodes: Sequence[int],
    fixed_nodes: Sequence[int],
    fixed_u_cm: Sequence[float],
    fixed_v_cm: Sequence[float],
    tank_cm: tuple[float, float],
) -> None:
    """Raise ValueError unless the placement names each node once (CAN ids 0-63) and
    every fixed leg stands inside the tank (``tank_cm``: across, downhill)."""
    if not len(fixed_nodes) == len(fixed_u_cm) == len(fixed_v_cm):
        raise ValueError("fixed_leg_nodes, fixed_leg_u_cm and fixed_leg_v_cm must pair up")
    nodes = list(gantry_nodes) + list(fixed_nodes)
    if len(set(nodes)) != len(nodes):
        raise ValueError("gantry_leg_nodes and fixed_leg_nodes must not repeat a node id")
    if any(not 0 <= n <= 63 for n in nodes):
        raise ValueError("gantry_leg_nodes and fixed_leg_nodes must be CAN node ids 0-63")
    for u, v in zip(fixed_u_cm, fixed_v_cm, strict=True):
        if not (0.0 <= u <= tank_cm[0] and 0.0 <= v <= tank_cm[1]):
            raise ValueError("fixed_leg_u_cm/fixed_leg_v_cm must lie inside the tank")


def quadruped_legs_cm(
    grid_mm: Sequence[tuple[float, float]],
    origin_cm: tuple[float, float],
    locations: Sequence[int] = QUADRUPED_LEG_LOCATIONS,
) -> tuple[tuple[float, float], ...]:
    """Slope (u, v) cm of the front legs: the grid locations ``locations`` of the grid
    ``grid_mm`` (gantry mm), rounded to the 0.01 cm."""
    out = []
    for i in locations:
        u, v = gantry_to_slope(origin_cm, *grid_mm[i])
        out.append((round(u, 2), round(v, 2)))
    return tuple(out)
