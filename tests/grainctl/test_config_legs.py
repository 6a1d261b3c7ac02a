"""[legs] keys of issue 21: which nodes share a board, and the watchdog check at open."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.sim.rig import SimConfig, SimRig
from grainctl.config import load_settings, parse_settings
from grainctl.errors import ConfigError

PROFILE = Path(__file__).resolve().parents[2] / "deploy" / "quadruped.toml"


def test_boards_round_trip_and_default_to_a_board_per_node(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text("[legs]\nnode_ids = [0, 1, 2]\nboards = [[0, 1]]\n")
    legs = load_settings(path).legs
    assert legs.boards == ((0, 1),)
    assert legs.board_of(1) == (0, 1) and legs.board_of(2) == (2,)
    assert load_settings().legs.boards == ()


def test_the_quadrupeds_front_legs_are_one_board() -> None:
    legs = load_settings(PROFILE).legs
    assert legs.boards == ((0, 1),)


@pytest.mark.parametrize(
    ("legs", "says"),
    [
        ({"node_ids": [0, 1], "boards": [[0, 2]]}, "boards: node 2 is not in node_ids"),
        ({"node_ids": [0, 1, 2], "boards": [[0, 1], [1, 2]]}, "boards: node 1 is on two boards"),
        ({"node_ids": [0, 1, 2], "boards": [[0, 1, 2]]}, "is not one or two nodes"),
        ({"board": [[0]]}, "legs.board: unknown key"),
        ({"watchdog_check_s": 0.05}, "watchdog_check_s must be 0 or in"),
    ],
)
def test_bad_leg_keys_name_the_key(legs: dict[str, object], says: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_settings({"legs": legs}, "rig.toml")
    assert says in str(err.value)


def test_the_simulated_rig_keeps_the_boards_real_deadlines() -> None:
    # the emulated boards are reached with the config's own deadlines, and emulated as
    # the config says
    s = parse_settings({"legs": {"node_ids": [0, 1], "boards": [[0, 1]]}})
    legs = SimRig(SimConfig(), gantry=None, legs=s.legs, camera=s.camera).legs_config
    assert legs.boards == ((0, 1),)
    assert legs.heartbeat_timeout_s == s.legs.heartbeat_timeout_s
    assert legs.encoder_timeout_s == s.legs.encoder_timeout_s
    assert legs.check_silence_s == pytest.approx(s.legs.watchdog_timeout_s + 0.02)
