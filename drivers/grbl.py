"""The gantry: a GRBL 1.1 board over a serial tty, as an asyncio driver.

``async with GrblGantry(GrblConfig(port="/dev/ttyACM0")) as gantry:`` opens the port
with DTR deasserted (toggling DTR resets an Arduino), soft-resets the board (GRBL
prints no banner on open) and waits for its banner, homes with ``$H`` when
``homing`` is configured (else unlocks with ``$X``) and sets ``G21 G90``.

- :meth:`GrblGantry.move_to` moves in absolute mm. Targets outside the configured
  soft limits, and any motion before homing, are refused with
  :class:`~drivers.faults.GantryRejected` before a byte is sent. Long moves are
  streamed as collinear ``G1`` segments so that no more than about
  ``max_queued_motion_s`` of motion is ever queued in GRBL's planner (what is
  queued cannot be taken back short of a reset).
- :meth:`GrblGantry.wait_idle` returns when GRBL reports ``Idle`` after the last
  line was planned (``ok`` means planned, not done).
- A status poll (``?`` at ``status_poll_hz`` <= 5 Hz) runs while the port is open;
  no status reply within ``silence_timeout_s`` is :class:`~drivers.faults.GantrySilent`,
  except while homing, in the "Reset to continue" lock or while a reset is under
  way, where GRBL does not answer ``?``.
- ``ALARM:N`` -> :class:`~drivers.faults.GantryAlarm`; a banner nobody asked for
  (the board reset) -> :class:`~drivers.faults.GantryReset`; ``error:N`` ->
  :class:`~drivers.faults.GantryError`; EOF/EIO on the port ->
  :class:`~drivers.faults.GantryTransportLost`. A fault latches: every later
  command raises it until :meth:`GrblGantry.reset` (or close and open).
- :meth:`GrblGantry.stop` is feed hold, then a soft reset once the hold completed
  (which flushes the planner without an alarm), then unlock.
  :meth:`GrblGantry.emergency_stop` writes ``0x18`` to the port at once, ahead of
  anything queued, and latches. Neither is a safety function: wire a hardware
  e-stop.

Reading uses ``loop.add_reader`` on the port's non-blocking fd; writes are small and
non-blocking (a remainder waits for ``add_writer``). No thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import termios
import time
from collections import deque
from collections.abc import Awaitable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import serial

from drivers.faults import (
    GantryAlarm,
    GantryError,
    GantryFault,
    GantryHomingFailed,
    GantryRejected,
    GantryReset,
    GantrySilent,
    GantryTransportLost,
)
from firmware_protocol import grbl
from firmware_protocol.grbl import Realtime

logger = logging.getLogger(__name__)

# GRBL pauses about 500 ms after an ALARM line; a reset's banner may follow it.
_ALARM_PAUSE_S = 0.5
_MAX_POLL_HZ = 5.0
_REQUERY_S = 0.25  # a status query unanswered this long is asked again
# A 0x18 that nothing answers (no banner, no ALARM line) this long was dropped: by a
# board in the 500 ms after ALARM:1/2 (protocol.c clears a reset received then) or by
# a bootloader. It is sent once more.
_RESEND_S = _ALARM_PAUSE_S + 0.25
_MAX_RESENDS = 2
# At open, a running board answers '?' within a round trip; one that is booting
# (reset by the port's DTR) answers nothing until its banner.
_PROBE_S = 0.3
_HOMING_HINT = (
    "stock GRBL homes Z first (config.h HOMING_CYCLE_0 is Z, HOMING_CYCLE_1 X|Y): a "
    "2-axis gantry without a Z switch needs firmware built with "
    "'#define HOMING_CYCLE_0 ((1<<X_AXIS)|(1<<Y_AXIS))' and no HOMING_CYCLE_1; check "
    "the switches, $22=1 (homing), $23 (homing direction), $25/$24 (seek/feed rate), "
    "$27 (pull-off), $130/$131 (max travel); see docs/HARDWARE.md"
)


@dataclass(frozen=True)
class BoardFrame:
    """The board's machine frame, learned after homing. Lengths in mm.

    ``machine = slope + offset`` per axis (the slope frame's axes run as the board's),
    and the board accepts machine targets within ``travel`` (limits.c: ``[-$13N, 0]``,
    or ``[0, $13N]`` for an axis homing toward its minimum with
    ``HOMING_FORCE_SET_ORIGIN``).
    """

    offset: tuple[float, float]
    travel: tuple[tuple[float, float], tuple[float, float]]
    homed_machine: tuple[float, float]
    force_set_origin: bool

    def to_machine(self, x: float, y: float) -> tuple[float, float]:
        return (x + self.offset[0], y + self.offset[1])

    def to_slope(self, x: float, y: float) -> tuple[float, float]:
        return (x - self.offset[0], y - self.offset[1])

    def slope_travel(self, axis: int) -> tuple[float, float]:
        lo, hi = self.travel[axis]
        return (lo - self.offset[axis], hi - self.offset[axis])


_IDENTITY = BoardFrame(
    (0.0, 0.0), ((-math.inf, math.inf), (-math.inf, math.inf)), (0.0, 0.0), False
)


@dataclass(frozen=True)
class GrblConfig:
    """Settings of one GRBL gantry. Lengths in mm, feeds in mm/min, times in s."""

    port: str = "/dev/ttyACM0"
    baudrate: int = 115200
    homing: bool = True
    soft_limit_x_mm: tuple[float, float] = (0.0, 600.0)
    soft_limit_y_mm: tuple[float, float] = (0.0, 600.0)
    feed_mm_min: float = 3000.0
    # Where the carriage stands after homing, in the slope frame (mm): the driver maps
    # the slope frame onto the board's machine frame from it and the homed MPos.
    home_mm: tuple[float, float] = (0.0, 0.0)
    # A board that resets when the port opens (DTR on Arduino-type boards) prints its
    # power-up banner this long after the open at most (bootloader, 0.5-2 s).
    boot_timeout_s: float = 2.5
    status_poll_hz: float = 5.0
    silence_timeout_s: float = 1.0
    reply_timeout_s: float = 2.0
    homing_timeout_s: float = 60.0
    max_queued_motion_s: float = 1.0
    device: str = "gantry"

    def __post_init__(self) -> None:
        if not self.port:
            raise ValueError("port must be a tty path")
        if self.baudrate <= 0:
            raise ValueError("baudrate must be > 0")
        for name in ("soft_limit_x_mm", "soft_limit_y_mm"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"{name} must be (min, max) with min < max")
        if not (math.isfinite(self.feed_mm_min) and self.feed_mm_min > 0):
            raise ValueError("feed_mm_min must be > 0")
        if len(self.home_mm) != 2 or not all(math.isfinite(v) for v in self.home_mm):
            raise ValueError("home_mm must be (x, y), finite")
        if not (math.isfinite(self.boot_timeout_s) and 0 <= self.boot_timeout_s <= 10):
            raise ValueError("boot_timeout_s must be in [0, 10]")
        if not 0 < self.status_poll_hz <= _MAX_POLL_HZ:
            raise ValueError(f"status_poll_hz must be in (0, {_MAX_POLL_HZ}]")
        for name in ("silence_timeout_s", "reply_timeout_s", "homing_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.silence_timeout_s < 1.0 / self.status_poll_hz:
            raise ValueError("silence_timeout_s must be >= one status poll period")
        if not self.max_queued_motion_s > 0:
            raise ValueError("max_queued_motion_s must be > 0")
        if not self.device:
            raise ValueError("device must be a non-empty name")


@dataclass(frozen=True)
class GantryStatus:
    """One status report: GRBL state and machine position (mm)."""

    state: str  # Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep
    substate: int | None
    x_mm: float
    y_mm: float
    z_mm: float
    feed_mm_min: float | None
    planner_free: int | None
    rx_free: int | None
    received_at: float  # time.monotonic()
    report: grbl.Status
    # machine position (GRBL's MPos); x_mm, y_mm are in the slope frame
    machine_x_mm: float = math.nan
    machine_y_mm: float = math.nan

    @property
    def position_mm(self) -> tuple[float, float]:
        """Position in the slope frame (mm)."""
        return (self.x_mm, self.y_mm)

    @property
    def machine_mm(self) -> tuple[float, float]:
        return (self.machine_x_mm, self.machine_y_mm)

    @property
    def state_text(self) -> str:
        return self.report.state_text


@dataclass
class _Pending:
    line: str
    future: asyncio.Future[None]
    sent_at: float
    deadline: float
    latch: bool


@dataclass
class _Counters:
    lines_sent: int = 0
    garbled_lines: int = 0
    unexpected_replies: int = 0
    lost_answers: int = 0
    status_reports: int = 0
    estops: int = 0
    resets_resent: int = 0
    boot_banners: int = 0
    messages: list[str] = field(default_factory=list)


class GrblGantry:
    """A GRBL 1.1 gantry on a serial port; see the module docstring."""

    def __init__(self, config: GrblConfig) -> None:
        self.config = config
        self.device = config.device
        self.counters = _Counters()
        self._serial: serial.Serial | None = None
        self._fd = -1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._poll_task: asyncio.Task[None] | None = None
        self._tx_lock = asyncio.Lock()
        self._motion_lock = asyncio.Lock()
        self._init_state()

    def _init_state(self) -> None:
        self._parser = grbl.GrblLineParser()
        self._flow = grbl.CharacterCounter()
        self._pending: deque[_Pending] = deque()
        self._wbuf = bytearray()
        self._writer_armed = False
        self._transport_ok = False
        self._fault: GantryFault | None = None
        self._homed = False
        self._homing = False
        self._critical_lock = False
        self._board_locked = False
        self._awaiting_banner = False
        self._awaiting_boot = False
        self._frame = _IDENTITY
        self._critical_alarm_t: float | None = None  # an ALARM:1/2 whose lock message is due
        self._heard_since_reset = False
        self._resends = 0
        self._reset_sent_at: float | None = None
        self._resets_sent = 0
        self._banners_seen = 0
        self._banner_waiters: list[asyncio.Future[None]] = []
        self._status_waiters: list[asyncio.Future[GantryStatus]] = []
        self._collector: list[grbl.Message] | None = None
        self._status: GantryStatus | None = None
        self._status_query_t = -math.inf
        self._last_status_t = -math.inf
        self._first_unanswered_t: float | None = None
        self._last_query_t = -math.inf
        self._last_ack_t = -math.inf
        self._wco: tuple[float, ...] | None = None
        self._planned_end: tuple[float, float] | None = None
        self._streaming = False
        self._epoch = 0
        self._changed = asyncio.Event()

    # --- life cycle ---------------------------------------------------------------------

    async def __aenter__(self) -> GrblGantry:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def open(self) -> None:
        """Open the port, soft-reset, home or unlock, set ``G21 G90``."""
        if self._serial is not None:
            return
        self._init_state()
        self._loop = asyncio.get_running_loop()
        await self._open_port()
        try:
            if not await self._wait_boot():
                await self._soft_reset()
            status = await self.query_status()
            if self.config.homing:
                await self._home()
                await self._command(grbl.mm_absolute())
                await self._learn_frame()
            else:
                if status.state == "Alarm":
                    await self._command(grbl.unlock())
                self._homed = True
                await self._command(grbl.mm_absolute())
            await self.query_status()
        except BaseException:
            await self.close()
            raise
        logger.info("%s: GRBL ready on %s", self.device, self.config.port)

    async def _open_port(self) -> None:
        ser = serial.Serial()
        ser.port = self.config.port
        ser.baudrate = self.config.baudrate
        ser.timeout = 0
        ser.write_timeout = 0
        ser.exclusive = True
        # DTR low before open: raising it resets an Arduino. pyserial sets it during
        # open() and ignores the EINVAL/ENOTTY a pty gives for the modem-line ioctl.
        ser.dtr = False
        try:
            ser.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise GantryTransportLost(
                self.device, f"cannot open {self.config.port}: {exc}"
            ) from exc
        try:
            ser.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            logger.debug("%s: input flush failed: %s", self.device, exc)
        self._serial = ser
        self._fd = ser.fileno()
        os.set_blocking(self._fd, False)
        self._transport_ok = True
        assert self._loop is not None
        self._loop.add_reader(self._fd, self._on_readable)
        self._poll_task = self._loop.create_task(
            self._poll_loop(), name=f"{self.device}-status-poll"
        )

    async def close(self) -> None:
        """Stop polling and close the port; a moving gantry gets a feed hold. Safe twice."""
        ser = self._serial
        if ser is None:
            return
        self._serial = None
        moving = self._status is not None and self._status.state in ("Run", "Jog")
        if self._transport_ok and (moving or self._streaming):
            with contextlib.suppress(OSError):
                os.write(self._fd, Realtime.FEED_HOLD.byte)
        task, self._poll_task = self._poll_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._detach()
        self._fail_all(GantryFault(self.device, "driver closed"))
        self._epoch += 1
        self._notify()
        with contextlib.suppress(serial.SerialException, OSError):
            ser.close()
        self._fd = -1
        logger.info("%s: closed", self.device)

    def _detach(self) -> None:
        if self._loop is not None and self._fd >= 0:
            with contextlib.suppress(ValueError, OSError):
                self._loop.remove_reader(self._fd)
            with contextlib.suppress(ValueError, OSError):
                self._loop.remove_writer(self._fd)
        self._writer_armed = False
        self._wbuf.clear()

    # --- public API -----------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    @property
    def homed(self) -> bool:
        return self._homed

    @property
    def fault(self) -> GantryFault | None:
        """The latched fault, if any."""
        return self._fault

    @property
    def frame(self) -> BoardFrame | None:
        """The board's machine frame as learned after homing (None before, or without
        homing: then the slope frame is the machine frame)."""
        return None if self._frame is _IDENTITY else self._frame

    @property
    def position_mm(self) -> tuple[float, float]:
        """Position (x, y) in the slope frame, mm, from the last status report."""
        if self._status is None:
            raise GantryRejected(self.device, "no status report yet")
        return self._status.position_mm

    def status(self) -> GantryStatus | None:
        """The last status report received (None before the first)."""
        return self._status

    async def query_status(self) -> GantryStatus:
        """Send ``?`` now and return the next status report (one round trip)."""
        self._require_transport()
        if self._critical_lock or self._homing:
            if self._fault is not None:
                raise self._fault.with_traceback(None)
            raise GantryRejected(self.device, "GRBL does not answer '?' now (homing or locked)")
        assert self._loop is not None
        fut: asyncio.Future[GantryStatus] = self._loop.create_future()
        self._status_waiters.append(fut)
        self._send_query()
        try:
            async with asyncio.timeout(self.config.silence_timeout_s):
                return await fut
        except TimeoutError:
            self._latch(
                GantrySilent(
                    self.device, f"no status reply within {self.config.silence_timeout_s:g} s"
                )
            )
            raise self._fault_or_silent() from None
        finally:
            if fut in self._status_waiters:
                self._status_waiters.remove(fut)

    async def move_to(self, x_mm: float, y_mm: float, feed_mm_min: float | None = None) -> None:
        """Queue an absolute move; returns once all of it is planned (see :meth:`wait_idle`)."""
        feed = self.config.feed_mm_min if feed_mm_min is None else feed_mm_min
        self._check_motion(x_mm, y_mm, feed)
        async with self._motion_lock:
            self._check_motion(x_mm, y_mm, feed)
            await self._stream_move(float(x_mm), float(y_mm), float(feed))

    async def wait_idle(self) -> GantryStatus:
        """Wait until GRBL reports Idle with nothing left to plan; return that status."""
        self._raise_if_fault()
        while True:
            self._raise_if_fault()
            st = self._status
            if st is not None and self._idle_now():
                return st
            await self._wait_change()

    async def home(self) -> None:
        """Run GRBL's homing cycle (``$H``), then ``G21 G90``. Motion: call it deliberately."""
        self._raise_if_fault()
        if not self.config.homing:
            raise GantryRejected(self.device, "homing is not configured")
        async with self._motion_lock:
            await self._home()
            await self._command(grbl.mm_absolute())
            await self._learn_frame()
        await self.query_status()

    async def stop(self) -> None:
        """Feed hold, wait for the hold to complete, soft reset (flush), unlock if safe."""
        self._require_transport()
        self._epoch += 1
        self._notify()
        hold_t = time.monotonic()
        self._write_realtime(Realtime.FEED_HOLD)
        if not self._critical_lock:
            self._send_query()
            deadline = self.config.reply_timeout_s + self.config.max_queued_motion_s
            try:
                async with asyncio.timeout(deadline):
                    while not self._held(hold_t):
                        self._require_transport()
                        await self._wait_change()
            except TimeoutError:
                logger.warning("%s: feed hold did not complete; resetting anyway", self.device)
        await self._soft_reset()
        if self._fault is None:
            await self._after_reset()

    async def emergency_stop(self) -> None:
        """Soft reset (``0x18``) on the wire now, ahead of anything queued; latches.

        Safe in any state, twice, and after close. Runs to completion without yielding.
        """
        self._estop_now()

    async def reset(self) -> None:
        """Clear the latched fault: soft reset, then unlock if the position is retained.

        Never starts motion: if homing is configured and the position was lost, the
        gantry stays locked and :meth:`home` must be called.
        """
        self._require_transport()
        self._epoch += 1
        self._fault = None
        self._notify()
        await self._soft_reset()
        await self._after_reset()

    async def read_settings(self) -> dict[int, str]:
        """``$$``: GRBL's settings as printed (``{110: "6000.000", ...}``)."""
        collected = await self._collect(grbl.settings_dump())
        return {m.number: m.value for m in collected if isinstance(m, grbl.Setting)}

    async def _collect(self, line: str) -> list[grbl.Message]:
        """Send ``line``; the pushed lines that came before its ``ok``."""
        self._raise_if_fault()
        async with self._tx_lock:
            self._collector = []
            collected = self._collector
        try:
            fut = await self._send_line(line, latch=False)
            await self._await_answer(fut)
        finally:
            self._collector = None
        return collected

    async def _learn_frame(self) -> None:
        """After ``$H``: the build ($I), the settings ($$), the offsets ($#) and the homed
        MPos give the board's frame; an axis not at its homed position was not homed."""
        options = [m for m in await self._collect(grbl.build_info()) if isinstance(m, grbl.Options)]
        force = bool(options) and "Z" in options[0].codes
        settings = {
            m.number: m.float_value
            for m in await self._collect(grbl.settings_dump())
            if isinstance(m, grbl.Setting)
        }
        params = {
            m.name: m.values
            for m in await self._collect(grbl.parameters())
            if isinstance(m, grbl.Parameter)
        }
        # $10 bit 0 clear: reports carry WPos; seed the offset they add (G54 + G92).
        if "G54" in params and "G92" in params:
            self._wco = tuple(a + b for a, b in zip(params["G54"], params["G92"], strict=False))
        status = await self.query_status()
        dirs = int(settings.get(23, 0))
        pulloff = settings.get(27, 1.0)
        homed = status.machine_mm
        travel: list[tuple[float, float]] = []
        unhomed: list[str] = []
        for axis, name in enumerate("XY"):
            span = settings.get(130 + axis)
            if span is None:
                raise GantryHomingFailed(self.device, 0, f"${130 + axis} missing from '$$'")
            negative = bool(dirs >> axis & 1)
            if force:
                expect = 0.0
                travel.append((0.0, span) if negative else (-span, 0.0))
            else:
                expect = -span + pulloff if negative else -pulloff
                travel.append((-span, 0.0))
            steps = settings.get(100 + axis, 0.0)
            tol = max(0.01, 2.0 / steps) if steps > 0 else 0.01
            if not abs(homed[axis] - expect) <= tol:
                unhomed.append(f"{name} at {homed[axis]:g}, not {expect:g}")
        if unhomed:
            fault = GantryHomingFailed(
                self.device,
                0,
                f"'$H' left {', '.join(unhomed)} mm (machine): the firmware's homing "
                f"cycles (config.h HOMING_CYCLE_0/1) do not home every gantry axis; "
                + _HOMING_HINT,
            )
            self._homed = False
            self._latch(fault)
            raise fault
        offset = (homed[0] - self.config.home_mm[0], homed[1] - self.config.home_mm[1])
        frame = BoardFrame(offset, (travel[0], travel[1]), (homed[0], homed[1]), force)
        self._frame = frame
        self._planned_end = None
        for axis, name in enumerate(("soft_limit_x_mm", "soft_limit_y_mm")):
            lo, hi = getattr(self.config, name)
            blo, bhi = frame.slope_travel(axis)
            if lo < blo - 1e-6 or hi > bhi + 1e-6:
                logger.warning(
                    "%s: %s %g..%g reaches beyond the board's travel %g..%g (slope frame; "
                    "$13%d, $23, HOMING_FORCE_SET_ORIGIN, gantry.home_mm): targets beyond "
                    "it are refused",
                    self.device,
                    name,
                    lo,
                    hi,
                    blo,
                    bhi,
                    axis,
                )
        logger.info(
            "%s: board frame: machine = slope + (%g, %g) mm, travel X %g..%g Y %g..%g (machine)%s",
            self.device,
            offset[0],
            offset[1],
            *travel[0],
            *travel[1],
            ", HOMING_FORCE_SET_ORIGIN" if force else "",
        )

    # --- checks -----------------------------------------------------------------------------

    def _require_transport(self) -> None:
        if self._serial is None:
            raise GantryRejected(self.device, "not open")
        if not self._transport_ok:
            if self._fault is not None:
                raise self._fault.with_traceback(None)
            raise GantryTransportLost(self.device, "port lost")

    def _raise_if_fault(self) -> None:
        self._require_transport()
        if self._fault is not None:
            raise self._fault.with_traceback(None)

    def _check_motion(self, x_mm: float, y_mm: float, feed: float) -> None:
        self._raise_if_fault()
        (x0, x1), (y0, y1) = self.config.soft_limit_x_mm, self.config.soft_limit_y_mm
        for name, v in (("x_mm", x_mm), ("y_mm", y_mm), ("feed_mm_min", feed)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise GantryRejected(self.device, f"{name} must be a finite number, got {v!r}")
        if not (x0 <= x_mm <= x1 and y0 <= y_mm <= y1):
            raise GantryRejected(
                self.device,
                f"target ({x_mm:g}, {y_mm:g}) mm outside soft limits x {x0:g}..{x1:g}, "
                f"y {y0:g}..{y1:g}",
            )
        if not feed > 0:
            raise GantryRejected(self.device, f"feed_mm_min must be > 0, got {feed:g}")
        if not self._homed:
            raise GantryRejected(self.device, "not homed: call home() first")
        # The board's own travel, in its frame, as the line will carry the target.
        frame = self._frame
        m = frame.to_machine(x_mm, y_mm)
        for axis, name in enumerate("XY"):
            v = float(grbl.format_number(m[axis]))
            lo, hi = frame.travel[axis]
            if not lo <= v <= hi:
                raise GantryRejected(
                    self.device,
                    f"target ({x_mm:g}, {y_mm:g}) mm is machine {name}{v:g}, outside the "
                    f"board's travel {name} {lo:g}..{hi:g} ($13{axis}, $23, "
                    f"HOMING_FORCE_SET_ORIGIN; gantry.home_mm)",
                )

    def _fault_or_silent(self) -> GantryFault:
        return self._fault or GantrySilent(self.device, "no reply")

    # --- faults -----------------------------------------------------------------------------

    def _latch(self, fault: GantryFault) -> None:
        """Latch ``fault`` (the first one wins, except a lost port) and fail every waiter."""
        if self._fault is None or (
            isinstance(fault, GantryTransportLost)
            and not isinstance(self._fault, GantryTransportLost)
        ):
            self._fault = fault
            logger.error("%s", fault)
        self._epoch += 1
        self._fail_all(self._fault or fault)
        self._notify()

    def _fail_all(self, exc: GantryFault) -> None:
        for p in self._pending:
            self._fail_future(p.future, exc)
        for fut in self._status_waiters:
            self._fail_future(fut, exc)
        self._status_waiters.clear()
        for bfut in self._banner_waiters:
            self._fail_future(bfut, exc)
        self._banner_waiters.clear()

    @staticmethod
    def _fail_future(fut: asyncio.Future[Any], exc: Exception) -> None:
        if not fut.done():
            fut.set_exception(exc)
            fut.exception()  # marks it retrieved: nobody may be awaiting it

    def _transport_lost(self, reason: str) -> None:
        if not self._transport_ok:
            return
        self._transport_ok = False
        self._detach()
        self._latch(GantryTransportLost(self.device, reason))

    def _estop_now(self) -> None:
        self.counters.estops += 1
        fd = self._fd
        if self._serial is not None and self._transport_ok and fd >= 0:
            # Anything not yet on the wire is dropped so 0x18 goes first.
            self._wbuf.clear()
            with contextlib.suppress(termios.error, OSError):
                termios.tcflush(fd, termios.TCOFLUSH)
            self._reset_sent()
            try:
                os.write(fd, Realtime.SOFT_RESET.byte)
            except BlockingIOError:
                self._wbuf[:0] = Realtime.SOFT_RESET.byte
                self._arm_writer()
            except OSError as exc:
                self._transport_lost(f"write failed: {exc}")
        if self._serial is not None:
            self._latch(GantryReset(self.device, "emergency stop: soft reset sent"))

    # --- writing ----------------------------------------------------------------------------

    def _write(self, data: bytes) -> None:
        if not self._transport_ok:
            self._require_transport()
        if not self._wbuf:
            try:
                n = os.write(self._fd, data)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                self._transport_lost(f"write failed: {exc}")
                self._require_transport()
                return
            data = data[n:]
        if data:
            self._wbuf += data
            self._arm_writer()

    def _write_realtime(self, rt: Realtime) -> None:
        # Realtime bytes may go anywhere in the stream: ahead of any queued line bytes.
        if not self._transport_ok:
            self._require_transport()
        try:
            n = os.write(self._fd, rt.byte)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._transport_lost(f"write failed: {exc}")
            self._require_transport()
            return
        if n == 0:
            self._wbuf[:0] = rt.byte
            self._arm_writer()

    def _arm_writer(self) -> None:
        if not self._writer_armed and self._loop is not None:
            self._loop.add_writer(self._fd, self._on_writable)
            self._writer_armed = True

    def _on_writable(self) -> None:
        if not self._wbuf or not self._transport_ok:
            self._disarm_writer()
            return
        try:
            n = os.write(self._fd, bytes(self._wbuf[:256]))
        except BlockingIOError:
            return
        except OSError as exc:
            self._transport_lost(f"write failed: {exc}")
            return
        del self._wbuf[:n]
        if not self._wbuf:
            self._disarm_writer()

    def _disarm_writer(self) -> None:
        if self._writer_armed and self._loop is not None:
            with contextlib.suppress(ValueError, OSError):
                self._loop.remove_writer(self._fd)
        self._writer_armed = False

    def _send_query(self) -> None:
        now = time.monotonic()
        self._write_realtime(Realtime.STATUS_REPORT)
        self._last_query_t = now
        if self._first_unanswered_t is None:
            self._first_unanswered_t = now

    async def _send_line(
        self, line: str, *, latch: bool = True, answer_within_s: float | None = None
    ) -> asyncio.Future[None]:
        """Send one line once it fits GRBL's RX buffer; the future resolves on its answer."""
        try:
            data = grbl.encode_line(line)
        except grbl.GrblCommandError as exc:
            raise GantryRejected(self.device, str(exc)) from exc
        async with self._tx_lock:
            while True:
                self._raise_if_fault()
                if self._flow.can_send(line):
                    break
                await self._wait_change()
            assert self._loop is not None
            fut: asyncio.Future[None] = self._loop.create_future()
            now = time.monotonic()
            limit = self.config.reply_timeout_s if answer_within_s is None else answer_within_s
            self._flow.sent(line)
            self._pending.append(_Pending(line, fut, now, now + limit, latch))
            self._write(data)
            self.counters.lines_sent += 1
            logger.debug("%s: -> %s", self.device, line)
        return fut

    async def _await_answer(self, fut: asyncio.Future[None]) -> None:
        # Answer deadlines are enforced by the poll loop (_check_deadlines).
        epoch = self._epoch
        while not fut.done():
            if self._epoch != epoch and not fut.done():
                self._raise_if_fault()
                raise GantryFault(self.device, "interrupted by stop()")
            await self._wait_change()
        fut.result()

    async def _command(self, line: str, answer_within_s: float | None = None) -> None:
        fut = await self._send_line(line, answer_within_s=answer_within_s)
        await self._await_answer(fut)

    # --- waiting ----------------------------------------------------------------------------

    def _notify(self) -> None:
        ev, self._changed = self._changed, asyncio.Event()
        ev.set()

    def _wait_change(self) -> Awaitable[bool]:
        return self._changed.wait()

    def _idle_now(self) -> bool:
        st = self._status
        return (
            st is not None
            and st.state == "Idle"
            and not self._pending
            and not self._streaming
            and self._status_query_t > self._last_ack_t
        )

    def _held(self, since: float) -> bool:
        """Motion has stopped, by a report asked for after ``since``."""
        if self._critical_lock or self._fault is not None:
            return True
        st = self._status
        if st is None or self._status_query_t < since:
            return False
        if st.state in ("Idle", "Alarm", "Sleep"):
            return True
        return st.state in ("Hold", "Door") and st.substate == 0

    # --- sequences --------------------------------------------------------------------------

    async def _wait_boot(self) -> bool:
        """Right after the port opened: True if the board printed a power-up banner (it
        reset when the port opened), False if it is running and needs our reset.

        A running board answers ``?`` at once. A board reset by DTR is in its bootloader
        for 0.5-2 s and then prints its banner; a 0x18 sent meanwhile may be lost or
        handled after that banner (a second banner), so none is sent until the board
        has spoken. A board that answers nothing (the ALARM:1/2 lock, homing, a board
        that is off) gets its 0x18 after ``boot_timeout_s``.
        """
        assert self._loop is not None
        banner: asyncio.Future[None] = self._loop.create_future()
        status: asyncio.Future[GantryStatus] = self._loop.create_future()
        self._banner_waiters.append(banner)
        self._status_waiters.append(status)
        self._awaiting_boot = True
        self._notify()
        try:
            self._send_query()
            t0 = time.monotonic()
            either: set[asyncio.Future[Any]] = {banner, status}
            done, _ = await asyncio.wait(either, timeout=_PROBE_S)
            if status in done and not status.exception():
                return False
            left = self.config.boot_timeout_s - (time.monotonic() - t0)
            if banner not in done and left > 0:
                await asyncio.wait({banner}, timeout=left)
            if banner.done() and not banner.exception():
                self.counters.boot_banners += 1
                logger.info("%s: board reset when the port opened (DTR)", self.device)
                return True
            self._raise_if_fault()
            return False
        finally:
            self._awaiting_boot = False
            self._first_unanswered_t = None
            for fut in (banner, status):
                if not fut.done():
                    fut.cancel()
            if banner in self._banner_waiters:
                self._banner_waiters.remove(banner)
            if status in self._status_waiters:
                self._status_waiters.remove(status)

    async def _soft_reset(self) -> None:
        assert self._loop is not None
        await self._wait_lock_message()
        fut: asyncio.Future[None] = self._loop.create_future()
        self._banner_waiters.append(fut)
        self._reset_sent()
        self._write_realtime(Realtime.SOFT_RESET)
        window = self._banner_window()
        try:
            async with asyncio.timeout(window):
                await fut
        except TimeoutError:
            self._latch(GantrySilent(self.device, f"no banner within {window:g} s of a reset"))
            raise self._fault_or_silent() from None
        finally:
            if fut in self._banner_waiters:
                self._banner_waiters.remove(fut)

    async def _wait_lock_message(self) -> None:
        # After ALARM:1/2 GRBL pauses 500 ms, prints "[MSG:Reset to continue]" and only
        # then listens for a reset: one sent before is dropped. Wait for the message
        # (or, if it never parses, the end of the pause).
        t_alarm = self._critical_alarm_t
        if t_alarm is None:
            return
        deadline = t_alarm + _ALARM_PAUSE_S + 0.25
        while self._critical_alarm_t is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._require_transport()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(left):
                    await self._wait_change()

    def _reset_sent(self) -> None:
        # Each 0x18 is answered by one banner, but GRBL may fold a second 0x18 into a
        # reset already under way: banners are expected while fewer have come than
        # resets were sent, within the window after the last one.
        self._awaiting_banner = True
        self._reset_sent_at = time.monotonic()
        self._resets_sent += 1
        self._heard_since_reset = False
        self._resends = 0

    def _resend_reset(self, why: str) -> None:
        """A 0x18 was dropped by the board: send it again (realtime, at once)."""
        if not (self._transport_ok and self._fd >= 0):
            return
        resends = self._resends
        self._reset_sent()
        self._resends = resends + 1
        self.counters.resets_resent += 1
        logger.warning("%s: soft reset dropped (%s); sent again", self.device, why)
        try:
            self._write_realtime(Realtime.SOFT_RESET)
        except GantryFault:
            return

    def _banner_window(self) -> float:
        return self.config.reply_timeout_s + _ALARM_PAUSE_S

    async def _after_reset(self) -> None:
        status = await self.query_status()
        if status.state == "Alarm":
            if self._homed or not self.config.homing:
                await self._command(grbl.unlock())
                self._homed = True
            else:
                logger.warning("%s: position lost; locked until home()", self.device)
                return
        await self._command(grbl.mm_absolute())

    async def _home(self) -> None:
        self._homed = False
        self._homing = True
        self._first_unanswered_t = None
        self._notify()
        try:
            await self._command(grbl.home(), answer_within_s=self.config.homing_timeout_s)
        finally:
            self._homing = False
            self._first_unanswered_t = None
        self._homed = True
        self._board_locked = False
        self._planned_end = None
        logger.info("%s: homed", self.device)

    async def _stream_move(self, x: float, y: float, feed: float) -> None:
        epoch = self._epoch
        status = self._status or await self.query_status()
        start = self._planned_end if self._planned_end is not None else status.position_mm
        budget_mm = feed / 60.0 * self.config.max_queued_motion_s
        dist = math.hypot(x - start[0], y - start[1])
        n = max(1, math.ceil(dist / (budget_mm / 2.0) - 1e-9))
        futures: list[asyncio.Future[None]] = []
        self._streaming = True
        try:
            for i in range(1, n + 1):
                if i == n:
                    p = (x, y)
                else:
                    f = i / n
                    p = (start[0] + (x - start[0]) * f, start[1] + (y - start[1]) * f)
                while True:
                    self._check_epoch(epoch)
                    pos = self._status.position_mm if self._status else start
                    if math.hypot(p[0] - pos[0], p[1] - pos[1]) <= budget_mm * (1 + 1e-6):
                        break
                    await self._wait_change()
                self._check_epoch(epoch)
                mx, my = self._frame.to_machine(*p)
                line = grbl.linear(x=mx, y=my, feed_mm_min=feed)
                if self._frame is not _IDENTITY:
                    # G53: machine coordinates, whatever work offsets the board holds
                    line = "G53 " + line
                futures.append(await self._send_line(line))
                self._planned_end = p
                for fut in futures:
                    if fut.done():
                        fut.result()
            for fut in futures:
                await self._await_answer(fut)
        finally:
            self._streaming = False
            self._notify()

    def _check_epoch(self, epoch: int) -> None:
        self._raise_if_fault()
        if self._epoch != epoch:
            raise GantryFault(self.device, "move interrupted by stop()")

    # --- status poll ------------------------------------------------------------------------

    def _silence_tolerated(self) -> bool:
        return (
            self._homing
            or self._critical_lock
            or self._awaiting_banner
            or self._awaiting_boot
            or self._critical_alarm_t is not None
        )

    async def _poll_loop(self) -> None:
        period = 1.0 / self.config.status_poll_hz
        while True:
            await asyncio.sleep(period)
            if not self._transport_ok:
                return
            now = time.monotonic()
            self._check_deadlines(now)
            if not self._transport_ok:
                return
            if self._silence_tolerated():
                self._first_unanswered_t = None
                continue
            first = self._first_unanswered_t
            if first is not None and now - first > self.config.silence_timeout_s:
                self._first_unanswered_t = None
                self._latch(
                    GantrySilent(
                        self.device,
                        f"no status reply within {self.config.silence_timeout_s:g} s",
                    )
                )
                continue
            # One query in flight (asked again only after _REQUERY_S without an
            # answer): a report then answers a known query, so a report asked for
            # before the last line was planned is never taken for a later one.
            outstanding = first is not None and now - first < _REQUERY_S
            if now - self._last_query_t >= period * 0.95 and not outstanding:
                try:
                    self._send_query()
                except GantryFault:
                    return

    def _check_deadlines(self, now: float) -> None:
        t_alarm = self._critical_alarm_t
        if t_alarm is not None and now - t_alarm > _ALARM_PAUSE_S + 0.5:
            # "[MSG:Reset to continue]" never parsed: the pause is over all the same.
            self._critical_alarm_t = None
            if self._awaiting_banner and (self._reset_sent_at or -math.inf) >= t_alarm:
                self._resend_reset("sent in the pause after an ALARM:1/2")
                return
        started = self._reset_sent_at
        if started is not None and now - started > self._banner_window() + _ALARM_PAUSE_S:
            self._banners_seen = self._resets_sent
        if (
            self._awaiting_banner
            and started is not None
            and not self._heard_since_reset
            and self._critical_alarm_t is None
            and self._resends < _MAX_RESENDS
            and now - started > _RESEND_S
        ):
            self._resend_reset(f"nothing answered it within {_RESEND_S:g} s")
            return
        if self._awaiting_banner and started is not None and now - started > self._banner_window():
            self._awaiting_banner = False
            self._latch(GantrySilent(self.device, "no banner after a soft reset"))
            return
        if self._pending and not self._awaiting_banner and not self._critical_lock:
            p = self._pending[0]
            if now > p.deadline and not p.future.done():
                if p.line == grbl.home():
                    self._latch(
                        GantryHomingFailed(
                            self.device,
                            0,
                            f"no answer to '$H' within {self.config.homing_timeout_s:g} s: "
                            "homing did not finish; " + _HOMING_HINT,
                        )
                    )
                else:
                    self._latch(GantrySilent(self.device, f"no answer to {p.line!r}"))

    # --- reading ----------------------------------------------------------------------------

    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            self._transport_lost(f"read failed: {exc}")
            return
        if not data:
            self._transport_lost("port closed (EOF)")
            return
        t = time.monotonic()
        chunk = data
        while True:
            try:
                messages = self._parser.feed(chunk)
            except grbl.GrblProtocolError as exc:
                for m in exc.messages:
                    self._dispatch(m, t)
                self.counters.garbled_lines += 1
                logger.warning("%s: garbled line from GRBL: %s", self.device, exc)
                chunk = b""
                continue
            for m in messages:
                self._dispatch(m, t)
            break
        self._notify()

    def _dispatch(self, msg: grbl.Message, t: float) -> None:
        if isinstance(msg, grbl.Status):
            self._on_status(msg, t)
        elif isinstance(msg, grbl.Ok):
            self._on_answer(None, t)
        elif isinstance(msg, grbl.Error):
            self._on_answer(msg.code, t)
        elif isinstance(msg, grbl.Alarm):
            self._on_alarm(msg, t)
        elif isinstance(msg, grbl.Banner):
            self._on_banner(msg, t)
        elif isinstance(msg, grbl.Msg):
            logger.info("%s: [MSG:%s]", self.device, msg.text)
            if msg.reset_to_continue:
                self._critical_lock = True
                t_alarm, self._critical_alarm_t = self._critical_alarm_t, None
                # The board has just dropped any reset it got during its pause (an
                # e-stop that came with the fault, a reset() right after it).
                if (
                    self._awaiting_banner
                    and t_alarm is not None
                    and self._reset_sent_at is not None
                    and self._reset_sent_at >= t_alarm
                ):
                    self._resend_reset("sent in the pause after an ALARM:1/2")
            elif msg.alarm_lock:
                self._board_locked = True
            elif msg.text == "Caution: Unlocked":
                self._board_locked = False
        else:
            if self._collector is not None:
                self._collector.append(msg)
            else:
                logger.debug("%s: <- %s", self.device, msg)

    def _on_status(self, report: grbl.Status, t: float) -> None:
        self.counters.status_reports += 1
        if report.wco is not None:
            self._wco = report.wco
        pos = report.machine_position(self._wco)
        if pos is None:
            pos = (
                (*self._status.machine_mm, self._status.z_mm)
                if self._status
                else (math.nan, math.nan, math.nan)
            )
        mx, my = pos[0], pos[1] if len(pos) > 1 else math.nan
        sx, sy = self._frame.to_slope(mx, my)
        status = GantryStatus(
            state=report.state,
            substate=report.substate,
            x_mm=sx,
            y_mm=sy,
            z_mm=pos[2] if len(pos) > 2 else 0.0,
            feed_mm_min=report.feed,
            planner_free=report.buffer[0] if report.buffer else None,
            rx_free=report.buffer[1] if report.buffer else None,
            received_at=t,
            report=report,
            machine_x_mm=mx,
            machine_y_mm=my,
        )
        query_t = self._first_unanswered_t
        if query_t is None:
            query_t = self._last_query_t
        self._first_unanswered_t = None
        self._status = status
        self._status_query_t = query_t
        self._last_status_t = t
        waiters, self._status_waiters = self._status_waiters, []
        for fut in waiters:
            if not fut.done():
                fut.set_result(status)
        self._resync_answers(status, query_t)
        if self._idle_now():
            self._planned_end = None
        if (
            report.state == "Alarm"
            and self._fault is None
            and self._homed
            and not self._board_locked
            and not self._awaiting_banner
            and not self._homing
        ):
            self._latch(GantryAlarm(self.device, 0, "controller in Alarm (ALARM line lost)"))

    def _resync_answers(self, status: GantryStatus, query_t: float) -> None:
        # Idle with an empty RX buffer, in a report asked for after a line was sent,
        # means GRBL answered that line; if its answer never parsed, it was lost.
        if status.state != "Idle" or status.rx_free is None:
            return
        if status.rx_free < self._flow.rx_buffer_size:
            return
        while self._pending and self._pending[0].sent_at < query_t and not self._awaiting_banner:
            p = self._pending.popleft()
            self._flow.acked()
            self.counters.lost_answers += 1
            logger.warning("%s: answer to %r lost; assuming ok", self.device, p.line)
            if not p.future.done():
                p.future.set_result(None)

    def _on_answer(self, code: int | None, t: float) -> None:
        if not self._pending:
            self.counters.unexpected_replies += 1
            logger.warning(
                "%s: unexpected %s", self.device, "ok" if code is None else f"error:{code}"
            )
            return
        p = self._pending.popleft()
        self._flow.acked()
        self._last_ack_t = t
        if p.future.done():
            return
        if code is None:
            p.future.set_result(None)
            return
        exc = GantryError(self.device, code, grbl.error_message(code), p.line)
        if p.latch:
            self._latch(exc)
        self._fail_future(p.future, exc)

    def _on_alarm(self, alarm: grbl.Alarm, t: float) -> None:
        self._heard_since_reset = True
        if alarm.position_lost:
            self._homed = False
            self._frame = _IDENTITY
        if alarm.critical:
            self._critical_lock = True
            self._critical_alarm_t = t
        if self._awaiting_boot:
            # pushed before this session's reset, which is still to come
            logger.warning("%s: ALARM:%d at open; resetting", self.device, alarm.code)
            return
        if self._homing and alarm.code in (8, 9):
            self._latch(
                GantryHomingFailed(self.device, alarm.code, f"{alarm.message}; {_HOMING_HINT}")
            )
            return
        expected = (
            self._awaiting_banner
            and self._reset_sent_at is not None
            and t - self._reset_sent_at < self._banner_window()
            and alarm.code in (3, 6)
        )
        if expected:
            logger.warning("%s: ALARM:%d after our reset (position lost)", self.device, alarm.code)
            return
        self._latch(GantryAlarm(self.device, alarm.code, alarm.message))

    def _on_banner(self, banner: grbl.Banner, t: float) -> None:
        started = self._reset_sent_at
        self._heard_since_reset = True
        self._critical_alarm_t = None
        boot = self._awaiting_boot
        expected = boot or (
            self._banners_seen < self._resets_sent
            and started is not None
            and t - started < self._banner_window() + _ALARM_PAUSE_S
        )
        if expected and not boot:
            self._banners_seen += 1
        self._critical_lock = False
        self._board_locked = False
        self._awaiting_banner = False
        self._wco = None
        self._planned_end = None
        # After a reset GRBL forgets every line it held; an "ok" for the line that
        # caused an alarm may have come before this banner.
        dropped = GantryReset(self.device, "line dropped by a reset")
        for p in self._pending:
            self._fail_future(p.future, self._fault or dropped)
        self._pending.clear()
        self._flow.reset()
        self._first_unanswered_t = None
        if expected:
            logger.info("%s: %s", self.device, banner.text)
            waiters, self._banner_waiters = self._banner_waiters, []
            for fut in waiters:
                if not fut.done():
                    fut.set_result(None)
            return
        self._homed = False
        self._frame = _IDENTITY
        self._latch(GantryReset(self.device, f"unexpected banner {banner.text!r}: board reset"))
