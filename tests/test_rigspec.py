"""rigspec: the rig's facts, stated once and agreed on by the sections that share them."""

from __future__ import annotations

import pytest

from drivers.sim.granular import GranularConfig
from grainctl.config import parse_settings
from grainctl.errors import ConfigError
from grainctl.perception.config import PerceptionConfig
from rigspec.grid import grid_locations_mm
from rigspec.legs import QUADRUPED_LEG_LOCATIONS, quadruped_legs_cm
from rigspec.tank import GANTRY_ORIGIN_CM, TANK_CM, gantry_to_slope, slope_to_gantry


def test_defaults_are_the_rigs() -> None:
    assert GranularConfig().tank_cm == TANK_CM
    assert PerceptionConfig().tank_cm == (TANK_CM, TANK_CM)
    assert GranularConfig().gantry_origin_cm == PerceptionConfig().gantry_origin_cm
    assert PerceptionConfig().gantry_origin_cm == GANTRY_ORIGIN_CM
    assert PerceptionConfig().grid_locations_mm() == grid_locations_mm()


def test_grid_layout_and_transform() -> None:
    grid = grid_locations_mm((100.0, 200.0), (10.0, 20.0), 3, 2)
    row0 = [(90.0, 190.0), (100.0, 190.0), (110.0, 190.0)]
    row1 = [(90.0, 210.0), (100.0, 210.0), (110.0, 210.0)]
    assert grid == row0 + row1
    assert gantry_to_slope((1.0, 2.0), 100.0, 50.0) == (11.0, 7.0)
    assert slope_to_gantry((1.0, 2.0), 11.0, 7.0) == (100.0, 50.0)
    legs = quadruped_legs_cm(grid_locations_mm(), GANTRY_ORIGIN_CM)
    assert len(legs) == len(QUADRUPED_LEG_LOCATIONS)
    assert legs == ((23.62, 35.4), (35.78, 35.4))


def test_sections_sharing_a_fact_must_agree() -> None:
    with pytest.raises(ConfigError, match=r"perception\.tank_cm .* world\.tank_cm"):
        parse_settings({"world": {"tank_cm": 40.0, "cell_cm": 0.25}})
    with pytest.raises(ConfigError, match="gantry_origin_cm"):
        parse_settings({"perception": {"gantry_origin_cm": [1.0, 0.0]}})
    ok = parse_settings(
        {
            "world": {"tank_cm": 40.0},
            "perception": {"tank_cm": [40.0, 40.0], "roi_cm": [0.0, 0.0, 40.0, 40.0]},
        }
    )
    assert ok.world.tank_cm == 40.0
    # on a real rig the simulated world is not used, so it does not have to agree
    hw = parse_settings(
        {
            "rig": {"backend": "hardware"},
            "legs": {"interface": "socketcan"},
            "world": {"tank_cm": 40.0},
        }
    )
    assert hw.perception.tank_cm == (TANK_CM, TANK_CM)
