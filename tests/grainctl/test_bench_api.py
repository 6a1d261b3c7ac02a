"""The API benchmark's load client: plain HTTP/1.1 keep-alive requests and an event
stream against the daemon served on loopback."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import pytest

from bench.api import POLL_INTERVAL_S, ServerProcess, _Conn, _floor, _free_port
from tests.grainctl.api.support import live_server


async def _talk(url: str) -> tuple[list[int], list[str]]:
    conn = await _Conn.open(url)
    try:
        # one connection, several requests: keep-alive, each body read to its end
        codes = [await conn.get(p) for p in ("/api/health", "/api/status", "/api/nope")]
    finally:
        conn.close()
    events = await _Conn.open(url)
    try:
        code, headers = await events.head("/api/events")
        assert code == 200 and headers["content-type"].startswith("text/event-stream")
        lines: list[str] = []
        while not any(ln.startswith("data:") for ln in lines):
            lines.append((await asyncio.wait_for(events.reader.readline(), 10.0)).decode())
    finally:
        events.close()
    return codes, lines


def test_load_client_requests_and_follows_events(tmp_path: Path) -> None:
    with live_server(None, tmp_path) as server:
        codes, lines = asyncio.run(_talk(server.url))
    assert codes == [200, 200, 404]
    assert any(ln.strip() == "event: status" for ln in lines), lines
    data = next(ln for ln in lines if ln.startswith("data:"))
    assert json.loads(data.removeprefix("data:"))["state"] in ("idle", "fault")


def test_the_floor_runs_in_its_own_process_under_the_load(tmp_path: Path) -> None:
    doc = {"state": "idle", "trial": None, "last_trial": None}
    latencies = _floor(doc, 1.0, POLL_INTERVAL_S, tmp_path)
    # 8 pollers at 20 requests/s each for about a second, every one answered
    assert len(latencies) > 40, len(latencies)
    assert all(ms > 0 for ms in latencies)


def test_a_server_that_exits_at_start_is_named_with_its_error(tmp_path: Path) -> None:
    argv = [sys.executable, "-c", "import sys; sys.exit('no such config')"]
    server = ServerProcess(argv, {}, _free_port(), tmp_path / "serve.log", name="grainctl serve")
    with pytest.raises(RuntimeError, match="grainctl serve exited 1: no such config"):
        server.__enter__()
    server.close()
