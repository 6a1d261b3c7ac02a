"""Apps on the simulated rig, each with its own data directory."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from grainctl.api import create_app
from grainctl.config import Settings
from tests.grainctl.api.support import TOKEN, sim_settings


@pytest.fixture
def make_client(tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """``make_client(settings=None)``: a started app (the lifespan runs) in ``tmp_path``."""
    clients: list[TestClient] = []

    def make(settings: Settings | None = None) -> TestClient:
        app = create_app(
            settings or sim_settings(), token=TOKEN, data_dir=tmp_path, preload_model=False
        )
        c = TestClient(app)
        c.__enter__()
        clients.append(c)
        return c

    yield make
    for c in reversed(clients):
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()
