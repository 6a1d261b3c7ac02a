"""A simulated-rig daemon behind its API, with its emulators at hand, for the fault tests."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from drivers.sim.grbl_emulator import GrblEmulator
from drivers.sim.odrive_emulator import OdriveEmulator
from drivers.sim.realsense_twin import RealSenseTwin
from firmware_protocol import cansimple as cs
from grainctl.api import create_app
from grainctl.daemon import Daemon
from grainctl.store import TrialStore
from grainctl.trials.profiles import quadruped_settings
from tests.grainctl.api.support import AUTH, TOKEN, sim_settings

CTRL_X = 0x18  # GRBL soft reset
FEED_HOLD = ord("!")


@dataclass
class Lab:
    """The API client, its daemon, and the emulators under it."""

    client: TestClient
    daemon: Daemon

    @property
    def grbl(self) -> GrblEmulator:
        rig = self.daemon.rig
        assert rig is not None and rig.sim is not None and rig.sim.grbl is not None
        return rig.sim.grbl

    @property
    def odrive(self) -> OdriveEmulator:
        rig = self.daemon.rig
        assert rig is not None and rig.sim is not None and rig.sim.odrive is not None
        return rig.sim.odrive

    @property
    def camera(self) -> RealSenseTwin:
        rig = self.daemon.rig
        assert rig is not None and rig.sim is not None and rig.sim.camera is not None
        return rig.sim.camera

    @property
    def store(self) -> TrialStore:
        assert self.daemon.store is not None
        return self.daemon.store

    @property
    def node_ids(self) -> tuple[int, ...]:
        return self.daemon.settings.legs.node_ids

    def get(self, path: str) -> Any:
        r = self.client.get(path)
        assert r.status_code == 200, (path, r.status_code, r.text)
        return r.json()

    def post(self, path: str, body: Any = None) -> Any:
        return self.client.post(path, json=body, headers=AUTH)

    def wait(
        self, path: str, pred: Callable[[dict[str, Any]], bool], timeout: float = 20.0
    ) -> tuple[dict[str, Any], float]:
        """GET ``path`` until ``pred`` holds; its JSON and the monotonic time it held."""
        deadline = time.monotonic() + timeout
        while True:
            doc = self.get(path)
            now = time.monotonic()
            if pred(doc):
                return doc, now
            if now > deadline:
                raise AssertionError(f"{path}: condition not met in {timeout} s; last {doc}")
            time.sleep(0.005)

    def start_trial(self, body: dict[str, Any]) -> int:
        r = self.post("/api/trials", body)
        assert r.status_code == 201, r.text
        return int(r.json()["id"])

    def legs_stopped_since(self, t0: float) -> dict[int, str]:
        """Per node, how it was stopped after ``t0``: ``estop`` or ``idle`` (a command seen
        on the bus), ``tripped`` (its own watchdog), or ``""`` (still in closed loop)."""
        frames = self.odrive.received(since=t0)
        out: dict[int, str] = {}
        for n in self.node_ids:
            mine = [f for f in frames if f.node_id == n and not f.is_remote]
            if any(f.cmd_id == cs.CmdId.ESTOP for f in mine):
                out[n] = "estop"
            elif any(
                f.cmd_id == cs.CmdId.SET_AXIS_STATE
                and int.from_bytes(f.data[:4], "little") == cs.AxisState.IDLE
                for f in mine
            ):
                out[n] = "idle"
            elif self.odrive.axis(n).state != cs.AxisState.CLOSED_LOOP_CONTROL:
                out[n] = "tripped"
            else:
                out[n] = ""
        return out

    def gantry_stopped_since(self, t0: float) -> bool:
        """A soft reset or a feed hold reached the GRBL board after ``t0``."""
        return bool(self.grbl.realtime_times(CTRL_X, t0) or self.grbl.realtime_times(FEED_HOLD, t0))


@contextmanager
def lab(data_dir: Path, *, quadruped: bool = False, **sections: dict[str, Any]) -> Iterator[Lab]:
    """A started app (its lifespan opens the daemon and the simulated rig); ``quadruped``:
    the two-legged rig without gantry."""
    # the emulators in this interpreter: the faults are injected into them and their wire
    # logs read
    rig = {"backend": "sim-in-process", **sections.pop("rig", {})}
    settings = sim_settings(shared=False, rig=rig, **sections)
    if quadruped:
        settings = quadruped_settings(settings)
    app = create_app(settings, token=TOKEN, data_dir=data_dir, preload_model=False)
    with TestClient(app, raise_server_exceptions=False) as client:
        yield Lab(client, app.state.daemon)
