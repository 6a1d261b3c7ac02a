"""Rig operations shared by the collection and the manipulation trials.

:class:`RigSteps` wraps an open :class:`grainctl.rig.Rig` and its calibration with the
moves a step is made of: move the gantry and wait for it, take a frame of the scene as
it is now (on the simulator: rendered after the world settled), observe it off the
event loop, move the gantry aside when it would hide an obstacle, excavate with a leg,
wait for the slope to settle and pace the excavations, and check for faults the devices
latched on their own. Times given in the rig's seconds are, on the wire-level simulated
rig, read off its clock (:class:`drivers.sim.clock.SimClock`, which stands still while
the world computes an avalanche: a settle ends once the avalanche of the dig before it
has run, however loaded the machine); on the direct rig they are divided by its
speedup.

Fault checking: every wait and motion first raises the first fault any device latched
(:class:`FaultLatch`, or a device's own ``fault``), even one no command has met yet.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from drivers.faults import DeviceFault
from grainctl.perception import observe
from rigspec.tank import gantry_to_slope

if TYPE_CHECKING:
    from drivers.odrive import Excavation, OdriveLeg
    from drivers.realsense import DepthFrame
    from drivers.sim.clock import SimClock
    from grainctl.perception import Calibration, Observation, PerceptionConfig
    from grainctl.rig import Rig

logger = logging.getLogger(__name__)

HOME_MM = (0.0, 0.0)
AT_MM = 0.05  # the gantry counts as at a target this close to it
GANTRY_ACCEL_MM_S2 = 500.0  # GRBL's $120/$121 on the rig (and the emulator's default)
MOTION_PHASES = ("move", "dig", "wait")
_T = TypeVar("_T")

# A leg standing on the slope seen from above, relative to its axis (u0, u1, v0, v1 cm),
# flattened: the C (parked upright, 6 cm long) and the motor and hub beside it. Used to
# blank fixed legs (the quadruped's) out of the frame before perception.
FIXED_LEG_MASK_CM = (
    -1.0, 1.0, -3.3, 3.3,
    -5.0, -1.0, -1.5, 1.5,
)  # fmt: skip
FIXED_LEG_TOP_CM = 8.0  # the parked C's tip above the prepared surface, with margin


class FaultLatch:
    """Pass as the rig's ``on_fault``: remembers the first fault and wakes the waits."""

    def __init__(self) -> None:
        self.fault: DeviceFault | None = None
        self._event: asyncio.Event | None = None

    def __call__(self, fault: DeviceFault) -> None:
        if self.fault is None:
            self.fault = fault
        self.event.set()

    @property
    def event(self) -> asyncio.Event:
        if self._event is None:
            self._event = asyncio.Event()
        return self._event

    def check(self) -> None:
        if self.fault is not None:
            raise self.fault

    def cause(self, fault: DeviceFault) -> DeviceFault:
        """The fault a trial ends with, given the one that reached it: the first fault
        latched here when there is one. Stopping everything after a fault makes other
        devices fail their commands (a gantry move "interrupted by stop()"), and one of
        those can reach the trial first; the first fault is the cause."""
        return self.fault if self.fault is not None else fault


def travel_s(dist_mm: float, v_mm_s: float, accel_mm_s2: float = GANTRY_ACCEL_MM_S2) -> float:
    """Duration of a straight move from rest to rest (trapezoidal speed profile)."""
    if dist_mm <= 0:
        return 0.0
    ramp = v_mm_s * v_mm_s / accel_mm_s2  # distance to reach v and stop again
    if dist_mm <= ramp:
        return 2.0 * math.sqrt(dist_mm / accel_mm_s2)
    return 2.0 * v_mm_s / accel_mm_s2 + (dist_mm - ramp) / v_mm_s


# --- where the gantry may stand for a frame ------------------------------------------


def footprint_clear(
    config: PerceptionConfig,
    at_mm: tuple[float, float],
    obstacles_cm: Sequence[tuple[float, float]],
    reach_cm: float,
) -> bool:
    """Whether the gantry's footprint (``config.gantry_mask_cm`` around the leg) with the
    gantry at ``at_mm`` stays ``reach_cm`` away from every obstacle centre ``(u, v)``."""
    lu, lv = gantry_to_slope(config.gantry_origin_cm, *at_mm)
    b = config.gantry_mask_cm
    for u, v in obstacles_cm:
        for i in range(0, len(b), 4):
            du = max(lu + b[i] - u, 0.0, u - (lu + b[i + 1]))
            dv = max(lv + b[i + 2] - v, 0.0, v - (lv + b[i + 3]))
            if math.hypot(du, dv) < reach_cm:
                return False
    return True


def aside_mm(
    config: PerceptionConfig,
    at_mm: tuple[float, float],
    obstacles_cm: Sequence[tuple[float, float]],
    reach_cm: float,
    x_limits_mm: tuple[float, float],
    step_mm: int = 10,
) -> tuple[float, float] | None:
    """The nearest gantry position across the slope (same ``y``, within ``x_limits_mm``)
    whose footprint is clear of every obstacle; None when there is none."""
    lo, hi = x_limits_mm
    x0, y0 = at_mm
    span = int(hi - lo) + step_mm
    for dx in sorted(range(-span, span + 1, step_mm), key=lambda d: (abs(d), d)):
        x = x0 + dx
        if dx and lo <= x <= hi and footprint_clear(config, (x, y0), obstacles_cm, reach_cm):
            return (x, y0)
    return None


def fixed_leg_pixel_mask(
    calib: Calibration,
    legs_cm: Sequence[tuple[float, float]],
    margin_cm: float = 0.6,
) -> np.ndarray:
    """``(H, W)`` bool: depth pixels that may show a fixed leg standing at ``legs_cm``
    (its C and hub, :data:`FIXED_LEG_MASK_CM`, from the surface up to
    :data:`FIXED_LEG_TOP_CM`)."""
    import cv2

    mask = np.zeros((calib.height, calib.width), dtype=np.uint8)
    b = FIXED_LEG_MASK_CM
    for lu, lv in legs_cm:
        for i in range(0, len(b), 4):
            u0, u1 = lu + b[i] - margin_cm, lu + b[i + 1] + margin_cm
            v0, v1 = lv + b[i + 2] - margin_cm, lv + b[i + 3] + margin_cm
            us = np.array([u0, u1, u1, u0] * 2)
            vs = np.array([v0, v0, v1, v1] * 2)
            hs = np.array([-2.0] * 4 + [FIXED_LEG_TOP_CM] * 4)
            x, y = calib.slope_to_pixel(us, vs, hs)
            pts = np.stack([np.asarray(x), np.asarray(y)], -1).astype(np.float32)
            hull = cv2.convexHull(pts).round().astype(np.int32)
            cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)


def blank_pixels(frame: DepthFrame, mask: np.ndarray) -> DepthFrame:
    """A copy of ``frame`` without depth (0) where ``mask`` is set."""
    depth = frame.depth.copy()
    depth[mask] = 0
    return dataclasses.replace(frame, depth=depth)


# --- one view of the scene -------------------------------------------------------------


@dataclass
class View:
    frame: DepthFrame
    obs: Observation
    truth: list[Any] | None  # simulator: the world's obstacle poses at the frame
    at_mm: tuple[float, float] | None  # the gantry's position (None: no gantry)


def seen(view: View) -> list[tuple[int, float, float]]:
    """Obstacles detected in this frame (tracks held from earlier frames left out)."""
    return [(o.id, o.u_cm, o.v_cm) for o in view.obs.obstacles if o.missed == 0]


class RigSteps:
    """The rig's step operations on an open rig (see the module docstring).

    ``expected`` is the number of obstacles on the slope (a frame seeing fewer is taken
    again aside); ``radius_cm`` the obstacles' contact radius. ``phase_s`` accumulates
    wall time per phase (``move``, ``frame``, ``observe``, ``dig``, ``wait``, ...), and
    ``motion_s`` the rig's own seconds of the motion phases (:data:`MOTION_PHASES`): the
    time they take on the rig (on the simulator, ``speedup`` times their wall time for
    the legs and waits; a gantry move's duration at its feed and acceleration, since the
    driver's status poll, at wall-clock rate, paces it).
    """

    def __init__(
        self,
        rig: Rig,
        calib: Calibration,
        faults: FaultLatch | None = None,
        *,
        frame_latency_s: float = 0.1,
        aside: bool = True,
        aside_clearance_cm: float = 2.0,
        radius_cm: float = 2.5,
        phase_s: dict[str, float] | None = None,
    ) -> None:
        self.rig = rig
        self.calib = calib
        self.faults = faults or FaultLatch()
        self.frame_latency_s = frame_latency_s
        self.aside = aside
        self.aside_clearance_cm = aside_clearance_cm
        self.radius_cm = radius_cm
        self.phase_s: dict[str, float] = phase_s if phase_s is not None else {}
        self.motion_s: dict[str, float] = {}
        self.counts: dict[str, int] = {}  # how often each phase ran
        self.scale = 1.0 / (rig.scene.speedup or 1.0)
        # the in-process simulated rig's clock (simulated seconds); None on hardware, on
        # the direct rig and for a simulator process, whose rig seconds are wall / scale
        self.clock: SimClock | None = rig.scene.clock
        self.expected = 0
        self.asides = 0
        self.last_dig: float | None = None  # rig_now() at the start of the last excavation
        self.pixel_mask: np.ndarray | None = None  # depth pixels blanked before perception

    # --- faults ----------------------------------------------------------------------

    def check(self) -> None:
        """Raise the first fault any device latched, even one no command has met yet."""
        self.faults.check()
        for device in (self.rig.gantry, self.rig.legs, self.rig.camera):
            fault = getattr(device, "fault", None) if device is not None else None
            if fault is not None:
                raise fault

    def phase(self, name: str, since: float, rig_s: float | None = None) -> None:
        """Account the wall time since ``since`` to ``name``; for a motion phase also its
        duration on the rig (``rig_s``, default the wall time times the speedup)."""
        wall = time.monotonic() - since
        ph = self.phase_s
        ph[name] = ph.get(name, 0.0) + wall
        self.counts[name] = self.counts.get(name, 0) + 1
        if name in MOTION_PHASES:
            m = self.motion_s
            m[name] = m.get(name, 0.0) + (wall / self.scale if rig_s is None else rig_s)

    def rig_seconds(self, wall_s: float) -> float:
        """The rig's seconds of a stretch of ``wall_s`` accounted here: motion at the rig's
        pace, everything else (perception, decisions, records) at wall time."""
        motion_wall = sum(self.phase_s.get(p, 0.0) for p in MOTION_PHASES)
        return wall_s - motion_wall + sum(self.motion_s.values())

    # --- motion and time -------------------------------------------------------------

    async def move(self, target: tuple[float, float]) -> None:
        """Move the gantry to ``target`` mm and wait until it is idle there."""
        gantry = self.rig.gantry
        assert gantry is not None
        self.check()
        if math.dist(gantry.position_mm, target) <= AT_MM:
            return
        t = time.monotonic()
        travel = travel_s(math.dist(gantry.position_mm, target), gantry.config.feed_mm_min / 60.0)
        await gantry.move_to(*target)
        await gantry.wait_idle()
        self.phase("move", t, travel)

    async def sleep_until(self, deadline: float) -> None:
        """Wait until ``deadline`` (monotonic), woken early by a latched fault."""
        t = time.monotonic()
        remaining = deadline - t
        self.check()
        if remaining > 0:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remaining):
                    await self.faults.event.wait()
            self.check()
        self.phase("wait", t)

    def rig_now(self) -> float:
        """The rig's time (s): the simulated rig's clock, else the wall clock / scale."""
        if self.clock is not None:
            return self.clock.now()
        return time.monotonic() / self.scale

    async def sleep_rig_until(self, deadline: float) -> None:
        """Wait until the rig's time :meth:`rig_now` reaches ``deadline``, woken early by
        a latched fault. On the simulated rig the wait lasts as long as its clock stands
        still (an avalanche being computed) on top of the wall time at its speedup."""
        t, start = time.monotonic(), self.rig_now()
        self.check()
        while (left := deadline - self.rig_now()) > 0:
            # a held clock: look again soon rather than sleep its whole speed-up time
            wall = max(left * self.scale, 0.001)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wall):
                    await self.faults.event.wait()
            self.check()
            if self.clock is None:
                break  # the wall clock does not stand still
        self.phase("wait", t, None if self.clock is None else self.rig_now() - start)

    async def settle(self, settle_s: float) -> None:
        """Wait ``settle_s`` of the rig's seconds."""
        await self.sleep_rig_until(self.rig_now() + settle_s)

    async def pace(self, interval_s: float) -> None:
        """Wait until ``interval_s`` (rig seconds) since the last excavation began."""
        if self.last_dig is not None:
            await self.sleep_rig_until(self.last_dig + interval_s)

    async def excavate(self, leg: OdriveLeg, direction: int = 1) -> Excavation:
        """One revolution of ``leg``."""
        self.check()
        t = time.monotonic()
        self.last_dig = start = self.rig_now()
        result = await leg.excavate(direction)
        # on the simulated rig its clock's seconds: it stands still while the dig's
        # avalanche is computed, which the wall time / speedup would count
        self.phase("dig", t, None if self.clock is None else self.rig_now() - start)
        return result

    # --- the scene -------------------------------------------------------------------

    async def reset_world(self, seed: int, obstacles: Sequence[tuple[str, float, float]]) -> None:
        """The scene reset with ``obstacles`` (kind, u, v cm): on the simulator a freshly
        smoothed slope with them; on hardware the technician's (nothing to do)."""
        t = time.monotonic()
        await self.rig.scene.reset(seed, obstacles)
        self.last_dig = None
        self.phase("reset", t)

    # --- frames ----------------------------------------------------------------------

    async def fresh_frame(self) -> tuple[DepthFrame, list[Any] | None]:
        """A frame of the scene as it is now, and on the simulator the world's truth."""
        assert self.rig.camera is not None
        t = time.monotonic()
        now = await self.rig.scene.settle(self.frame_latency_s)
        while not now.fresh(frame := await self._next_frame()):
            pass
        self.phase("frame", t)
        return frame, now.truth

    async def _next_frame(self) -> DepthFrame:
        assert self.rig.camera is not None
        self.check()
        return await self.rig.camera.next_frame()

    async def observe(
        self, prev: View | None, at_mm: tuple[float, float] | None, expected: int | None
    ) -> View:
        """A fresh frame, perceived off the event loop (``prev`` carries identities)."""

        frame, truth = await self.fresh_frame()
        t = time.monotonic()
        seen_frame = frame if self.pixel_mask is None else blank_pixels(frame, self.pixel_mask)
        # off the event loop: the drivers' keep-alive traffic (the legs' watchdog feed)
        # must not wait behind image processing
        obs = await asyncio.to_thread(
            observe,
            seen_frame,
            self.calib,
            prev.obs if prev is not None else None,
            gantry_mm=at_mm,
            expected=expected if prev is None else None,
        )
        self.phase("observe", t)
        return View(frame, obs, truth, at_mm)

    async def look(
        self, prev: View | None, at_mm: tuple[float, float] | None, expected: int | None = None
    ) -> View:
        """A frame of the scene as it is now, observed with the gantry at ``at_mm``; when
        the gantry hides (or is about to hide) an obstacle there, it first moves aside."""
        view = await self.observe(prev, at_mm, expected)
        if at_mm is None or not self.aside or self.rig.gantry is None:
            return view
        tracked = [(o.u_cm, o.v_cm) for o in view.obs.obstacles]
        if len(seen(view)) >= self.expected and self.clear(at_mm, tracked):
            return view
        to = self.aside_of(at_mm, tracked)
        if to is None:
            return view
        self.asides += 1
        await self.move(to)
        return await self.observe(prev, to, expected)

    def keep_aside(self, view: View, look_at: tuple[float, float]) -> bool:
        """Whether the frame just taken aside serves as the next one too (the gantry
        would hide an obstacle at ``look_at``)."""
        if not self.aside:
            return False
        tracked = [(o.u_cm, o.v_cm) for o in view.obs.obstacles]
        return len(seen(view)) >= self.expected and not self.clear(look_at, tracked)

    def clear(self, at_mm: tuple[float, float], obstacles: Sequence[tuple[float, float]]) -> bool:
        reach = self.radius_cm + self.aside_clearance_cm
        return footprint_clear(self.calib.config, at_mm, obstacles, reach)

    def aside_of(
        self, at_mm: tuple[float, float], obstacles: Sequence[tuple[float, float]]
    ) -> tuple[float, float] | None:
        assert self.rig.gantry is not None
        reach = self.radius_cm + self.aside_clearance_cm
        to = aside_mm(
            self.calib.config, at_mm, obstacles, reach, self.rig.gantry.config.soft_limit_x_mm
        )
        if to is None and math.dist(at_mm, HOME_MM) > AT_MM:
            return HOME_MM
        return to
