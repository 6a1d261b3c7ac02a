"""The API benchmark's load client: plain HTTP/1.1 keep-alive requests and an event
stream against the daemon served on loopback."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from bench.api import _Conn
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
