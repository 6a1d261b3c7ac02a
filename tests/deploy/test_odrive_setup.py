"""deploy/odrive_setup.py against a stand-in for an odrivetool board object."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import pytest

from grainctl.config import parse_settings

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "odrive_setup.py"


def load_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("odrive_setup", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def factory_axis() -> SimpleNamespace:
    # attribute names of firmware 0.5.6, values as shipped
    return SimpleNamespace(
        config=SimpleNamespace(
            can=SimpleNamespace(node_id=0, heartbeat_rate_ms=100, encoder_rate_ms=10),
            enable_watchdog=False,
            watchdog_timeout=0.0,
        ),
        controller=SimpleNamespace(config=SimpleNamespace(vel_ramp_rate=1.0)),
    )


class FakeBoard:
    def __init__(self) -> None:
        self.serial_number = 0x2060358F524B
        self.fw_version_major, self.fw_version_minor, self.fw_version_revision = 0, 5, 6
        self.axis0 = factory_axis()
        self.axis1 = factory_axis()
        self.can = SimpleNamespace(config=SimpleNamespace(baud_rate=250000))
        self.saved = 0

    def save_configuration(self) -> bool:
        self.saved += 1
        return True

    def reboot(self) -> None:
        pass


def test_sets_node_ids_heartbeat_watchdog_and_ramp() -> None:
    script = load_script()
    settings = parse_settings({"legs": {"node_ids": [3, 4], "boards": [[3, 4]]}})
    board = FakeBoard()
    changes = script.configure(board, (3, 4), settings.legs, save=True)
    for axis, node in ((board.axis0, 3), (board.axis1, 4)):
        assert axis.config.can.node_id == node
        assert axis.config.can.heartbeat_rate_ms == 100
        assert axis.config.enable_watchdog is True
        assert axis.config.watchdog_timeout == pytest.approx(0.2)
        assert axis.controller.config.vel_ramp_rate == pytest.approx(10.0)
    assert board.saved == 1
    assert any("enable_watchdog" in c for c in changes)
    assert any("vel_ramp_rate" in c for c in changes)
    # a second run finds nothing to change and saves nothing
    assert script.configure(board, (3, 4), settings.legs, save=True) == []
    assert board.saved == 1


def test_refuses_firmware_other_than_0_5() -> None:
    script = load_script()
    board = FakeBoard()
    board.fw_version_minor = 6
    with pytest.raises(SystemExit, match=r"0\.6"):
        script.configure(board, (0,), parse_settings({}).legs, save=False)


def test_the_nodes_of_a_board_come_from_the_config() -> None:
    script = load_script()
    legs = parse_settings({"legs": {"node_ids": [0, 1, 2], "boards": [[0, 1]]}}).legs
    assert script.board_nodes(legs, None) == [(0, 1), (2,)]
    assert script.board_nodes(legs, "2") == [(2,)]
    with pytest.raises(SystemExit, match="node_ids"):
        script.board_nodes(legs, "7")


def test_without_the_odrive_package_it_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    script = load_script()
    monkeypatch.setitem(sys.modules, "odrive", None)  # import odrive raises ImportError
    with pytest.raises(SystemExit) as info:
        script.main(["--nodes", "0"])
    message = str(info.value.code)
    assert "pip install" in message and "odrive" in message and "odrivetool" in message


def test_dry_run_changes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    script = load_script()
    board = FakeBoard()
    fake: Any = ModuleType("odrive")
    fake.find_any = lambda **kw: board
    monkeypatch.setitem(sys.modules, "odrive", fake)
    assert script.main(["--nodes", "0", "--dry-run"]) == 0
    assert board.axis0.config.enable_watchdog is False and board.saved == 0
