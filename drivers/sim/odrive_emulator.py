"""A simulated ODrive (firmware 0.5.6) answering CANSimple on a python-can bus.

:class:`OdriveEmulator` runs one thread ("sim-odrive") with its own ``can.Bus``
(python-can's ``virtual`` interface by default) and one simulated axis per node
id, each behaving as a single-axis board. Per axis it sends the heartbeat every
100 ms and the encoder estimates every 10 ms (wall clock), answers RTR requests,
and integrates the commanded motion over the simulated rig's time (``clock``, a
:class:`drivers.sim.clock.SimClock`: wall time x ``speedup``, standing still while the
world computes an avalanche; a late thread pauses the boards rather than jumping them
ahead: see ``_max_step_s``):

- velocity control follows ``input_vel`` through the velocity ramp (VEL_RAMP) or
  directly (PASSTHROUGH), limited by ``vel_limit``;
- position control is the P loop ``vel = pos_gain * (input_pos - pos) + vel_ff``
  limited by ``vel_limit`` (integrated exactly, so any speed-up is stable); as in
  0.5.x, switching into position control copies the position into ``input_pos``;
- torque and voltage control leave the leg still (it is buried in grain);
- the watchdog (wall clock): any frame to the node feeds it; an expiry sets
  ``WATCHDOG_TIMER_EXPIRED``, outside IDLE it also drops to IDLE (a trip), and in IDLE
  too unless ``watchdog_in_idle`` is off (0.5.6 checks it in every state: an idle
  board shows 0x800 a timeout after the host's last frame);
- any axis error disarms (IDLE); CLOSED_LOOP is refused while an error is set;
- ``boards`` groups nodes that are the two axes of one board: Clear_Errors to either
  clears both (0.5.6's ``clear_errors`` is the board's), but feeds only the node it
  was sent to, so an expired sibling shows 0x800 again at once;
- the encoder estimates (broadcast and RTR) read 0.0 until the axis's first closed loop
  after power-up, then where the leg really stands (``power_up_pos_rev`` at power-up);
- CLOSED_LOOP requested again while in closed loop re-arms: the setpoints are seeded
  again (velocity ramp from 0, ``input_pos`` at the estimate), counted in ``rearms``;
- ``firmware="0.6"`` answers an RTR on 0x00 (Get_Version) and reports 0.6's error bits
  for an e-stop and a watchdog expiry (0x2000000, 0x1000000); 0.5.6 ignores 0x00.

The defaults are a board set up by ``deploy/odrive_setup.py`` (watchdog 0.2 s,
``vel_ramp_rate`` 10 rev/s^2); :meth:`OdriveEmulator.factory` is one as shipped
(watchdog off, ramp 1.0 rev/s^2).

Rotation is reported to ``world.turn_leg(node_id, delta_rev)``. Every received
frame is logged with its ``time.monotonic()`` arrival time. Fault injection:
:meth:`stop_heartbeats`, :meth:`stop_estimates`, :meth:`drop_closed_loop`,
:meth:`set_axis_error` (once, or a cause that Clear_Errors does not remove),
:meth:`fail_closed_loop`, :meth:`restore`. A failing host interface is
:class:`FaultyBus`, a wrapper around the driver's bus.
"""

from __future__ import annotations

import collections
import dataclasses
import errno
import logging
import math
import threading
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import can

from drivers.odrive import wire_time
from drivers.sim.clock import SimClock
from drivers.sim.world import FlatWorld, World
from firmware_protocol import cansimple as cs

log = logging.getLogger(__name__)

_LOG_LENGTH = 50_000  # received frames kept, about 9 MB
_INT32_MAX = 2**31 - 1


@dataclass(frozen=True)
class ReceivedFrame:
    t: float  # time.monotonic() when the emulator read it off the bus
    arbitration_id: int
    data: bytes
    is_remote: bool

    @property
    def node_id(self) -> int:
        return self.arbitration_id >> cs.CMD_ID_BITS

    @property
    def cmd_id(self) -> int:
        return self.arbitration_id & 0x1F


@dataclass(frozen=True)
class AxisSnapshot:
    node_id: int
    state: cs.AxisState
    axis_error: cs.AxisError
    control_mode: cs.ControlMode
    input_mode: cs.InputMode
    pos_rev: float
    vel_rev_s: float
    input_pos_rev: float
    input_vel_rev_s: float
    pos_gain: float
    watchdog_trips: int  # expiries out of a state other than IDLE
    rearms: int  # CLOSED_LOOP requests received while in closed loop
    estimates_valid: bool  # False until the first closed loop after power-up
    heartbeats_on: bool
    estimates_on: bool


class _Axis:
    def __init__(self, node_id: int, now: float, pos_rev: float = 0.0) -> None:
        self.node_id = node_id
        self.state = cs.AxisState.IDLE
        self.axis_error = cs.AxisError.NONE
        self.motor_error = cs.MotorError.NONE
        self.encoder_error = cs.EncoderError.NONE
        self.sensorless_error = cs.SensorlessError.NONE
        self.controller_error = cs.ControllerError.NONE
        # Factory defaults of 0.5.6.
        self.control_mode = cs.ControlMode.POSITION_CONTROL
        self.input_mode = cs.InputMode.PASSTHROUGH
        self.pos = pos_rev  # rev, where the leg really stands
        self.estimates_valid = False  # 0.0 is reported until the first closed loop
        self.vel = 0.0  # rev/s
        self.vel_setpoint = 0.0  # rev/s
        self.input_pos = 0.0  # rev
        self.input_vel = 0.0  # rev/s
        self.input_torque = 0.0  # Nm
        self.vel_limit = 2.0  # rev/s
        self.current_limit = 10.0  # A
        self.pos_gain = 20.0  # (rev/s)/rev
        self.vel_gain = 0.16
        self.vel_integrator_gain = 0.32
        self.traj_vel_limit = 2.0
        self.traj_accel_limit = 0.5
        self.traj_decel_limit = 0.5
        self.traj_inertia = 0.0
        self.last_feed = now
        self.watchdog_trips = 0
        self.rearms = 0
        self.heartbeats_on = True
        self.estimates_on = True
        # injected causes: raised again by every Clear_Errors / by a closed-loop request
        self.error_after_clear = cs.AxisError.NONE
        self.error_on_closed_loop = cs.AxisError.NONE

    def estimates(self) -> tuple[float, float]:
        """(pos rev, vel rev/s) as the board reports them."""
        return (self.pos, self.vel) if self.estimates_valid else (0.0, 0.0)

    def disarm(self) -> None:
        self.state = cs.AxisState.IDLE
        self.vel = 0.0
        self.vel_setpoint = 0.0

    def snapshot(self) -> AxisSnapshot:
        return AxisSnapshot(
            node_id=self.node_id,
            state=self.state,
            axis_error=self.axis_error,
            control_mode=self.control_mode,
            input_mode=self.input_mode,
            pos_rev=self.pos,
            vel_rev_s=self.vel,
            input_pos_rev=self.input_pos,
            input_vel_rev_s=self.input_vel,
            pos_gain=self.pos_gain,
            watchdog_trips=self.watchdog_trips,
            rearms=self.rearms,
            estimates_valid=self.estimates_valid,
            heartbeats_on=self.heartbeats_on,
            estimates_on=self.estimates_on,
        )


class OdriveEmulator:
    """Simulated ODrive axes on ``interface``/``channel``; a (sync) context manager."""

    def __init__(
        self,
        channel: str = "grainctl",
        node_ids: tuple[int, ...] = (0,),
        world: World | None = None,
        speedup: float = 1.0,
        interface: str = "virtual",
        watchdog_timeout_s: float = 0.2,
        vel_ramp_rev_s2: float = 10.0,
        heartbeat_period_s: float = 0.1,
        encoder_period_s: float = 0.01,
        bus_voltage_v: float = 24.0,
        boards: tuple[tuple[int, ...], ...] = (),
        watchdog_in_idle: bool = True,
        power_up_pos_rev: float = 0.0,
        firmware: str = "0.5.6",
        clock: SimClock | None = None,
    ) -> None:
        """``clock``: the simulated rig's time the legs move in (default: its own, at
        ``speedup``; given, its speed-up is the one in effect)."""
        if not node_ids or len(set(node_ids)) != len(node_ids):
            raise ValueError("node_ids must be distinct and non-empty")
        for n in node_ids:
            if not (0 <= n <= cs.MAX_NODE_ID):
                raise ValueError(f"node_ids must be in 0..{cs.MAX_NODE_ID} (got {n})")
        if not (speedup > 0 and math.isfinite(speedup)):
            raise ValueError("speedup must be > 0")
        if watchdog_timeout_s < 0:
            raise ValueError("watchdog_timeout_s must be >= 0 (0 disables it)")
        if vel_ramp_rev_s2 <= 0:
            raise ValueError("vel_ramp_rev_s2 must be > 0")
        if heartbeat_period_s <= 0 or encoder_period_s <= 0:
            raise ValueError("heartbeat_period_s and encoder_period_s must be > 0")
        if firmware not in ("0.5.6", "0.6"):
            raise ValueError("firmware must be '0.5.6' or '0.6'")
        if not math.isfinite(power_up_pos_rev):
            raise ValueError("power_up_pos_rev must be finite")
        self._board_of: dict[int, tuple[int, ...]] = {n: (n,) for n in node_ids}
        for board in boards:
            if not (1 <= len(board) <= 2) or len(set(board)) != len(board):
                raise ValueError(f"boards: {board!r} is not one or two distinct nodes")
            for n in board:
                if n not in node_ids or self._board_of[n] != (n,):
                    raise ValueError(f"boards: node {n} is not an emulated node or twice")
            for n in board:
                self._board_of[n] = tuple(board)
        self.watchdog_in_idle = watchdog_in_idle
        self.firmware = firmware
        self.channel = channel
        self.interface = interface
        self.world: World = world if world is not None else FlatWorld()
        self.clock = clock if clock is not None else SimClock(speedup)
        self.speedup = self.clock.speedup
        self.watchdog_timeout_s = watchdog_timeout_s
        self.vel_ramp_rev_s2 = vel_ramp_rev_s2
        self.heartbeat_period_s = heartbeat_period_s
        self.encoder_period_s = encoder_period_s
        # Simulated seconds one step may integrate. A thread that ran late would otherwise
        # move an axis a whole stall ahead at once (a revolution in 30 ms at speed-up 100),
        # past where the host, one estimate behind, hands over to the hold, and a leg turns
        # past its end and back through the grains. The boards pause instead: at most
        # 1.5 s (half a turn at the excavation's 0.33 rev/s) or two estimate periods,
        # whichever is longer (at 100x, 0.66 rev where the host saw the last 0.33); either
        # way a leg overshoots by less than the half turn to the next dig.
        self._max_step_s = max(1.5, 2.0 * encoder_period_s * self.speedup)
        self.bus_voltage_v = bus_voltage_v
        now = time.monotonic()
        self._axes = {n: _Axis(n, now, power_up_pos_rev) for n in node_ids}
        self._lock = threading.Lock()
        self._log: collections.deque[ReceivedFrame] = collections.deque(maxlen=_LOG_LENGTH)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None
        self._last_t = now  # wall (monotonic) time of the last step
        self._last_sim = self.clock.now()  # and its simulated time
        self._current_name = f"odrive-{channel}"
        self.bad_frames = 0

    @classmethod
    def factory(cls, **kwargs: object) -> OdriveEmulator:
        """Boards as shipped: ``enable_watchdog`` off (``watchdog_timeout`` 0) and
        ``controller.config.vel_ramp_rate`` 1.0 rev/s^2; other arguments as the
        constructor's."""
        kwargs.setdefault("watchdog_timeout_s", 0.0)
        kwargs.setdefault("vel_ramp_rev_s2", 1.0)
        return cls(**kwargs)  # type: ignore[arg-type]

    # --- lifecycle ----------------------------------------------------------------------

    def start(self) -> Self:
        if self._thread is not None:
            return self
        self._bus = can.Bus(interface=self.interface, channel=self.channel)
        self._stop.clear()
        now = time.monotonic()
        with self._lock:
            self._last_t = now
            self._last_sim = self.clock.at(now)
            for axis in self._axes.values():
                axis.last_feed = now
        self._thread = threading.Thread(target=self._run, name="sim-odrive", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread, join it and shut the bus; safe to call twice."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
        report = getattr(self.world, "report_current", None)
        if report is not None:
            report(self._current_name, math.inf)  # stopped: nothing of it to wait for
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- introspection ------------------------------------------------------------------

    def axis(self, node_id: int) -> AxisSnapshot:
        with self._lock:
            return self._axes[node_id].snapshot()

    def received(self, since: float = 0.0) -> list[ReceivedFrame]:
        """Frames received at or after ``since`` (``time.monotonic()``), oldest first."""
        with self._lock:
            return [f for f in self._log if f.t >= since]

    # --- fault injection (thread-safe) --------------------------------------------------

    def stop_heartbeats(self, node_id: int) -> None:
        with self._lock:
            self._axes[node_id].heartbeats_on = False

    def stop_estimates(self, node_id: int) -> None:
        with self._lock:
            self._axes[node_id].estimates_on = False

    def drop_closed_loop(self, node_id: int) -> None:
        """The axis falls to IDLE without an error (as after a brown-out of the gate driver)."""
        with self._lock:
            self._axes[node_id].disarm()

    def set_axis_error(
        self, node_id: int, error: cs.AxisError | int, *, persists: bool = False
    ) -> None:
        """Raise axis error bits; the axis disarms as the firmware does. With ``persists``
        the cause stays (a broken phase): every Clear_Errors raises the bits again."""
        with self._lock:
            axis = self._axes[node_id]
            axis.axis_error = cs.AxisError(axis.axis_error | int(error))
            if error:
                axis.disarm()
            if persists:
                axis.error_after_clear = cs.AxisError(axis.error_after_clear | int(error))

    def fail_closed_loop(self, node_id: int, error: cs.AxisError | int) -> None:
        """Every request for closed loop raises ``error`` and leaves the axis IDLE (as when
        the motor check on entering closed loop fails)."""
        with self._lock:
            self._axes[node_id].error_on_closed_loop = cs.AxisError(int(error))

    def restore(self) -> None:
        """Resume heartbeats and estimates and remove the injected causes of errors;
        errors already raised stay until Clear_Errors."""
        with self._lock:
            for axis in self._axes.values():
                axis.heartbeats_on = True
                axis.estimates_on = True
                axis.error_after_clear = cs.AxisError.NONE
                axis.error_on_closed_loop = cs.AxisError.NONE

    # --- the thread ---------------------------------------------------------------------

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        next_hb = next_enc = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, min(next_hb, next_enc) - time.monotonic())
            try:
                msgs = []
                msg = bus.recv(timeout=timeout)
                while msg is not None:  # every frame already waiting, oldest first
                    msgs.append(msg)
                    msg = bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                if self._stop.is_set():
                    break
                log.warning("odrive emulator: receive failed: %s", exc)
                time.sleep(0.01)
                continue
            now = time.monotonic()
            wall_minus_mono = time.time() - now
            out: list[tuple[int, cs.Message | cs.Version06]] = []
            with self._lock:
                # Each frame takes effect when it reached the bus, as on the board (its CAN
                # interrupt), even if this thread got to it late: a watchdog feed that
                # arrived in time counts although the thread was not scheduled.
                for m in msgs:
                    t = wire_time(m, now, wall_minus_mono)
                    self._advance(t)
                    self._receive(m, t, out)
                self._advance(now)
                self._report_current()
                if now >= next_enc:
                    out.extend(
                        (a.node_id, cs.GetEncoderEstimates(*a.estimates()))
                        for a in self._axes.values()
                        if a.estimates_on
                    )
                    next_enc = _next_tick(next_enc, self.encoder_period_s, now)
                if now >= next_hb:
                    out.extend(
                        (a.node_id, self._heartbeat(a))
                        for a in self._axes.values()
                        if a.heartbeats_on
                    )
                    next_hb = _next_tick(next_hb, self.heartbeat_period_s, now)
            for node_id, message in out:
                try:
                    if isinstance(message, cs.Version06):
                        frame = cs.CanFrame(
                            cs.arbitration_id(node_id, cs.GET_VERSION_06), message.pack()
                        )
                    else:
                        frame = cs.encode(node_id, message)
                    bus.send(
                        can.Message(
                            arbitration_id=frame.arbitration_id,
                            data=frame.data,
                            is_extended_id=False,
                        )
                    )
                except (can.CanError, OSError, cs.CanSimpleError) as exc:
                    if self._stop.is_set():
                        break
                    log.warning("odrive emulator: send failed: %s", exc)

    def _report_current(self) -> None:
        """Tell the world how far this board's motion is reported (see
        ``LockedWorld.report_current``): up to the last step while an axis is in closed
        loop, for good while none is (nothing moves until a new command)."""
        report = getattr(self.world, "report_current", None)
        if report is None:
            return
        moving = any(a.state is cs.AxisState.CLOSED_LOOP_CONTROL for a in self._axes.values())
        report(self._current_name, self._last_sim if moving else math.inf)

    @property
    def _watchdog_bit(self) -> cs.AxisError:
        if self.firmware == "0.6":
            return cs.AxisError(cs.OdriveError06.WATCHDOG_TIMER_EXPIRED)
        return cs.AxisError.WATCHDOG_TIMER_EXPIRED

    def _heartbeat(self, a: _Axis) -> cs.Heartbeat:
        return cs.Heartbeat(
            axis_error=a.axis_error,
            axis_state=a.state,
            motor_error_flag=bool(a.motor_error),
            encoder_error_flag=bool(a.encoder_error),
            controller_error_flag=bool(a.controller_error),
            trajectory_done=True,
        )

    def _advance(self, now: float) -> None:
        """Step to wall time ``now``: the watchdog on the wall clock, motion over the
        simulated seconds the clock advanced since the last step (none while it is held)."""
        if now - self._last_t <= 0:
            return
        self._last_t = now
        sim_now = self.clock.at(now)
        dt = min(max(0.0, sim_now - self._last_sim), self._max_step_s)
        self._last_sim = max(self._last_sim, sim_now)
        for a in self._axes.values():
            idle = a.state is cs.AxisState.IDLE
            if (
                self.watchdog_timeout_s > 0
                and (not idle or self.watchdog_in_idle)
                and now - a.last_feed > self.watchdog_timeout_s
                and not a.axis_error & self._watchdog_bit
            ):
                a.axis_error |= self._watchdog_bit
                if not idle:
                    a.watchdog_trips += 1
                    a.disarm()
                log.log(
                    logging.DEBUG if idle else logging.INFO,
                    "odrive emulator: node %d watchdog expired%s (no frame for %.0f ms)",
                    a.node_id,
                    " in IDLE" if idle else "",
                    (now - a.last_feed) * 1000.0,
                )
            if a.state is not cs.AxisState.CLOSED_LOOP_CONTROL:
                a.vel = 0.0
                continue
            if dt <= 0.0:
                continue  # the clock stands still: so does the leg (its speed as it was)
            p0 = a.pos
            self._integrate(a, dt)
            delta = a.pos - p0
            if delta:
                self.world.turn_leg(a.node_id, delta)

    def _integrate(self, a: _Axis, dt: float) -> None:
        lim = a.vel_limit
        if a.control_mode is cs.ControlMode.VELOCITY_CONTROL:
            target = max(-lim, min(lim, a.input_vel))
            if a.input_mode is cs.InputMode.VEL_RAMP:
                v0 = a.vel_setpoint
                diff = target - v0
                t_ramp = abs(diff) / self.vel_ramp_rev_s2
                if t_ramp >= dt:
                    v1 = v0 + math.copysign(self.vel_ramp_rev_s2 * dt, diff)
                    a.pos += 0.5 * (v0 + v1) * dt
                else:
                    v1 = target
                    a.pos += 0.5 * (v0 + target) * t_ramp + target * (dt - t_ramp)
            else:
                v1 = target
                a.pos += v1 * dt
            a.vel_setpoint = v1
            a.vel = v1
        elif a.control_mode is cs.ControlMode.POSITION_CONTROL and a.pos_gain > 0:
            kp = a.pos_gain
            a.vel_setpoint = a.input_vel
            # d(pos)/dt = kp * (pos_eq - pos), clamped to ±vel_limit.
            pos_eq = a.input_pos + a.input_vel / kp
            e = a.pos - pos_eq
            t = dt
            if kp * abs(e) > lim:
                d_sat = abs(e) - lim / kp
                t_sat = d_sat / lim if lim > 0 else math.inf
                s = -math.copysign(1.0, e)
                if t_sat >= t:
                    a.pos += s * lim * t
                    a.vel = s * lim
                    return
                a.pos += s * d_sat
                t -= t_sat
                e = a.pos - pos_eq
            e1 = e * math.exp(-kp * t)
            a.pos = pos_eq + e1
            a.vel = -kp * e1
        else:
            a.vel = 0.0

    def _receive(
        self, msg: can.Message, now: float, out: list[tuple[int, cs.Message | cs.Version06]]
    ) -> None:
        self._log.append(
            ReceivedFrame(now, msg.arbitration_id, bytes(msg.data), bool(msg.is_remote_frame))
        )
        if msg.is_error_frame or msg.is_extended_id:
            return
        a = self._axes.get(msg.arbitration_id >> cs.CMD_ID_BITS)
        if a is None:
            return
        a.last_feed = now  # 0.5.6 feeds the watchdog on every frame to the node
        if (
            msg.is_remote_frame
            and msg.arbitration_id & 0x1F == cs.GET_VERSION_06
            and self.firmware == "0.6"
        ):
            out.append((a.node_id, cs.Version06(2, 3, 6, 56, 0, 6, 8, 0)))
            return
        try:
            m = cs.decode(
                cs.CanFrame(msg.arbitration_id, bytes(msg.data), bool(msg.is_remote_frame))
            ).message
        except cs.CanSimpleError as exc:
            self.bad_frames += 1
            log.debug("odrive emulator: bad frame 0x%03X: %s", msg.arbitration_id, exc)
            return
        if not _all_finite(m):
            self.bad_frames += 1
            log.debug("odrive emulator: non-finite setpoint in 0x%03X", msg.arbitration_id)
            return
        reply = self._apply(a, m)
        if reply is not None:
            out.append((a.node_id, reply))

    def _apply(self, a: _Axis, m: cs.Message) -> cs.Message | None:
        match m:
            case cs.Request(cmd=cmd):
                return self._reply(a, cmd)
            case cs.GetAdcVoltageRequest():
                return cs.GetAdcVoltage(1.65)
            case cs.Estop():
                a.axis_error |= (
                    cs.AxisError(cs.OdriveError06.ESTOP_REQUESTED)
                    if self.firmware == "0.6"
                    else cs.AxisError.ESTOP_REQUESTED
                )
                a.disarm()
            case cs.SetAxisState(requested_state=state):
                self._request_state(a, state)
            case cs.SetControllerMode(control_mode=control, input_mode=inp):
                a.control_mode = control
                a.input_mode = inp
                if control >= cs.ControlMode.POSITION_CONTROL:
                    a.input_pos = a.pos  # 0.5.x control_mode_updated()
            case cs.SetInputPos(input_pos_rev=pos, vel_ff_rev_s=vel_ff, torque_ff_nm=torque_ff):
                a.input_pos = pos
                a.input_vel = vel_ff
                a.input_torque = torque_ff
            case cs.SetInputVel(input_vel_rev_s=vel, torque_ff_nm=torque_ff):
                a.input_vel = vel
                a.input_torque = torque_ff
            case cs.SetInputTorque(input_torque_nm=torque):
                a.input_torque = torque
            case cs.SetLimits(vel_limit_rev_s=vel_limit, current_limit_a=current_limit):
                a.vel_limit = max(0.0, vel_limit)
                a.current_limit = current_limit
            case cs.SetTrajVelLimit(traj_vel_limit_rev_s=v):
                a.traj_vel_limit = v
            case cs.SetTrajAccelLimits(accel_limit_rev_s2=acc, decel_limit_rev_s2=dec):
                a.traj_accel_limit = acc
                a.traj_decel_limit = dec
            case cs.SetTrajInertia(inertia_nm_s2_per_rev=inertia):
                a.traj_inertia = inertia
            case cs.SetPosGain(pos_gain=gain):
                a.pos_gain = gain
            case cs.SetVelGains(vel_gain=vg, vel_integrator_gain=vig):
                a.vel_gain = vg
                a.vel_integrator_gain = vig
            case cs.SetLinearCount(count=count):
                a.pos = count / cs.ENCODER_CPR
                a.input_pos = a.pos
            case cs.ClearErrors():
                # 0.5.6: odrv.clear_errors(), every axis of the board
                for n in self._board_of.get(a.node_id, (a.node_id,)):
                    b = self._axes.get(n)
                    if b is None:
                        continue
                    b.axis_error = b.error_after_clear
                    b.motor_error = cs.MotorError.NONE
                    b.encoder_error = cs.EncoderError.NONE
                    b.sensorless_error = cs.SensorlessError.NONE
                    b.controller_error = cs.ControllerError.NONE
            case cs.Reboot():
                fresh = _Axis(a.node_id, time.monotonic(), a.pos)  # the shaft stays put
                fresh.error_after_clear = a.error_after_clear  # a reboot mends no hardware
                fresh.error_on_closed_loop = a.error_on_closed_loop
                a.__dict__.update(fresh.__dict__)
            case cs.SetAxisNodeId(node_id=new_id):
                if new_id != a.node_id and new_id not in self._axes:
                    del self._axes[a.node_id]
                    board = tuple(
                        new_id if n == a.node_id else n for n in self._board_of[a.node_id]
                    )
                    del self._board_of[a.node_id]
                    for n in board:
                        self._board_of[n] = board
                    a.node_id = new_id
                    self._axes[new_id] = a
            case _:
                pass  # heartbeats/replies of other devices, anticogging: nothing to model
        return None

    def _request_state(self, a: _Axis, state: cs.AxisState) -> None:
        if state is cs.AxisState.IDLE:
            a.disarm()
        elif state is cs.AxisState.CLOSED_LOOP_CONTROL:
            if a.axis_error:
                return
            if a.error_on_closed_loop:
                a.axis_error = a.error_on_closed_loop
                a.disarm()
                return
            if a.state is cs.AxisState.CLOSED_LOOP_CONTROL:
                # 0.5.6 leaves closed loop and enters it again: setpoints seeded anew
                a.rearms += 1
                log.info(
                    "odrive emulator: node %d re-armed (closed loop requested again)", a.node_id
                )
            a.state = cs.AxisState.CLOSED_LOOP_CONTROL
            a.estimates_valid = True
            a.vel = 0.0
            a.vel_setpoint = 0.0
            if a.control_mode >= cs.ControlMode.POSITION_CONTROL:
                a.input_pos = a.pos
        # Calibration and other sequences complete at once and leave the axis IDLE.

    def _reply(self, a: _Axis, cmd: cs.CmdId) -> cs.Message | None:
        closed = a.state is cs.AxisState.CLOSED_LOOP_CONTROL
        iq = 2.0 * a.vel if closed else 0.0  # A, a rough torque for digging
        match cmd:
            case cs.CmdId.GET_MOTOR_ERROR:
                return cs.GetMotorError(a.motor_error)
            case cs.CmdId.GET_ENCODER_ERROR:
                return cs.GetEncoderError(a.encoder_error)
            case cs.CmdId.GET_SENSORLESS_ERROR:
                return cs.GetSensorlessError(a.sensorless_error)
            case cs.CmdId.GET_ENCODER_ESTIMATES:
                return cs.GetEncoderEstimates(*a.estimates())
            case cs.CmdId.GET_ENCODER_COUNT:
                pos = a.estimates()[0]
                shadow = max(-_INT32_MAX - 1, min(_INT32_MAX, round(pos * cs.ENCODER_CPR)))
                return cs.GetEncoderCount(shadow, shadow % cs.ENCODER_CPR)
            case cs.CmdId.GET_IQ:
                return cs.GetIq(iq, iq)
            case cs.CmdId.GET_SENSORLESS_ESTIMATES:
                return cs.GetSensorlessEstimates(a.pos, a.vel)
            case cs.CmdId.GET_BUS_VOLTAGE_CURRENT:
                return cs.GetBusVoltageCurrent(self.bus_voltage_v, 0.05 + 0.1 * abs(iq))
            case cs.CmdId.GET_CONTROLLER_ERROR:
                return cs.GetControllerError(a.controller_error)
        return None


def _all_finite(m: cs.Message) -> bool:
    return all(
        math.isfinite(v)
        for f in dataclasses.fields(m)
        if isinstance(v := getattr(m, f.name), float)
    )


def _next_tick(scheduled: float, period: float, now: float) -> float:
    nxt = scheduled + period
    return nxt if nxt > now else now + period


class FaultyBus(can.BusABC):
    """A host-side bus whose :meth:`send` can be made to fail like a dead interface.

    Wraps ``inner`` (e.g. a virtual bus); after :meth:`fail_sends` every send
    raises ``can.CanOperationError`` with ``errno`` (ENOBUFS by default, as
    SocketCAN does when the controller is bus-off and its queue is full).
    :meth:`shutdown` shuts ``inner`` down too.
    """

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.channel_info = f"faulty {inner.channel_info}"
        self._fail_errno: int | None = None
        self._lock = threading.Lock()
        super().__init__(channel=self.channel_info)

    def fail_sends(self, code: int = errno.ENOBUFS) -> None:
        with self._lock:
            self._fail_errno = code

    def restore(self) -> None:
        with self._lock:
            self._fail_errno = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        with self._lock:
            code = self._fail_errno
        if code is not None:
            raise can.CanOperationError(f"Failed to transmit: {errno.errorcode.get(code)}", code)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def fileno(self) -> int:
        return self.inner.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


__all__ = ["AxisSnapshot", "FaultyBus", "OdriveEmulator", "ReceivedFrame"]
