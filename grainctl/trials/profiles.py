"""Settings profiles of the trials: the quadruped rig, and the simulated rig's profile
(:func:`sim_settings`, the one profile of the evaluation, the collection and the
benchmarks).

The quadruped (``rig.mode = "quadruped"``): no gantry; the two front legs are ODrive
nodes 0 and 1 on one CAN bus, standing at two of the gantry's grid locations (the
middle row's outer columns, :data:`QUADRUPED_LEG_LOCATIONS`: 12 cm apart across the
slope, where the dynamics model was trained to see excavations). As a config file::

    [rig]
    mode = "quadruped"
    [legs]
    node_ids = [0, 1]
    leg_positions_cm = [[23.62, 35.4], [35.78, 35.4]]
    [legs]
    node_ids = [0, 1]

The simulated world stands the legs there too (:func:`grainctl.rig.world_config`).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

from drivers.odrive import OdriveConfig
from grainctl.errors import TrialError
from rigspec import legs
from rigspec.legs import QUADRUPED_LEG_LOCATIONS, QUADRUPED_NODES

if TYPE_CHECKING:
    from grainctl.config import Settings

__all__ = [
    "QUADRUPED_LEG_LOCATIONS",
    "QUADRUPED_NODES",
    "leg_positions",
    "quadruped_legs_cm",
    "quadruped_settings",
    "sim_settings",
]

SIM_SPEEDUP = 50.0  # the simulated trials' and the collection's default time speedup
SIM_ENCODER_TIMEOUT_S = 0.5  # s, the legs' encoder deadline there (see sim_settings)


def quadruped_legs_cm(settings: Settings) -> tuple[tuple[float, float], ...]:
    """Slope (u, v) cm of the front legs: the grid locations of
    :data:`QUADRUPED_LEG_LOCATIONS`, rounded to the 0.01 cm."""
    p = settings.perception
    return legs.quadruped_legs_cm(p.grid_locations_mm(), p.gantry_origin_cm)


def quadruped_settings(settings: Settings) -> Settings:
    """``settings`` as the quadruped rig (no gantry, two front legs, see the module)."""
    where = quadruped_legs_cm(settings)
    return settings.model_copy(
        update={
            "rig": settings.rig.model_copy(
                update={"mode": "quadruped", "leg_positions_cm": tuple(where)}
            ),
            "legs": dataclasses.replace(settings.legs, node_ids=QUADRUPED_NODES),
        }
    )


def sim_settings(settings: Settings, speedup: float | None = None) -> Settings:
    """The settings of trials and collection on the simulated rig (others are returned as
    given): time runs ``speedup`` (default :data:`SIM_SPEEDUP`) times faster, and a legs'
    encoder deadline left at the driver's default is relaxed to
    :data:`SIM_ENCODER_TIMEOUT_S`: the emulated ODrive computes each dig of the simulated
    slope in its own thread, which on a busy machine can pause its encoder stream past
    0.1 s and fail a trial that no real ODrive would."""
    if not settings.rig.on_simulator:
        return settings
    x = SIM_SPEEDUP if speedup is None else float(speedup)
    update: dict[str, Any] = {"sim": dataclasses.replace(settings.sim, speedup=x)}
    if settings.legs.encoder_timeout_s == OdriveConfig().encoder_timeout_s:
        update["legs"] = dataclasses.replace(settings.legs, encoder_timeout_s=SIM_ENCODER_TIMEOUT_S)
    return settings.model_copy(update=update)


def leg_positions(settings: Settings) -> dict[int, tuple[float, float]]:
    """Quadruped: slope (u, v) cm of each front leg of ``legs.node_ids``
    (``rig.leg_positions_cm``, checked to name one position per leg)."""
    if len(settings.rig.leg_positions_cm) != len(settings.legs.node_ids):
        raise TrialError(
            f"quadruped: legs.node_ids {list(settings.legs.node_ids)} need one position each "
            "in rig.leg_positions_cm (see grainctl.trials.profiles.quadruped_settings)"
        )
    return {
        int(n): (float(u), float(v))
        for n, (u, v) in zip(settings.legs.node_ids, settings.rig.leg_positions_cm, strict=True)
    }
