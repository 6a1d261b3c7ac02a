"""The trial queue over HTTP: what is refused (nothing queued), order, removal, moves,
pause and resume, the hold of an e-stop until the reset, and persistence."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from grainctl.tokens import TOKENS_FILE, create_token
from tests.grainctl.api.support import AUTH, wait_for

M = {"kind": "manipulate", "task": "single", "method": "baseline", "max_steps": 1}
C = {"kind": "collect", "method": None}


def _queue(client: TestClient) -> dict[str, Any]:
    doc: dict[str, Any] = client.get("/api/queue").json()
    return doc


def _loc(r: Any) -> list[Any]:
    assert r.status_code == 422, r.text
    return list(r.json()["detail"][0]["loc"])


def test_bad_entries_are_refused_and_nothing_is_queued(client: TestClient) -> None:
    bad = {**M, "task": "quadruped"}  # this rig has the gantry
    assert _loc(client.post("/api/queue", json={"trials": [M, bad]}, headers=AUTH)) == [
        "body", "trials", 1, "task",
    ]  # fmt: skip
    r = client.post("/api/queue", json={"trials": [M, {**M, "max_steps": 0}]}, headers=AUTH)
    assert _loc(r)[:3] == ["body", "trials", 1] and "max_steps" in _loc(r)
    r = client.post("/api/queue", json={"trials": [{"kind": "manipulate"}]}, headers=AUTH)
    assert r.status_code == 422
    outside = {**M, "targets": [{"x_cm": 5.0, "y_cm": 5.0}]}  # as POST /api/trials refuses
    r = client.post("/api/queue", json={"trials": [outside]}, headers=AUTH)
    assert _loc(r) == ["body", "trials", 0, "targets"] and "workspace" in r.text
    r = client.post("/api/queue", json={"trials": [M] * 1000}, headers=AUTH)
    assert r.status_code == 413  # over the 64 KiB body limit
    batch = {"kind": "manipulate", "methods": ["baseline"], "seeds": [1]}
    r = client.post("/api/queue", json={"batch": {**batch, "tasks": ["quadruped"]}}, headers=AUTH)
    assert _loc(r) == ["body", "batch", "tasks"]
    telepathy = {**batch, "tasks": ["single"], "methods": ["telepathy"]}
    r = client.post("/api/queue", json={"batch": telepathy}, headers=AUTH)
    assert _loc(r) == ["body", "batch", "methods"]
    big = {**batch, "tasks": ["single"], "seeds": list(range(101)), "repeats": 10}
    r = client.post("/api/queue", json={"batch": big}, headers=AUTH)
    assert _loc(r) == ["body", "batch"] and "1010 trials" in r.json()["detail"][0]["msg"]
    assert _loc(client.post("/api/queue", json={}, headers=AUTH)) == ["body"]
    r = client.post("/api/queue", json={"trials": [M], "batch": {**batch, "tasks": ["single"]}},
                    headers=AUTH)  # fmt: skip
    assert _loc(r) == ["body"]
    assert client.post("/api/queue", json={"trials": [M]}).status_code == 401
    q = _queue(client)
    assert q["entries"] == [] and q["done"] == [] and q["state"] == "empty"


def test_a_viewer_reads_the_queue_but_cannot_change_it(client: TestClient, tmp_path: Path) -> None:
    secret = create_token(tmp_path / TOKENS_FILE, "screen", "viewer")
    viewer = {"Authorization": f"Bearer {secret}"}
    assert client.post("/api/queue/pause", headers=AUTH).status_code == 200
    r = client.post("/api/queue", json={"trials": [M]}, headers=AUTH)
    entry = r.json()["entries"][0]["id"]
    for method, path, body in (
        ("POST", "/api/queue", {"trials": [M]}),
        ("DELETE", f"/api/queue/{entry}", None),
        ("POST", f"/api/queue/{entry}/move", {"position": 0}),
        ("POST", "/api/queue/resume", None),
    ):
        assert client.request(method, path, json=body, headers=viewer).status_code == 403, path
    q = client.get("/api/queue", headers=viewer).json()
    assert [e["id"] for e in q["entries"]] == [entry] and q["state"] == "paused"


def test_entries_run_in_queue_order_after_moves_and_removals(client: TestClient) -> None:
    assert client.post("/api/queue/pause", headers=AUTH).json()["state"] == "paused"
    r = client.post("/api/queue", json={"trials": [{**M, "seed": s} for s in (1, 2, 3)]},
                    headers=AUTH)  # fmt: skip
    assert r.status_code == 201, r.text
    a, b, c = (e["id"] for e in r.json()["entries"])
    r = client.post(f"/api/queue/{c}/move", json={"position": 0}, headers=AUTH)
    assert [e["id"] for e in r.json()["entries"]] == [c, a, b]
    assert _loc(client.post(f"/api/queue/{c}/move", json={"position": 3}, headers=AUTH)) == [
        "body", "position",
    ]  # fmt: skip
    assert client.delete(f"/api/queue/{b}", headers=AUTH).json()["id"] == b
    assert client.delete(f"/api/queue/{b}", headers=AUTH).status_code == 404
    assert client.post("/api/queue/999/move", json={"position": 0}, headers=AUTH).status_code == 404
    assert [e["id"] for e in _queue(client)["entries"]] == [c, a]
    assert client.get("/api/status").json()["queue"]["state"] == "paused"

    assert client.post("/api/queue/resume", headers=AUTH).status_code == 200
    q = wait_for(client, "/api/queue", lambda q: q["state"] == "empty", timeout=60)
    done = q["done"][::-1]  # oldest first
    assert [e["id"] for e in done] == [c, a]
    assert [e["status"] for e in done] == ["completed", "completed"]
    seeds = [client.get(f"/api/trials/{e['trial_id']}").json()["seed"] for e in done]
    assert seeds == [3, 1]
    assert q["entries"] == []


def test_an_estop_holds_the_queue_until_the_reset(client: TestClient) -> None:
    batch = {**C, "methods": [None], "seeds": [1, 2], "max_steps": 50}
    del batch["method"]
    r = client.post("/api/queue", json={"batch": batch}, headers=AUTH)
    assert r.status_code == 201, r.text
    first, second = (e["id"] for e in r.json()["entries"])
    q = wait_for(client, "/api/queue", lambda q: q["trial_id"] is not None)
    trial_id = q["trial_id"]
    assert q["current"] == first
    wait_for(client, f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1)
    # a manual trial while a queued one runs
    assert client.post("/api/trials", json={**C, "max_steps": 1}, headers=AUTH).status_code == 409
    assert client.delete(f"/api/queue/{first}", headers=AUTH).status_code == 409
    assert client.post("/api/estop", headers=AUTH).json()["state"] == "estopped"
    q = wait_for(client, "/api/queue", lambda q: q["current"] is None)
    assert q["state"] == "held" and "reset" in q["reason"]
    assert q["done"][0]["id"] == first and q["done"][0]["status"] == "estopped"
    assert [e["id"] for e in q["entries"]] == [second] and q["entries"][0]["status"] == "pending"
    assert client.get("/api/status").json()["queue"]["state"] == "held"

    assert client.post("/api/reset", headers=AUTH).status_code == 200
    q = wait_for(client, "/api/queue", lambda q: q["current"] == second and q["trial_id"])
    assert q["trial_id"] != trial_id
    client.post(f"/api/trials/{q['trial_id']}/abort", headers=AUTH)
    q = wait_for(client, "/api/queue", lambda q: q["state"] == "empty")
    assert q["done"][0]["id"] == second and q["done"][0]["status"] == "aborted"


def test_the_queue_is_kept_across_restarts(make_client: Callable[..., TestClient]) -> None:
    first = make_client()
    first.post("/api/queue/pause", headers=AUTH)
    r = first.post("/api/queue", json={"trials": [{**M, "seed": 4}, C]}, headers=AUTH)
    ids = [e["id"] for e in r.json()["entries"]]
    first.__exit__(None, None, None)

    second = make_client()
    q = _queue(second)
    assert q["state"] == "paused" and [e["id"] for e in q["entries"]] == ids
    assert q["entries"][0]["request"] == {**M, "seed": 4}
    assert q["entries"][1]["request"] == C  # the plan group drawn: method null kept
    r = second.post("/api/queue", json={"trials": [M]}, headers=AUTH)
    assert r.json()["entries"][0]["id"] == ids[-1] + 1


def test_an_estop_hold_is_kept_across_a_restart(make_client: Callable[..., TestClient]) -> None:
    first = make_client()
    assert first.post("/api/estop", headers=AUTH).json()["state"] == "estopped"
    r = first.post("/api/queue", json={"trials": [{**M, "seed": 5}]}, headers=AUTH)
    (entry,) = (e["id"] for e in r.json()["entries"])
    # the runner saves the hold of the latched e-stop
    wait_for(first, "/api/queue", lambda q: "estopped" in q["reason"] and q["state"] == "held")
    first.__exit__(None, None, None)

    # the restarted rig is idle, and the queue does not move it until resume
    second = make_client()
    assert second.get("/api/status").json()["state"] == "idle"
    q = _queue(second)
    assert q["state"] == "held" and "restart" in q["reason"] and "resume" in q["reason"]
    time.sleep(1.5)  # three of the runner's polls
    q = _queue(second)
    assert q["current"] is None and q["entries"][0]["status"] == "pending"
    assert second.get("/api/trials").json()["total"] == 0

    assert second.post("/api/queue/resume", headers=AUTH).status_code == 200
    q = wait_for(second, "/api/queue", lambda q: q["state"] == "empty", timeout=60)
    assert q["done"][0]["id"] == entry and q["done"][0]["status"] == "completed"
