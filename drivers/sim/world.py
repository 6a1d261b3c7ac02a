"""The world hook between the simulated devices and whatever they act on.

The emulators report what the actuators did (gantry position, leg rotation) and
the camera twin asks for depth frames. Everything the emulators know about the
scene goes through :class:`World`; the granular slope implements it, and
:class:`FlatWorld` is the minimal stand-in (an undisturbed plane) for device tests.

Frames: gantry coordinates are millimetres of the two linear axes, origin at the
homed corner. Depth frames are ``(height, width)`` ``uint16`` in the camera's depth
units (1 mm by default, as a D435 ships), 0 meaning "no depth".

Emulators run in their own threads; :class:`LockedWorld` serialises their calls and
owns the simulated rig's clock (:class:`drivers.sim.clock.SimClock`), which it holds
while the world has an avalanche pending.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from drivers.sim.clock import SimClock

# Avalanche work per hold of the world's lock by the "sim-world" thread (CPU seconds);
# between two slices the camera and whoever queries the world may take the lock.
PHYSICS_SLICE_S = 0.005


@dataclass(frozen=True)
class DepthCameraModel:
    """Pinhole intrinsics of the depth stream (D435 depth at 640x480 by default)."""

    width: int = 640
    height: int = 480
    fx: float = 385.0  # px
    fy: float = 385.0  # px
    ppx: float = 320.0  # px
    ppy: float = 240.0  # px
    depth_unit_m: float = 0.001  # metres per z16 count
    fps: int = 15


class World(Protocol):
    camera: DepthCameraModel

    def set_gantry(self, x_mm: float, y_mm: float) -> None:
        """The gantry carriage is now at ``(x_mm, y_mm)``."""

    def turn_leg(self, node_id: int, delta_rev: float) -> None:
        """Leg ``node_id`` turned by ``delta_rev`` revolutions (signed) since the last call."""

    def render_depth(self) -> np.ndarray:
        """The scene as the camera sees it now: ``(height, width)`` uint16."""


class FlatWorld:
    """An undisturbed plane at ``distance_mm`` from the camera; legs dig nothing."""

    def __init__(self, camera: DepthCameraModel | None = None, distance_mm: float = 600.0) -> None:
        self.camera = camera or DepthCameraModel()
        self.gantry_mm = (0.0, 0.0)
        self.leg_rev: dict[int, float] = {}
        counts = round(distance_mm / (self.camera.depth_unit_m * 1000.0))
        self._frame = np.full((self.camera.height, self.camera.width), counts, dtype=np.uint16)

    def set_gantry(self, x_mm: float, y_mm: float) -> None:
        self.gantry_mm = (x_mm, y_mm)

    def turn_leg(self, node_id: int, delta_rev: float) -> None:
        self.leg_rev[node_id] = self.leg_rev.get(node_id, 0.0) + delta_rev

    def render_depth(self) -> np.ndarray:
        return self._frame.copy()


class LockedWorld:
    """Wraps a world so that calls from several emulator threads never interleave.

    With ``deferred=True`` the actuator reports (:meth:`set_gantry`, :meth:`turn_leg`)
    only enqueue and return at once; a "sim-world" thread applies them in order. The
    emulators' own timing (CAN heartbeats, encoder estimates, the watchdog) then never
    waits on a dig or an avalanche. Whoever takes :attr:`lock` or renders sees every
    report made before, because both apply the queue first. Call :meth:`start` and
    :meth:`close` in that mode.

    ``clock`` (default: a :class:`SimClock` at speed-up 1) is the simulated rig's time.
    From the moment a dig's avalanche is pending (a ``turn_leg`` report crossed the
    bottom of a revolution) until it has run, the clock is held: the avalanche is
    complete at the simulated time of its dig, whatever the CPU. In deferred mode the
    "sim-world" thread computes it, :data:`PHYSICS_SLICE_S` at a time with the lock let
    go between slices (the camera streams the slope as it was before the dig
    meanwhile); any query that needs the settled world finishes it first.
    """

    def __init__(
        self, world: World, *, deferred: bool = False, clock: SimClock | None = None
    ) -> None:
        self.inner = world
        self.camera = world.camera
        self.clock = clock if clock is not None else SimClock()
        self._holding = False  # this world holds self.clock (an avalanche is pending)
        # per emulator: the simulated time its reports are complete up to (inf: it moves
        # nothing now); see report_current / wait_current
        self._current: dict[str, float] = {}
        self._current_cv = threading.Condition()
        self._rlock = threading.RLock()
        self.lock = _ApplyingLock(self)
        self._deferred = deferred
        self._queue: queue.SimpleQueue[tuple[str, float, float]] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self) -> None:
        if self._deferred and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sim-world", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def set_gantry(self, x_mm: float, y_mm: float) -> None:
        self._report(("gantry", x_mm, y_mm))

    def turn_leg(self, node_id: int, delta_rev: float) -> None:
        self._report(("leg", float(node_id), delta_rev))

    def render_depth(self) -> np.ndarray:
        with self.lock:
            return self.inner.render_depth()

    # --- the world at a simulated time -------------------------------------------------
    #
    # Each emulator integrates its motion in its own thread, so at a given simulated time
    # one may not have reported its motion up to it yet (a thread the OS did not run). A
    # frame rendered then would show a leg where it was some milliseconds of wall time
    # (simulated seconds at speed-up) before. The emulators say how far their reports go;
    # the camera waits for them before it renders a frame of a simulated time.

    def report_current(self, name: str, sim_t: float) -> None:
        """Emulator ``name`` has reported every motion up to simulated time ``sim_t``
        (``math.inf``: it moves nothing until a new command, or it has stopped)."""
        with self._current_cv:
            self._current[name] = sim_t
            self._current_cv.notify_all()

    def wait_current(self, sim_t: float, timeout_s: float) -> bool:
        """Wait (at most ``timeout_s`` wall seconds) until every emulator has reported its
        motion up to simulated time ``sim_t``; False when one has not by then."""
        with self._current_cv:
            return self._current_cv.wait_for(
                lambda: min(self._current.values(), default=math.inf) >= sim_t, timeout_s
            )

    def reset(self, seed: int, obstacles: Sequence[tuple[str, float, float]]) -> None:
        """Reset the granular slope (``GranularWorld.reset``); its slope is relaxed before
        the lock is taken, so the camera goes on rendering meanwhile."""
        inner: Any = self.inner
        slope = inner.prepare_slope(seed)
        with self.lock:
            inner.reset(seed, obstacles=list(obstacles), slope=slope)

    def _report(self, item: tuple[str, float, float]) -> None:
        if self._deferred:
            self._queue.put(item)
        else:
            with self.lock:
                self._apply(item)

    def _apply(self, item: tuple[str, float, float]) -> None:
        kind, a, b = item
        if kind == "gantry":
            self.inner.set_gantry(a, b)
        else:
            self.inner.turn_leg(int(a), b)
        self._sync_clock()

    def _pending(self) -> bool:
        return bool(getattr(self.inner, "avalanche_pending", False))

    def _sync_clock(self) -> None:
        """Hold the clock while the world has physics pending, release it once done.
        Called with the lock held, after anything that may start or finish an avalanche."""
        pending = self._pending()
        if pending and not self._holding:
            self.clock.hold()
            self._holding = True
        elif not pending and self._holding:
            self.clock.release()
            self._holding = False

    def _apply_pending(self) -> None:
        # Called with the lock held.
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            self._apply(item)

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._pending():
                with self._rlock:
                    self._apply_pending()
                    advance = getattr(self.inner, "advance_avalanche", None)
                    if advance is not None:
                        advance(PHYSICS_SLICE_S)
                    self._sync_clock()
                time.sleep(0.0005)  # a lock is not handed over: let a waiting camera take it
                continue
            try:
                item = self._queue.get(timeout=0.05)
            except queue.Empty:
                continue
            with self._rlock:
                self._apply(item)
                self._apply_pending()


class _ApplyingLock:
    """The world's lock; taking it first applies every queued actuator report."""

    def __init__(self, world: LockedWorld) -> None:
        self._world = world

    def __enter__(self) -> _ApplyingLock:
        self._world._rlock.acquire()
        try:
            self._world._apply_pending()
        except BaseException:
            self._world._rlock.release()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self._world._sync_clock()  # a query may have finished the avalanche
        finally:
            self._world._rlock.release()
