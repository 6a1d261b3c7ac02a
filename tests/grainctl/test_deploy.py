"""The onboard deployment: the quadruped's config profile and the systemd unit."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from grainctl.api import create_app
from grainctl.cli import build_parser, main
from grainctl.config import load_settings, parse_settings
from grainctl.trials.profiles import quadruped_legs_cm, quadruped_settings
from grainctl.trials.runner import leg_positions

ROOT = Path(__file__).resolve().parents[2]
PROFILE = ROOT / "deploy" / "quadruped.toml"
UNIT = ROOT / "deploy" / "grainctl.service"
INSTALL_DIR = "/opt/grainctl"  # where the README installs the checkout


def _unit() -> dict[str, dict[str, list[str]]]:
    """The unit's sections, each key with all its values (systemd allows repeats)."""
    out: dict[str, dict[str, list[str]]] = {}
    section: dict[str, list[str]] = {}
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = out.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        section.setdefault(key, []).append(value)
    return out


def test_check_config_accepts_the_quadruped_profile(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", "--config", str(PROFILE)]) == 0
    resolved = json.loads(capsys.readouterr().out)
    assert resolved["rig"] == {
        "backend": "hardware",
        "sim_socket": "",
        "mode": "quadruped",
        "data_dir": "/var/lib/grainctl",
        "model_threads": 1,
        "model_dtype": "auto",
        "leg_positions_cm": [[23.62, 35.4], [35.78, 35.4]],
    }
    assert resolved["legs"]["node_ids"] == [0, 1]
    assert resolved["legs"]["interface"] == "socketcan"
    assert resolved["api"]["host"] == "127.0.0.1" and resolved["api"]["token"] == ""


def test_the_profile_is_the_quadruped_the_trials_know() -> None:
    settings = load_settings(PROFILE)
    # the legs stand where the simulator's quadruped and the task sampling put them
    assert leg_positions(settings) == dict(zip((0, 1), quadruped_legs_cm(settings), strict=True))
    reference = quadruped_settings(settings)
    assert reference.rig == settings.rig and reference.legs == settings.legs


def test_the_profile_runs_on_the_simulated_rig(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same profile, simulated: two legs, no gantry, the store where
    ``GRAINCTL_DATA_DIR`` (the service's) says, not the profile's ``data_dir``."""
    monkeypatch.setenv("GRAINCTL_DATA_DIR", str(tmp_path))
    data = load_settings(PROFILE).model_dump(mode="python")
    data["rig"]["backend"] = "sim"
    data["sim"]["speedup"] = 100.0
    data["legs"]["encoder_timeout_s"] = 0.3
    settings = parse_settings(data)
    with TestClient(create_app(settings, token="t", preload_model=False)) as client:
        status = client.get("/api/status").json()
    assert status["mode"] == "quadruped" and status["state"] == "idle", status
    assert sorted(status["devices"]) == ["camera", "leg0", "leg1"]
    assert status["gantry_position_mm"] is None
    assert any(tmp_path.iterdir()), "the trial store is not in $GRAINCTL_DATA_DIR"


def test_the_unit_runs_the_daemon_as_a_service() -> None:
    service = _unit()["Service"]
    assert service["Restart"] == ["on-failure"]
    assert service["User"] == ["grainctl"] and service["Group"] == ["grainctl"]
    assert service["WorkingDirectory"] == [INSTALL_DIR]
    assert service["EnvironmentFile"] == ["/etc/grainctl/grainctl.env"]
    assert "GRAINCTL_DATA_DIR=/var/lib/grainctl" in service["Environment"]
    assert service["StateDirectory"] == ["grainctl"]
    # uvicorn turns SIGINT into the daemon's graceful shutdown (motors stopped)
    assert service["KillSignal"] == ["SIGINT"]
    assert 5 <= int(service["TimeoutStopSec"][0]) <= 60
    exe, *args = service["ExecStart"][0].split()
    assert exe == f"{INSTALL_DIR}/.venv/bin/grainctl"
    parsed = build_parser().parse_args(args)
    assert parsed.command == "serve" and parsed.config == Path("/etc/grainctl/quadruped.toml")


def test_systemd_accepts_the_unit(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    # the unit as installed from this checkout (its ExecStart must exist)
    unit = tmp_path / "grainctl.service"
    unit.write_text(UNIT.read_text().replace(INSTALL_DIR, str(ROOT)))
    run = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify exits 0 on keys it ignores; it prints why
    assert run.returncode == 0 and not (run.stdout + run.stderr).strip(), run.stdout + run.stderr
