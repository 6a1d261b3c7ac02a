from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from grainctl.api import create_app
from grainctl.config import parse_settings

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def client() -> Iterator[TestClient]:
    settings = parse_settings({"sim": {"world": "flat", "speedup": 20.0}})
    with TestClient(create_app(settings, token=TOKEN)) as c:
        yield c


def test_health_and_status(client: TestClient) -> None:
    assert client.get("/api/health").json() == {"status": "ok"}
    st = client.get("/api/status").json()
    assert st["state"] == "idle"
    assert set(st["devices"]) == {"gantry", "leg0", "camera"}
    assert st["devices"]["gantry"]["homed"] is True


def test_every_mutating_route_needs_the_token(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    mutating = [
        (path.replace("{id}", "1"), method.upper())
        for path, ops in paths.items()
        for method in ops
        if method.upper() not in ("GET", "HEAD", "OPTIONS")
    ]
    assert mutating, "no mutating routes found"
    for path, method in mutating:
        assert client.request(method, path).status_code == 401, path
        bad = {"Authorization": "Bearer wrong"}
        assert client.request(method, path, headers=bad).status_code == 401, path
    assert client.get("/api/status").json()["state"] == "idle"


def test_estop_latches_until_reset(client: TestClient) -> None:
    r = client.post("/api/estop", headers=AUTH)
    assert r.status_code == 200 and r.json()["state"] == "estopped"
    assert client.post("/api/estop", headers=AUTH).json()["state"] == "estopped"  # idempotent
    assert client.get("/api/status").json()["state"] == "estopped"
    r = client.post("/api/reset", headers=AUTH)
    assert r.status_code == 200 and r.json()["state"] == "idle"
