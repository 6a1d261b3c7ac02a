"""A GRBL 1.1h board served on a pseudo-terminal, byte for byte.

``GrblEmulator.start()`` opens a pty pair (raw mode) and returns the slave's path
(``/dev/pts/N``); :class:`drivers.grbl.GrblGantry` opens it like any serial port. A
thread "sim-grbl" plays the board:

- realtime bytes (``?``, ``!``, ``~``, ``0x18``, ``0x85``, overrides) are taken out of
  the stream on arrival, as GRBL's serial interrupt does; a soft reset halts motion at
  once;
- other bytes enter a 128-byte RX buffer (overflow is dropped and counted); lines leave
  it when the parser takes them, and motion lines are answered ``ok`` when they enter
  the planner (15 blocks), so ``ok`` means planned, not done;
- motion runs at the commanded feed (G0 at the ``$110`` rate), trapezoidal with
  ``$120`` acceleration, blending collinear blocks, in the simulated rig's time
  (``clock``, a :class:`drivers.sim.clock.SimClock`: wall time x ``speedup``, standing
  still while the world computes an avalanche), as homing and dwells do; replies,
  byte time, the boot and the alarm pause keep wall-clock time;
- states Idle, Run, Hold:0/1, Jog, Alarm, Home, Check, Sleep, Door:0/2; with homing
  enabled it boots in Alarm (``[MSG:'$H'|'$X' to unlock]``) and G-code gets error:9;
- ``$H`` runs the build's homing cycles (no status replies meanwhile) toward the
  switches ``$23`` names and sets the machine position as ``limits_go_home()`` does;
  a cycle with an axis that has no switch ends in ALARM:9 after the search distance;
  ``$X`` unlocks; soft limits (``$20=1``) are checked in the machine frame and throw
  ALARM:2 with the "Reset to continue" lock (no status replies, only ``0x18`` is
  heard), a reset in motion throws ALARM:3, GRBL pauses ``alarm_pause_s`` (wall
  clock) after every ALARM line, and after a reset in the lock the ``ok`` of the
  offending line arrives before the banner;
- the firmware build and the board around it are a :class:`GrblBuild` (config.h
  options, DTR auto-reset, baud rate): :meth:`GrblBuild.stock` is GRBL 1.1h as most
  boards are flashed, the default is a build made for this rig;
- lines of 80 or more significant characters get error:11; ``$$``, ``$N=V``, ``$G``,
  ``$I``, ``$#``, ``$N``, ``$C``, ``$SLP``, ``$RST=`` and ``$J=`` jogs behave as on GRBL.

Every line and realtime byte read off the pty is logged with ``time.monotonic()`` at
the moment of the read (:meth:`wire_log`), which is what the e-stop latency bench
measures. The carriage position goes to ``world.set_gantry(x, y)`` as it moves
(pass a :class:`drivers.sim.world.LockedWorld` when other emulators share the world).

Faults, injectable from any thread at run time: :meth:`unplug`, :meth:`send_garbage`,
:meth:`truncate_next_reply`, :meth:`raise_alarm`, :meth:`board_reset`,
:meth:`delay_replies`, :meth:`go_silent`, :meth:`drop_next_answer`,
:meth:`fail_next_line`, :meth:`restore`.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import re
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass
from types import TracebackType

from drivers.sim.clock import SimClock
from drivers.sim.world import FlatWorld, World
from firmware_protocol import grbl
from firmware_protocol.grbl import Realtime

logger = logging.getLogger(__name__)

VERSION = "1.1h"
BUILD_DATE = "20190830"
_BUSY_TICK_S = 0.004
_IDLE_TICK_S = 0.05
# wire events kept (lines, realtime bytes, replies): about 15 minutes of a trial's traffic
_WIRE_LOG_LENGTH = 100_000
_COLLINEAR = 0.9999
_EPS_MM = 1e-6
# Refresh counts of GRBL's report.c: WCO and Ov appear every N reports.
_WCO_BUSY, _WCO_IDLE = 30, 10
_OVR_BUSY, _OVR_IDLE = 20, 10
_INT_SETTINGS = frozenset({0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32})
# The G-codes the emulator knows, by modal group (two of one group in a line: error:21).
_GCODE_GROUPS: dict[float, str] = {
    0: "motion",
    1: "motion",
    4: "non-modal",
    53: "non-modal",
    17: "plane",
    20: "units",
    21: "units",
    54: "coordinate system",
    90: "distance",
    91: "distance",
    94: "feed mode",
}
_HELP = "$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x"
_WORD = re.compile(r"([A-Z])([-+]?[0-9]*\.?[0-9]*)")


@dataclass(frozen=True)
class WireEvent:
    """One item off (``rx``) or onto (``tx``) the pty; ``t`` is ``time.monotonic()``."""

    t: float
    direction: str  # "rx" host -> board, "tx" board -> host
    kind: str  # "realtime" (data is one byte) or "line" (data without its terminator)
    data: bytes


@dataclass
class _Block:
    target: tuple[float, float, float]  # mm, machine coordinates
    feed_mm_s: float
    rapid: bool = False
    jog: bool = False
    line_number: int | None = None


@dataclass
class _Homing:
    """One homing cycle under way (physical positions, mm; times simulated s)."""

    axes: str
    later: list[str]  # the cycles still to run after this one
    t0: float
    t1: float
    start: tuple[float, float, float]
    end: tuple[float, float, float]
    fails: bool  # an axis of the cycle has no switch: ALARM:9 at the search's end


class _Wait(Exception):
    """The parser cannot take this line yet (planner full, sync): leave it buffered."""


class _Deferred(Exception):
    """The line was taken; its ``ok`` comes later (dwell)."""


class _Refused(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


def _default_settings(
    homing: bool,
    soft_limits: tuple[tuple[float, float], tuple[float, float]],
    max_feed_mm_min: float,
    acceleration_mm_s2: float,
) -> dict[int, float]:
    (x0, x1), (y0, y1) = soft_limits
    return {
        0: 10,
        1: 25,
        2: 0,
        3: 0,
        4: 0,
        5: 0,
        6: 0,
        10: 3,  # MPos and Bf in status reports
        11: 0.010,
        12: 0.002,
        13: 0,
        20: 1 if homing else 0,
        21: 0,
        22: 1 if homing else 0,
        23: 3,  # X and Y home toward their minimum (the switches' end)
        24: 25.0,
        25: 500.0,
        26: 250,
        27: 1.0,
        30: 1000,
        31: 0,
        32: 0,
        100: 250.0,
        101: 250.0,
        102: 250.0,
        110: max_feed_mm_min,
        111: max_feed_mm_min,
        112: max_feed_mm_min,
        120: acceleration_mm_s2,
        121: acceleration_mm_s2,
        122: acceleration_mm_s2,
        130: x1 - x0,
        131: y1 - y0,
        132: 100.0,
    }


_AXES = "XYZ"
# limits.c: the search phase runs 1.5 x max travel ($13N) at the seek rate ($25).
_HOMING_SEARCH_SCALAR = 1.5


@dataclass(frozen=True)
class GrblBuild:
    """What a board was flashed with (config.h) and how it sits on the serial line.

    The defaults are a build made for a 2-axis gantry: ``HOMING_FORCE_SET_ORIGIN``
    (machine zero where homing ends), one X|Y homing cycle, a board that does not reset
    when the port opens, no byte time. :meth:`stock` is GRBL 1.1h with config.h as
    shipped, on an Arduino-type board.
    """

    # config.h HOMING_FORCE_SET_ORIGIN: homing sets machine zero; without it machine
    # space is negative (MPos -max_travel + pull-off, or -pull-off, after $H).
    homing_force_set_origin: bool = True
    # config.h HOMING_CYCLE_0, _1, _2: the axes each cycle homes together, in order.
    homing_cycles: tuple[str, ...] = ("XY",)
    # The axes wired to a homing switch (a 2-axis gantry has none on Z).
    limit_switches: str = "XY"
    # DTR auto-reset: opening the port resets the board, and its bootloader runs
    # ``boot_delay_s`` (wall clock) before GRBL prints its banner.
    reset_on_open: bool = False
    boot_delay_s: float = 1.0
    # Bytes the host sends while the board boots: kept (the USB-serial bridge hands
    # them over once GRBL runs) or dropped (eaten by the bootloader).
    boot_keeps_input: bool = True
    # Serial line rate: each byte takes 10 bit times (8N1) each way; None: no byte time.
    baudrate: int | None = None

    def __post_init__(self) -> None:
        if not self.homing_cycles or any(
            not c or any(a not in _AXES for a in c) for c in self.homing_cycles
        ):
            raise ValueError("homing_cycles must be non-empty strings of X, Y, Z")
        if any(a not in _AXES for a in self.limit_switches):
            raise ValueError("limit_switches must be letters of X, Y, Z")
        if not (math.isfinite(self.boot_delay_s) and self.boot_delay_s >= 0):
            raise ValueError("boot_delay_s must be >= 0")
        if self.baudrate is not None and not self.baudrate > 0:
            raise ValueError("baudrate must be > 0")

    @classmethod
    def stock(cls, **changes: object) -> GrblBuild:
        """GRBL 1.1h, config.h unchanged (Z homes first, negative machine space), on an
        Arduino that resets when the port opens, at 115200 baud."""
        kw: dict[str, object] = {
            "homing_force_set_origin": False,
            "homing_cycles": ("Z", "XY"),
            "reset_on_open": True,
            "baudrate": 115200,
        }
        kw.update(changes)
        return cls(**kw)  # type: ignore[arg-type]

    @property
    def byte_time_s(self) -> float:
        return 0.0 if self.baudrate is None else 10.0 / self.baudrate

    @property
    def option_codes(self) -> str:
        """``$I``'s ``[OPT:...]`` letters (report.c): V variable spindle, Z force origin."""
        return "V" + ("Z" if self.homing_force_set_origin else "")


class GrblEmulator:
    """``with GrblEmulator(speedup=20) as emu: GrblGantry(GrblConfig(port=emu.path))``.

    ``soft_limits`` is the carriage's physical travel in the world's frame (mm);
    ``$130``/``$131`` are its widths. ``home_mm`` is where the carriage stands after
    homing (default: the corner ``$23`` homes toward); ``position_mm`` is physical,
    status reports give the machine position.
    """

    def __init__(
        self,
        world: World | None = None,
        speedup: float = 1.0,
        homing: bool = True,
        soft_limits: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 600.0), (0.0, 600.0)),
        max_feed_mm_min: float = 6000.0,
        acceleration_mm_s2: float = 500.0,
        homing_time_s: float = 2.0,
        alarm_pause_s: float = 0.5,
        start_position_mm: tuple[float, float] = (0.0, 0.0),
        rx_buffer_size: int = grbl.RX_BUFFER_SIZE,
        planner_blocks: int = grbl.PLANNER_BLOCKS,
        build: GrblBuild | None = None,
        home_mm: tuple[float, float] | None = None,
        clock: SimClock | None = None,
    ) -> None:
        """``clock``: the simulated rig's time the carriage moves in (default: its own,
        at ``speedup``; given, its speed-up is the one in effect)."""
        if not speedup > 0:
            raise ValueError("speedup must be > 0")
        (x0, x1), (y0, y1) = soft_limits
        if not (x0 < x1 and y0 < y1):
            raise ValueError("soft_limits must be ((xmin, xmax), (ymin, ymax)) with min < max")
        if not max_feed_mm_min > 0:
            raise ValueError("max_feed_mm_min must be > 0")
        if not acceleration_mm_s2 > 0:
            raise ValueError("acceleration_mm_s2 must be > 0")
        if not homing_time_s >= 0:
            raise ValueError("homing_time_s must be >= 0")
        if not alarm_pause_s >= 0:
            raise ValueError("alarm_pause_s must be >= 0")
        self.world: World = world if world is not None else FlatWorld()
        self.clock = clock if clock is not None else SimClock(speedup)
        self.speedup = self.clock.speedup
        self.soft_limits = ((float(x0), float(x1)), (float(y0), float(y1)))
        self.homing_time_s = homing_time_s
        self.alarm_pause_s = alarm_pause_s
        self.build = build if build is not None else GrblBuild()
        self.home_mm = None if home_mm is None else (float(home_mm[0]), float(home_mm[1]))
        self.rx_buffer_size = rx_buffer_size
        self.planner_blocks = planner_blocks
        self._defaults = _default_settings(homing, soft_limits, max_feed_mm_min, acceleration_mm_s2)
        self.settings: dict[int, float] = dict(self._defaults)
        self._start_position = (float(start_position_mm[0]), float(start_position_mm[1]), 0.0)

        self._lock = threading.RLock()
        self._wire_cv = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self._stop = False
        self._master = -1
        self._slave = -1
        self._wake_r = -1
        self._wake_w = -1
        self.path = ""
        self._wire: deque[WireEvent] = deque(maxlen=_WIRE_LOG_LENGTH)
        self._out: deque[tuple[float, bytes]] = deque()
        self._rx_line_log = bytearray()
        # byte time: when the wire each way is next free, and bytes still on the wire in
        self._tx_free_at = 0.0
        self._rx_free_at = 0.0
        self._rx_wire: deque[tuple[float, int]] = deque()
        # DTR auto-reset: whether the host has the port open; the boot's end
        self._host_open = False
        self._boot_until: float | None = None
        self.boots = 0

        # fault injection
        self._silent = False
        self._reply_delay_s = 0.0
        self._truncate_next = False
        self._drop_next_answer = False
        self._fail_next: int | None = None
        self._unplug_requested = False
        self._unplugged = threading.Event()

        # counters
        self.rx_overflows = 0
        self.lines_received = 0

        # machine position (GRBL's sys_position, mm) and physical = machine + offset
        self._pos = [0.0, 0.0, 0.0]
        self._offset = list(self._start_position)
        self._power_on()

    # --- life cycle ---------------------------------------------------------------------

    def start(self) -> str:
        """Open the pty, print the power-up banner, start "sim-grbl"; return the tty path."""
        with self._lock:
            if self._thread is not None:
                return self.path
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            self.path = os.ttyname(self._slave)
            self._stop = False
            if self.build.reset_on_open:
                # Without our own handle on the slave, the master reads POLLHUP until a
                # host opens the port: that open is the DTR edge that resets the board.
                os.close(self._slave)
                self._slave = -1
                self._hup_poll = select.poll()
                self._hup_poll.register(self._master, select.POLLIN)
            else:
                # Power-up output sits in the pty before anyone opens it; pyserial's open
                # flushes it, as a host opening a running board (DTR low) sees no banner.
                self._print_welcome(time.monotonic())
                self._flush_output(max([time.monotonic()] + [t for t, _ in self._out]))
            self._thread = threading.Thread(target=self._run, name="sim-grbl", daemon=True)
            self._thread.start()
        logger.info("GRBL emulator on %s (speedup %.3g)", self.path, self.speedup)
        return self.path

    def close(self) -> None:
        """Stop and join the thread, close the pty. Safe to call twice."""
        with self._lock:
            thread = self._thread
            self._stop = True
            self._wake()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._report_current(math.inf)
        with self._lock:
            self._thread = None
            for name in ("_master", "_slave", "_wake_r", "_wake_w"):
                fd = getattr(self, name)
                if fd >= 0:
                    with contextlib.suppress(OSError):
                        os.close(fd)
                    setattr(self, name, -1)

    def __enter__(self) -> GrblEmulator:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- observation ----------------------------------------------------------------------

    @property
    def position_mm(self) -> tuple[float, float]:
        """Where the carriage physically is, in the world's frame (mm)."""
        with self._lock:
            return (self._pos[0] + self._offset[0], self._pos[1] + self._offset[1])

    @property
    def machine_position_mm(self) -> tuple[float, float]:
        """GRBL's machine position (MPos, mm)."""
        with self._lock:
            return (self._pos[0], self._pos[1])

    @property
    def machine_z_mm(self) -> float:
        with self._lock:
            return self._pos[2]

    @property
    def state(self) -> str:
        """The machine state as a status report prints it (``Idle``, ``Hold:1``, ...)."""
        with self._lock:
            return self._state_text()

    @property
    def homed(self) -> bool:
        with self._lock:
            return self._homed

    @property
    def planner_depth(self) -> int:
        with self._lock:
            return len(self._blocks)

    @property
    def queued_mm(self) -> float:
        """Path length of the motion still in the planner, from the carriage (mm)."""
        with self._lock:
            total, prev = 0.0, tuple(self._pos)
            for blk in self._blocks:
                total += math.dist(prev, blk.target)
                prev = blk.target
            return total

    def wire_log(self) -> list[WireEvent]:
        with self._lock:
            return list(self._wire)

    def received_lines(self) -> list[str]:
        """The lines read off the pty (without terminator), in order: every one, up to
        the wire log's last ``_WIRE_LOG_LENGTH`` events."""
        with self._lock:
            return [
                e.data.decode("ascii", "replace")
                for e in self._wire
                if e.kind == "line" and e.direction == "rx"
            ]

    def realtime_times(self, byte: int, after: float = -math.inf) -> list[float]:
        """Monotonic read times of every realtime ``byte`` read after ``after``."""
        with self._lock:
            return [
                e.t
                for e in self._wire
                if e.kind == "realtime"
                and e.direction == "rx"
                and e.data[0] == byte
                and e.t > after
            ]

    def wait_wire(self, byte: int, after: float, timeout: float) -> float | None:
        """Block until realtime ``byte`` is read after ``after``; its read time, or None."""
        deadline = time.monotonic() + timeout
        with self._wire_cv:
            while True:
                times = self.realtime_times(byte, after)
                if times:
                    return times[0]
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._wire_cv.wait(left)

    # --- fault injection (any thread) ---------------------------------------------------

    def unplug(self) -> None:
        """Close the pty master: the host's reads see EOF/EIO, as when the USB cable goes."""
        with self._lock:
            if self._master < 0 or self._thread is None:
                return
            self._unplug_requested = True
            self._wake()
        self._unplugged.wait(timeout=2.0)

    def send_garbage(self, data: bytes) -> None:
        """Put ``data`` on the wire as is, between two reply lines."""
        with self._lock:
            self._out.append((time.monotonic() + self._reply_delay_s, bytes(data)))
            self._wake()

    def truncate_next_reply(self) -> None:
        """Cut the next status report short (its line end is kept)."""
        with self._lock:
            self._truncate_next = True

    def raise_alarm(self, code: int) -> None:
        """Throw ``ALARM:code`` now (1 hard limit and 2 soft limit lock until reset)."""
        with self._lock:
            if code == 1:
                self._pins = "X"
            self._alarm(code, time.monotonic())
            self._wake()

    def board_reset(self) -> None:
        """Power-cycle the board: a banner out of the blue, position and homing lost."""
        with self._lock:
            self._out.clear()
            self._power_on()
            self._print_welcome(time.monotonic())
            self._wake()

    def delay_replies(self, seconds: float) -> None:
        """Hold every line the board prints for ``seconds`` before it goes on the wire."""
        with self._lock:
            self._reply_delay_s = max(0.0, float(seconds))

    def go_silent(self) -> None:
        """Print nothing at all (the board keeps working; its output is lost)."""
        with self._lock:
            self._silent = True

    def drop_next_answer(self) -> None:
        """Lose the next ``ok`` / ``error:N`` on the wire (the line itself is executed)."""
        with self._lock:
            self._drop_next_answer = True

    def fail_next_line(self, code: int) -> None:
        """Answer the next line received with ``error:code`` instead of executing it."""
        with self._lock:
            self._fail_next = code

    def restore(self) -> None:
        """Undo :meth:`go_silent`, :meth:`delay_replies` (held lines go out now) and
        pending one-shot faults."""
        with self._lock:
            self._silent = False
            self._reply_delay_s = 0.0
            now = time.monotonic()
            self._out = deque((min(t, now), data) for t, data in self._out)
            self._truncate_next = False
            self._drop_next_answer = False
            self._fail_next = None

    # --- board state ----------------------------------------------------------------------

    def _power_on(self) -> None:
        # The carriage stays where it is; the board forgets it was homed, and its
        # machine position starts at 0 there.
        self._offset = [self._pos[i] + self._offset[i] for i in range(3)]
        self._pos = [0.0, 0.0, 0.0]
        self._homed = False
        self._state = "Alarm" if self.settings[22] else "Idle"
        self._reset_state()

    def _reset_state(self) -> None:
        """What GRBL clears on every reset (its position counters survive)."""
        self._substate: int | None = None
        self._blocks: deque[_Block] = deque()
        self._v = 0.0  # mm/s along the current block
        self._rx = bytearray()
        self._status_wanted = False
        self._critical = False
        self._ok_before_banner = False
        self._paused_until = 0.0
        self._reset_requested = False
        self._reset_alarm: int | None = None
        self._reset_alarm_reported = False
        self._lock_message_at: float | None = None
        self._soft_limit_hold = False
        self._jog_cancel = False
        self._stopping = False
        # homing: the cycles left, the current one's (start, end, start and end
        # physical position, whether it fails for want of a switch)
        self._homing: _Homing | None = None
        self._dwell_until: float | None = None
        self._pins = ""
        self._wco_counter = 0
        self._ovr_counter = 0
        self._ov = [100, 100, 100]
        self._spindle = 0.0
        self._modal_motion = 0
        self._inches = False
        self._incremental = False
        self._feed_mm_min: float | None = None
        self._line_number: int | None = None
        self._check_mode = False

    def _state_text(self) -> str:
        if self._check_mode and self._state == "Idle":
            return "Check"
        return self._state if self._substate is None else f"{self._state}:{self._substate}"

    def _moving(self) -> bool:
        return self._v > 0.0 or self._homing is not None

    # --- thread ---------------------------------------------------------------------------

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"\0")

    def _run(self) -> None:
        last = time.monotonic()
        last_sim = self.clock.at(last)
        while True:
            with self._lock:
                if self._stop:
                    return
                if self._unplug_requested:
                    self._do_unplug()
                if self.build.reset_on_open and self._master >= 0:
                    self._check_host(time.monotonic())
                busy = bool(self._blocks) or self._moving() or bool(self._out)
                busy = busy or self._paused_until > last or self._dwell_until is not None
                busy = busy or bool(self._rx_wire) or self._boot_until is not None
                busy = busy or self._lock_message_at is not None
                tick = _BUSY_TICK_S if busy else _IDLE_TICK_S
                due = [t for t in (self._out[0][0] if self._out else None,) if t is not None]
                if self._rx_wire:
                    due.append(self._rx_wire[0][0])
                if due:
                    tick = max(0.0, min(tick, min(due) - time.monotonic()))
                listen = self._master >= 0 and (not self.build.reset_on_open or self._host_open)
                fds = [self._wake_r] + ([self._master] if listen else [])
            try:
                readable, _, _ = select.select(fds, [], [], tick)
            except (OSError, ValueError):
                readable = []
            with self._lock:
                if self._stop:
                    return
                now = time.monotonic()
                if self._wake_r in readable:
                    with contextlib.suppress(OSError):
                        os.read(self._wake_r, 4096)
                try:
                    if self._master >= 0 and self._master in readable:
                        self._read(now)
                    self._take_input(now)
                    sim_now = self.clock.at(now)
                    self._advance(sim_now - last_sim, now)
                    last_sim = max(last_sim, sim_now)
                    self._report_current(last_sim)
                    self._step(now)
                    self._flush_output(now)
                except Exception:
                    logger.exception("GRBL emulator step failed")
                last = now

    def _report_current(self, sim_t: float) -> None:
        """Tell the world how far the carriage's motion is reported (see
        ``LockedWorld.report_current``): up to ``sim_t`` while it moves, for good while it
        stands (it moves only on a command)."""
        report = getattr(self.world, "report_current", None)
        if report is not None:
            report(f"grbl-{id(self)}", sim_t if self._moving() else math.inf)

    def _do_unplug(self) -> None:
        self._unplug_requested = False
        if self._master >= 0:
            with contextlib.suppress(OSError):
                os.close(self._master)
            self._master = -1
        self._out.clear()
        self._unplugged.set()
        logger.info("GRBL emulator unplugged")

    def _read(self, now: float) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                logger.warning("GRBL emulator read failed: %s", exc)
            return  # EIO: nobody has the slave open
        # Byte time: each byte reaches the board one byte time after the one before.
        bt = self.build.byte_time_s
        for b in data:
            t = now
            if bt:
                t = max(now, self._rx_free_at)
                self._rx_free_at = t + bt
            self._rx_wire.append((t, b))

    def _check_host(self, now: float) -> None:
        """DTR auto-reset: a host opening the port resets the board (see GrblBuild)."""
        hup = any(ev & select.POLLHUP for _, ev in self._hup_poll.poll(0))
        if hup:
            self._host_open = False
            return
        if self._host_open:
            return
        self._host_open = True
        self.boots += 1
        self._out.clear()
        self._rx_wire.clear()
        self._v = 0.0
        self._power_on()
        self._boot_until = now + self.build.boot_delay_s
        logger.info(
            "GRBL emulator: port opened, board resets (boot %.2f s)", self.build.boot_delay_s
        )

    def _booting(self, now: float) -> bool:
        return self._boot_until is not None and now < self._boot_until

    def _take_input(self, now: float) -> None:
        taken = False
        while self._rx_wire and self._rx_wire[0][0] <= now:
            if self._booting(now):
                if self.build.boot_keeps_input:
                    break
                self._rx_wire.popleft()
                continue
            t, b = self._rx_wire.popleft()
            self._on_byte(t, b)
            taken = True
        if taken:
            self._wire_cv.notify_all()

    def _on_byte(self, now: float, b: int) -> None:
        if grbl.is_realtime(b):
            self._wire.append(WireEvent(now, "rx", "realtime", bytes((b,))))
            self._on_realtime(Realtime(b), now)
            return
        if b >= 0x80:
            return
        if b in (0x0A, 0x0D):
            self._wire.append(WireEvent(now, "rx", "line", bytes(self._rx_line_log)))
            self._rx_line_log.clear()
            self.lines_received += 1
        elif len(self._rx_line_log) < 4096:
            self._rx_line_log.append(b)
        if len(self._rx) < self.rx_buffer_size:
            self._rx.append(b)
        else:
            self.rx_overflows += 1

    # --- output ---------------------------------------------------------------------------

    def _emit(self, line: str, now: float) -> None:
        if self._silent:
            return
        if self._drop_next_answer and (line == "ok" or line.startswith("error:")):
            self._drop_next_answer = False
            return
        data = line.encode("ascii")
        if self._truncate_next and line.startswith("<"):
            self._truncate_next = False
            data = data[: max(1, len(data) // 2)]
        release = now + self._reply_delay_s
        if self._out:
            release = max(release, self._out[-1][0])
        bt = self.build.byte_time_s
        if bt:
            # the line is whole on the host's side once its last byte is through
            release = max(release, self._tx_free_at) + (len(data) + 2) * bt
            self._tx_free_at = release
        self._out.append((release, data + b"\r\n"))

    def _flush_output(self, now: float) -> None:
        while self._out and self._out[0][0] <= now:
            if self._master < 0:
                self._out.clear()
                return
            data = self._out[0][1]
            try:
                n = os.write(self._master, data)
            except BlockingIOError:
                return
            except OSError as exc:
                logger.debug("GRBL emulator write failed: %s", exc)
                self._out.clear()
                return
            self._wire.append(WireEvent(now, "tx", "line", data[:n].rstrip(b"\r\n")))
            if n < len(data):
                self._out[0] = (self._out[0][0], data[n:])
                return
            self._out.popleft()

    def _print_welcome(self, now: float) -> None:
        self._emit(f"Grbl {VERSION} ['$' for help]", now)
        if self._state in ("Alarm", "Sleep"):
            self._state = "Alarm"
            self._emit("[MSG:'$H'|'$X' to unlock]", now)

    # --- realtime commands ----------------------------------------------------------------

    def _on_realtime(self, rt: Realtime, now: float) -> None:
        if rt is Realtime.SOFT_RESET:
            # GRBL's ISR calls mc_reset(): steppers stop at once, the rest follows.
            if not self._reset_requested:
                moving = self._moving() or self._state in ("Run", "Jog")
                if self._homing is not None:
                    self._reset_alarm = 6
                elif moving and not self._critical:
                    self._reset_alarm = 3
            self._reset_requested = True
            self._v = 0.0
            self._homing_abort()
            return
        if self._critical or self._reset_requested:
            return
        if rt is Realtime.STATUS_REPORT:
            self._status_wanted = True
        elif rt is Realtime.FEED_HOLD:
            if self._state in ("Run", "Idle"):
                self._state = "Hold"
                self._substate = 1 if self._v > 0 else 0
            elif self._state == "Jog":
                self._jog_cancel = True
        elif rt is Realtime.CYCLE_START:
            if self._state in ("Hold", "Door") and self._substate == 0:
                self._state = "Run" if self._blocks else "Idle"
                self._substate = None
        elif rt is Realtime.JOG_CANCEL:
            if self._state == "Jog":
                self._jog_cancel = True
        elif rt is Realtime.SAFETY_DOOR:
            if self._state in ("Idle", "Run", "Hold", "Jog"):
                self._state = "Door"
                self._substate = 2 if self._v > 0 else 0
                self._emit("[MSG:Check Door]", now)
        elif rt is Realtime.FEED_OVR_RESET:
            self._ov[0] = 100
        elif rt in (
            Realtime.FEED_OVR_COARSE_PLUS,
            Realtime.FEED_OVR_COARSE_MINUS,
            Realtime.FEED_OVR_FINE_PLUS,
            Realtime.FEED_OVR_FINE_MINUS,
        ):
            step = {0x91: 10, 0x92: -10, 0x93: 1, 0x94: -1}[int(rt)]
            self._ov[0] = min(200, max(10, self._ov[0] + step))
        elif rt in (Realtime.RAPID_OVR_RESET, Realtime.RAPID_OVR_MEDIUM, Realtime.RAPID_OVR_LOW):
            self._ov[1] = {0x95: 100, 0x96: 50, 0x97: 25}[int(rt)]
        elif rt is Realtime.SPINDLE_OVR_RESET:
            self._ov[2] = 100
        elif rt in (
            Realtime.SPINDLE_OVR_COARSE_PLUS,
            Realtime.SPINDLE_OVR_COARSE_MINUS,
            Realtime.SPINDLE_OVR_FINE_PLUS,
            Realtime.SPINDLE_OVR_FINE_MINUS,
        ):
            step = {0x9A: 10, 0x9B: -10, 0x9C: 1, 0x9D: -1}[int(rt)]
            self._ov[2] = min(200, max(50, self._ov[2] + step))

    def _homing_abort(self) -> None:
        if self._homing is not None:
            self._homing = None
            self._homed = False

    # --- alarms and resets ------------------------------------------------------------------

    def _alarm(self, code: int, now: float) -> None:
        self._v = 0.0
        self._blocks.clear()
        self._homing_abort()
        self._dwell_until = None
        self._soft_limit_hold = False
        self._jog_cancel = False
        self._state, self._substate = "Alarm", None
        self._status_wanted = False
        if code in grbl.POSITION_LOST_ALARMS:
            self._homed = False
        self._emit(f"ALARM:{code}", now)
        if code in grbl.CRITICAL_ALARMS:
            # "Reset to continue" comes after report_alarm_message()'s delay, and then a
            # reset received meanwhile is dropped (_step).
            self._critical = True
            self._lock_message_at = now + self.alarm_pause_s
        self._paused_until = now + self.alarm_pause_s

    def _do_reset(self, now: float) -> None:
        if self._reset_alarm is not None and not self._reset_alarm_reported:
            self._reset_alarm_reported = True
            self._alarm(self._reset_alarm, now)
            return  # the banner follows after GRBL's pause
        ok_first = self._ok_before_banner
        state = self._state
        if self._check_mode:
            state = "Idle"
        position = list(self._pos)
        homed = self._homed
        self._reset_state()
        self._pos, self._homed = position, homed
        self._state = "Alarm" if state in ("Alarm", "Sleep") else "Idle"
        if ok_first:
            self._emit("ok", now)
        self._print_welcome(now)

    # --- simulation step --------------------------------------------------------------------

    def _step(self, now: float) -> None:
        if self._boot_until is not None:
            if now < self._boot_until:
                return
            self._boot_until = None
            self._print_welcome(now)
        if self._lock_message_at is not None and now >= self._lock_message_at:
            self._lock_message_at = None
            # protocol.c, critical event: system_clear_exec_state_flag(EXEC_RESET) drops
            # any reset that came during the pause, then it waits for a new one.
            self._reset_requested = False
            self._reset_alarm = None
            self._emit("[MSG:Reset to continue]", now)
        if now < self._paused_until:
            return
        if self._reset_requested:
            self._do_reset(now)
            if now < self._paused_until or self._reset_requested:
                return
        if self._critical or self._state == "Sleep":
            return
        if self._dwell_until is not None and self.clock.at(now) >= self._dwell_until:
            self._dwell_until = None
            self._emit("ok", now)
        if self._homing is None and self._dwell_until is None:
            self._process_lines(now)
        if self._status_wanted and self._homing is None:
            self._status_wanted = False
            self._emit(self._status_report(), now)

    def _advance(self, dt_sim: float, now: float) -> None:
        """Motion over ``dt_sim`` simulated seconds, up to wall time ``now``."""
        dt = max(0.0, dt_sim)
        if self._homing is not None:
            self._advance_homing(now)
            return
        if self._state == "Alarm" or self._critical:
            self._v = 0.0
            return
        accel = float(self.settings[120])
        moved = False
        while self._blocks and dt > 0:
            blk = self._blocks[0]
            delta = [blk.target[i] - self._pos[i] for i in range(3)]
            dist = math.sqrt(sum(d * d for d in delta))
            if dist < _EPS_MM:
                self._pos = list(blk.target)
                self._blocks.popleft()
                moved = True
                continue
            stopping = self._state in ("Hold", "Door") or self._jog_cancel or self._soft_limit_hold
            if stopping:
                self._v = max(0.0, self._v - accel * dt)
                if self._v == 0.0:
                    break
            else:
                vmax = blk.feed_mm_s * (self._ov[1] if blk.rapid else self._ov[0]) / 100.0
                if blk.jog:
                    vmax = blk.feed_mm_s
                avail = dist + self._collinear_ahead(delta, dist)
                vbrake = math.sqrt(2.0 * accel * avail)
                self._v = min(self._v + accel * dt, vmax, max(vbrake, 1e-3))
            step = self._v * dt
            if step >= dist:
                used = dist / self._v
                self._pos = list(blk.target)
                self._blocks.popleft()
                dt -= used
                if not self._blocks or not self._continues(delta, dist, self._blocks[0]):
                    self._v = 0.0
            else:
                for i in range(3):
                    self._pos[i] += delta[i] / dist * step
                dt = 0.0
            moved = True
        if not self._blocks:
            self._v = 0.0
        if self._v == 0.0:
            if self._state in ("Hold", "Door") and self._substate in (1, 2):
                self._substate = 0
            if self._jog_cancel:
                self._jog_cancel = False
                self._blocks.clear()
                if self._state == "Jog":
                    self._state = "Idle"
            if not self._blocks and self._state in ("Run", "Jog"):
                self._state = "Idle"
        if moved:
            self._report_position()
            self._check_hard_limits(now)

    def _continues(self, delta: list[float], dist: float, nxt: _Block) -> bool:
        """Whether ``nxt``, starting at the carriage, goes on in direction ``delta``."""
        d2 = [nxt.target[i] - self._pos[i] for i in range(3)]
        n2 = math.sqrt(sum(d * d for d in d2))
        if n2 < _EPS_MM:
            return True
        return sum(delta[i] * d2[i] for i in range(3)) / (dist * n2) > _COLLINEAR

    def _collinear_ahead(self, delta: list[float], dist: float) -> float:
        """Distance of the blocks after the current one that continue in its direction."""
        total = 0.0
        prev = self._blocks[0].target
        for blk in list(self._blocks)[1:]:
            d2 = [blk.target[i] - prev[i] for i in range(3)]
            n2 = math.sqrt(sum(d * d for d in d2))
            if (
                n2 >= _EPS_MM
                and sum(delta[i] * d2[i] for i in range(3)) / (dist * n2) <= _COLLINEAR
            ):
                break
            total += n2
            prev = blk.target
        return total

    def _dir_negative(self, axis: int) -> bool:
        """``$23`` bit set: the axis homes toward its minimum."""
        return bool(int(self.settings[23]) >> axis & 1)

    def _machine_travel(self, axis: int) -> tuple[float, float]:
        """The machine-frame range GRBL's soft limits allow (limits.c)."""
        travel = float(self.settings[130 + axis])
        if self.build.homing_force_set_origin and self._dir_negative(axis):
            return (0.0, travel)
        return (-travel, 0.0)

    def _homed_machine_position(self, axis: int) -> float:
        """The machine position limits_go_home() sets on a homed axis (mm)."""
        if self.build.homing_force_set_origin:
            return 0.0
        pulloff = float(self.settings[27])
        if self._dir_negative(axis):
            return -float(self.settings[130 + axis]) + pulloff
        return -pulloff

    def _home_physical(self, axis: int) -> float:
        if axis == 2:
            return 0.0
        if self.home_mm is not None:
            return self.home_mm[axis]
        lo, hi = self.soft_limits[axis]
        return lo if self._dir_negative(axis) else hi

    def _start_homing_cycle(self, cycles: list[str], now: float) -> None:
        axes = cycles.pop(0)
        idx = [_AXES.index(a) for a in axes]
        phys = (
            self._pos[0] + self._offset[0],
            self._pos[1] + self._offset[1],
            self._pos[2] + self._offset[2],
        )
        end = list(phys)
        fails = any(a not in self.build.limit_switches for a in axes)
        if fails:
            # The approach runs the whole search distance without finding a switch.
            search = _HOMING_SEARCH_SCALAR * max(float(self.settings[130 + i]) for i in idx)
            duration = search / float(self.settings[25]) * 60.0
            for i in idx:
                if _AXES[i] in self.build.limit_switches:
                    end[i] = self._home_physical(i)
                else:
                    end[i] = phys[i] + (-search if self._dir_negative(i) else search)
        else:
            duration = self.homing_time_s / len(self.build.homing_cycles)
            for i in idx:
                end[i] = self._home_physical(i)
        t0 = self.clock.at(now)
        end3 = (end[0], end[1], end[2])
        self._homing = _Homing(axes, cycles, t0, t0 + duration, phys, end3, fails)

    def _advance_homing(self, now: float) -> None:
        h = self._homing
        assert h is not None
        t = self.clock.at(now)
        frac = 1.0 if h.t1 <= h.t0 else min(1.0, max(0.0, t - h.t0) / (h.t1 - h.t0))
        for i in range(3):
            self._pos[i] = h.start[i] + (h.end[i] - h.start[i]) * frac - self._offset[i]
        self._report_position()
        if frac < 1.0:
            return
        if h.fails:
            # limits_go_home(): no switch within the search -> mc_reset() and ALARM:9;
            # the reset completes after the alarm's pause: "$H"'s ok, then the banner.
            self._homing = None
            self._alarm(9, now)
            self._homed = False
            self._reset_requested = True
            self._reset_alarm_reported = True
            self._ok_before_banner = True
            return
        for a in h.axes:
            i = _AXES.index(a)
            m = self._homed_machine_position(i)
            self._offset[i] = h.end[i] - m
            self._pos[i] = m
        if h.later:
            self._start_homing_cycle(h.later, now)
            return
        if frac >= 1.0:
            self._homing = None
            self._homed = True
            # mc_homing_cycle() runs the realtime handler before "$H" returns: a '?'
            # held during homing is answered in state Home, then comes the "ok".
            if self._status_wanted:
                self._status_wanted = False
                self._emit(self._status_report(), now)
            self._state, self._substate = "Idle", None
            self._emit("ok", now)

    def _report_position(self) -> None:
        try:
            self.world.set_gantry(self._pos[0] + self._offset[0], self._pos[1] + self._offset[1])
        except Exception:
            logger.exception("world.set_gantry failed")

    def _check_hard_limits(self, now: float) -> None:
        if not self.settings[21]:
            return
        # The switches sit a pull-off beyond the physical travel.
        pulloff = float(self.settings[27])
        (x0, x1), (y0, y1) = self.soft_limits
        x0, x1, y0, y1 = x0 - pulloff, x1 + pulloff, y0 - pulloff, y1 + pulloff
        x, y = self._pos[0] + self._offset[0], self._pos[1] + self._offset[1]
        if x < x0 - _EPS_MM or x > x1 + _EPS_MM or y < y0 - _EPS_MM or y > y1 + _EPS_MM:
            self._pos[0] = min(max(x, x0), x1) - self._offset[0]
            self._pos[1] = min(max(y, y0), y1) - self._offset[1]
            self._pins = "X" if not x0 <= x <= x1 else "Y"
            self._alarm(1, now)

    # --- line processing ------------------------------------------------------------------

    def _process_lines(self, now: float) -> None:
        while not self._critical and self._dwell_until is None and self._homing is None:
            if now < self._paused_until or self._reset_requested:
                return
            ends = [i for i in (self._rx.find(b"\n"), self._rx.find(b"\r")) if i >= 0]
            if not ends:
                return
            end = min(ends)
            raw = self._rx[:end].decode("ascii", "replace")
            try:
                reply = self._execute(raw, now)
            except _Wait:
                return
            except _Deferred:
                reply = None
            except _Refused as exc:
                reply = f"error:{exc.code}"
            del self._rx[: end + 1]
            if reply:
                self._emit(reply, now)

    def _execute(self, raw: str, now: float) -> str | None:
        if self._fail_next is not None:
            code, self._fail_next = self._fail_next, None
            raise _Refused(code)
        kept: list[str] = []
        in_paren = False
        for ch in raw:
            if in_paren:
                in_paren = ch != ")"
            elif ch == "(":
                in_paren = True
            elif ch == ";":
                break
            elif ch > " " and ch != "\x7f":
                kept.append(ch)
        if len(kept) >= grbl.LINE_BUFFER_SIZE:
            raise _Refused(11)
        line = "".join(kept).upper()
        if not line:
            return "ok"
        if line[0] == "$":
            return self._system(line, now)
        if self._state in ("Alarm", "Jog"):
            raise _Refused(9)
        self._gcode(line, now, jog=False)
        return "ok"

    # --- $ commands -------------------------------------------------------------------------

    def _system(self, line: str, now: float) -> str | None:
        cmd = line[1:]
        idle = self._state in ("Idle", "Alarm") and not self._check_mode
        if cmd == "":
            self._emit(
                "[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]", now
            )
            return "ok"
        if cmd.startswith("J"):
            if self._state not in ("Idle", "Jog"):
                raise _Refused(8)
            if not cmd.startswith("J="):
                raise _Refused(3)
            self._gcode(cmd[2:], now, jog=True)
            return "ok"
        if cmd == "$":
            if self._state in ("Run", "Hold"):
                raise _Refused(8)
            for n in sorted(self.settings):
                self._emit(f"${n}={self._format_setting(n)}", now)
            return "ok"
        if cmd == "G":
            motion = f"G{self._modal_motion}"
            units = "G20" if self._inches else "G21"
            dist = "G91" if self._incremental else "G90"
            feed = grbl.format_number(self._feed_mm_min or 0.0, 0)
            words = f"{motion} G54 G17 {units} {dist} G94 M5 M9 T0 F{feed} S0"
            self._emit(f"[GC:{words}]", now)
            return "ok"
        if cmd == "C":
            if self._check_mode:
                self._emit("[MSG:Disabled]", now)
                self._emit("ok", now)
                self._reset_requested = True
                return None
            if self._state != "Idle":
                raise _Refused(8)
            self._check_mode = True
            self._emit("[MSG:Enabled]", now)
            return "ok"
        if cmd == "X":
            if self._state == "Alarm":
                self._emit("[MSG:Caution: Unlocked]", now)
                self._state, self._substate = "Idle", None
            return "ok"
        if not idle:
            raise _Refused(8)
        if cmd == "H":
            if not self.settings[22]:
                raise _Refused(5)
            self._state, self._substate = "Home", None
            self._start_homing_cycle(list(self.build.homing_cycles), now)
            return None  # "ok" when homing completes
        if cmd == "#":
            for name in ("G54", "G55", "G56", "G57", "G58", "G59", "G28", "G30", "G92"):
                self._emit(f"[{name}:0.000,0.000,0.000]", now)
            self._emit("[TLO:0.000]", now)
            self._emit("[PRB:0.000,0.000,0.000:0]", now)
            return "ok"
        if cmd == "I":
            self._emit(f"[VER:{VERSION}.{BUILD_DATE}:]", now)
            codes = self.build.option_codes
            self._emit(f"[OPT:{codes},{self.planner_blocks},{self.rx_buffer_size}]", now)
            return "ok"
        if cmd == "N":
            self._emit("$N0=", now)
            self._emit("$N1=", now)
            return "ok"
        if cmd.startswith("N") and len(cmd) >= 3 and cmd[1] in "01" and cmd[2] == "=":
            return "ok"
        if cmd == "SLP":
            self._emit("[MSG:Sleeping]", now)
            self._state, self._substate = "Sleep", None
            return "ok"
        if cmd.startswith("RST="):
            if cmd[4:] not in ("$", "#", "*"):
                raise _Refused(3)
            if cmd[4:] in ("$", "*"):
                self.settings = dict(self._defaults)
            self._emit("[MSG:Restoring defaults]", now)
            return "ok"
        m = re.fullmatch(r"([0-9]+)=(.*)", cmd)
        if not m:
            raise _Refused(3)
        self._store_setting(int(m.group(1)), m.group(2))
        return "ok"

    def _format_setting(self, n: int) -> str:
        v = self.settings[n]
        return str(int(v)) if n in _INT_SETTINGS else f"{v:.3f}"

    def _store_setting(self, n: int, text: str) -> None:
        if not re.fullmatch(r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)", text):
            raise _Refused(2)
        value = float(text)
        if value < 0:
            raise _Refused(4)
        if n not in self.settings:
            raise _Refused(3)
        if n == 0 and value < 3:
            raise _Refused(6)
        if n in _INT_SETTINGS:
            value = float(int(value))
        if n == 20 and value and not self.settings[22]:
            raise _Refused(10)
        if n == 22 and not value:
            self.settings[20] = 0
        self.settings[n] = value

    # --- g-code -----------------------------------------------------------------------------

    def _gcode(self, line: str, now: float, jog: bool) -> None:
        words: dict[str, float] = {}
        gcodes: list[float] = []
        mcodes: list[float] = []
        pos = 0
        while pos < len(line):
            m = _WORD.match(line, pos)
            if not m:
                raise _Refused(1)
            letter, num = m.group(1), m.group(2)
            if num in ("", ".", "-", "+", "-.", "+."):
                raise _Refused(2)
            value = float(num)
            pos = m.end()
            if letter == "G":
                gcodes.append(value)
            elif letter == "M":
                mcodes.append(value)
            elif letter in "XYZFNPST":
                if letter in words:
                    raise _Refused(25)
                words[letter] = value
            else:
                raise _Refused(20)
        motion: int | None = None
        dwell = False
        inches, incremental = self._inches, self._incremental
        groups: set[str] = set()
        for g in gcodes:
            group = _GCODE_GROUPS.get(g)
            if group is None:
                raise _Refused(20)
            if group in groups:
                raise _Refused(21)
            groups.add(group)
            if jog and g not in (20, 21, 53, 90, 91):
                raise _Refused(16)
            if g in (0, 1):
                motion = int(g)
            elif g == 4:
                dwell = True
            elif g in (20, 21):
                inches = g == 20
            elif g in (90, 91):
                incremental = g == 91
        for mc in mcodes:
            if jog:
                raise _Refused(16)
            if mc not in (0, 1, 2, 3, 4, 5, 7, 8, 9, 30):
                raise _Refused(20)
        if jog and any(k in words for k in "PST"):
            raise _Refused(16)
        if "N" in words and not (0 <= words["N"] <= 9_999_999 and words["N"].is_integer()):
            raise _Refused(27)
        if "P" in words and not dwell:
            raise _Refused(36)
        if dwell and "P" not in words:
            raise _Refused(28)
        scale = 25.4 if inches else 1.0
        feed = self._feed_mm_min
        if "F" in words:
            if words["F"] <= 0:
                raise _Refused(22) if jog else _Refused(4)
            feed = words["F"] * scale
        axes = [k for k in "XYZ" if k in words]
        if jog:
            if not axes:
                raise _Refused(26)
            if "F" not in words:
                raise _Refused(22)
            motion = 1
        elif axes and motion is None:
            motion = self._modal_motion
        if dwell:
            if axes:
                raise _Refused(31)
            if self._blocks or self._moving():
                raise _Wait()
        if motion == 1 and axes and feed is None:
            raise _Refused(22)
        target: tuple[float, float, float] | None = None
        if axes:
            base = self._planned_end()
            t = list(base)
            for i, k in enumerate("XYZ"):
                if k in words:
                    t[i] = (base[i] if incremental else 0.0) + words[k] * scale
            target = (t[0], t[1], t[2])
            if self.settings[20] and not self._within_limits(target):
                if jog:
                    raise _Refused(15)
                if not self._check_mode:
                    self._soft_limit(now)
                    return
            if not self._check_mode and len(self._blocks) >= self.planner_blocks:
                raise _Wait()
        # Accepted: update the modal state, then plan.
        if not jog:
            self._inches, self._incremental = inches, incremental
            if motion is not None:
                self._modal_motion = motion
            if "F" in words:
                self._feed_mm_min = feed
        if self._check_mode:
            return
        if dwell:
            self._dwell_until = self.clock.at(now) + words["P"]  # simulated s
            raise _Deferred()
        if target is None or motion is None:
            return
        if math.dist(target, self._planned_end()) < _EPS_MM:
            return  # GRBL drops zero-length blocks
        if motion == 0:
            rate = float(min(self.settings[110], self.settings[111]))
            blk = _Block(target, rate / 60.0, rapid=True)
        else:
            assert feed is not None
            rate = min(feed, float(max(self.settings[110], self.settings[111])))
            blk = _Block(target, rate / 60.0, jog=jog)
        if "N" in words:
            blk.line_number = int(words["N"])
        self._blocks.append(blk)
        if self._state == "Idle":
            self._state, self._substate = ("Jog" if jog else "Run"), None

    def _planned_end(self) -> tuple[float, float, float]:
        if self._blocks:
            return self._blocks[-1].target
        return (self._pos[0], self._pos[1], self._pos[2])

    def _within_limits(self, target: tuple[float, float, float]) -> bool:
        # limits_soft_check(), in the machine frame (X and Y: the gantry has no Z)
        eps = 1e-9
        for i in (0, 1):
            lo, hi = self._machine_travel(i)
            if not lo - eps <= target[i] <= hi + eps:
                return False
        return True

    def _soft_limit(self, now: float) -> None:
        # GRBL 1.1: feed hold to a controlled stop first, then reset and ALARM:2.
        if self._v > 0.0:
            self._soft_limit_hold = True
            raise _Wait()
        self._ok_before_banner = True
        self._alarm(2, now)
        raise _Deferred()  # the line's "ok" comes after the reset, before the banner

    # --- status report ----------------------------------------------------------------------

    def _status_report(self) -> str:
        busy = self._state in ("Run", "Hold", "Jog", "Home", "Door")
        fields = [self._state_text()]
        scale = 1 / 25.4 if self.settings[13] else 1.0
        xyz = ",".join(f"{p * scale:.3f}" for p in self._pos)
        fields.append(f"MPos:{xyz}" if int(self.settings[10]) & 1 else f"WPos:{xyz}")
        if int(self.settings[10]) & 2:
            free_blocks = self.planner_blocks - len(self._blocks)
            fields.append(f"Bf:{free_blocks},{self.rx_buffer_size - len(self._rx)}")
        if self._blocks and self._blocks[0].line_number is not None:
            fields.append(f"Ln:{self._blocks[0].line_number}")
        fields.append(f"FS:{round(self._v * 60.0 * scale)},{round(self._spindle)}")
        if self._pins:
            fields.append(f"Pn:{self._pins}")
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = (_WCO_BUSY if busy else _WCO_IDLE) - 1
            self._ovr_counter = max(self._ovr_counter, 1)
            fields.append("WCO:0.000,0.000,0.000")
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = (_OVR_BUSY if busy else _OVR_IDLE) - 1
            fields.append(f"Ov:{self._ov[0]},{self._ov[1]},{self._ov[2]}")
        return "<" + "|".join(fields) + ">"
