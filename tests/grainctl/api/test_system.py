from __future__ import annotations

import re
from collections.abc import Callable

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from grainctl.config import parse_settings
from tests.grainctl.api.support import AUTH


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client(parse_settings({"sim": {"world": "flat", "speedup": 20.0}}))


def test_health_and_status(client: TestClient) -> None:
    assert client.get("/api/health").json() == {"status": "ok"}
    st = client.get("/api/status").json()
    assert st["state"] == "idle"
    assert set(st["devices"]) == {"gantry", "leg0", "camera"}
    assert st["devices"]["gantry"]["homed"] is True


def test_requests_are_answered_on_the_event_loop(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a plain-def handler or dependency runs in the thread pool: a thread hop (and a
    # wait for the interpreter lock) in every request
    import anyio.to_thread

    hops: list[object] = []
    run_sync = anyio.to_thread.run_sync

    async def counted(func: Callable[..., object], *args: object, **kw: object) -> object:
        hops.append(func)
        return await run_sync(func, *args, **kw)

    monkeypatch.setattr(anyio.to_thread, "run_sync", counted)
    assert client.get("/api/status").status_code == 200
    assert client.get("/api/trials").status_code == 200
    assert client.post("/api/estop", headers=AUTH).status_code == 200
    assert client.post("/api/estop").status_code == 401
    assert hops == []


def test_every_mutating_route_needs_the_token(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    mutating = [
        (re.sub(r"\{[^}]+\}", "1", path), method.upper())
        for path, ops in paths.items()
        for method in ops
        if method.upper() not in ("GET", "HEAD", "OPTIONS")
    ]
    # routes left out of the schema too
    hidden = [
        (re.sub(r"\{[^}]+\}", "1", route.path), method)
        for route in client.app.routes  # type: ignore[attr-defined]
        if isinstance(route, APIRoute) and not route.include_in_schema
        for method in route.methods
        if method not in ("GET", "HEAD", "OPTIONS")
    ]
    expected = {"/api/estop", "/api/reset", "/api/trials", "/api/trials/1/abort",
                "/api/trials/1/continue", "/api/queue", "/api/queue/1/move",
                "/api/queue/pause", "/api/queue/resume", "/api/queue/1"}  # fmt: skip
    assert expected <= {p for p, _ in mutating}, mutating
    for path, method in mutating + hidden:
        # a new window of failed authentications for each route (429 after too many)
        client.app.state.auth_limiter = None  # type: ignore[attr-defined]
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
