"""A simulated slope and its calibration, shared by the perception tests."""

from __future__ import annotations

import pytest

from drivers.sim.granular import GranularWorld
from grainctl.perception import Calibration, PerceptionConfig, calibrate
from grainctl.perception.sim import render_frame

HOME_MM = (0.0, 0.0)  # the gantry's home: arm, motor and leg outside the tank


@pytest.fixture(scope="module")
def world() -> GranularWorld:
    w = GranularWorld(seed=21)
    w.set_gantry(*HOME_MM)
    return w


@pytest.fixture(scope="module")
def calib(world: GranularWorld) -> Calibration:
    world.reset(21)
    world.set_gantry(*HOME_MM)
    return calibrate(render_frame(world), PerceptionConfig())
