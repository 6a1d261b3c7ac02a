from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from tests.grainctl.api.support import AUTH, live_server


def _events(response: httpx.Response, out: list[tuple[str, Any]], done: threading.Event) -> None:
    kind, data = "message", []
    for line in response.iter_lines():
        if not line:
            if data:
                out.append((kind, json.loads("\n".join(data))))
                if (
                    kind == "state"
                    and out[-1][1]["state"] == "idle"
                    and any(k == "step" for k, _ in out)
                ):
                    done.set()
                    return
            kind, data = "message", []
        elif line.startswith("event:"):
            kind = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())


def test_events_stream_state_trial_and_steps(tmp_path: Path) -> None:
    got: list[tuple[str, Any]] = []
    done = threading.Event()
    with (
        live_server(None, tmp_path) as server,
        httpx.Client(base_url=server.url, timeout=httpx.Timeout(10.0, read=30.0)) as http,
        http.stream("GET", "/api/events") as response,
    ):
        assert response.headers["content-type"].startswith("text/event-stream")
        reader = threading.Thread(target=_events, args=(response, got, done), name="sse-reader")
        reader.start()
        r = http.post(
            "/api/trials", json={"kind": "collect", "method": None, "max_steps": 2}, headers=AUTH
        )
        assert r.status_code == 201
        trial_id = r.json()["id"]
        assert done.wait(30.0), got
        reader.join()
    kinds = [k for k, _ in got]
    assert kinds[0] == "status" and got[0][1]["state"] == "idle"
    states = [d["state"] for k, d in got if k == "state"]
    assert states == ["running", "idle"]
    statuses = [d["status"] for k, d in got if k == "trial"]
    assert statuses[0] == "pending" and statuses[-1] == "completed"
    assert "running" in statuses
    steps = [d for k, d in got if k == "step"]
    assert [s["index"] for s in steps] == [0, 1, 2]
    assert all(s["trial_id"] == trial_id for s in steps)
    assert steps[0]["action"] is not None and steps[-1]["action"] is None
    assert len(steps[0]["obstacles_before"]) == 1 and "predictions" in steps[0]
    # a step is published after it is recorded, and the trial ends after its last step
    assert kinds.index("step") < len(kinds) - 1 - kinds[::-1].index("trial")


def test_a_resumed_stream_replays_what_it_missed(tmp_path: Path) -> None:
    with (
        live_server(None, tmp_path) as server,
        httpx.Client(base_url=server.url, timeout=httpx.Timeout(10.0, read=30.0)) as http,
    ):
        body = {"kind": "collect", "method": None, "max_steps": 1}
        trial_id = http.post("/api/trials", json=body, headers=AUTH).json()["id"]
        while http.get(f"/api/trials/{trial_id}").json()["status"] != "completed":
            time.sleep(0.05)
        seen: list[tuple[int | None, str, Any]] = []
        with http.stream("GET", "/api/events", headers={"Last-Event-ID": "0"}) as response:
            ident, kind = None, "message"
            for line in response.iter_lines():
                if line.startswith("id:"):
                    ident = int(line[3:])
                elif line.startswith("event:"):
                    kind = line[6:].strip()
                elif line.startswith("data:"):
                    seen.append((ident, kind, json.loads(line[5:])))
                    ident, kind = None, "message"
                    last = seen[-1]
                    if last[1] == "trial" and last[2]["status"] == "completed":
                        break
    assert seen[0][1] == "status"
    ids = [i for i, _, _ in seen[1:]]
    assert ids == list(range(1, len(ids) + 1))  # every event since the start, in order
    assert [d["index"] for _, k, d in seen if k == "step"] == [0, 1]
