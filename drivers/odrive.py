"""ODrive legs over CANSimple (firmware 0.5.6) on any python-can interface.

:class:`OdriveBus` owns one ``can.Bus`` (read by the asyncio loop when the bus has a
file descriptor, socketcan and slcan; else by a ``can.Notifier`` thread) for every leg
on that bus, e.g. a quadruped's two front legs. On open
it checks every board once, then arms each leg, and hands out :class:`OdriveLeg`
handles:

1. heartbeats and encoder estimates seen; a leg found outside IDLE is idled;
2. firmware: an RTR on 0x00 (Get_Version) is answered by 0.6 and ignored by 0.5.6;
   0.6 is refused (:class:`LegMisconfigured`): it reads the heartbeat's error word
   differently (0x800 is DC_BUS_OVER_REGEN_CURRENT there, its e-stop is 0x2000000);
3. watchdog: 0.5.6 can neither set nor read it over CAN, and a factory board has it
   off. The host falls silent toward every node for longer than the configured
   timeout; the next idle heartbeat must show WATCHDOG_TIMER_EXPIRED (0.5.6 checks it
   in IDLE too), else the leg is refused naming the settings (``deploy/odrive_setup.py``
   sets them). This is the only silence, once per open: never on the control path;
4. arm (clear errors, velocity control with the velocity ramp, closed loop). While a
   leg arms, an error is judged by the first heartbeat that must show it (one sent a
   heartbeat period after Clear_Errors, by the frame's bus time stamp), not by the arm
   timeout.

Quirks of the firmware the driver keeps to: Clear_Errors clears every axis of a board,
so before arming a leg whose board's other axis (``OdriveConfig.boards``) is idle or
released, a fresh heartbeat of that axis is read and an error on it stops the arming
instead of being erased. The estimates read 0.0 until the first closed loop after
power-up: a position is known only from an estimate after a heartbeat in closed loop.
Requesting closed loop while in it re-arms the axis (setpoints seeded again): it is
requested only from another state. ``controller.config.vel_ramp_rate`` (1.0 rev/s^2
on a factory board) is measured at each excavation's start and a ramp slower than
``vel_ramp_rev_s2`` is logged with the setting to change.

The legs form one error group: the first fault on any node (stale heartbeat, an
axis error, a drop out of closed loop, a failed send) is latched on the bus,
every leg is commanded to IDLE, every pending call raises that fault, and new
motion is refused until :meth:`OdriveBus.reset`.

Watchdog: 0.5.x cannot configure ``axis.config.watchdog_timeout`` over CAN; the
config states the expected value and the bus resends each armed leg's current
setpoint every quarter of it. Every frame addressed to a node feeds its watchdog,
RTR polls included, so while a leg moves only its control path talks to it
(:meth:`OdriveLeg.request` is refused then).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import can

from drivers.faults import (
    LegAxisError,
    LegFault,
    LegMisconfigured,
    LegRejected,
    LegSilent,
    LegStateLost,
    LegTransportLost,
)
from drivers.slcan import ChunkedSlcanBus
from firmware_protocol import cansimple as cs

log = logging.getLogger(__name__)

_NODE_MASK = 0x7E0  # the node bits of an 11-bit CANSimple id


@dataclass(frozen=True)
class OdriveConfig:
    interface: str = "virtual"  # python-can interface name (socketcan, pcan, slcan, virtual, ...)
    channel: str = "grainctl"
    bitrate: int = 250_000  # bit/s; ignored by interfaces configured outside (socketcan)
    node_ids: tuple[int, ...] = (0,)
    rev_per_s: float = 0.33  # rev/s of an excavation
    # Expected controller.config.vel_ramp_rate, rev/s^2 (not settable over CANSimple 0.5).
    vel_ramp_rev_s2: float = 10.0
    pos_gain: float = 20.0  # (rev/s)/rev, sent at open; holds the end angle
    heartbeat_period_s: float = 0.1  # axis.config.can.heartbeat_rate_ms
    heartbeat_timeout_s: float = 0.3  # no heartbeat for this long: a silent leg (3 periods)
    encoder_period_s: float = 0.01  # axis.config.can.encoder_rate_ms
    # Expected axis.config.watchdog_timeout, s (not settable over CANSimple 0.5).
    watchdog_timeout_s: float = 0.2
    encoder_timeout_s: float = 0.1  # no encoder estimate for this long during motion -> fault
    end_tolerance_deg: float = 5.0
    settle_tolerance_deg: float = 1.0
    settle_timeout_s: float = 0.5
    arm_timeout_s: float = 1.0
    request_timeout_s: float = 0.1
    send_timeout_s: float = 0.01
    device_prefix: str = "leg"
    # Legs that are the two axes of one board (0.5.6's Clear_Errors clears both), one
    # tuple of node ids per board; a node not listed has a board of its own.
    boards: tuple[tuple[int, ...], ...] = ()
    # Host silence toward each node at open before its idle heartbeat must show the
    # watchdog's 0x800, s; 0: watchdog_timeout_s + 20 ms (the bus and the board's clock).
    # Longer where the way to the board adds latency each way (a serial CAN adapter).
    watchdog_check_s: float = 0.0
    # slcan only: the wait after opening the serial CAN adapter, s. An adapter that resets
    # when its port opens (Arduino-type boards) needs python-can's 2 s; 0 for one that
    # does not (CANable-type USB adapters, a pty).
    adapter_boot_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.interface:
            raise ValueError("interface must be a python-can interface name")
        if self.bitrate <= 0:
            raise ValueError("bitrate must be > 0")
        if not self.node_ids:
            raise ValueError("node_ids must name at least one node")
        if len(set(self.node_ids)) != len(self.node_ids):
            raise ValueError("node_ids must be distinct")
        for n in self.node_ids:
            if not isinstance(n, int) or not (0 <= n <= cs.MAX_NODE_ID):
                raise ValueError(f"node_ids must be in 0..{cs.MAX_NODE_ID} (got {n!r})")
        positive = (
            "rev_per_s",
            "vel_ramp_rev_s2",
            "pos_gain",
            "heartbeat_period_s",
            "encoder_period_s",
            "encoder_timeout_s",
            "end_tolerance_deg",
            "settle_tolerance_deg",
            "settle_timeout_s",
            "arm_timeout_s",
            "request_timeout_s",
            "send_timeout_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0")
        if self.rev_per_s > 10.0:
            raise ValueError("rev_per_s must be <= 10")
        if not (
            math.isfinite(self.heartbeat_timeout_s)
            and self.heartbeat_timeout_s >= 2.0 * self.heartbeat_period_s
        ):
            raise ValueError("heartbeat_timeout_s must be >= 2 heartbeat periods")
        if not (0 < self.watchdog_timeout_s <= 0.2):
            raise ValueError("watchdog_timeout_s must be in (0, 0.2]")
        if self.end_tolerance_deg > 90.0:
            raise ValueError("end_tolerance_deg must be <= 90")
        if self.settle_tolerance_deg > self.end_tolerance_deg:
            raise ValueError("settle_tolerance_deg must be <= end_tolerance_deg")
        if not self.device_prefix:
            raise ValueError("device_prefix must not be empty")
        seen: set[int] = set()
        for board in self.boards:
            if not (1 <= len(board) <= 2):
                raise ValueError(f"boards: {list(board)} is not one or two nodes (a board)")
            for n in board:
                if n not in self.node_ids:
                    raise ValueError(f"boards: node {n!r} is not in node_ids")
                if n in seen:
                    raise ValueError(f"boards: node {n} is on two boards")
                seen.add(n)
        if not (math.isfinite(self.adapter_boot_s) and 0 <= self.adapter_boot_s <= 10):
            raise ValueError("adapter_boot_s must be in [0, 10]")
        if self.watchdog_check_s and not (
            math.isfinite(self.watchdog_check_s)
            and self.watchdog_timeout_s <= self.watchdog_check_s <= 3.0
        ):
            raise ValueError("watchdog_check_s must be 0 or in [watchdog_timeout_s, 3]")

    @property
    def stale_after_s(self) -> float:
        """A heartbeat older than this is a silent leg."""
        return self.heartbeat_timeout_s

    @property
    def feed_period_s(self) -> float:
        """An armed leg gets a frame at least this often (4 per watchdog timeout)."""
        return self.watchdog_timeout_s / 4.0

    @property
    def check_silence_s(self) -> float:
        """The host's silence toward a node in the watchdog check at open."""
        return self.watchdog_check_s or self.watchdog_timeout_s + 0.02

    def board_of(self, node_id: int) -> tuple[int, ...]:
        """The nodes on ``node_id``'s board, itself included."""
        for board in self.boards:
            if node_id in board:
                return tuple(board)
        return (node_id,)

    @property
    def excavation_timeout_s(self) -> float:
        return 2.0 / self.rev_per_s + self.rev_per_s / self.vel_ramp_rev_s2 + 1.0


@dataclass(frozen=True)
class Excavation:
    """One finished revolution, measured on the encoder estimates (wall-clock times)."""

    node_id: int
    direction: int
    start_rev: float
    target_rev: float
    end_rev: float
    period_s: float  # from the velocity command to the first estimate within end tolerance
    duration_s: float  # from the velocity command to settled
    end_error_deg: float  # end - target once settled


class _Mode(enum.Enum):
    OPENING = "opening"  # waiting for the first heartbeat; errors are stale
    DISARMED = "disarmed"  # IDLE on purpose
    ARMING = "arming"
    ARMED = "armed"  # in CLOSED_LOOP_CONTROL and expected to stay there
    CLOSED = "closed"


class _Phase(enum.Enum):
    RUN = "run"  # velocity control at the excavation rate
    APPROACH = "approach"  # position control towards the target
    SETTLE = "settle"  # within end tolerance, waiting to settle


class _Motion:
    def __init__(
        self, start: float, target: float, direction: int, t0: float, done: asyncio.Future[float]
    ) -> None:
        self.start = start
        self.target = target
        self.direction = direction
        self.t0 = t0
        self.done = done
        self.phase = _Phase.RUN
        self.prev_pos = start
        self.t_reached: float | None = None
        self.ramp_measured = False


def _describe(error: cs.AxisError) -> str:
    names = [m.name for m in cs.AxisError if m.value and (error & m.value) and m.name]
    rest = int(error) & ~sum(m.value for m in cs.AxisError)
    if rest:
        names.append(f"0x{rest:X}")
    return "|".join(names) or "NONE"


# While disarmed these are expected: the watchdog may expire in IDLE, and an e-stop
# leaves ESTOP_REQUESTED until errors are cleared.
_TOLERATED_DISARMED = cs.AxisError.WATCHDOG_TIMER_EXPIRED | cs.AxisError.ESTOP_REQUESTED
_WATCHDOG = cs.AxisError.WATCHDOG_TIMER_EXPIRED

_HeartbeatWatcher = tuple[
    Callable[[cs.Heartbeat], bool], Callable[[cs.Heartbeat], bool] | None, asyncio.Future[bool]
]


def wire_time(msg: can.Message, now: float, wall_minus_mono: float) -> float:
    """When ``msg`` was on the bus, on the monotonic clock (python-can stamps frames with
    ``time.time()``: the kernel's receive time on SocketCAN, the send time on ``virtual``);
    ``now`` when the stamp is missing or not in the last second."""
    t = msg.timestamp - wall_minus_mono if msg.timestamp else now
    return t if now - 1.0 <= t <= now else now


class OdriveLeg:
    """One axis on an :class:`OdriveBus`; get it from :meth:`OdriveBus.leg`."""

    def __init__(self, owner: OdriveBus, node_id: int) -> None:
        self._owner = owner
        self._cfg = owner.config
        self.node_id = node_id
        self.name = f"{self._cfg.device_prefix}{node_id}"
        self._mode = _Mode.OPENING
        self._heartbeat: cs.Heartbeat | None = None
        # when the last heartbeat arrived (monotonic; the bus's own receive stamp where it
        # gives one): a board's silence is judged by its frames' arrival, not by when
        # the host got round to reading them
        self._last_heartbeat: float | None = None
        self._heartbeat_sent = 0.0  # when the last heartbeat was on the wire (monotonic)
        self._pos: float | None = None  # None until an estimate after closed loop (A4)
        self._pos_valid = False  # a heartbeat in closed loop was seen
        self._vel = 0.0
        self._last_estimate: float | None = None  # arrival, as _last_heartbeat
        self._version: cs.Version06 | None = None  # a 0.6 board answered Get_Version
        self._state_cmd: cs.AxisState | None = None  # the last state requested ...
        self._state_cmd_sent = 0.0  # ... and when (monotonic); an e-stop counts as IDLE
        self._vel_ramp: float | None = None  # measured at an excavation's start, rev/s^2
        self._ramp_warned = False
        self._setpoint: cs.CanFrame | None = None  # resent to feed the watchdog
        self._last_sent = 0.0
        self._hold_target: float | None = None
        self._motion: _Motion | None = None
        self._excavating = False
        # (wanted, refused, future): the future gets True on a wanted heartbeat, False on a
        # refused one (see _wait_heartbeat)
        self._hb_watchers: list[_HeartbeatWatcher] = []
        self._est_watchers: list[asyncio.Future[None]] = []
        self._waiters: dict[cs.CmdId, list[asyncio.Future[cs.Message]]] = {}

    # --- state ----------------------------------------------------------------------

    @property
    def state(self) -> cs.AxisState | None:
        """The axis state of the last heartbeat (None before the first)."""
        return self._heartbeat.axis_state if self._heartbeat else None

    @property
    def axis_error(self) -> cs.AxisError:
        return self._heartbeat.axis_error if self._heartbeat else cs.AxisError.NONE

    @property
    def last_heartbeat(self) -> float | None:
        """``time.monotonic()`` when the last heartbeat arrived."""
        return self._last_heartbeat

    @property
    def position_rev(self) -> float | None:
        """The last encoder position estimate (rev); None until the leg has been in closed
        loop (before the first closed loop after power-up the board reports 0.0)."""
        return self._pos

    @property
    def vel_ramp_rev_s2(self) -> float | None:
        """The velocity ramp the last excavation started with, rev/s^2 of wall time
        (None before one); compare with ``OdriveConfig.vel_ramp_rev_s2``."""
        return self._vel_ramp

    @property
    def velocity_rev_s(self) -> float:
        return self._vel

    @property
    def armed(self) -> bool:
        return self._mode is _Mode.ARMED

    @property
    def moving(self) -> bool:
        return self._motion is not None

    # --- public commands ------------------------------------------------------------

    async def excavate(self, direction: int = 1) -> Excavation:
        """Turn exactly one revolution (``direction`` +1 or -1), then hold that angle."""
        if direction not in (1, -1):
            raise LegRejected(self.name, f"direction must be +1 or -1 (got {direction!r})")
        self._owner._check_motion_allowed(self)
        if self._excavating:
            raise LegRejected(self.name, "an excavation is already in flight")
        self._excavating = True
        try:
            return await self._excavate(direction)
        finally:
            self._excavating = False

    async def stop(self) -> None:
        """End any excavation and put the axis in IDLE (no torque)."""
        if self._mode is _Mode.CLOSED or not self._owner._is_open:
            return
        self._abort(LegFault(self.name, "stopped"), mode=_Mode.DISARMED)
        self._owner._send(self, cs.encode(self.node_id, cs.SetAxisState(cs.AxisState.IDLE)))

    async def emergency_stop(self) -> None:
        """CANSimple estop to every node of the bus; an e-stop is never partial."""
        await self._owner.emergency_stop()

    async def request(self, cmd: cs.CmdId, timeout_s: float | None = None) -> cs.Message:
        """RTR round trip for the ``Get_*`` message ``cmd``; refused while the leg moves."""
        if self._mode is _Mode.CLOSED or not self._owner._is_open:
            raise LegRejected(self.name, "the leg is closed")
        if self._motion is not None:
            raise LegRejected(self.name, "only the control path may talk to a moving leg")
        try:
            frame = cs.request(self.node_id, cmd)
        except cs.CanSimpleError as exc:
            raise LegRejected(self.name, str(exc)) from None
        wait = self._cfg.request_timeout_s if timeout_s is None else timeout_s
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[cs.Message] = loop.create_future()
        waiters = self._waiters.setdefault(cs.CmdId(cmd), [])
        waiters.append(fut)
        self._owner._listen()
        try:
            self._owner._send(self, frame)
            async with asyncio.timeout(wait):
                return await fut
        except TimeoutError:
            raise LegSilent(
                self.name, f"no reply to {cs.CmdId(cmd).name} within {wait * 1000:.0f} ms"
            ) from None
        finally:
            with contextlib.suppress(ValueError):
                waiters.remove(fut)

    async def close(self) -> None:
        """Put this leg in IDLE and release it; safe to call twice. The bus stays open."""
        if self._mode is _Mode.CLOSED:
            return
        if self._owner._is_open:
            self._abort(LegFault(self.name, "closed"), mode=_Mode.DISARMED)
            self._owner._send_quietly(
                self, cs.encode(self.node_id, cs.SetAxisState(cs.AxisState.IDLE))
            )
        self._mode = _Mode.CLOSED

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    # --- private hooks ----------------------------------------------------------------

    async def _wait_alive(self) -> None:
        cfg = self._cfg
        first_wait = cfg.stale_after_s + cfg.heartbeat_period_s
        if self._last_heartbeat is None:
            await self._wait_heartbeat(
                lambda hb: True,
                first_wait,
                lambda: LegSilent(self.name, f"no heartbeat within {first_wait:.2f} s"),
            )
        if self._last_estimate is None:
            fut = asyncio.get_running_loop().create_future()
            self._est_watchers.append(fut)
            self._owner._listen()
            try:
                async with asyncio.timeout(first_wait):
                    await fut
            except TimeoutError:
                raise LegSilent(
                    self.name, f"no encoder estimate within {first_wait:.2f} s"
                ) from None
            finally:
                with contextlib.suppress(ValueError):
                    self._est_watchers.remove(fut)

    async def _verify(self) -> None:
        """Once at open, every leg at once: the firmware is 0.5.6 and the watchdog is armed
        (see the module's docstring). Nothing is sent to the node during the silence."""
        cfg = self._cfg
        node = self.node_id
        hb = self._heartbeat
        assert hb is not None
        if hb.axis_state is not cs.AxisState.IDLE:
            log.warning("%s found in %s at open: idled", self.name, hb.axis_state.name)
            self._owner._send(self, cs.encode(node, cs.SetAxisState(cs.AxisState.IDLE)))
        if hb.axis_error:
            # left from before this session (the board's other axis is opened alongside)
            log.info("%s: %s at open, cleared", self.name, _describe(hb.axis_error))
            self._owner._send(self, cs.encode(node, cs.ClearErrors()))
        # the watchdog's timeout runs from this, the last frame to the node until it arms
        self._owner._send(self, cs.version_request(node))
        silence = cfg.check_silence_s
        quiet_from = self._last_sent
        await self._wait_heartbeat(
            lambda hb: self._heartbeat_sent >= quiet_from + silence,
            silence + cfg.stale_after_s,
            lambda: LegSilent(self.name, "no heartbeat during the watchdog check at open"),
        )
        fault: LegFault | None = None
        if self._version is not None:
            v = self._version
            fault = LegMisconfigured(
                self.name,
                f"firmware {v.firmware} (hardware {v.hardware}) answered Get_Version: this "
                "driver speaks CANSimple 0.5.6 only, and 0.6 reads the heartbeat's error "
                "word differently (0x800 is DC_BUS_OVER_REGEN_CURRENT there, not the "
                "watchdog; its e-stop is 0x2000000). Flash 0.5.6 (docs/HARDWARE.md)",
            )
        elif not self.axis_error & _WATCHDOG:
            fault = LegMisconfigured(
                self.name,
                f"watchdog not armed: the idle heartbeat {silence * 1000:.0f} ms after the "
                "host's last frame shows no WATCHDOG_TIMER_EXPIRED (0x800). Set "
                f"axis.config.enable_watchdog = True and axis.config.watchdog_timeout = "
                f"{cfg.watchdog_timeout_s:g} (s, legs.watchdog_timeout_s), then "
                "save_configuration(): deploy/odrive_setup.py does it (docs/HARDWARE.md)",
            )
        if fault is not None:
            self._owner._latch(fault)
            raise fault
        log.info("%s: 0.5.6, watchdog armed (expired within %.0f ms)", self.name, silence * 1e3)

    def _in_closed_loop(self) -> bool:
        """The board is in closed loop because the driver asked, with nothing asked since."""
        hb = self._heartbeat
        return (
            hb is not None
            and hb.axis_state is cs.AxisState.CLOSED_LOOP_CONTROL
            and not hb.axis_error
            and self._state_cmd is cs.AxisState.CLOSED_LOOP_CONTROL
            and self._heartbeat_sent > self._state_cmd_sent
        )

    async def _fresh_heartbeat(self) -> None:
        """Wait for a heartbeat put on the bus after now."""
        after = time.monotonic()
        within = self._cfg.stale_after_s + self._cfg.heartbeat_period_s
        await self._wait_heartbeat(
            lambda hb: self._heartbeat_sent >= after,
            within,
            lambda: LegSilent(self.name, f"no heartbeat within {within:.2f} s"),
        )

    async def _arm(self) -> None:
        cfg = self._cfg
        node = self.node_id
        await self._owner._read_siblings(self, ())  # before the clear that erases theirs
        self._mode = _Mode.ARMING
        self._hold_target = None
        self._owner._listen()
        zero = cs.encode(node, cs.SetInputVel(0.0, 0.0))
        # Fed from the clear on: 0.5.6's watchdog expires in IDLE too, and an expiry
        # between the clear and the closed-loop request would refuse the request.
        self._setpoint = zero
        self._owner._send(self, cs.encode(node, cs.ClearErrors()))
        await self._wait_cleared(cfg.arm_timeout_s)
        self._owner._send(self, cs.encode(node, cs.SetPosGain(cfg.pos_gain)))
        self._owner._send(
            self,
            cs.encode(
                node, cs.SetControllerMode(cs.ControlMode.VELOCITY_CONTROL, cs.InputMode.VEL_RAMP)
            ),
        )
        self._owner._send(self, zero)
        if self._in_closed_loop():
            # requested again it would re-arm: the setpoints would be seeded anew
            log.debug("%s already in closed loop", self.name)
        else:
            self._owner._send(
                self, cs.encode(node, cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL))
            )

        def refused() -> LegFault:
            if self.axis_error:
                return LegAxisError(
                    self.name,
                    int(self.axis_error),
                    f"{_describe(self.axis_error)} while entering closed loop",
                )
            state = self.state.name if self.state is not None else "unknown"
            return LegStateLost(self.name, f"did not enter closed loop (state {state})")

        await self._wait_heartbeat(
            lambda hb: (
                hb.axis_state is cs.AxisState.CLOSED_LOOP_CONTROL
                and hb.axis_error == cs.AxisError.NONE
            ),
            cfg.arm_timeout_s,
            refused,
            # after a heartbeat without errors, any error is a new one
            refused_by=lambda hb: bool(hb.axis_error),
        )
        if self._pos is None:  # the first estimate after closed loop is the first position
            fut = asyncio.get_running_loop().create_future()
            self._est_watchers.append(fut)
            self._owner._listen()
            try:
                async with asyncio.timeout(cfg.arm_timeout_s):
                    await fut
            except TimeoutError:
                fault = LegSilent(self.name, "no encoder estimate after entering closed loop")
                self._owner._latch(fault)
                raise fault from None
            finally:
                with contextlib.suppress(ValueError):
                    self._est_watchers.remove(fut)
        self._mode = _Mode.ARMED
        log.info("%s armed at %.4f rev", self.name, self._pos)

    async def _wait_cleared(
        self, within_s: float, tolerated: cs.AxisError = cs.AxisError.NONE
    ) -> None:
        """Wait for a heartbeat without errors (but ``tolerated``) after Clear_Errors was
        just sent."""
        # A heartbeat put on the wire before the board read the clear may still show the
        # old error; one sent a heartbeat period after it shows an error that did not clear.
        # A tolerated bit in it cleared and came back (an unfed idle watchdog expires a
        # timeout after the clear, before that heartbeat when the host or the bus is late),
        # so the fault names only the others.
        cleared_by = time.monotonic() + self._cfg.heartbeat_period_s
        await self._wait_heartbeat(
            lambda hb: not hb.axis_error & ~tolerated,
            within_s,
            lambda: LegAxisError(
                self.name,
                int(self.axis_error),
                f"{_describe(self.axis_error & ~tolerated)} did not clear",
            ),
            refused_by=lambda hb: self._heartbeat_sent >= cleared_by,
        )

    async def _wait_heartbeat(
        self,
        wanted: Callable[[cs.Heartbeat], bool],
        within_s: float,
        fault: Callable[[], LegFault],
        refused_by: Callable[[cs.Heartbeat], bool] | None = None,
    ) -> None:
        """Wait for a heartbeat that is ``wanted``; latch and raise ``fault()`` when none
        came within ``within_s`` or one that is not wanted is ``refused_by``."""
        fut: asyncio.Future[bool] = asyncio.get_running_loop().create_future()
        entry: _HeartbeatWatcher = (wanted, refused_by, fut)
        self._hb_watchers.append(entry)
        self._owner._listen()
        try:
            async with asyncio.timeout(within_s):
                ok = await fut
        except TimeoutError:
            ok = False
        finally:
            with contextlib.suppress(ValueError):
                self._hb_watchers.remove(entry)
        if not ok:
            f = fault()
            self._owner._latch(f)
            raise f

    async def _excavate(self, direction: int) -> Excavation:
        cfg = self._cfg
        if self._mode is not _Mode.ARMED:
            await self._arm()
        assert self._pos is not None
        pos = self._pos
        tol = cfg.end_tolerance_deg / 360.0
        hold = self._hold_target
        start = hold if hold is not None and abs(pos - hold) <= tol else pos
        target = start + direction
        loop = asyncio.get_running_loop()
        t0 = time.monotonic()
        motion = _Motion(start, target, direction, t0, loop.create_future())
        motion.prev_pos = pos
        self._motion = motion
        self._hold_target = None
        self._owner._listen()
        try:
            self._owner._send(
                self,
                cs.encode(
                    self.node_id,
                    cs.SetControllerMode(cs.ControlMode.VELOCITY_CONTROL, cs.InputMode.VEL_RAMP),
                ),
            )
            run = cs.encode(self.node_id, cs.SetInputVel(direction * cfg.rev_per_s, 0.0))
            self._owner._send(self, run)
            self._setpoint = run
            try:
                async with asyncio.timeout(cfg.excavation_timeout_s):
                    t_end = await asyncio.shield(motion.done)
            except TimeoutError:
                fault = LegFault(
                    self.name,
                    f"excavation did not finish within {cfg.excavation_timeout_s:.1f} s",
                )
                self._owner._latch(fault)
                raise fault from None
        except asyncio.CancelledError:
            motion.done.cancel()
            self._abort(LegFault(self.name, "excavation cancelled"), mode=_Mode.DISARMED)
            self._owner._send_quietly(
                self, cs.encode(self.node_id, cs.SetAxisState(cs.AxisState.IDLE))
            )
            raise
        finally:
            self._motion = None
            if not motion.done.done():
                motion.done.cancel()
            elif not motion.done.cancelled():
                motion.done.exception()  # retrieved here when a fault ended the motion early
        end = self._pos
        assert end is not None and motion.t_reached is not None
        self._hold_target = target
        result = Excavation(
            node_id=self.node_id,
            direction=direction,
            start_rev=start,
            target_rev=target,
            end_rev=end,
            period_s=motion.t_reached - t0,
            duration_s=t_end - t0,
            end_error_deg=(end - target) * 360.0,
        )
        log.info(
            "%s excavated %+d rev in %.3f s, end error %.2f deg",
            self.name,
            direction,
            result.period_s,
            result.end_error_deg,
        )
        return result

    def _enter_hold(self, target: float) -> None:
        # 0.5.x quirk: Set_Controller_Mode into position control copies the current
        # estimate into input_pos, so the mode goes first and the target after it.
        node = self.node_id
        self._owner._send(
            self,
            cs.encode(
                node,
                cs.SetControllerMode(cs.ControlMode.POSITION_CONTROL, cs.InputMode.PASSTHROUGH),
            ),
        )
        hold = cs.encode(node, cs.SetInputPos(target, 0.0, 0.0))
        self._owner._send(self, hold)
        self._setpoint = hold

    def _measure_ramp(self, m: _Motion, sent: float) -> None:
        """From the first estimate at half the cruise speed (``sent``: its bus time)."""
        cfg = self._cfg
        if m.ramp_measured or self._vel * m.direction < 0.5 * cfg.rev_per_s:
            return
        m.ramp_measured = True
        half = 0.5 * cfg.rev_per_s
        # less one estimate period: the estimate may come that much after the speed did
        took = sent - m.t0
        self._vel_ramp = half / max(took - cfg.encoder_period_s, cfg.encoder_period_s)
        expected = half / cfg.vel_ramp_rev_s2
        if took > expected + 2.0 * cfg.encoder_period_s + 0.05 and not self._ramp_warned:
            self._ramp_warned = True
            log.warning(
                "%s: half the excavation speed after %.0f ms (about %.2g rev/s^2): the "
                "board's axis.controller.config.vel_ramp_rate is not legs.vel_ramp_rev_s2 "
                "= %g (a factory board has 1.0); set it with deploy/odrive_setup.py",
                self.name,
                took * 1000.0,
                self._vel_ramp,
                cfg.vel_ramp_rev_s2,
            )

    def _step_motion(self, now: float, sent: float) -> None:
        m = self._motion
        if m is None or m.done.done() or self._pos is None:
            return
        cfg = self._cfg
        pos = self._pos
        err = pos - m.target
        if m.phase is _Phase.RUN:
            self._measure_ramp(m, sent)
            remaining = -err * m.direction
            step = abs(pos - m.prev_pos)
            # Hand over where the position loop asks for about the cruise speed,
            # one estimate early so a coarse estimate stream does not overshoot.
            handover = cfg.rev_per_s / cfg.pos_gain + step
            if remaining <= handover:
                try:
                    self._enter_hold(m.target)
                except LegTransportLost:
                    return
                m.phase = _Phase.APPROACH
        m.prev_pos = pos
        tol = cfg.end_tolerance_deg / 360.0
        if m.phase is _Phase.APPROACH and abs(err) <= tol:
            m.t_reached = now
            m.phase = _Phase.SETTLE
        if m.phase is _Phase.SETTLE:
            assert m.t_reached is not None
            settled = abs(err) <= cfg.settle_tolerance_deg / 360.0 and abs(self._vel) <= (
                cfg.rev_per_s / 4.0
            )
            if settled or now - m.t_reached >= cfg.settle_timeout_s:
                if abs(err) > tol:
                    self._owner._latch(
                        LegFault(self.name, f"did not settle: {err * 360.0:+.1f} deg off target")
                    )
                    return
                m.done.set_result(now)

    def _on_message(self, message: cs.Message, now: float, sent: float) -> None:
        if isinstance(message, cs.Heartbeat):
            self._on_heartbeat(message, now, sent)
            return
        if isinstance(message, cs.GetEncoderEstimates):
            self._last_estimate = sent
            if self._pos_valid:  # 0.0 until the first closed loop after power-up
                self._pos = message.pos_rev
                self._vel = message.vel_rev_s
            for watcher in self._est_watchers:
                if not watcher.done():
                    watcher.set_result(None)
            self._step_motion(now, sent)
        if isinstance(message, cs.Request):
            return
        cmd = type(message).CMD
        for fut in self._waiters.get(cmd, ()):
            if not fut.done():
                fut.set_result(message)

    def _on_heartbeat(self, hb: cs.Heartbeat, now: float, sent: float) -> None:
        if hb.axis_state is cs.AxisState.CLOSED_LOOP_CONTROL:
            self._pos_valid = True  # estimates after this heartbeat were sent in closed loop
        self._heartbeat = hb
        self._last_heartbeat = sent
        self._heartbeat_sent = sent
        for wanted, refused_by, fut in list(self._hb_watchers):
            if fut.done():
                continue
            if wanted(hb):
                fut.set_result(True)
            elif refused_by is not None and refused_by(hb):
                fut.set_result(False)
        if self._owner._fault is not None:
            return
        if self._mode is _Mode.ARMED:
            if hb.axis_error:
                self._owner._latch(
                    LegAxisError(self.name, int(hb.axis_error), _describe(hb.axis_error))
                )
            elif hb.axis_state is not cs.AxisState.CLOSED_LOOP_CONTROL:
                self._owner._latch(
                    LegStateLost(self.name, f"axis left closed loop: {hb.axis_state.name}")
                )
        elif self._mode is _Mode.DISARMED:
            unexpected = cs.AxisError(hb.axis_error & ~_TOLERATED_DISARMED)
            if unexpected:
                self._owner._latch(
                    LegAxisError(self.name, int(hb.axis_error), _describe(unexpected))
                )

    def _on_tick(self, now: float) -> None:
        cfg = self._cfg
        if self._mode in (_Mode.OPENING, _Mode.CLOSED):
            return
        if self._last_heartbeat is not None:
            age = now - self._last_heartbeat
            if age > cfg.stale_after_s:
                self._owner._latch(LegSilent(self.name, f"last heartbeat {age * 1000:.0f} ms ago"))
                return
        if self._motion is not None and self._last_estimate is not None:
            age = now - self._last_estimate
            if age > cfg.encoder_timeout_s:
                self._owner._latch(
                    LegSilent(self.name, f"last encoder estimate {age * 1000:.0f} ms ago")
                )
                return
        if (
            self._mode in (_Mode.ARMING, _Mode.ARMED)
            and self._setpoint is not None
            and now - self._last_sent >= cfg.feed_period_s
        ):
            with contextlib.suppress(LegTransportLost):
                self._owner._send(self, self._setpoint)

    def _abort(self, fault: LegFault, mode: _Mode) -> None:
        """Stop feeding, forget the setpoint and fail everything waiting on this leg."""
        if self._mode is not _Mode.CLOSED:
            self._mode = mode if self._mode is not _Mode.OPENING else self._mode
        self._setpoint = None
        self._hold_target = None
        if self._motion is not None and not self._motion.done.done():
            self._motion.done.set_exception(fault)
        for _, _, watcher in self._hb_watchers:
            if not watcher.done():
                watcher.set_exception(fault)
        for fut in self._est_watchers:
            if not fut.done():
                fut.set_exception(fault)
        for waiters in self._waiters.values():
            for w in waiters:
                if not w.done():
                    w.set_exception(fault)


_DRAIN_MAX_FRAMES = 1024  # per tick: a bus flooded faster than this is read by the loop
_CMD_MASK = (1 << cs.CMD_ID_BITS) - 1
_ESTIMATES = int(cs.CmdId.GET_ENCODER_ESTIMATES)


def _newest_estimates(msgs: list[can.Message]) -> list[can.Message]:
    """``msgs`` (in arrival order) less each encoder estimate that a later one from the
    same node follows. With nothing waiting on a leg's frames (no motion, no request, no
    watcher) an estimate only sets the leg's position, velocity and arrival time, and
    the next one sets them again: at each supervision tick (:meth:`OdriveBus._tick_period`)
    the boards' 100 Hz estimates are read in full and decoded once a tick and node."""
    seen: set[int] = set()
    kept: list[can.Message] = []
    for msg in reversed(msgs):
        arb = msg.arbitration_id
        if (
            arb & _CMD_MASK == _ESTIMATES
            and not msg.is_remote_frame
            and not msg.is_extended_id
            and not msg.is_error_frame
        ):
            if arb in seen:
                continue
            seen.add(arb)
        kept.append(msg)
    kept.reverse()
    return kept


def _open_bus(**kwargs: Any) -> can.BusABC:
    if kwargs["interface"] == "slcan":
        return ChunkedSlcanBus(**{k: v for k, v in kwargs.items() if k != "interface"})
    return can.Bus(**kwargs)


def _fileno(bus: can.BusABC) -> int:
    """The bus's file descriptor, -1 when it has none."""
    try:
        return int(bus.fileno())
    except (NotImplementedError, can.CanError, OSError, ValueError):
        return -1


class _Receiver(can.Listener):
    def __init__(self, owner: OdriveBus) -> None:
        self._owner = owner

    def on_message_received(self, msg: can.Message) -> None:
        self._owner._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self._owner._on_receive_error(exc)


class OdriveBus:
    """One CAN bus with one or more ODrive legs: ``async with OdriveBus(cfg) as bus``.

    ``bus`` is an already open ``can.BusABC`` to use instead of opening
    ``config.interface``/``config.channel``; it is shut down by :meth:`close` too.
    ``on_fault`` is called (in the event loop) once when a fault latches.
    """

    def __init__(
        self,
        config: OdriveConfig | None = None,
        *,
        bus: can.BusABC | None = None,
        on_fault: Callable[[LegFault], None] | None = None,
    ) -> None:
        self.config = config or OdriveConfig()
        self._given_bus = bus
        self._on_fault_cb = on_fault
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._reader_fd = -1  # the bus's descriptor while the loop reads it
        self._listening = False  # the loop reads it as frames arrive (else at each tick)
        self._tick_task: asyncio.Task[None] | None = None
        self._legs = {n: OdriveLeg(self, n) for n in self.config.node_ids}
        self._fault: LegFault | None = None
        self._estopped = False
        self._is_open = False
        self._closed = False
        self.bad_frames = 0
        self.late_ticks = 0  # supervision ticks late by more than a feed period
        self.late_tick_s = 0.0  # their total lateness, s
        self.device = f"{self.config.device_prefix}bus"

    # --- public -----------------------------------------------------------------------

    @property
    def legs(self) -> tuple[OdriveLeg, ...]:
        return tuple(self._legs.values())

    def leg(self, node_id: int) -> OdriveLeg:
        try:
            return self._legs[node_id]
        except KeyError:
            raise LegRejected(
                f"{self.config.device_prefix}{node_id}", "node is not on this bus"
            ) from None

    @property
    def fault(self) -> LegFault | None:
        """The latched fault, if any."""
        return self._fault

    @property
    def estopped(self) -> bool:
        return self._estopped

    async def open(self) -> None:
        """Open the CAN bus and arm every leg; raises the first fault (everything closed then)."""
        if self._is_open or self._closed:
            raise LegRejected(self.device, "open() is called once per OdriveBus")
        cfg = self.config
        loop = asyncio.get_running_loop()
        filters: list[can.typechecking.CanFilter] = [
            {"can_id": n << cs.CMD_ID_BITS, "can_mask": _NODE_MASK, "extended": False}
            for n in cfg.node_ids
        ]
        if self._given_bus is not None:
            self._bus = self._given_bus
        else:
            try:
                # off the loop: opening blocks (slcan: adapter_boot_s for the adapter to boot)
                extra: dict[str, Any] = (
                    {"sleep_after_open": cfg.adapter_boot_s} if cfg.interface == "slcan" else {}
                )
                self._bus = await asyncio.to_thread(
                    _open_bus,
                    interface=cfg.interface,
                    channel=cfg.channel,
                    bitrate=cfg.bitrate,
                    can_filters=filters,
                    **extra,
                )
            except (can.CanError, OSError, ImportError, ValueError) as exc:
                self._closed = True
                raise LegTransportLost(
                    self.device, f"cannot open {cfg.interface}:{cfg.channel}: {exc}"
                ) from exc
        self._is_open = True
        fd = _fileno(self._bus)
        if fd >= 0:
            # A bus with a file descriptor (socketcan, slcan's serial port) is read by the
            # loop. Not by python-can's Notifier: in its loop reader a receive error is not
            # passed to the listener, and a port that hung up stays readable, so the error
            # would repeat at every loop turn and latch nothing. While a leg moves or
            # waits for an answer the loop reads each frame as it arrives; otherwise every
            # tick reads what came since (a board's 100 Hz estimates then wake the loop 40
            # times a second, not 100; silence deadlines are 0.2-0.3 s).
            self._reader_fd = fd
            self._listen()
        else:
            # no descriptor (virtual, some vendor interfaces): python-can's reader thread;
            # a short timeout keeps close() from blocking the loop for long
            self._notifier = can.Notifier(self._bus, [_Receiver(self)], timeout=0.02, loop=loop)
        self._tick_task = loop.create_task(self._tick_loop(), name=f"{self.device}-tick")
        try:
            legs = tuple(self._legs.values())
            for phase in (OdriveLeg._wait_alive, OdriveLeg._verify, OdriveLeg._arm):
                results = await asyncio.gather(
                    *(phase(leg) for leg in legs), return_exceptions=True
                )
                for r in results:
                    if isinstance(r, BaseException):
                        raise self._fault or r
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Put every leg in IDLE, stop the notifier, shut the bus; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._is_open:
            for leg in self._legs.values():
                leg._abort(LegFault(leg.name, "bus closed"), mode=_Mode.DISARMED)
            for leg in self._legs.values():
                if leg._mode is not _Mode.CLOSED:
                    self._send_quietly(
                        leg, cs.encode(leg.node_id, cs.SetAxisState(cs.AxisState.IDLE))
                    )
                leg._mode = _Mode.CLOSED
        self._is_open = False
        if self._tick_task is not None:
            self._tick_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._tick_task
            self._tick_task = None
        self._stop_reader()
        if self._notifier is not None:
            self._notifier.stop(timeout=0.5)
            self._notifier = None
        if self._bus is not None:
            with contextlib.suppress(can.CanError, OSError):
                self._bus.shutdown()
            self._bus = None

    async def __aenter__(self) -> Self:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def emergency_stop(self) -> None:
        """CANSimple estop to every node at once, then latch; raises if a send failed."""
        if not self._is_open:
            return
        failed: list[LegTransportLost] = []
        for leg in self._legs.values():
            try:
                self._send(leg, cs.encode(leg.node_id, cs.Estop()), latch=False)
            except LegTransportLost as exc:
                failed.append(exc)
        self._estopped = True
        for leg in self._legs.values():
            leg._abort(LegFault(leg.name, "emergency stop"), mode=_Mode.DISARMED)
        log.warning("emergency stop sent to nodes %s", list(self._legs))
        if failed:
            self._latch(failed[0])
            raise failed[0]

    async def stop(self) -> None:
        """Stop every leg (IDLE)."""
        for leg in self._legs.values():
            await leg.stop()

    async def reset(self) -> None:
        """Clear a latched fault or e-stop and the axes' errors; legs stay IDLE.

        Raises the fault again when it is still active (stale heartbeat, error
        that does not clear). Motion re-arms on the next :meth:`OdriveLeg.excavate`.
        """
        if not self._is_open:
            raise LegRejected(self.device, "the bus is not open")
        clearing = tuple(n for n, leg in self._legs.items() if leg._mode is not _Mode.CLOSED)
        for n in clearing:
            await self._read_siblings(self._legs[n], clearing)
        self._fault = None
        self._estopped = False
        for leg in self._legs.values():
            if leg._mode in (_Mode.ARMED, _Mode.ARMING):
                # legs stay IDLE: an armed one is idled, not left unfed in closed loop (and
                # asked for closed loop again by the next arm: a re-arm)
                leg._abort(LegFault(leg.name, "reset"), mode=_Mode.DISARMED)
                self._send(leg, cs.encode(leg.node_id, cs.SetAxisState(cs.AxisState.IDLE)))
        for leg in self._legs.values():
            if leg._mode is not _Mode.CLOSED:
                leg._mode = _Mode.ARMING  # errors are judged by the waits below
                self._send(leg, cs.encode(leg.node_id, cs.ClearErrors()))
        for leg in self._legs.values():
            if leg._mode is not _Mode.CLOSED:
                # an idle leg's watchdog expires again a timeout after the clear (A2)
                await leg._wait_cleared(
                    self.config.stale_after_s + self.config.heartbeat_period_s, _WATCHDOG
                )
                leg._mode = _Mode.DISARMED

    # --- private hooks ----------------------------------------------------------------

    async def _read_siblings(self, leg: OdriveLeg, clearing: tuple[int, ...]) -> None:
        """Before Clear_Errors to ``leg``: it clears every axis of the board. Each other
        axis of the board that is idle or released and not in ``clearing`` must show, in
        a heartbeat sent from now on, no error but the idle watchdog's (which returns at
        once: that axis is not fed). Raises the fault the heartbeat latched (an idle leg
        is supervised) or :class:`LegRejected` (a released one); nothing is sent."""
        siblings = [
            self._legs[n]
            for n in self.config.board_of(leg.node_id)
            if n != leg.node_id
            and n not in clearing
            and self._legs[n]._mode in (_Mode.DISARMED, _Mode.CLOSED)
        ]
        if not siblings:
            return
        await asyncio.gather(*(s._fresh_heartbeat() for s in siblings))
        if self._fault is not None:  # an idle sibling's error latched on that heartbeat
            raise self._fault
        for s in siblings:
            kept = cs.AxisError(s.axis_error & ~_WATCHDOG)
            if kept:
                raise LegRejected(
                    leg.name,
                    f"{s.name} on the same board shows {_describe(kept)}: Clear_Errors "
                    f"clears every axis of a board, so {leg.name} is not armed; "
                    "reset() clears it on purpose",
                )

    def _check_motion_allowed(self, leg: OdriveLeg) -> None:
        if not self._is_open or leg._mode is _Mode.CLOSED:
            raise LegRejected(leg.name, "the leg is closed")
        if self._fault is not None:
            raise self._fault
        if self._estopped:
            raise LegRejected(leg.name, "emergency stop latched; reset() first")

    def _send(self, leg: OdriveLeg, frame: cs.CanFrame, *, latch: bool = True) -> None:
        bus = self._bus
        if bus is None:
            raise LegTransportLost(leg.name, "the bus is closed")
        msg = can.Message(
            arbitration_id=frame.arbitration_id,
            data=frame.data,
            is_extended_id=False,
            is_remote_frame=frame.is_remote,
            dlc=frame.dlc,
        )
        try:
            bus.send(msg, timeout=self.config.send_timeout_s)
        except (can.CanError, OSError) as exc:
            fault = LegTransportLost(leg.name, f"send failed: {exc}")
            if latch:
                self._latch(fault)
            raise fault from exc
        leg._last_sent = time.monotonic()
        cmd = frame.cmd_id
        if cmd == cs.CmdId.SET_AXIS_STATE or cmd == cs.CmdId.ESTOP:
            requested = int.from_bytes(frame.data[:4], "little") if frame.data else 1
            leg._state_cmd = cs.AxisState(requested) if cmd == cs.CmdId.SET_AXIS_STATE else None
            leg._state_cmd_sent = leg._last_sent

    def _send_quietly(self, leg: OdriveLeg, frame: cs.CanFrame) -> None:
        try:
            self._send(leg, frame, latch=False)
        except LegTransportLost as exc:
            log.warning("%s", exc)

    def _latch(self, fault: LegFault) -> None:
        """First fault wins: every leg goes IDLE and every waiter gets ``fault``."""
        if self._fault is not None or not self._is_open:
            return
        self._fault = fault
        log.error("leg fault latched: %s", fault)
        for leg in self._legs.values():
            leg._abort(fault, mode=_Mode.DISARMED)
        for leg in self._legs.values():
            if leg._mode is not _Mode.CLOSED:
                self._send_quietly(leg, cs.encode(leg.node_id, cs.SetAxisState(cs.AxisState.IDLE)))
        if self._on_fault_cb is not None:
            try:
                self._on_fault_cb(fault)
            except Exception:
                log.exception("on_fault callback failed")

    def _on_frame(self, msg: can.Message) -> None:
        if not self._is_open:
            return
        now = time.monotonic()
        if msg.is_error_frame or msg.is_extended_id:
            return
        leg = self._legs.get(msg.arbitration_id >> cs.CMD_ID_BITS)
        if leg is None:
            return  # a released leg's heartbeats are still read: see _read_siblings
        try:
            frame = cs.CanFrame(msg.arbitration_id, bytes(msg.data), bool(msg.is_remote_frame))
            version = cs.decode_version(frame)
            if version is not None:  # 0.6 answering the probe at open
                leg._version = version
                return
            decoded = cs.decode(frame)
        except cs.CanSimpleError as exc:
            self.bad_frames += 1
            log.warning("%s: dropped malformed frame 0x%03X: %s", leg.name, msg.arbitration_id, exc)
            return
        leg._on_message(decoded.message, now, wire_time(msg, now, time.time() - now))

    def _any_moving(self) -> bool:
        return any(
            leg._motion is not None or leg._mode is _Mode.ARMING for leg in self._legs.values()
        )

    def _tick_period(self) -> float:
        """Seconds to the next supervision tick. A leg in motion or arming: 10 ms. An
        armed leg: half a feed period (it then gets a frame every 1-1.5 feed periods).
        No leg armed (nothing to feed): a quarter of the heartbeat timeout, at most half
        the watchdog, so a board that falls silent is named within 1.25 timeouts and an
        idle daemon wakes about 13 times a second for the bus, not 40. An arm sends its
        first frames at once and listens to the bus for the answers; the tick it waits
        for (for the next feed) comes at most half a watchdog later."""
        cfg = self.config
        if self._any_moving():
            return min(0.01, cfg.feed_period_s / 4.0)
        if any(leg._mode is _Mode.ARMED for leg in self._legs.values()):
            return cfg.feed_period_s / 2.0
        return min(cfg.stale_after_s / 4.0, cfg.watchdog_timeout_s / 2.0)

    def _on_receive_error(self, exc: Exception) -> None:
        self._latch(LegTransportLost(self.device, f"receive failed: {exc}"))

    def _on_readable(self, fd: int) -> None:
        self._drain()

    def _wants_frames(self) -> bool:
        """A leg moves, arms or waits for a frame: frames are read as they arrive."""
        return any(
            leg._motion is not None
            or leg._mode is _Mode.ARMING
            or leg._hb_watchers
            or leg._est_watchers
            or any(leg._waiters.values())
            for leg in self._legs.values()
        )

    def _listen(self) -> None:
        """Read frames as they arrive (until a tick finds nothing waiting for them)."""
        if self._reader_fd >= 0 and not self._listening:
            asyncio.get_running_loop().add_reader(
                self._reader_fd, self._on_readable, self._reader_fd
            )
            self._listening = True

    def _stop_listening(self) -> None:
        if self._listening:
            self._listening = False
            with contextlib.suppress(RuntimeError, ValueError, OSError):
                asyncio.get_running_loop().remove_reader(self._reader_fd)

    def _stop_reader(self) -> None:
        self._stop_listening()
        self._reader_fd = -1

    def _drain(self) -> None:
        """Read every frame the bus already holds (a tick judges silence after them).

        After the loop was held up, frames that arrived meanwhile wait unread; each
        carries its arrival (socketcan: the kernel's receive stamp; slcan: when its line
        was read, which is now), so reading them first keeps a late loop from being taken
        for a silent board while a board that really fell silent still shows its last
        frame's age. A Notifier thread (no descriptor) has queued its frames on the loop
        already, ahead of this tick."""
        bus = self._bus
        fd = self._reader_fd
        if fd < 0 or bus is None:
            return
        chunked = bus if isinstance(bus, ChunkedSlcanBus) else None
        read = 0
        while read < _DRAIN_MAX_FRAMES:
            if self._bus is not bus or self._reader_fd < 0:
                return
            try:
                if chunked is not None:
                    # every whole line buffered or readable, in one read of the port
                    msgs = chunked.recv_ready()
                # the descriptor readable: a port that hung up is readable too, and its
                # read raises
                elif select.select([fd], [], [], 0)[0]:
                    msg = bus.recv(0)
                    msgs = [msg] if msg is not None else []
                else:
                    return
            except (can.CanError, OSError) as exc:
                # the transport is gone (a serial adapter unplugged, its pty hung up): read
                # no more, latch the fault once
                self._stop_reader()
                self._on_receive_error(exc)
                return
            if not msgs:
                return
            read += len(msgs)
            if not self._wants_frames():
                msgs = _newest_estimates(msgs)
            for msg in msgs:
                if self._bus is not bus or self._reader_fd < 0:
                    return
                self._on_frame(msg)

    async def _tick_loop(self) -> None:
        # A tick later than its period by more than a feed period is counted and logged:
        # the host did not run the loop (the scheduler, another thread holding the
        # interpreter), and the board's watchdog may have seen that silence.
        watchdog = self.config.watchdog_timeout_s
        last = time.monotonic()
        while True:
            period = self._tick_period()
            await asyncio.sleep(period)
            now = time.monotonic()
            late = now - last - period
            last = now
            if late > self.config.feed_period_s:
                self.late_ticks += 1
                self.late_tick_s += late
                # a warning once the lateness eats half the watchdog's margin
                level = logging.WARNING if late > watchdog / 2 else logging.DEBUG
                log.log(
                    level,
                    "%s: control loop ran %.0f ms late (watchdog %.0f ms)",
                    self.device,
                    late * 1000,
                    watchdog * 1000,
                )
            self._drain()
            if not self._wants_frames():
                self._stop_listening()
            now = time.monotonic()
            for leg in self._legs.values():
                leg._on_tick(now)


__all__ = ["Excavation", "OdriveBus", "OdriveConfig", "OdriveLeg"]
