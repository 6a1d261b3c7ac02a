from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from bench.api import ServerThread
from grainctl.cli import build_parser, main
from grainctl.client import TOKEN_ENV, step_line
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
    assert "HTTP 422: max_steps: max_steps must be within 1-1000" in capsys.readouterr().err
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
