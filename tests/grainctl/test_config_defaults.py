"""The defaults live in the code: config.toml shows them, ``config dump`` writes them,
and a config file overlays them key by key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from drivers.odrive import OdriveConfig
from grainctl.cli import main
from grainctl.config import Settings, dump_settings, load_settings, parse_settings
from grainctl.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "config.toml"
PROFILE = ROOT / "deploy" / "quadruped.toml"


def test_config_toml_shows_the_codes_defaults() -> None:
    assert load_settings(EXAMPLE) == Settings()
    assert load_settings() == Settings()


def test_dump_writes_every_key_and_loads_back(tmp_path: Path) -> None:
    doc = tomllib.loads(dump_settings())
    full = Settings().model_dump(mode="json")
    assert {s: set(v) for s, v in doc.items()} == {s: set(v) for s, v in full.items()}
    out = tmp_path / "dumped.toml"
    assert main(["config", "dump", "--output", str(out)]) == 0
    assert load_settings(out) == Settings()
    # a config's own values come back as they were
    assert main(["config", "dump", "--config", str(PROFILE), "-o", str(out)]) == 0
    assert load_settings(out) == load_settings(PROFILE)


def test_dump_prints_to_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "dump"]) == 0
    assert parse_settings(tomllib.loads(capsys.readouterr().out)) == Settings()


def test_a_config_file_overlays_the_defaults_key_by_key() -> None:
    quad = load_settings(PROFILE)
    # keys the profile sets
    assert quad.rig.mode == "quadruped" and quad.legs.node_ids == (0, 1)
    # keys of a section it sets but leaves out, and sections it leaves out
    assert quad.legs.heartbeat_timeout_s == OdriveConfig().heartbeat_timeout_s
    assert quad.gantry == Settings().gantry
    assert quad.notify == Settings().notify
    assert quad.world == Settings().world


def test_a_hardware_config_names_its_can_adapter(tmp_path: Path) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[rig]\nbackend = "hardware"\n[legs]\nchannel = "can0"\n')
    with pytest.raises(ConfigError, match=r"rig\.toml: legs\.interface: a real rig") as err:
        load_settings(cfg)
    assert "'virtual'" in str(err.value)
    with pytest.raises(ConfigError, match=r"legs\.interface"):
        parse_settings({"rig": {"backend": "hardware"}, "legs": {"interface": "virtual"}})
    ok = parse_settings({"rig": {"backend": "hardware"}, "legs": {"interface": "socketcan"}})
    assert ok.legs.interface == "socketcan"
    # the simulated rig (in this process or reached over its socket) sets its own bus
    assert parse_settings({}).legs.interface == "virtual"
    linked = {"rig": {"backend": "hardware", "sim_socket": "/run/sim.sock"}}
    assert parse_settings(linked).rig.simulated


def test_unknown_keys_are_still_refused() -> None:
    with pytest.raises(ConfigError, match=r"legs\.interfce: unknown key"):
        parse_settings({"legs": {"interfce": "socketcan"}})


def test_a_quadruped_names_where_each_leg_stands() -> None:
    hw = {"backend": "hardware", "mode": "quadruped"}
    legs = {"interface": "socketcan", "node_ids": [0, 1]}
    with pytest.raises(ConfigError, match=r"rig\.leg_positions_cm: .* \[0, 1\] .*1 given"):
        parse_settings({"rig": {**hw, "leg_positions_cm": [[20.0, 35.0]]}, "legs": legs})
    with pytest.raises(ConfigError, match=r"rig\.leg_positions_cm: \[20\.0, 75\.0\] is outside"):
        parse_settings(
            {"rig": {**hw, "leg_positions_cm": [[20.0, 35.0], [20.0, 75.0]]}, "legs": legs}
        )
    with pytest.raises(ConfigError, match=r"rides the carriage"):
        parse_settings({"rig": {"leg_positions_cm": [[20.0, 35.0]]}})
    ok = parse_settings(
        {"rig": {**hw, "leg_positions_cm": [[20.0, 35.0], [32.0, 35.0]]}, "legs": legs}
    )
    assert ok.rig.leg_positions_cm == ((20.0, 35.0), (32.0, 35.0))


def test_the_simulated_quadrupeds_world_stands_its_legs_where_the_rig_says() -> None:
    from grainctl.rig import world_config
    from grainctl.trials.profiles import leg_positions, quadruped_settings

    quad = quadruped_settings(Settings())
    assert leg_positions(quad) == dict(zip((0, 1), quad.rig.leg_positions_cm, strict=True))
    doc = quad.model_dump(mode="json")
    world = world_config(parse_settings(doc))  # the world's leg keys left out
    assert world.gantry_leg_nodes == () and world.fixed_leg_nodes == (0, 1)
    assert (world.fixed_leg_u_cm, world.fixed_leg_v_cm) == ((23.62, 35.78), (35.4, 35.4))
    doc["world"].update(
        gantry_leg_nodes=[],
        fixed_leg_nodes=[0, 1],
        fixed_leg_u_cm=[23.62, 35.78],
        fixed_leg_v_cm=[35.4, 35.4],
    )
    assert world_config(parse_settings(doc)) == world  # or stated the same
    doc["world"]["fixed_leg_u_cm"] = [20.0, 35.78]  # one leg of the world elsewhere
    with pytest.raises(ConfigError, match=r"world: the simulated quadruped stands its legs"):
        parse_settings(doc)
    # a gantry's simulated world keeps the legs it is given
    gantry = parse_settings(
        {"world": {"fixed_leg_nodes": [3], "fixed_leg_u_cm": [30.0], "fixed_leg_v_cm": [35.0]}}
    )
    assert world_config(gantry).fixed_leg_nodes == (3,)
