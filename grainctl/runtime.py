"""The interpreter set up for device control, by the process's entry point only.

Two process-wide settings serve the loops that feed the legs' watchdog and answer the
API while other threads compute (the model, the emulators of "sim-in-process"):

- the heap frozen (``gc.freeze``): a full collection walks every tracked object with
  the interpreter stopped; with torch loaded that is 0.1-0.3 s, longer than the legs'
  0.2 s watchdog. What exists at :meth:`InterpreterTuning.__enter__` (imported modules,
  torch) is left out of the collector's passes (and what exists at each
  :meth:`InterpreterTuning.freeze_now`); what is created later is still collected;
- the GIL switch interval at 1 ms (the default is 5 ms): a thread that wants the
  interpreter waits up to this for it, the event loop at every wake-up.

:class:`InterpreterTuning` sets both and undoes both on exit. ``grainctl serve`` and
``grainctl sim`` enter it around their whole run; nothing else changes them.
"""

from __future__ import annotations

import gc
import sys
import threading
from types import TracebackType

SWITCH_INTERVAL_S = 0.001


class InterpreterTuning:
    """``with InterpreterTuning():`` the heap frozen and the switch interval short.

    Nested uses (a bench run inside the test session, say) leave both to the outermost,
    which alone sets them and undoes them."""

    _depth = 0  # entered and not yet left, in this process
    _lock = threading.Lock()

    def __init__(self, switch_interval_s: float = SWITCH_INTERVAL_S) -> None:
        if not switch_interval_s > 0:
            raise ValueError("switch_interval_s must be > 0")
        self.switch_interval_s = switch_interval_s
        self._previous: float | None = None
        self._entered = False

    def __enter__(self) -> InterpreterTuning:
        if self._entered:
            raise RuntimeError("InterpreterTuning is not reentrant")
        self._entered = True
        cls = type(self)
        with cls._lock:
            cls._depth += 1
            if cls._depth == 1:
                self._previous = sys.getswitchinterval()
                sys.setswitchinterval(self.switch_interval_s)
                gc.collect()
                gc.freeze()
        return self

    def freeze_now(self) -> None:
        """Collect, then leave what is alive now out of the collector's passes too: for an
        entry point that keeps loading between runs of the control loops (a test session
        between tests, whose objects would otherwise make each full pass longer)."""
        if not self._entered:
            raise RuntimeError("InterpreterTuning.freeze_now() outside its with block")
        if self._previous is not None:  # the outermost owns the freeze
            gc.collect()
            gc.freeze()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        cls = type(self)
        with cls._lock:
            cls._depth -= 1
            if self._previous is not None:
                gc.unfreeze()
                sys.setswitchinterval(self._previous)
        self._previous = None
        self._entered = False
