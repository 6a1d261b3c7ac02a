"""The simulated rig's clock: simulated seconds that never run ahead of the physics.

:class:`SimClock` runs at wall time x ``speedup`` and stands still while it is held.
The shared world (:class:`drivers.sim.world.LockedWorld`) holds it while the granular
world has an avalanche pending: an avalanche is instantaneous in simulated time, so
it is complete at the simulated moment of its dig however long the CPU takes to
compute it, and a slow or loaded machine stretches wall time instead of letting the
legs, the gantry and the waits of a trial run on past physics not yet computed.

What moves in the world reads this clock (the emulators' motion, homing and dwell);
what keeps wall-clock rates on the rig (heartbeats, encoder broadcasts, status
replies, the watchdog, the camera's 15 Hz stream, serial byte time) does not: that
periodic traffic is real time on the real rig too, and it perturbs no physics.

Times: ``now()`` is simulated seconds since the clock was made (it starts at 0);
``wall`` is the wall clock it reads (``time.monotonic`` by default), seconds.
Thread-safe; ``now()`` never decreases.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable


class SimClock:
    """Simulated seconds: wall time x ``speedup``, standing still while held."""

    def __init__(self, speedup: float = 1.0, wall: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError("speedup must be > 0")
        self.speedup = float(speedup)
        self._wall = wall
        self._lock = threading.Lock()
        self._base_sim = 0.0  # simulated seconds at _base_wall
        self._base_wall = wall()
        self._holds = 0
        self.held_wall_s = 0.0  # wall seconds spent held, in total
        self._held_since = 0.0

    def now(self) -> float:
        """Simulated seconds now."""
        return self.at(self._wall())

    def at(self, wall_t: float) -> float:
        """Simulated seconds at wall time ``wall_t`` (an instant of the recent past, a
        frame's arrival say): never before the clock last stood still or started."""
        with self._lock:
            if self._holds:
                return self._base_sim
            return self._base_sim + max(0.0, wall_t - self._base_wall) * self.speedup

    @property
    def held(self) -> bool:
        with self._lock:
            return self._holds > 0

    def hold(self) -> None:
        """Stop the clock (holds nest: it runs again once each is released)."""
        with self._lock:
            if self._holds == 0:
                w = self._wall()
                self._base_sim += max(0.0, w - self._base_wall) * self.speedup
                self._base_wall = w
                self._held_since = w
            self._holds += 1

    def release(self) -> None:
        """Let the clock run again from where it stood."""
        with self._lock:
            if self._holds == 0:
                raise RuntimeError("SimClock.release() without a hold")
            self._holds -= 1
            if self._holds == 0:
                w = self._wall()
                self.held_wall_s += max(0.0, w - self._held_since)
                self._base_wall = w

    def wall_until(self, sim_t: float) -> float:
        """Wall seconds until simulated time ``sim_t`` if the clock runs on meanwhile (0
        when it is past); while held, the wall time it would take from now on release."""
        return max(0.0, sim_t - self.now()) / self.speedup
