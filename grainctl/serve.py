"""``grainctl serve``: the daemon and its API in one asyncio process (uvicorn)."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import uvicorn
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from grainctl.api import create_app
from grainctl.config import Settings, config_base
from grainctl.notify import require_secret
from grainctl.runtime import InterpreterTuning

# A request's line and headers, bytes: h11's default bound (httptools has none)
MAX_HEAD_BYTES = 16 * 1024


class _HeadTooLarge(Exception):
    pass


class BoundedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol that refuses, 431, and closes a connection whose request
    line and headers pass ``MAX_HEAD_BYTES``. httptools buffers a header however long it
    is, so without this one request could grow the daemon by any size. A head is measured
    by what httptools has handed over of it (the line, the complete headers) and, while it
    stays open, by every byte read after the read it began in (that read may also carry
    the end of the request before it, a pipelined body say, so it does not count)."""

    _head_open = False
    _head_began = False  # in the read being parsed
    _head_bytes = 0
    _too_large = False

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._head_open, self._head_began, self._head_bytes = True, True, 0
        self._too_large = False

    def _head_size(self) -> int:
        parsed = len(self.url) + sum(len(k) + len(v) + 4 for k, v in self.headers)  # "k: v\r\n"
        return max(parsed, self._head_bytes)

    def on_headers_complete(self) -> None:
        self._head_open = False
        if self._head_size() > MAX_HEAD_BYTES:
            self._too_large = True
            raise _HeadTooLarge  # httptools raises it on as a parser error: send_400_response
        super().on_headers_complete()

    def data_received(self, data: bytes) -> None:
        self._head_began = False
        open_before = self._head_open
        super().data_received(data)
        if not self._head_open or self.transport.is_closing():
            return
        if open_before and not self._head_began:
            self._head_bytes += len(data)
        if self._head_size() > MAX_HEAD_BYTES:
            self._refuse_head()

    def send_400_response(self, msg: str) -> None:
        if self._too_large:  # the parser stopped at on_headers_complete's raise
            self._refuse_head()
        else:
            super().send_400_response(msg)

    def _refuse_head(self) -> None:
        body = b"request line and headers over %d bytes" % MAX_HEAD_BYTES
        self.transport.write(
            STATUS_LINE[431]
            + b"content-type: text/plain; charset=utf-8\r\n"
            + b"content-length: %d\r\nconnection: close\r\n\r\n" % len(body)
            + body
        )
        self.transport.close()


def server_config(app: Any, **options: Any) -> uvicorn.Config:
    """uvicorn's settings for the daemon's app, ``options`` added: the plain asyncio event
    loop, and HTTP parsed by httptools (C) with a bounded head
    (:class:`BoundedHttpToolsProtocol`), which costs each request less of the interpreter
    the control loop shares than the pure-Python h11 does (``grainctl bench api``)."""
    return uvicorn.Config(
        app, http=BoundedHttpToolsProtocol, loop="asyncio", lifespan="on", **options
    )


def import_policy_code() -> None:
    """The learned policies' code (torch) imported before the heap is frozen, so that the
    collector's full passes leave it out (the lifespan's preload then finds it loaded);
    without torch the lifespan logs that the learned policies are unavailable. An entry
    point calls this before it enters :class:`grainctl.runtime.InterpreterTuning`."""
    with contextlib.suppress(ImportError):
        import grainctl.policy.predictor  # noqa: F401


def serve(
    settings: Settings,
    *,
    host: str | None = None,
    port: int | None = None,
    config_path: Path | None = None,
) -> int:
    # a relative data_dir is relative to the config file's folder
    base = config_base(config_path)
    # here, not in the lifespan: a missing webhook secret stops start-up with one line
    require_secret(settings.notify)
    app = create_app(settings, data_dir=settings.data_dir(base), config_path=config_path)
    server = uvicorn.Server(
        server_config(
            app,
            host=host or settings.api.host,
            port=port if port is not None else settings.api.port,
            log_level="info",
            # One process owns the devices: no reload, no workers.
            workers=1,
            # Open event streams (a dashboard tab) would hold the exit forever; the
            # lifespan's shutdown, which stops the motors, runs after this.
            timeout_graceful_shutdown=2,
        )
    )
    import_policy_code()
    # uvicorn turns SIGINT/SIGTERM into a graceful exit, which runs the lifespan's
    # shutdown: every device is stopped and closed once.
    with InterpreterTuning():
        server.run()
    return 0
