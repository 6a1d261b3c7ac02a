from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from firmware_protocol import cansimple as cs
from tests.grainctl.api.support import AUTH, sim_settings, wait_for, wait_trial_end

JSON = {**AUTH, "Content-Type": "application/json"}
M = {"kind": "manipulate", "task": "single", "method": "baseline"}  # names what it runs
C = {"kind": "collect", "method": None}  # the plan group drawn


# --- bodies ----------------------------------------------------------------------------

# (body, field named by the error; None: the body as a whole)
# fmt: off
BAD_BODIES: list[tuple[Any, str | None]] = [
    ("not json", None),
    ([], None),
    ({"kind": "collect", "method": None, "foo": 1}, "foo"),
    ({"kind": "dig", "method": None}, "kind"),
    ({"kind": "collect", "method": "sideways"}, "method"),
    ({"kind": "collect", "method": None, "max_steps": 0}, "max_steps"),
    ({"kind": "collect", "method": None, "max_steps": "many"}, "max_steps"),
    ({"kind": "collect", "method": None, "seed": -1}, "seed"),
    ({"kind": "collect", "method": None, "seed": 2**70}, "seed"),
    ({"kind": "collect", "method": None,
      "obstacles": [{"x_cm": 30.0, "y_cm": 6.0 * i + 10} for i in range(5)]}, "obstacles"),
    ({"kind": "collect", "method": None, "obstacles": [{"x_cm": 1.0, "y_cm": 1.0}]}, "obstacles"),
    ({"kind": "collect", "method": None, "obstacles": [{"x_cm": 30.0}]}, "y_cm"),
    ({"kind": "collect", "method": None, "targets": [{"x_cm": 30.0, "y_cm": 30.0}]}, "targets"),
    ({"kind": "collect", "method": None, "obstacle": "sphere"}, "obstacle"),
    ({**M, "method": "telepathy"}, "method"),
    ({**M, "task": "juggle"}, "task"),
    ({**M, "k": 5}, "k"),
    ({**M, "targets": [{"x_cm": 30.0, "y_cm": 30.0 + i} for i in range(5)]}, "targets"),
    ({**M, "targets": [{"x_cm": 5.0, "y_cm": 5.0}]}, "targets"),  # outside
    ({**M, "targets": [{"id": 1, "x_cm": 30.0, "y_cm": 30.0}]}, "targets"),
    ({**M, "max_steps": 501}, "max_steps"),
    ({**M, "obstacles": [{"x_cm": 70.0, "y_cm": 30.0}]}, "obstacles"),
    ({**M, "confirm_reset": True}, "confirm_reset"),
    ({**M, "task": "quadruped"}, "task"),  # this rig has the gantry
]
# fmt: on


def test_bad_bodies_answer_422_naming_the_field(client: TestClient) -> None:
    for body, field in BAD_BODIES:
        if isinstance(body, str):
            r = client.post("/api/trials", content=body, headers=JSON)
        else:
            r = client.post("/api/trials", json=body, headers=AUTH)
        assert r.status_code == 422, (body, r.status_code, r.text)
        detail = r.json()["detail"]
        assert detail and detail[0]["loc"][0] == "body", (body, detail)
        if field is not None:
            assert field in detail[0]["loc"], (body, detail)
    # non-finite numbers (which Python's JSON reads) are refused too, and reported
    nan = '{"kind": "collect", "method": null, "seed": NaN}'
    r = client.post("/api/trials", content=nan, headers=JSON)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "seed"]
    r = client.post(
        "/api/trials",
        content='{"kind": "manipulate", "task": "single", "method": "baseline", '
        '"targets": [{"x_cm": Infinity, "y_cm": 1}]}',
        headers=JSON,
    )
    assert r.status_code == 422
    # bodies over 64 KiB are refused before they are parsed
    big = '{"kind": "collect", "method": "' + "x" * 70_000 + '"}'
    r = client.post("/api/trials", content=big, headers=JSON)
    assert r.status_code == 413
    assert client.get("/api/trials").json()["total"] == 0
    assert client.get("/api/status").json()["state"] == "idle"


def test_unknown_trials_answer_404(client: TestClient) -> None:
    assert client.get("/api/trials/99").status_code == 404
    assert client.post("/api/trials/99/abort", headers=AUTH).status_code == 404
    assert client.post("/api/trials/99/continue", headers=AUTH).status_code == 404
    assert client.get("/api/trials?limit=0").status_code == 422


# --- a collection trial ----------------------------------------------------------------


def test_collect_trial_runs_through_the_api(client: TestClient) -> None:
    r = client.post("/api/trials", json={**C, "max_steps": 2, "seed": 3}, headers=AUTH)
    assert r.status_code == 201, r.text
    trial_id = r.json()["id"]
    # one trial at a time
    again = client.post("/api/trials", json=C, headers=AUTH)
    assert again.status_code == 409
    st = client.get("/api/status").json()
    assert st["state"] == "running" and st["trial"]["id"] == trial_id

    trial = wait_trial_end(client, trial_id)
    assert trial["status"] == "completed" and trial["success"] is True, trial
    steps = trial["steps"]
    # two excavations, then the last frame without action
    assert [s["index"] for s in steps] == [0, 1, 2]
    assert steps[0]["action"] is not None and steps[1]["action"] is not None
    assert steps[2]["action"] is None
    for s in steps:
        (ob,) = s["obstacles_before"]
        assert 0.0 < ob["x_cm"] < 60.0 and 0.0 < ob["y_cm"] < 60.0
    assert steps[0]["action_pos_mm"] is not None and len(steps[0]["obstacles_after"]) == 1

    st = wait_for(client, "/api/status", lambda s: s["state"] == "idle")
    assert st["trial"] is None and st["last_trial"]["id"] == trial_id
    assert st["last_trial"]["success"] is True
    assert [o["id"] for o in st["obstacles"]] == [0]  # where the last frame saw it
    page = client.get("/api/trials?limit=1&offset=0").json()
    assert page["total"] == 1 and [t["id"] for t in page["trials"]] == [trial_id]
    assert page["trials"][0]["n_steps"] == 3
    assert client.get("/api/trials?limit=1&offset=1").json()["trials"] == []
    # the trial has ended: nothing to abort or continue
    assert client.post(f"/api/trials/{trial_id}/abort", headers=AUTH).status_code == 409
    assert client.post(f"/api/trials/{trial_id}/continue", headers=AUTH).status_code == 409


def _leg_idle(status: dict[str, Any]) -> bool:
    return bool(status["devices"]["leg0"]["state"] == "idle")


def test_collect_trial_waits_for_the_reset_until_continued(
    make_client: Callable[..., TestClient],
) -> None:
    # the emulators in this interpreter: the leg's board and its frames are read
    client = make_client(sim_settings(shared=False, rig={"backend": "sim-in-process"}))
    body = {
        **C,
        "max_steps": 1,
        "seed": 4,
        "confirm_reset": True,
        "obstacles": [{"x_cm": 31.0, "y_cm": 20.0}],
    }
    emulator = client.app.state.daemon.rig.sim.odrive  # type: ignore[attr-defined]
    wait_for(client, "/api/status", _leg_idle)  # no torque while the rig waits
    r = client.post("/api/trials", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    trial_id = r.json()["id"]
    st = wait_for(client, "/api/status", lambda s: s["state"] == "awaiting_reset")
    assert st["trial"]["awaiting_reset"] is True and st["trial"]["id"] == trial_id
    wait_for(client, "/api/status", _leg_idle)  # nor while a technician resets the tank
    assert emulator.axis(0).state is cs.AxisState.IDLE
    assert client.get(f"/api/trials/{trial_id}").json()["status"] == "awaiting_reset"
    assert client.post("/api/trials", json=C, headers=AUTH).status_code == 409
    assert client.post(f"/api/trials/{trial_id}/continue").status_code == 401

    t_continue = time.monotonic()
    r = client.post(f"/api/trials/{trial_id}/continue", headers=AUTH)
    assert r.status_code == 200
    trial = wait_trial_end(client, trial_id)
    assert trial["status"] == "completed" and trial["success"] is True
    # the excavation armed the leg; the end of the trial let it go again
    states = [
        int.from_bytes(f.data[:4], "little")
        for f in emulator.received(since=t_continue)
        if f.cmd_id == cs.CmdId.SET_AXIS_STATE and not f.is_remote
    ]
    assert cs.AxisState.CLOSED_LOOP_CONTROL in states, states
    assert states[-1] == cs.AxisState.IDLE, states
    wait_for(client, "/api/status", _leg_idle)
    # the obstacle was placed where the request said
    first = trial["steps"][0]["obstacles_before"][0]
    assert abs(first["x_cm"] - 31.0) < 1.0 and abs(first["y_cm"] - 20.0) < 1.5


def test_abort_ends_the_trial_aborted(client: TestClient) -> None:
    r = client.post("/api/trials", json={**C, "max_steps": 50}, headers=AUTH)
    trial_id = r.json()["id"]
    wait_for(client, f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1)
    r = client.post(f"/api/trials/{trial_id}/abort", headers=AUTH)
    assert r.status_code == 200
    trial = r.json()
    assert trial["status"] == "aborted" and trial["reason"] == "aborted by the operator"
    assert 1 <= trial["n_steps"] < 50
    st = wait_for(client, "/api/status", lambda s: s["state"] == "idle")
    assert st["trial"] is None and st["last_trial"]["status"] == "aborted"


def test_estop_during_a_trial_ends_it_estopped(client: TestClient) -> None:
    r = client.post("/api/trials", json={**C, "max_steps": 50}, headers=AUTH)
    trial_id = r.json()["id"]
    wait_for(client, f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1)
    r = client.post("/api/estop", headers=AUTH)
    assert r.status_code == 200 and r.json()["state"] == "estopped"
    trial = wait_trial_end(client, trial_id)
    assert trial["status"] == "estopped" and "emergency stop" in trial["reason"]
    # latched: no trial until the reset
    assert client.post("/api/trials", json=C, headers=AUTH).status_code == 409
    wait_for(client, "/api/status", lambda s: s["trial"] is None)
    r = client.post("/api/reset", headers=AUTH)
    assert r.status_code == 200 and r.json()["state"] == "idle"


# --- a manipulation trial ----------------------------------------------------------------


def test_manipulation_trial_reports_targets_and_outcome(client: TestClient) -> None:
    body = {**M, "max_steps": 2, "seed": 5}
    r = client.post("/api/trials", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    trial_id = r.json()["id"]
    st = client.get("/api/status").json()
    (target,) = st["targets"]  # drawn from the seed, inside the workspace
    assert 20.0 < target["x_cm"] < 40.0 and 25.0 < target["y_cm"] < 40.0
    trial = wait_trial_end(client, trial_id)
    assert trial["status"] == "completed" and trial["kind"] == "manipulate"
    assert trial["task"] == "single" and trial["method"] == "baseline"
    assert trial["targets"] == [[[target["x_cm"], target["y_cm"]]]]
    actions = [s["action"] for s in trial["steps"]]
    assert actions[-1] is None and 1 <= len(actions) <= 3
    assert all(0 <= a < 15 for a in actions[:-1])


@pytest.mark.parametrize("method", ["grain", "vector", "grain-plus"])
def test_learned_methods_run_with_their_shipped_models(client: TestClient, method: str) -> None:
    body = {**M, "method": method, "max_steps": 1, "seed": 2}
    r = client.post("/api/trials", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    trial = wait_trial_end(client, r.json()["id"])
    assert trial["status"] == "completed" and trial["method"] == method
    first = trial["steps"][0]
    assert first["predictions"]["decision"]["reason"]  # a model decided (or stopped)
    scores = first["predictions"]["decision"]["scores"]
    assert len(scores) == 15 and all(np.isfinite(scores))


# --- the depth view --------------------------------------------------------------------


def _png(r: Any) -> np.ndarray:
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def test_depth_view_is_a_png_and_503_without_a_frame(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client(sim_settings(sim={"world": "flat"}))
    img = _png(client.get("/api/camera/depth.png"))
    assert img.shape == (480, 640, 3)
    daemon = client.app.state.daemon  # type: ignore[attr-defined]
    assert daemon.rig is not None and daemon.rig.camera is not None
    camera = daemon.rig.camera
    saved = camera.latest
    camera.latest = lambda: None
    try:
        r = client.get("/api/camera/depth.png")
        assert r.status_code == 503 and "frame" in r.json()["detail"]
    finally:
        camera.latest = saved
    geo = client.get("/api/camera/geometry").json()
    assert geo["calibrated"] is True and len(geo["grid"]) == 15
    h = np.array(geo["pixel_to_slope"])
    for g in geo["grid"]:
        u, v, w = h @ np.array([g["px"], g["py"], 1.0])
        assert abs(u / w - g["x_cm"]) < 0.05 and abs(v / w - g["y_cm"]) < 0.05


def test_the_trial_list_is_read_once_per_change(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = client.app.state.daemon.store  # type: ignore[attr-defined]
    reads: list[int] = []
    list_trials = store.list_trials

    def counted(*args: Any, **kw: Any) -> Any:
        reads.append(1)
        return list_trials(*args, **kw)

    monkeypatch.setattr(store, "list_trials", counted)
    first = client.get("/api/trials").json()
    assert client.get("/api/trials").json() == first and len(reads) == 1
    assert client.get("/api/trials?limit=5").json()["limit"] == 5 and len(reads) == 2
    tid = store.create_trial("collect", "random").id
    page = client.get("/api/trials").json()
    assert page["total"] == first["total"] + 1 and page["trials"][0]["id"] == tid
    store.set_status(tid, "aborted", reason="test")
    assert client.get("/api/trials").json()["trials"][0]["status"] == "aborted"
    assert len(reads) == 4


def test_read_only_endpoints_need_no_token(client: TestClient) -> None:
    for path in ("/api/status", "/api/trials", "/api/health", "/api/camera/geometry"):
        assert client.get(path).status_code == 200, path
