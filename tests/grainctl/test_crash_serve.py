"""``grainctl serve`` killed (SIGKILL) in the middle of a manipulation trial, restarted.

(The same for ``grainctl collect``: tests/grainctl/test_collect.py,
test_sigkill_loses_no_completed_step.)
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from grainctl.store import TrialStatus, TrialStore

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "crash-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
CONFIG = (
    "[sim]\nspeedup = 20.0\ndeadline_slack = 3.0\n"
    "[gantry]\nfeed_mm_min = 6000.0\n[legs]\nencoder_timeout_s = 0.3\n"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Served:
    """One ``grainctl serve`` process on a free loopback port."""

    def __init__(self, config: Path, data_dir: Path, log: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = dict(os.environ, GRAINCTL_DATA_DIR=str(data_dir), GRAINCTL_API_TOKEN=TOKEN)
        self._log = log.open("ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "grainctl.cli", "serve", "--config", str(config),
             "--host", "127.0.0.1", "--port", str(self.port)],
            cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        self.http = httpx.Client(base_url=self.url, timeout=10.0)

    def wait_up(self, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, "grainctl serve exited at start"
            try:
                if self.http.get("/api/status").json()["state"] == "idle":
                    return
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            time.sleep(0.1)
        raise AssertionError("grainctl serve did not come up")

    def wait(self, path: str, pred: Callable[[Any], bool], timeout: float = 60.0) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            assert self.proc.poll() is None, "grainctl serve exited"
            doc = self.http.get(path).json()
            if pred(doc):
                return doc
            assert time.monotonic() < deadline, f"{path}: not met; last {doc}"
            time.sleep(0.02)

    def kill(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.http.close()
        self._log.close()


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Callable[[], Served]]:
    config = tmp_path / "config.toml"
    config.write_text(CONFIG)
    started: list[Served] = []

    def start() -> Served:
        s = Served(config, tmp_path / "data", tmp_path / "serve.log")
        started.append(s)
        s.wait_up()
        return s

    yield start
    for s in started:
        s.kill(signal.SIGKILL)


@pytest.mark.timeout(240)
def test_sigkill_mid_trial_leaves_it_interrupted_with_every_step(
    tmp_path: Path, serve: Callable[[], Served]
) -> None:
    first = serve()
    # a target the obstacle does not reach in a few steps
    body = {
        "kind": "manipulate",
        "task": "single",
        "method": "baseline",
        "max_steps": 30,
        "seed": 3,
        "obstacles": [{"x_cm": 20.0, "y_cm": 12.0}],
        "targets": [{"x_cm": 35.0, "y_cm": 37.5}],
    }
    r = first.http.post("/api/trials", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    trial_id = r.json()["id"]
    first.wait(f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 2)
    first.kill(signal.SIGKILL)
    assert first.proc.returncode == -signal.SIGKILL

    data = tmp_path / "data"
    with TrialStore(data, readonly=True) as store:  # as the kill left it
        left = store.get_trial(trial_id)
        assert left.status is TrialStatus.RUNNING
        committed = [s.index for s in store.steps(trial_id)]
    assert len(committed) >= 2

    second = serve()
    trial = second.http.get(f"/api/trials/{trial_id}").json()
    assert trial["status"] == "interrupted" and "interrupted" in trial["reason"], trial
    assert [s["index"] for s in trial["steps"]] == committed
    # the restarted daemon runs trials again
    r = second.http.post("/api/trials", json={**body, "max_steps": 1}, headers=AUTH)
    assert r.status_code == 201, r.text
    again = r.json()["id"]
    done = second.wait(f"/api/trials/{again}", lambda t: t["status"] != "running")
    assert done["status"] == "completed", done
    second.kill(signal.SIGTERM)
    # a graceful exit (uvicorn re-raises the signal once its shutdown has run)
    assert second.proc.returncode in (0, -signal.SIGTERM)

    with TrialStore(data, readonly=True) as store:
        assert store.get_trial(trial_id).status is TrialStatus.INTERRUPTED
        steps = store.steps(trial_id)
        assert [s.index for s in steps] == committed
        for s in steps:
            assert store.load_frame(s).shape == (480, 640)
            assert s.obstacles_before
        report = store.check_integrity()
        assert report.ok, report.problems
        assert report.n_frames_checked >= len(committed) + 1
