"""``grainctl queue ...`` against a served daemon."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from bench.api import ServerThread
from grainctl.cli import build_parser, main
from grainctl.queue_cli import _seeds
from tests.grainctl.api.support import TOKEN, live_server


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ServerThread]:
    build_parser()  # the CLI's plugins imported before the rig runs (see test_client.py)
    with live_server(None, tmp_path) as s:
        yield s


def test_seed_ranges() -> None:
    assert _seeds("1,2,5-8") == [1, 2, 5, 6, 7, 8]
    with pytest.raises(Exception, match="1,2,5-8"):
        _seeds("one")


def test_batch_add_move_rm_pause_resume_list(
    server: ServerThread, capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["--url", server.url, "--token", TOKEN]
    assert main(["queue", "pause", *common]) == 0
    assert capsys.readouterr().out.strip() == "queue paused"
    batch = ["--kind", "manipulate", "--methods", "baseline", "--tasks", "single"]
    rc = main(["queue", "batch", *common, *batch, "--seeds", "1-2", "--max-steps", "1"])
    assert rc == 0
    assert capsys.readouterr().out.strip() == "queued 2 trials (entry 1-2); queue paused"
    add = ["--kind", "manipulate", "--task", "single", "--method", "baseline", "--seed", "7"]
    assert main(["queue", "add", *common, *add, "--max-steps", "1"]) == 0
    assert "(entry 3)" in capsys.readouterr().out
    assert main(["queue", "move", "3", "0", *common]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "queue paused: paused by the operator"
    assert [int(line.split()[0]) for line in lines[1:]] == [3, 1, 2]
    assert "seed 7" in lines[1] and "pending" in lines[1]
    assert main(["queue", "rm", "1", *common]) == 0
    assert capsys.readouterr().out.strip() == "entry 1 removed"
    # refused: named, exit 2, nothing changed
    assert main(["queue", "rm", "1", *common]) == 2
    assert "HTTP 404" in capsys.readouterr().err
    assert main(["queue", "add", *common, "--kind", "manipulate", "--method", "baseline"]) == 2
    assert "task" in capsys.readouterr().err

    assert main(["queue", "resume", *common]) == 0
    capsys.readouterr()
    q = wait_for_queue(server)
    assert [e["id"] for e in q["done"]] == [2, 3] and q["entries"] == []
    assert main(["queue", "list", "--url", server.url]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "queue empty" and out[1] == "done (newest first):"
    assert out[2].split()[:2] == ["2", "completed"] and "trial 2" in out[2]


def wait_for_queue(server: ServerThread, timeout: float = 60.0) -> dict[str, Any]:
    """The queue once it is empty (the condition is the event)."""
    deadline = time.monotonic() + timeout
    while True:
        q: dict[str, Any] = httpx.get(f"{server.url}/api/queue").json()
        if q["state"] == "empty" or time.monotonic() > deadline:
            return q
        time.sleep(0.05)
