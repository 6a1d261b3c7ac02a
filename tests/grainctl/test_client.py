from __future__ import annotations

import socket
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from bench.api import ServerThread
from grainctl.cli import build_parser, main
from grainctl.client import EXIT_STREAM_LOST, TOKEN_ENV, step_line
from tests.grainctl.api.support import TOKEN, live_server, wait_for


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ServerThread]:
    # the CLI's plugins imported before the rig runs: importing them beside it would take
    # the interpreter from the drivers' keep-alive traffic
    build_parser()
    with live_server(None, tmp_path) as s:
        yield s


def _status(server: ServerThread) -> dict[str, object]:
    doc: dict[str, object] = httpx.get(f"{server.url}/api/status").json()
    return doc


def test_start_follow_prints_each_step_and_the_outcome(
    server: ServerThread, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(TOKEN_ENV, TOKEN)
    args = ["trial", "start", "--url", server.url, "--kind", "collect", "--max-steps", "2"]
    rc = main([*args, "--seed", "2", "--follow"])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0, out
    assert out[0] == "trial 1 started"
    steps = [line for line in out if line.startswith("trial 1 step ")]
    assert [s.split(":")[0] for s in steps] == ["trial 1 step 0", "trial 1 step 1"]
    assert all("action" in s and "obstacle 0" in s for s in steps)
    assert any(line.startswith("trial 1 final frame (step 2)") for line in out)
    assert out[-1] == "trial 1 completed: success"

    assert main(["trial", "list", "--url", server.url]) == 0
    listed = capsys.readouterr().out
    assert "collect" in listed and "completed" in listed and "(1 of 1 trials)" in listed
    assert main(["trial", "show", "1", "--url", server.url]) == 0
    shown = capsys.readouterr().out.splitlines()
    assert shown[0].startswith("trial 1: collect") and shown[-1] == "trial 1 completed: success"
    assert len([s for s in shown if "step" in s]) == 3


def test_follow_through_a_reset_and_an_abort(
    server: ServerThread, capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["--url", server.url, "--token", TOKEN]
    codes: list[int] = []
    args = ["trial", "start", *common, "--kind", "collect", "--max-steps", "40"]
    follower = threading.Thread(
        target=lambda: codes.append(main([*args, "--confirm-reset", "--follow"])),
        name="follow",
    )
    follower.start()
    try:
        wait_for_state(server, "awaiting_reset")
        assert main(["trial", "continue", "1", *common]) == 0
        with httpx.Client(base_url=server.url) as http:
            wait_for(http, "/api/trials/1", lambda t: t["n_steps"] >= 1)  # type: ignore[arg-type]
        assert main(["trial", "abort", "1", *common]) == 0
    finally:
        follower.join(timeout=30.0)
    out = capsys.readouterr().out
    assert codes == [1], out  # the trial did not complete
    assert "trial 1: awaiting_reset: reset the tank, then run `grainctl trial continue 1`" in out
    assert "trial 1: running" in out and "trial 1 step 0:" in out
    assert "trial 1 aborted: aborted by the operator" in out


def wait_for_state(server: ServerThread, state: str) -> None:
    with httpx.Client(base_url=server.url) as http:
        wait_for(http, "/api/status", lambda s: s["state"] == state)  # type: ignore[arg-type]


def test_errors_name_the_cause(
    server: ServerThread, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    assert main(["trial", "abort", "1", "--url", server.url]) == 2
    assert "HTTP 401" in capsys.readouterr().err
    bad = ["trial", "start", "--url", server.url, "--token", TOKEN, "--kind", "collect"]
    assert main([*bad, "--max-steps", "0"]) == 2
    assert "HTTP 422: max_steps: Input should be greater than or equal to 1" in (
        capsys.readouterr().err
    )
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["trial", "list", "--url", f"http://127.0.0.1:{port}"]) == 2
    assert "cannot reach the daemon" in capsys.readouterr().err
    assert _status(server)["state"] == "idle"


def test_step_line_of_a_manipulation_step() -> None:
    line = step_line(
        {
            "trial_id": 7,
            "index": 3,
            "action": 4,
            "action_pos_mm": [297.0, 354.0],
            "obstacles_before": [{"id": 2, "x_cm": 30.0, "y_cm": 18.0}],
            "obstacles_after": [{"id": 2, "x_cm": 30.5, "y_cm": 21.25}],
            "predicted": [{"id": 2, "x_cm": 30.4, "y_cm": 21.0}],
        }
    )
    assert line == (
        "trial 7 step 3: action 4 at (297.00, 354.00) mm | obstacle 2 (30.00, 18.00) -> "
        "(30.50, 21.25) cm | predicted 2 (30.40, 21.00) cm"
    )
    final = step_line(
        {
            "trial_id": 7,
            "index": 4,
            "action": None,
            "obstacles_before": [{"id": 2, "x_cm": 30.5, "y_cm": 21.25}],
            "why": "stop: no excavation is predicted to bring the obstacles closer",
        }
    )
    assert final == (
        "trial 7 final frame (step 4): obstacles 2 at (30.50, 21.25) cm | why: stop: no "
        "excavation is predicted to bring the obstacles closer"
    )


class _Stream:
    """An event stream that yields its events, then drops (as a broken connection)."""

    def __init__(self, events: list[tuple[int, str, dict[str, object]]], start: int | None):
        self.events, self.last_id, self.closed = events, start, False

    def __iter__(self) -> Iterator[tuple[str, object]]:
        for ident, kind, data in self.events:
            self.last_id = ident
            yield kind, data

    def close(self) -> None:
        self.closed = True


class _Daemon:
    """The client's side of a daemon whose streams are scripted."""

    def __init__(self, streams: list[list[tuple[int, str, dict[str, object]]]], status: str):
        self.streams, self.status, self.resumed_after = streams, status, list[object]()

    def events(self, last_event_id: int | None = None) -> _Stream:
        from grainctl.client import ClientError

        self.resumed_after.append(last_event_id)
        if not self.streams:
            raise ClientError("cannot reach the daemon")
        return _Stream(self.streams.pop(0), last_event_id)

    def show(self, trial_id: int) -> dict[str, object]:
        return {"id": trial_id, "status": self.status, "success": True, "reason": None}


def _step(trial_id: int, index: int) -> dict[str, object]:
    return {"trial_id": trial_id, "index": index, "action": 3, "obstacles_before": [],
            "obstacles_after": [], "predicted": []}  # fmt: skip


def test_follow_resumes_a_dropped_stream_after_its_last_event(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from grainctl.client import follow

    first = _Stream([(7, "step", _step(1, 0))], None)
    daemon = _Daemon([[(8, "step", _step(1, 1))]], "running")
    rc = follow(daemon, first, 1, sys.stdout, wait_s=0.0, reconnects=3)  # type: ignore[arg-type]
    # the second stream dropped too, and then no stream could be had: the trial runs on
    assert rc == EXIT_STREAM_LOST
    assert daemon.resumed_after == [7, 8, 8]  # 3 tries, each from the last event
    out, err = capsys.readouterr()
    assert "trial 1 step 0:" in out and "trial 1 step 1:" in out
    assert "completed" not in out and "trial 1 running" not in out  # no outcome printed
    assert "could not be resumed" in err and "trial 1 has not ended" in err


def test_follow_prints_the_outcome_once_the_resumed_stream_shows_the_end(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from grainctl.client import follow

    first = _Stream([(7, "step", _step(1, 0))], None)
    daemon = _Daemon([[(9, "trial", {"id": 1, "status": "completed"})]], "running")

    def shown_after_end(trial_id: int) -> dict[str, object]:
        # the trial runs until the resumed stream says it ended
        done = not daemon.streams
        return {"id": trial_id, "status": "completed" if done else "running", "success": True}

    daemon.show = shown_after_end  # type: ignore[method-assign]
    rc = follow(daemon, first, 1, sys.stdout, wait_s=0.0)  # type: ignore[arg-type]
    assert rc == 0 and daemon.resumed_after == [7]
    assert capsys.readouterr().out.splitlines()[-1] == "trial 1 completed: success"
