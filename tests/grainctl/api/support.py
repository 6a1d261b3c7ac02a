"""Helpers of the API tests: settings of a fast simulated rig, waits on the API."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from bench.api import ServerThread
from grainctl.config import Settings, parse_settings
from tests.sim_pool import shared_sim

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TERMINAL = ("completed", "aborted", "fault", "estopped", "interrupted")
# The granular slope, time 100x, the gantry's maximum feed, the legs' encoder deadline
# relaxed as for the trials on the simulator (grainctl.trials.profiles).
SIM: dict[str, Any] = {
    "sim": {"speedup": 100.0},
    "gantry": {"feed_mm_min": 6000.0},
    "legs": {"encoder_timeout_s": 0.3},
}


def sim_settings(*, shared: bool = True, **sections: dict[str, Any]) -> Settings:
    """The fast simulated rig with ``sections`` added; ``shared``: reached in the module's
    shared simulator process (:func:`tests.sim_pool.shared_sim`), else as configured
    (``rig.backend = "sim"`` starts a simulator child of its own)."""
    data = {k: dict(v) for k, v in SIM.items()}
    for key, value in sections.items():
        data.setdefault(key, {}).update(value)
    settings = parse_settings(data)
    return shared_sim(settings) if shared else settings


def wait_for(
    client: TestClient, path: str, pred: Callable[[dict[str, Any]], bool], timeout: float = 20.0
) -> dict[str, Any]:
    """GET ``path`` until ``pred`` holds for its JSON (the condition is the event)."""
    deadline = time.monotonic() + timeout
    while True:
        doc: dict[str, Any] = client.get(path).json()
        if pred(doc):
            return doc
        if time.monotonic() > deadline:
            raise AssertionError(f"{path}: condition not met in {timeout} s; last {doc}")
        time.sleep(0.02)


def wait_trial_end(client: TestClient, trial_id: int, timeout: float = 30.0) -> dict[str, Any]:
    return wait_for(client, f"/api/trials/{trial_id}", lambda t: t["status"] in TERMINAL, timeout)


def live_server(settings: Settings | None, data_dir: Path) -> ServerThread:
    """uvicorn serving a new app on a free loopback port, in a thread (a context manager)."""
    from grainctl.api import create_app

    app = create_app(
        settings or sim_settings(), token=TOKEN, data_dir=data_dir, preload_model=False
    )
    return ServerThread(app, name="test-api-server")
