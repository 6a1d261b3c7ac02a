"""Where the event loop of a ``grainctl serve`` process spends its slow callbacks.

Put this folder on ``PYTHONPATH`` and every ``grainctl serve`` started with that
environment (also the one ``bench api`` starts) writes one line per event-loop callback
that took longer than ``LOOPWATCH_MS`` (default 2) of wall time to
``LOOPWATCH_DIR/loopwatch-<pid>.txt`` (default ``/tmp``)::

    PYTHONPATH=scripts/loopwatch .venv/bin/python -m bench.api --json

Each line: seconds since the process started, the callback's wall time, the CPU time of
the loop's thread in it (``time.thread_time``), the time the thread waited runnable for a
core in it (``/proc/self/task/<tid>/schedstat``, field 2), and what ran (a task's
coroutine, with the request's method and path where the task is a request's).
Wall time well above CPU time with the run-queue wait making up the difference is the
operating system giving the core to another thread or process; wall time above both is
waiting for the interpreter lock or a blocking call.
"""

from __future__ import annotations

import asyncio.events
import os
import sys
import threading
import time
from typing import Any

if any(a == "serve" for a in sys.argv):
    _LIMIT_S = float(os.environ.get("LOOPWATCH_MS", "2")) / 1e3
    _out = open(  # noqa: SIM115 - open for the process's life, line-buffered
        os.path.join(os.environ.get("LOOPWATCH_DIR", "/tmp"), f"loopwatch-{os.getpid()}.txt"),
        "w",
        buffering=1,
    )
    _t0 = time.perf_counter()
    _run = asyncio.events.Handle._run

    def _waited_ns(tid: int) -> int:
        with open(f"/proc/self/task/{tid}/schedstat") as f:
            return int(f.read().split()[1])

    def _what(handle: asyncio.events.Handle) -> str:
        cb: Any = getattr(handle, "_callback", None)
        task = getattr(cb, "__self__", None)
        if not isinstance(task, asyncio.Task):
            return repr(cb)[:160]
        coro: Any = task.get_coro()
        text = f"task {getattr(coro, '__qualname__', coro)}"
        owner = coro.cr_frame.f_locals.get("self") if getattr(coro, "cr_frame", None) else None
        scope = getattr(owner, "scope", None)
        if isinstance(scope, dict):
            text += f" {scope.get('method', '')} {scope.get('path', '')}"
        return text

    def _timed_run(self: asyncio.events.Handle) -> None:
        tid = threading.get_native_id()
        w0, c0, t0 = _waited_ns(tid), time.thread_time(), time.perf_counter()
        _run(self)
        wall = time.perf_counter() - t0
        if wall > _LIMIT_S:
            cpu = time.thread_time() - c0
            waited = (_waited_ns(tid) - w0) / 1e9
            _out.write(
                f"{t0 - _t0:.3f} s wall {wall * 1e3:.1f} ms cpu {cpu * 1e3:.1f} ms "
                f"runqueue {waited * 1e3:.1f} ms {_what(self)}\n"
            )

    asyncio.events.Handle._run = _timed_run  # type: ignore[method-assign]
