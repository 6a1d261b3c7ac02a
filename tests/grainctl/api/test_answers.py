"""What the API answers is true: a refusal changed nothing, a reply shows the state after
the action, one rule for each field, and what the dashboard draws is served."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from grainctl.api import create_app
from grainctl.api.app import MAX_BODY_BYTES, STATIC_DIR
from grainctl.api.auth import FailedAuthLimiter
from grainctl.trials.runner import MAX_STEPS
from tests.grainctl.api.support import AUTH, TOKEN, sim_settings, wait_for, wait_trial_end

JSON = {**AUTH, "Content-Type": "application/json"}
BAD = {"Authorization": "Bearer wrong-token"}
M = {"kind": "manipulate", "task": "single", "method": "baseline"}
C = {"kind": "collect", "method": None}
BIG = b'{"x": "' + b"y" * (MAX_BODY_BYTES + 100) + b'"}'


def _chunks() -> Iterator[bytes]:  # no Content-Length: sent chunked
    for i in range(0, len(BIG), 8192):
        yield BIG[i : i + 8192]


def _refused(r: Any) -> None:
    assert r.status_code == 413, r.text
    assert r.headers["content-type"].startswith("application/json")
    assert "nothing was done" in r.json()["detail"]


def _oversized(client: TestClient, path: str) -> None:
    _refused(client.post(path, content=BIG, headers=JSON))
    _refused(client.post(path, content=_chunks(), headers=JSON))


def _state(client: TestClient) -> str:
    return str(client.get("/api/status").json()["state"])


# --- a refusal means nothing was done -----------------------------------------------------


def test_an_oversized_body_refused_estop_reset_or_start_changes_nothing(
    client: TestClient,
) -> None:
    _oversized(client, "/api/estop")
    assert _state(client) == "idle"
    assert client.post("/api/estop", headers=AUTH).status_code == 200
    _oversized(client, "/api/reset")
    assert _state(client) == "estopped"
    assert client.post("/api/reset", headers=AUTH).status_code == 200
    _oversized(client, "/api/trials")
    assert client.get("/api/trials").json()["total"] == 0
    assert _state(client) == "idle"


def test_an_oversized_body_refused_abort_or_continue_changes_nothing(
    client: TestClient,
) -> None:
    body = {**C, "max_steps": 1, "seed": 4, "confirm_reset": True}
    trial_id = client.post("/api/trials", json=body, headers=AUTH).json()["id"]
    wait_for(client, "/api/status", lambda s: s["state"] == "awaiting_reset")
    _oversized(client, f"/api/trials/{trial_id}/continue")
    _oversized(client, f"/api/trials/{trial_id}/abort")
    st = client.get("/api/status").json()
    assert st["state"] == "awaiting_reset" and st["trial"]["id"] == trial_id
    assert client.get(f"/api/trials/{trial_id}").json()["status"] == "awaiting_reset"
    r = client.post(f"/api/trials/{trial_id}/abort", headers=AUTH)
    assert r.status_code == 200 and r.json()["status"] == "aborted"


# --- a trial request names what it runs ----------------------------------------------------


def test_a_trial_request_names_kind_task_and_method(client: TestClient) -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({}, "kind"),
        ({"kind": "manipulate", "task": "single"}, "method"),
        ({"kind": "manipulate", "method": "baseline"}, "task"),
        ({"kind": "manipulate", "task": "single", "method": None}, "method"),
        ({"task": "single", "method": "baseline"}, "kind"),
        ({"kind": "collect"}, "method"),
    ]
    for body, field in cases:
        r = client.post("/api/trials", json=body, headers=AUTH)
        assert r.status_code == 422, (body, r.text)
        assert field in r.json()["detail"][0]["loc"], (body, r.json())
    assert client.get("/api/trials").json()["total"] == 0
    assert _state(client) == "idle"


# --- the right token is never refused -------------------------------------------------------


def test_the_right_token_is_never_rate_limited(tmp_path: Path) -> None:
    app = create_app(sim_settings(), token=TOKEN, data_dir=tmp_path, preload_model=False)
    app.state.auth_limiter = FailedAuthLimiter(max_failures=3, window_s=600.0)
    with TestClient(app) as c:
        for _ in range(5):
            c.post("/api/estop", headers=BAD)
        assert c.post("/api/estop", headers=BAD).status_code == 429
        r = c.post("/api/estop", headers=AUTH)
        assert r.status_code == 200 and r.json()["state"] == "estopped"
        assert c.post("/api/reset", headers=AUTH).status_code == 200
        assert c.post("/api/trials", json={}, headers=AUTH).status_code == 422
        assert c.post("/api/estop", headers=BAD).status_code == 429


# --- replies show the state after the action --------------------------------------------------


def test_the_estop_reply_shows_the_rig_after_the_stop(client: TestClient) -> None:
    body = {**M, "max_steps": 40, "seed": 3}
    trial_id = client.post("/api/trials", json=body, headers=AUTH).json()["id"]
    wait_for(client, f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1, timeout=30.0)
    r = client.post("/api/estop", headers=AUTH)
    assert r.status_code == 200
    st = r.json()
    assert st["state"] == "estopped"
    assert st["trial"] is None, st["trial"]
    assert st["last_trial"]["id"] == trial_id and st["last_trial"]["status"] == "estopped"
    assert st["devices"]["leg0"]["state"] != "closed_loop_control", st["devices"]


# --- one max_steps rule -----------------------------------------------------------------------


def test_max_steps_has_one_rule_in_the_schema_the_form_and_the_checks(
    client: TestClient,
) -> None:
    schema = client.get("/openapi.json").json()["components"]["schemas"]["TrialBody"]
    rule = next(a for a in schema["properties"]["max_steps"]["anyOf"] if a.get("type"))
    assert (rule["minimum"], rule["maximum"]) == (1, MAX_STEPS)
    form = (STATIC_DIR / "index.html").read_text()
    tag = re.search(r'<input id="max-steps"[^>]*>', form)
    assert tag is not None
    assert 'min="1"' in tag.group(0) and f'max="{MAX_STEPS}"' in tag.group(0)
    for kind in (M, C):
        for bad in (0, MAX_STEPS + 1, 10**9):
            r = client.post("/api/trials", json={**kind, "max_steps": bad}, headers=AUTH)
            assert r.status_code == 422 and "max_steps" in r.json()["detail"][0]["loc"]
            assert str(1 if bad < 1 else MAX_STEPS) in r.json()["detail"][0]["msg"]
    assert client.get("/api/trials").json()["total"] == 0


# --- what the dashboard draws ------------------------------------------------------------------


def test_the_geometry_has_the_workspace_that_trials_check(client: TestClient) -> None:
    geo = client.get("/api/camera/geometry").json()
    ((u0, v0, u1, v1),) = geo["workspace"]["regions"]
    inside = {"x_cm": (u0 + u1) / 2, "y_cm": (v0 + v1) / 2}
    outside = {"x_cm": u1 + 3.0, "y_cm": v1 + 3.0}
    r = client.post("/api/trials", json={**M, "max_steps": 1, "targets": [outside]}, headers=AUTH)
    assert r.status_code == 422 and "outside the workspace" in r.text
    r = client.post("/api/trials", json={**M, "max_steps": 1, "targets": [inside]}, headers=AUTH)
    assert r.status_code == 201, r.text
    wait_trial_end(client, r.json()["id"])


def test_the_gantry_rig_offers_no_quadruped_task(client: TestClient) -> None:
    tasks = client.get("/api/status").json()["tasks"]
    assert "quadruped" not in tasks and "single" in tasks
    assert 'value="quadruped"' not in (STATIC_DIR / "index.html").read_text()


def test_step_counts_agree_and_the_view_forgets_an_ended_trials_targets(
    client: TestClient,
) -> None:
    r = client.post("/api/trials", json={**M, "max_steps": 2, "seed": 5}, headers=AUTH)
    trial_id = r.json()["id"]
    assert client.get("/api/status").json()["targets"]
    # the live count and the history's agree while the trial runs
    wait_for(client, "/api/status", lambda s: (s["trial"] or {}).get("excavations", 0) >= 1)
    assert client.get("/api/trials").json()["trials"][0]["excavations"] >= 1
    trial = wait_trial_end(client, trial_id)
    dug = sum(s["action"] is not None for s in trial["steps"])
    assert trial["steps"][-1]["action"] is None  # the final look: no excavation
    assert trial["excavations"] == dug == trial["n_steps"] - 1
    assert client.get("/api/trials").json()["trials"][0]["excavations"] == dug
    st = client.get("/api/status").json()
    assert st["last_trial"]["excavations"] == dug
    assert st["targets"] == [] and st["predicted"] == []


# --- /docs offline ---------------------------------------------------------------------------


def test_docs_render_from_the_daemons_own_files(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    assert not re.findall(r"https?://", page.text), page.text
    assets = re.findall(r"""(?:src|href)=['"]([^'"]+)['"]""", page.text)
    assert any(a.endswith(".js") for a in assets) and any(a.endswith(".css") for a in assets)
    for a in assets:
        assert client.get(a).status_code == 200, a
    assert client.get("/redoc").status_code == 404  # it would need a CDN
