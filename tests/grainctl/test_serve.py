"""The HTTP server's own bounds, on a live loopback server: a request head over
``MAX_HEAD_BYTES`` is refused with 431 and the server goes on answering."""

from __future__ import annotations

import contextlib
import socket
import time
from pathlib import Path

from grainctl.serve import MAX_HEAD_BYTES
from tests.grainctl.api.support import live_server


def _exchange(port: int, *parts: bytes) -> bytes:
    """Send ``parts`` on a new connection, 0.2 s apart (so that each is its own read);
    everything the server sends until it closes or goes quiet for 5 s."""
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as sock:
        # refused before all of it was read, the reply is still there
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            for k, part in enumerate(parts):
                if k:
                    time.sleep(0.2)
                sock.sendall(part)
        out = b""
        while True:
            try:
                chunk = sock.recv(65536)
            except (TimeoutError, ConnectionResetError):
                return out
            if not chunk:
                return out
            out += chunk


def _get(path: str, extra: bytes = b"", close: bool = True) -> bytes:
    head = b"GET " + path.encode() + b" HTTP/1.1\r\nHost: x\r\n"
    return head + (b"Connection: close\r\n" if close else b"") + extra + b"\r\n"


def test_an_oversized_request_head_is_refused_and_the_server_goes_on(tmp_path: Path) -> None:
    big = b"a" * (2 * MAX_HEAD_BYTES)
    with live_server(None, tmp_path) as srv:
        for parts in (
            [_get("/api/health", b"X-Big: " + big + big + b"\r\n")],
            [_get("/api/health?" + "q" * (2 * MAX_HEAD_BYTES))],
            [_get("/api/health", b"".join(b"X-%d: v\r\n" % i for i in range(MAX_HEAD_BYTES // 6)))],
            # a head that never ends: refused at the first read past the bound
            [b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Big: ", big, big],
        ):
            reply = _exchange(srv.port, *parts)
            assert reply.startswith(b"HTTP/1.1 431 "), reply[:80]
        # a head under the bound
        ok = _exchange(srv.port, _get("/api/health", b"X-Fine: " + b"a" * 8000 + b"\r\n"))
        assert ok.startswith(b"HTTP/1.1 200 "), ok[:80]
        # a body over the head's bound (the body's own bound is the app's), and a request
        # pipelined behind it whose head begins in the same read and ends in the next
        body = b"{" + b" " * (3 * MAX_HEAD_BYTES) + b"}"
        post = (
            b"POST /api/trials HTTP/1.1\r\nHost: x\r\n"
            b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n" % len(body) + body
        )
        get = _get("/api/health")
        reply = _exchange(srv.port, post + get[:-10], get[-10:])
        assert reply.startswith(b"HTTP/1.1 401 "), reply[:80]
        assert reply.count(b"HTTP/1.1 200 ") == 1, reply[-200:]
