"""The HTTP server's own bounds, on a live loopback server: a request head over
``MAX_HEAD_BYTES`` is refused with 431 and the server goes on answering."""

from __future__ import annotations

import contextlib
import socket
from pathlib import Path

from grainctl.serve import MAX_HEAD_BYTES
from tests.grainctl.api.support import live_server


def _exchange(port: int, request: bytes) -> bytes:
    """Send ``request`` on a new connection; everything the server sends until it closes
    or goes quiet for 5 s."""
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as sock:
        # refused before all of it was read, the reply is still there
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            sock.sendall(request)
        out = b""
        while True:
            try:
                chunk = sock.recv(65536)
            except (TimeoutError, ConnectionResetError):
                return out
            if not chunk:
                return out
            out += chunk


def _get(path: str, extra: bytes = b"") -> bytes:
    head = b"GET " + path.encode() + b" HTTP/1.1\r\nHost: x\r\nConnection: close\r\n"
    return head + extra + b"\r\n"


def test_an_oversized_request_head_is_refused_and_the_server_goes_on(tmp_path: Path) -> None:
    with live_server(None, tmp_path) as srv:
        for head in (
            _get("/api/health", b"X-Big: " + b"a" * (4 * MAX_HEAD_BYTES) + b"\r\n"),
            _get("/api/health?" + "q" * (2 * MAX_HEAD_BYTES)),
            _get("/api/health", b"".join(b"X-%d: v\r\n" % i for i in range(MAX_HEAD_BYTES // 6))),
            # a head that never ends: refused once the bytes read pass the bound
            b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * (2 * MAX_HEAD_BYTES),
        ):
            reply = _exchange(srv.port, head)
            assert reply.startswith(b"HTTP/1.1 431 "), reply[:80]
        # a head under the bound, and a body over it (the body's own bound is the app's)
        ok = _exchange(srv.port, _get("/api/health", b"X-Fine: " + b"a" * 8000 + b"\r\n"))
        assert ok.startswith(b"HTTP/1.1 200 "), ok[:80]
        body = b"{" + b" " * (3 * MAX_HEAD_BYTES) + b"}"
        post = (
            b"POST /api/trials HTTP/1.1\r\nHost: x\r\nConnection: close\r\n"
            b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n" % len(body) + body
        )
        reply = _exchange(srv.port, post)
        assert reply.split(b" ")[1] in (b"401", b"413"), reply[:80]
