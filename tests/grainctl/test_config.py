from __future__ import annotations

from pathlib import Path

import pytest

from grainctl.config import Settings, load_settings, parse_settings
from grainctl.errors import ConfigError


def test_embedded_default_is_the_simulated_rig() -> None:
    s = load_settings()
    assert s.rig.backend == "sim"
    assert s.api.host == "127.0.0.1"
    assert s.legs.rev_per_s == pytest.approx(0.33)
    assert s == Settings()  # no file: the defaults, which live in the code


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"gantry": {"feeed_mm_min": 10}}, "gantry.feeed_mm_min: unknown key"),
        ({"nonsense": {}}, "nonsense: unknown key"),
        ({"rig": {"backend": "mars"}}, "rig.backend"),
        ({"api": {"port": 70000}}, "api.port"),
        ({"gantry": {"feed_mm_min": -5}}, "feed_mm_min must be > 0"),
        ({"legs": {"watchdog_timeout_s": 1.0}}, "watchdog_timeout_s must be in (0, 0.2]"),
        ({"world": {"tilt_deg": 40}}, "tilt_deg must be within 0-35"),
        ({"sim": {"speedup": 0}}, "speedup must be in"),
        ({"legs": {"node_ids": "zero"}}, "legs.node_ids"),
        ({"gantry": {"home_mm": [0.0, "nan"]}}, "home_mm must be (x, y), finite"),
        ({"gantry": {"boot_timeout_s": 30}}, "boot_timeout_s must be in [0, 10]"),
        ({"gantry": {"homing_cycle": "XY"}}, "gantry.homing_cycle: unknown key"),
        ({"sim": {"grbl_homing_cycles": ["Q"]}}, "homing_cycles must be non-empty strings"),
        ({"sim": {"grbl_boot_s": 5}}, "grbl_boot_s must be in [0, 2]"),
        ({"sim": {"grbl_baudrate": 0}}, "grbl_baudrate must be in"),
    ],
)
def test_bad_values_name_the_key(data: dict, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_settings(data, "rig.toml")
    assert key in str(err.value)
    assert str(err.value).startswith("rig.toml:")


def test_broken_toml_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[gantry\nport = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_settings(bad)
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_settings(tmp_path / "absent.toml")


def test_values_are_typed_and_frozen(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text("[gantry]\nsoft_limit_x_mm = [10, 400]\n[legs]\nnode_ids = [0, 1]\n")
    s = load_settings(path)
    assert s.gantry.soft_limit_x_mm == (10.0, 400.0)
    assert s.legs.node_ids == (0, 1)
    with pytest.raises(Exception):  # noqa: B017 - pydantic's and dataclasses' frozen errors
        s.gantry.port = "/dev/null"  # type: ignore[misc]


def test_data_dir_environment_override(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    s = parse_settings({"rig": {"data_dir": "trials"}})
    monkeypatch.delenv("GRAINCTL_DATA_DIR", raising=False)
    assert s.data_dir(tmp_path) == tmp_path / "trials"
    monkeypatch.setenv("GRAINCTL_DATA_DIR", str(tmp_path / "elsewhere"))
    assert s.data_dir(tmp_path) == tmp_path / "elsewhere"


def test_gantry_frame_and_board_keys_round_trip() -> None:
    s = parse_settings(
        {
            "gantry": {"home_mm": [5, 7.5], "boot_timeout_s": 1.5},
            "sim": {"grbl_force_origin": True, "grbl_homing_cycles": ["Z", "XY"]},
        }
    )
    assert s.gantry.home_mm == (5.0, 7.5) and s.gantry.boot_timeout_s == 1.5
    build = s.sim.grbl_build()
    assert build.homing_force_set_origin and build.homing_cycles == ("Z", "XY")
    default = parse_settings({}).sim.grbl_build()
    assert not default.homing_force_set_origin and default.reset_on_open
    assert default.baudrate == 115200


def test_camera_playback_is_an_existing_recording(tmp_path: Path) -> None:
    rec = tmp_path / "slope.db3"
    rec.write_bytes(b"")
    s = parse_settings({"camera": {"playback": str(rec), "playback_loop": True}})
    assert (s.camera.playback, s.camera.playback_loop) == (str(rec), True)
    assert load_settings().camera.playback == ""  # the live camera by default
    for camera, says in [
        ({"playback": str(tmp_path / "absent.db3")}, "camera: playback: no such recording"),
        ({"playback": str(tmp_path / "slope.mp4")}, "camera: playback must be a .bag or .db3"),
        ({"playback": str(rec), "playback_looop": True}, "camera.playback_looop: unknown key"),
        ({"playback": str(rec), "playback_loop": "often"}, "camera.playback_loop"),
    ]:
        with pytest.raises(ConfigError) as err:
            parse_settings({"camera": camera}, "rig.toml")
        assert says in str(err.value)
