"""The ODrive emulator on a raw python-can virtual bus (no driver in the way)."""

from __future__ import annotations

import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterator

import can
import pytest

from drivers.sim.odrive_emulator import FaultyBus, OdriveEmulator, ReceivedFrame
from drivers.sim.world import FlatWorld
from firmware_protocol import cansimple as cs


@pytest.fixture
def channel() -> str:
    return f"emu-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def host(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


def send(bus: can.BusABC, node: int, message: cs.Message) -> None:
    frame = cs.encode(node, message)
    bus.send(
        can.Message(
            arbitration_id=frame.arbitration_id,
            data=frame.data,
            is_extended_id=False,
            is_remote_frame=frame.is_remote,
            dlc=frame.dlc,
        )
    )


def recv_until(
    bus: can.BusABC, want: Callable[[int, cs.Message], bool], timeout: float = 1.0
) -> tuple[float, int, cs.Message]:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None:
            break
        d = cs.decode(cs.CanFrame(msg.arbitration_id, bytes(msg.data), msg.is_remote_frame))
        if want(d.node_id, d.message):
            return time.monotonic(), d.node_id, d.message
    raise AssertionError("the wanted frame did not arrive")


def heartbeat_of(node: int, pred: Callable[[cs.Heartbeat], bool] = lambda hb: True) -> Callable:
    return lambda n, m: n == node and isinstance(m, cs.Heartbeat) and pred(m)


def arm(bus: can.BusABC, node: int = 0) -> None:
    send(bus, node, cs.SetControllerMode(cs.ControlMode.VELOCITY_CONTROL, cs.InputMode.VEL_RAMP))
    send(bus, node, cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL))


def test_periodic_traffic_keeps_wall_clock_rates_at_any_speedup(
    channel: str, host: can.BusABC
) -> None:
    with OdriveEmulator(channel=channel, node_ids=(0, 5), speedup=20.0):
        counts: dict[tuple[int, type], int] = {}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.5:
            msg = host.recv(0.05)
            if msg is None:
                continue
            d = cs.decode(cs.CanFrame(msg.arbitration_id, bytes(msg.data)))
            key = (d.node_id, type(d.message))
            counts[key] = counts.get(key, 0) + 1
    for node in (0, 5):
        assert 4 <= counts[(node, cs.Heartbeat)] <= 7  # 100 ms
        assert 35 <= counts[(node, cs.GetEncoderEstimates)] <= 55  # 10 ms


def test_thread_is_named_and_close_is_idempotent(channel: str) -> None:
    emu = OdriveEmulator(channel=channel).start()
    assert "sim-odrive" in [t.name for t in threading.enumerate()]
    emu.close()
    emu.close()
    assert "sim-odrive" not in [t.name for t in threading.enumerate()]


def test_rtr_requests_get_replies(channel: str, host: can.BusABC) -> None:
    with OdriveEmulator(channel=channel, node_ids=(2,), bus_voltage_v=24.0):
        msg = can.Message(
            arbitration_id=(2 << 5) | 0x17, is_extended_id=False, is_remote_frame=True, dlc=8
        )
        host.send(msg)
        _, node, reply = recv_until(host, lambda n, m: isinstance(m, cs.GetBusVoltageCurrent))
        assert node == 2
        assert isinstance(reply, cs.GetBusVoltageCurrent)
        assert reply.bus_voltage_v == pytest.approx(24.0)
        # 0.5.6 also answers a data frame of length 0.
        host.send(can.Message(arbitration_id=(2 << 5) | 0x0A, data=b"", is_extended_id=False))
        recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderCount))
        send(host, 2, cs.GetAdcVoltageRequest(3))
        recv_until(host, lambda n, m: isinstance(m, cs.GetAdcVoltage))


def test_bad_frames_are_counted_and_ignored(channel: str, host: can.BusABC) -> None:
    with OdriveEmulator(channel=channel) as emu:
        host.send(can.Message(arbitration_id=0x00D, data=b"\x01\x02", is_extended_id=False))
        host.send(can.Message(arbitration_id=0x01F, data=b"", is_extended_id=False))
        nan_vel = struct.pack("<ff", float("nan"), 0.0)  # the codec never encodes this
        host.send(can.Message(arbitration_id=0x00D, data=nan_vel, is_extended_id=False))
        deadline = time.monotonic() + 1.0
        while emu.bad_frames < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.bad_frames == 3
        recv_until(host, heartbeat_of(0))  # still alive
        assert emu.axis(0).input_vel_rev_s == 0.0


class TurnsWorld(FlatWorld):
    def __init__(self) -> None:
        super().__init__()
        self.turns: list[float] = []

    def turn_leg(self, node_id: int, delta_rev: float) -> None:
        super().turn_leg(node_id, delta_rev)
        self.turns.append(delta_rev)


def test_a_late_thread_pauses_the_axes_instead_of_jumping_them(
    channel: str, host: can.BusABC
) -> None:
    world = TurnsWorld()
    with OdriveEmulator(channel=channel, world=world, speedup=100.0, watchdog_timeout_s=0.0) as emu:
        send(
            host, 0, cs.SetControllerMode(cs.ControlMode.VELOCITY_CONTROL, cs.InputMode.PASSTHROUGH)
        )
        send(host, 0, cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL))
        send(host, 0, cs.SetInputVel(1.0))  # rev/s: 100 rev/s of wall time
        recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates) and m.vel_rev_s > 0)
        with emu._lock:  # the emulator's thread cannot run for 60 ms: 6 rev of wall time
            before = emu._axes[0].pos
            time.sleep(0.06)
        recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates))
        moved = emu.axis(0).pos_rev - before
    # one step integrates at most two estimate periods at 100x (2 s): 2 rev at 1 rev/s
    assert max(world.turns) <= 2.0 * 0.01 * 100.0 * 1.0 + 1e-9
    assert moved > 0  # paused, then on again


def test_velocity_ramp_and_world_rotation(channel: str, host: can.BusABC) -> None:
    world = FlatWorld()
    with OdriveEmulator(channel=channel, world=world, speedup=5.0, vel_ramp_rev_s2=10.0) as emu:
        arm(host)
        t_cmd = time.monotonic()
        send(host, 0, cs.SetInputVel(1.0))
        # The ramp takes 0.1 s simulated = 20 ms wall at speedup 5.
        t_full, _, _ = recv_until(
            host,
            lambda n, m: isinstance(m, cs.GetEncoderEstimates) and m.vel_rev_s >= 1.0,
        )
        assert 0.01 <= t_full - t_cmd <= 0.08
        while time.monotonic() - t_cmd < 0.2:
            send(host, 0, cs.SetInputVel(1.0))  # keep the watchdog fed
            time.sleep(0.02)
        send(host, 0, cs.SetAxisState(cs.AxisState.IDLE))
        t_idle, _, _ = recv_until(
            host, heartbeat_of(0, lambda hb: hb.axis_state is cs.AxisState.IDLE)
        )
        snap = emu.axis(0)
    # At 1 rev/s x speedup 5 from the command until IDLE, less the ramp (0.05 rev): at
    # least 0.2 s wall, at most until the IDLE heartbeat came back (a loaded machine may
    # delay it).
    assert 5.0 * 0.2 - 0.1 <= snap.pos_rev <= 5.0 * (t_idle - t_cmd)
    assert world.leg_rev[0] == pytest.approx(snap.pos_rev, abs=1e-9)


def test_position_mode_switch_copies_the_estimate_into_input_pos(
    channel: str, host: can.BusABC
) -> None:
    with OdriveEmulator(channel=channel, speedup=10.0) as emu:
        arm(host)
        send(host, 0, cs.SetInputPos(5.0))  # ignored in velocity control
        send(host, 0, cs.SetInputVel(1.0))
        time.sleep(0.05)
        send(
            host, 0, cs.SetControllerMode(cs.ControlMode.POSITION_CONTROL, cs.InputMode.PASSTHROUGH)
        )
        deadline = time.monotonic() + 1.0
        while emu.axis(0).control_mode is not cs.ControlMode.POSITION_CONTROL:
            assert time.monotonic() < deadline, "the mode switch was not applied"
            time.sleep(0.005)
        snap = emu.axis(0)
        assert snap.input_pos_rev != pytest.approx(5.0)
        assert abs(snap.input_pos_rev - snap.pos_rev) < 0.5
        send(host, 0, cs.SetInputPos(2.0))
        deadline = time.monotonic() + 1.0
        while abs(emu.axis(0).pos_rev - 2.0) > 1e-3 and time.monotonic() < deadline:
            send(host, 0, cs.SetInputPos(2.0))
            time.sleep(0.02)
        assert emu.axis(0).pos_rev == pytest.approx(2.0, abs=1e-3)


def test_watchdog_trips_to_idle_when_not_fed(channel: str, host: can.BusABC) -> None:
    with OdriveEmulator(channel=channel, watchdog_timeout_s=0.2) as emu:
        arm(host)
        # Fed every 50 ms for 0.5 s: no trip.
        t0 = t_fed = t_last = time.monotonic()
        while t_last - t0 < 0.5:
            time.sleep(0.05)
            t_fed = time.monotonic()  # the last feed reaches the bus after this ...
            send(host, 0, cs.SetInputVel(0.0))
            t_last = time.monotonic()  # ... and before this
        assert emu.axis(0).state is cs.AxisState.CLOSED_LOOP_CONTROL
        t_trip, _, hb = recv_until(
            host,
            heartbeat_of(0, lambda hb: bool(hb.axis_error & cs.AxisError.WATCHDOG_TIMER_EXPIRED)),
        )
        assert isinstance(hb, cs.Heartbeat)
        assert hb.axis_state is cs.AxisState.IDLE
        # The trip comes 0.2 s after the last feed and shows on the next heartbeat (100 ms
        # period); 0.15 s more is left for two threads' scheduling on a loaded 2-core machine.
        assert t_trip - t_fed >= 0.2
        assert t_trip - t_last <= 0.2 + 0.1 + 0.15
        assert emu.axis(0).watchdog_trips == 1


def test_estop_latches_until_errors_are_cleared(channel: str, host: can.BusABC) -> None:
    with OdriveEmulator(channel=channel, watchdog_timeout_s=0.0) as emu:
        arm(host)
        recv_until(
            host, heartbeat_of(0, lambda hb: hb.axis_state is cs.AxisState.CLOSED_LOOP_CONTROL)
        )
        send(host, 0, cs.Estop())
        recv_until(host, heartbeat_of(0, lambda hb: hb.axis_error == cs.AxisError.ESTOP_REQUESTED))
        assert emu.axis(0).state is cs.AxisState.IDLE
        send(host, 0, cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL))
        time.sleep(0.05)
        assert emu.axis(0).state is cs.AxisState.IDLE  # refused while the error is set
        send(host, 0, cs.ClearErrors())
        send(host, 0, cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL))
        recv_until(
            host, heartbeat_of(0, lambda hb: hb.axis_state is cs.AxisState.CLOSED_LOOP_CONTROL)
        )
        assert emu.axis(0).axis_error == cs.AxisError.NONE


def test_injected_causes_outlast_clear_errors_until_restored(
    channel: str, host: can.BusABC
) -> None:
    closed = cs.AxisState.CLOSED_LOOP_CONTROL
    motor_failed = cs.AxisError.MOTOR_FAILED
    with OdriveEmulator(channel=channel, node_ids=(0, 1), watchdog_timeout_s=0.0) as emu:
        emu.set_axis_error(0, motor_failed, persists=True)
        emu.fail_closed_loop(1, cs.AxisError.INVALID_STATE)
        for node in (0, 1):
            send(host, node, cs.ClearErrors())
            arm(host, node)
        time.sleep(0.05)
        assert emu.axis(0).axis_error == motor_failed  # raised again by the clear
        assert emu.axis(1).axis_error == cs.AxisError.INVALID_STATE  # by the request
        assert emu.axis(0).state is emu.axis(1).state is cs.AxisState.IDLE
        send(host, 0, cs.Reboot())
        time.sleep(0.05)
        send(host, 0, cs.ClearErrors())
        time.sleep(0.05)
        assert emu.axis(0).axis_error == motor_failed  # a reboot mends nothing
        emu.restore()
        assert emu.axis(0).axis_error == motor_failed  # raised errors stay until cleared
        for node in (0, 1):
            send(host, node, cs.ClearErrors())
            arm(host, node)
            recv_until(host, heartbeat_of(node, lambda hb: hb.axis_state is closed))
            assert emu.axis(node).axis_error == cs.AxisError.NONE


def test_fault_injection_and_restore(channel: str, host: can.BusABC) -> None:
    with OdriveEmulator(channel=channel, node_ids=(0, 1), watchdog_timeout_s=0.0) as emu:
        emu.stop_heartbeats(0)
        stopped_wall = time.time()  # virtual-bus timestamps are wall clock
        seen: dict[int, int] = {0: 0, 1: 0}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.35:
            msg = host.recv(0.05)
            is_heartbeat = msg is not None and msg.arbitration_id & 0x1F == 0x01
            if msg is not None and is_heartbeat and msg.timestamp > stopped_wall + 0.005:
                seen[msg.arbitration_id >> 5] += 1
        assert seen[0] == 0  # node 0 silent for 3 periods ...
        assert seen[1] >= 3  # ... while node 1 goes on
        emu.restore()
        recv_until(host, heartbeat_of(0))
        arm(host, 1)
        closed = cs.AxisState.CLOSED_LOOP_CONTROL
        recv_until(host, heartbeat_of(1, lambda hb: hb.axis_state is closed))
        emu.set_axis_error(1, cs.AxisError.MOTOR_FAILED)
        _, _, hb = recv_until(host, heartbeat_of(1, lambda hb: bool(hb.axis_error)))
        assert isinstance(hb, cs.Heartbeat)
        assert hb.axis_error == cs.AxisError.MOTOR_FAILED
        assert hb.axis_state is cs.AxisState.IDLE


def test_received_frames_are_logged_with_monotonic_times(channel: str, host: can.BusABC) -> None:
    with OdriveEmulator(channel=channel) as emu:
        t0 = time.monotonic()
        send(host, 0, cs.Estop())
        deadline = time.monotonic() + 1.0
        frames: list[ReceivedFrame] = []
        while not frames and time.monotonic() < deadline:
            frames = [f for f in emu.received(since=t0) if f.cmd_id == cs.CmdId.ESTOP]
            time.sleep(0.005)
        assert len(frames) == 1
        assert frames[0].node_id == 0
        assert 0 <= frames[0].t - t0 < 0.05


def test_faulty_bus_fails_sends_like_a_dead_interface(channel: str) -> None:
    bus = FaultyBus(can.Bus(interface="virtual", channel=channel))
    try:
        bus.send(can.Message(arbitration_id=0x001, data=b"", is_extended_id=False))
        bus.fail_sends()
        with pytest.raises(can.CanOperationError):
            bus.send(can.Message(arbitration_id=0x001, data=b"", is_extended_id=False))
        bus.restore()
        bus.send(can.Message(arbitration_id=0x001, data=b"", is_extended_id=False))
    finally:
        bus.shutdown()


# --- what real 0.5.6 boards do (issue 21: A2-A7) ------------------------------------------

WATCHDOG = cs.AxisError.WATCHDOG_TIMER_EXPIRED


def test_the_watchdog_also_expires_in_idle(channel: str, host: can.BusABC) -> None:
    # A2: an idle axis shows 0x800 about a watchdog timeout after the host's last frame,
    # and stays IDLE (nothing to disarm; not counted as a trip out of closed loop)
    with OdriveEmulator(channel=channel, watchdog_timeout_s=0.2) as emu:
        t_fed = time.monotonic()
        send(host, 0, cs.ClearErrors())  # feeds it, and clears an expiry from before
        t_last = time.monotonic()
        t_seen, _, hb = recv_until(host, heartbeat_of(0, lambda hb: bool(hb.axis_error & WATCHDOG)))
        assert isinstance(hb, cs.Heartbeat)
        assert hb.axis_state is cs.AxisState.IDLE
        assert t_seen - t_fed >= 0.2
        assert t_seen - t_last <= 0.2 + 0.1 + 0.15  # next heartbeat; two threads, 2 cores
        assert emu.axis(0).watchdog_trips == 0


def test_a_factory_board_has_no_watchdog_and_a_slow_ramp(channel: str, host: can.BusABC) -> None:
    # A1/A5: enable_watchdog off, watchdog_timeout 0, vel_ramp_rate 1.0 rev/s^2
    emu = OdriveEmulator.factory(channel=channel, speedup=1.0)
    assert emu.watchdog_timeout_s == 0.0
    assert emu.vel_ramp_rev_s2 == pytest.approx(1.0)
    with emu:
        send(host, 0, cs.ClearErrors())
        time.sleep(0.35)
        _, _, hb = recv_until(host, heartbeat_of(0))
        assert isinstance(hb, cs.Heartbeat)
        assert hb.axis_error == cs.AxisError.NONE  # silence, and no expiry


def test_clear_errors_clears_every_axis_of_the_board(channel: str, host: can.BusABC) -> None:
    # A3: nodes 0 and 1 are the two axes of one board, node 2 has a board of its own
    motor_failed = cs.AxisError.MOTOR_FAILED
    with OdriveEmulator(
        channel=channel, node_ids=(0, 1, 2), boards=((0, 1),), watchdog_timeout_s=0.0
    ) as emu:
        emu.set_axis_error(1, motor_failed)
        emu.set_axis_error(2, motor_failed)
        send(host, 0, cs.ClearErrors())
        recv_until(host, heartbeat_of(1, lambda hb: hb.axis_error == cs.AxisError.NONE))
        assert emu.axis(2).axis_error == motor_failed  # another board
    with pytest.raises(ValueError, match="boards"):
        OdriveEmulator(channel=channel, node_ids=(0, 1), boards=((0, 3),))


def test_a_sibling_watchdog_that_expired_is_set_again_at_once(
    channel: str, host: can.BusABC
) -> None:
    # the clear sent to node 0 feeds node 0 only: node 1's expired watchdog sets 0x800 again
    with OdriveEmulator(channel=channel, node_ids=(0, 1), boards=((0, 1),)) as emu:
        recv_until(host, heartbeat_of(1, lambda hb: bool(hb.axis_error & WATCHDOG)))
        send(host, 0, cs.ClearErrors())
        time.sleep(0.05)
        assert emu.axis(1).axis_error & WATCHDOG
        assert not emu.axis(0).axis_error & WATCHDOG


def test_estimates_read_zero_until_the_first_closed_loop(channel: str, host: can.BusABC) -> None:
    # A4: the leg stands at 0.3 rev at power-up; the estimates say 0.0 until closed loop
    with OdriveEmulator(channel=channel, power_up_pos_rev=0.3, watchdog_timeout_s=0.0) as emu:
        _, _, est = recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates))
        assert isinstance(est, cs.GetEncoderEstimates)
        assert est.pos_rev == 0.0
        assert emu.axis(0).pos_rev == pytest.approx(0.3)
        arm(host)
        _, _, est = recv_until(
            host, lambda n, m: isinstance(m, cs.GetEncoderEstimates) and m.pos_rev != 0.0
        )
        assert isinstance(est, cs.GetEncoderEstimates)
        assert est.pos_rev == pytest.approx(0.3, abs=1e-6)
        send(host, 0, cs.SetAxisState(cs.AxisState.IDLE))
        time.sleep(0.05)
        _, _, est = recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates))
        assert isinstance(est, cs.GetEncoderEstimates)
        assert est.pos_rev == pytest.approx(0.3, abs=1e-6)  # valid from then on


def test_closed_loop_requested_again_re_arms(channel: str, host: can.BusABC) -> None:
    # A6: the setpoints are seeded again (the ramp starts from 0 again), counted
    with OdriveEmulator(channel=channel, speedup=1.0, watchdog_timeout_s=0.0) as emu:
        arm(host)
        send(host, 0, cs.SetInputVel(1.0))
        recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates) and m.vel_rev_s >= 1.0)
        assert emu.axis(0).rearms == 0
        send(host, 0, cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL))
        _, _, est = recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates))
        deadline = time.monotonic() + 1.0
        while emu.axis(0).rearms == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert emu.axis(0).rearms == 1
        _, _, est = recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates))
        assert isinstance(est, cs.GetEncoderEstimates)
        assert est.vel_rev_s < 1.0  # ramping up again


def test_firmware_0_6_answers_get_version_and_0_5_6_does_not(
    channel: str, host: can.BusABC
) -> None:
    def probe() -> cs.Version06 | None:
        frame = cs.version_request(0)
        host.send(
            can.Message(
                arbitration_id=frame.arbitration_id,
                is_extended_id=False,
                is_remote_frame=True,
                dlc=frame.dlc,
            )
        )
        deadline = time.monotonic() + 0.3
        while (left := deadline - time.monotonic()) > 0:
            msg = host.recv(left)
            if msg is None:
                break
            v = cs.decode_version(cs.CanFrame(msg.arbitration_id, bytes(msg.data), False))
            if v is not None:
                return v
        return None

    with OdriveEmulator(channel=channel):
        assert probe() is None
    with OdriveEmulator(channel=channel, firmware="0.6") as emu:
        version = probe()
        assert version is not None and version.fw_minor == 6
        send(host, 0, cs.Estop())
        _, _, hb = recv_until(host, heartbeat_of(0, lambda hb: bool(hb.axis_error)))
        assert isinstance(hb, cs.Heartbeat)
        assert int(hb.axis_error) == cs.OdriveError06.ESTOP_REQUESTED
        assert emu.axis(0).state is cs.AxisState.IDLE


def test_a_held_clock_stops_the_leg_while_its_traffic_keeps_wall_clock_rates(
    channel: str, host: can.BusABC
) -> None:
    from drivers.sim.clock import SimClock

    clock = SimClock(20.0)
    world = TurnsWorld()
    with OdriveEmulator(channel=channel, world=world, clock=clock, watchdog_timeout_s=0.0) as emu:
        assert emu.speedup == 20.0  # the clock's
        send(
            host, 0, cs.SetControllerMode(cs.ControlMode.VELOCITY_CONTROL, cs.InputMode.PASSTHROUGH)
        )
        send(host, 0, cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL))
        send(host, 0, cs.SetInputVel(0.5))
        recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates) and m.vel_rev_s > 0)
        clock.hold()  # the world computes an avalanche
        for _ in range(2):  # the board steps up to the moment the clock stood still
            recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates))
        held = emu.axis(0).pos_rev
        turns = len(world.turns)
        # heartbeats and estimates go on while the clock stands still, the leg does not
        for _ in range(3):
            recv_until(host, heartbeat_of(0))
        _, _, est = recv_until(host, lambda n, m: isinstance(m, cs.GetEncoderEstimates))
        assert isinstance(est, cs.GetEncoderEstimates) and est.pos_rev == pytest.approx(held)
        assert emu.axis(0).pos_rev == held and len(world.turns) == turns
        clock.release()
        recv_until(
            host,
            lambda n, m: isinstance(m, cs.GetEncoderEstimates) and m.pos_rev > held,
        )
