"""``grainctl serve`` killed (SIGKILL) in the middle of a manipulation trial, restarted.

(The same for ``grainctl collect``: tests/grainctl/test_collect.py,
test_sigkill_loses_no_completed_step.)
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from grainctl.store import TrialStatus, TrialStore
from tests.grainctl.served import Served

TOKEN = "crash-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
CONFIG = "[sim]\nspeedup = 20.0\n[gantry]\nfeed_mm_min = 6000.0\n[legs]\nencoder_timeout_s = 0.3\n"


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Callable[[], Served]]:
    config = tmp_path / "config.toml"
    config.write_text(CONFIG)
    started: list[Served] = []

    def start() -> Served:
        s = Served(config, tmp_path / "data", tmp_path / "serve.log", TOKEN)
        started.append(s)
        s.wait_up()
        return s

    yield start
    for s in started:
        s.stop(signal.SIGKILL)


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
    first.stop(signal.SIGKILL)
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
    second.stop(signal.SIGTERM)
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


@pytest.mark.timeout(300)
def test_sigkill_mid_queue_leaves_the_trial_interrupted_and_the_queue_goes_on(
    tmp_path: Path, serve: Callable[[], Served]
) -> None:
    first = serve()
    batch = {
        "kind": "manipulate",
        "methods": ["baseline"],
        "tasks": ["single"],
        "seeds": [1, 2, 3],
        "max_steps": 4,
        # a target the obstacle does not reach in a few steps: every trial runs 4 steps
        "obstacles": [{"x_cm": 20.0, "y_cm": 12.0}],
        "targets": [{"x_cm": 35.0, "y_cm": 37.5}],
    }
    r = first.http.post("/api/queue", json={"batch": batch}, headers=AUTH)
    assert r.status_code == 201, r.text
    one, two, three = (e["id"] for e in r.json()["entries"])
    q = first.wait("/api/queue", lambda q: q["current"] == two and q["trial_id"] is not None)
    second_trial = q["trial_id"]
    first.wait(f"/api/trials/{second_trial}", lambda t: t["n_steps"] >= 1)
    first.stop(signal.SIGKILL)

    again = serve()
    q = again.wait("/api/queue", lambda q: q["state"] == "empty", timeout=120)
    assert q["entries"] == []
    done = {e["id"]: e for e in q["done"]}
    assert [e["id"] for e in q["done"]] == [three, two, one]  # newest first
    assert done[one]["status"] == "completed"
    assert done[two]["status"] == "interrupted" and done[two]["trial_id"] == second_trial
    assert done[three]["status"] == "completed"
    assert done[three]["trial_id"] > second_trial
    trial = again.http.get(f"/api/trials/{second_trial}").json()
    assert trial["status"] == "interrupted", trial
    third = again.http.get(f"/api/trials/{done[three]['trial_id']}").json()
    assert third["status"] == "completed" and third["seed"] == 3
