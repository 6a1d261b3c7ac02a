"""The simulated rig as its own process: ``grainctl sim`` + ``grainctl serve --config
<its config>`` (the hardware backend's code path), and ``rig.backend = "sim"``
(the daemon starts the simulator as its child)."""

from __future__ import annotations

import os
import signal
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from grainctl.config import load_settings
from tests.grainctl.served import Served, SimProcess, sim_children_of

TOKEN = "sim-process-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SIM = "[sim]\nspeedup = 20.0\n"
DEVICES = "[gantry]\nfeed_mm_min = 6000.0\n[legs]\nencoder_timeout_s = 0.3\n"
TRIAL = {
    "kind": "manipulate",
    "task": "single",
    "method": "baseline",
    "max_steps": 2,
    "seed": 3,
    "obstacles": [{"x_cm": 30.0, "y_cm": 14.0}],
    "targets": [{"x_cm": 35.0, "y_cm": 37.5}],
}


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Callable[[Path], Served]]:
    started: list[Served] = []

    def start(config: Path) -> Served:
        s = Served(config, tmp_path / "data", tmp_path / "serve.log", TOKEN)
        started.append(s)
        s.wait_up()
        return s

    yield start
    for s in started:
        s.stop(signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


@pytest.mark.timeout(240)
def test_serve_on_the_printed_config_completes_a_trial(
    sim_process: Callable[[str], SimProcess], serve: Callable[[Path], Served]
) -> None:
    sim = sim_process(SIM + DEVICES)
    printed = tomllib.loads(sim.config_out.read_text())
    assert printed["rig"]["backend"] == "hardware"
    assert printed["rig"]["sim_socket"] == str(sim.control)
    assert printed["legs"]["interface"] == "slcan"
    assert printed["gantry"]["port"].startswith("/dev/pts/")
    assert printed["legs"]["channel"].startswith("/dev/pts/")
    assert "sim" not in printed and "world" not in printed
    load_settings(sim.config_out)  # a valid config as written

    daemon = serve(sim.config_out)
    status = daemon.http.get("/api/status").json()
    assert status["backend"] == "hardware"
    r = daemon.http.post("/api/trials", json=TRIAL, headers=AUTH)
    assert r.status_code == 201, r.text
    trial_id = r.json()["id"]
    done = daemon.wait(f"/api/trials/{trial_id}", lambda t: t["status"] != "running", 180)
    assert done["status"] == "completed", done
    assert len(done["steps"]) >= 2  # the excavations, then the last observation
    # the world's ground truth came over the control channel: the obstacle was placed
    assert done["steps"][0]["obstacles_before"], done["steps"][0]
    daemon.stop(signal.SIGTERM)
    assert sim.proc.poll() is None  # the daemon's end is not the simulator's


@pytest.mark.timeout(240)
def test_the_child_simulator_ends_with_the_daemon_and_its_crash_is_a_device_fault(
    tmp_path: Path, serve: Callable[[Path], Served]
) -> None:
    config = tmp_path / "config.toml"
    config.write_text('[rig]\nbackend = "sim"\n' + SIM + DEVICES)
    daemon = serve(config)
    children = sim_children_of(daemon.proc.pid)
    assert len(children) == 1, children
    child = children[0]
    assert _alive(child)
    os.kill(child, signal.SIGKILL)  # the simulator crashes: as if every cable were pulled
    status = daemon.wait("/api/status", lambda d: d["state"] == "fault", 30)
    assert status["last_fault"], status
    devices = status["devices"]
    faulted = [name for name, d in devices.items() if isinstance(d, dict) and d.get("fault")]
    assert faulted, devices
    daemon.stop(signal.SIGTERM)
    assert daemon.proc.returncode in (0, -signal.SIGTERM)

    # a fresh daemon, closed: its child goes with it
    again = serve(config)
    (child,) = sim_children_of(again.proc.pid)
    again.stop(signal.SIGTERM)
    deadline = time.monotonic() + 10.0
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child)
