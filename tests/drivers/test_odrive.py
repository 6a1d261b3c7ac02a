"""OdriveBus/OdriveLeg against the ODrive emulator on a virtual CAN bus.

The same bodies rerun on a real bus with ``-m hardware`` and
``GRAINCTL_HW_CAN=interface:channel`` (e.g. ``socketcan:can0``; legs at node 0,
and node 1 for the two-leg tests); tests that inject faults skip there.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import statistics
import time
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from typing import Any

import can
import pytest

from drivers.faults import (
    DeviceFault,
    LegAxisError,
    LegFault,
    LegMisconfigured,
    LegRejected,
    LegSilent,
    LegStateLost,
    LegTransportLost,
)
from drivers.odrive import OdriveBus, OdriveConfig, OdriveLeg
from drivers.sim.odrive_emulator import FaultyBus, OdriveEmulator
from drivers.sim.world import FlatWorld
from firmware_protocol import cansimple as cs

HW_CAN = os.environ.get("GRAINCTL_HW_CAN", "")
CLOSED = cs.AxisState.CLOSED_LOOP_CONTROL
IDLE = cs.AxisState.IDLE


@dataclass
class Rig:
    config: OdriveConfig
    emulator: OdriveEmulator | None
    world: FlatWorld | None

    @property
    def emu(self) -> OdriveEmulator:
        if self.emulator is None:
            pytest.skip("needs the emulator to inject the fault")
        return self.emulator


@pytest.fixture(params=["sim", pytest.param("hw", marks=pytest.mark.hardware)])
def make_rig(request: pytest.FixtureRequest) -> Iterator[Callable[..., Rig]]:
    emulators: list[OdriveEmulator] = []

    def make(
        node_ids: tuple[int, ...] = (0,),
        speedup: float = 10.0,
        emulator_kw: dict[str, Any] | None = None,
        **cfg: Any,
    ) -> Rig:
        """``emulator_kw`` sets up the emulated boards (a test that needs it skips on
        hardware); ``cfg`` is the driver's config (``boards`` goes to both)."""
        if request.param == "hw":
            if emulator_kw is not None:
                pytest.skip("needs the emulator's board setup")
            if ":" not in HW_CAN:
                pytest.skip("set GRAINCTL_HW_CAN=interface:channel")
            interface, channel = HW_CAN.split(":", 1)
            config = OdriveConfig(interface=interface, channel=channel, node_ids=node_ids, **cfg)
            return Rig(config, None, None)
        channel = f"odrive-test-{uuid.uuid4().hex[:8]}"
        world = FlatWorld()
        kw = dict(emulator_kw or {})
        kw.setdefault("boards", cfg.get("boards", ()))
        emulator = OdriveEmulator(
            channel=channel, node_ids=node_ids, world=world, speedup=speedup, **kw
        )
        emulators.append(emulator.start())
        return Rig(OdriveConfig(channel=channel, node_ids=node_ids, **cfg), emulator, world)

    yield make
    for emulator in emulators:
        emulator.close()


async def until(predicate: Callable[[], bool], within_s: float = 1.0, what: str = "") -> float:
    """Wait for ``predicate``; returns ``time.monotonic()`` when it held."""
    deadline = time.monotonic() + within_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what or predicate}")
        await asyncio.sleep(0.002)
    return time.monotonic()


async def moving(*legs: OdriveLeg, by_rev: float = 0.02) -> None:
    starts = [leg.position_rev or 0.0 for leg in legs]
    await until(
        lambda: all(
            abs((leg.position_rev or 0.0) - s) >= by_rev
            for leg, s in zip(legs, starts, strict=True)
        ),
        what="legs moving",
    )


@contextlib.asynccontextmanager
async def loop_stalls(over_s: float = 0.02) -> AsyncIterator[list[float]]:
    """Stalls of this event loop while inside (s each, those over ``over_s``), seen by
    a 5 ms ticker: a fault is latched by the driver's tick, which a loaded CI box delays."""
    stalls: list[float] = []

    async def watch() -> None:
        period = 0.005
        last = time.monotonic()
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            if now - last - period > over_s:
                stalls.append(now - last - period)
            last = now

    task = asyncio.create_task(watch())
    try:
        yield stalls
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def freeze_event_loop(seconds: float) -> None:
    """Block the loop as a hung control path would; emulator threads keep running."""
    time.sleep(seconds)


# --- config ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"node_ids": ()}, "node_ids"),
        ({"node_ids": (0, 0)}, "node_ids"),
        ({"node_ids": (64,)}, "node_ids"),
        ({"rev_per_s": 0.0}, "rev_per_s"),
        ({"watchdog_timeout_s": 0.5}, "watchdog_timeout_s"),
        ({"heartbeat_period_s": -1.0}, "heartbeat_period_s"),
        ({"end_tolerance_deg": 0.5, "settle_tolerance_deg": 1.0}, "settle_tolerance_deg"),
        ({"bitrate": 0}, "bitrate"),
        ({"node_ids": (0, 1), "boards": ((0, 2),)}, "boards"),
        ({"node_ids": (0, 1, 2), "boards": ((0, 1), (1, 2))}, "boards"),
        ({"node_ids": (0, 1, 2), "boards": ((0, 1, 2),)}, "boards"),
        ({"watchdog_check_s": 0.1}, "watchdog_check_s"),
        ({"adapter_boot_s": -1.0}, "adapter_boot_s"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        OdriveConfig(**kwargs)


def test_config_derived_deadlines() -> None:
    cfg = OdriveConfig()
    assert cfg.stale_after_s == pytest.approx(0.3)
    assert cfg.feed_period_s <= cfg.watchdog_timeout_s / 2


# --- open -----------------------------------------------------------------------------


async def test_open_clears_errors_and_arms_every_leg(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(node_ids=(0, 1))
    if rig.emulator is not None:
        rig.emulator.set_axis_error(0, cs.AxisError.ESTOP_REQUESTED)  # left from a last session
    t0 = time.monotonic()
    async with OdriveBus(rig.config) as bus:
        assert time.monotonic() - t0 < 1.0
        for leg in bus.legs:
            assert leg.armed
            assert leg.state is CLOSED
            assert leg.axis_error == cs.AxisError.NONE
            assert leg.position_rev is not None
            assert leg.last_heartbeat is not None
            assert time.monotonic() - leg.last_heartbeat <= rig.config.stale_after_s
        if rig.emulator is not None:
            for node in (0, 1):
                snap = rig.emulator.axis(node)
                assert snap.state is CLOSED
                assert snap.control_mode is cs.ControlMode.VELOCITY_CONTROL
                assert snap.input_mode is cs.InputMode.VEL_RAMP
                assert snap.pos_gain == pytest.approx(rig.config.pos_gain)
            cmds = [f.cmd_id for f in rig.emulator.received(since=t0) if f.node_id == 0]
            assert (
                cmds.index(cs.CmdId.CLEAR_ERRORS)
                < cmds.index(cs.CmdId.SET_CONTROLLER_MODE)
                < cmds.index(cs.CmdId.SET_AXIS_STATE)
            )


async def test_open_without_a_controller_is_silent() -> None:
    cfg = OdriveConfig(channel=f"nobody-{uuid.uuid4().hex[:8]}")
    t0 = time.monotonic()
    with pytest.raises(LegSilent):
        async with OdriveBus(cfg):
            pass
    assert time.monotonic() - t0 < 0.6


# An error the board raises again while the leg is armed is judged by the heartbeat that
# shows it, not by the arm timeout (made long here to tell the two apart).
SLOW_ARM_S = 5.0


async def test_an_error_that_returns_after_clear_errors_fails_the_open_at_once(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig(arm_timeout_s=SLOW_ARM_S)
    rig.emu.set_axis_error(0, cs.AxisError.MOTOR_FAILED, persists=True)  # a broken phase
    t0 = time.monotonic()
    with pytest.raises(LegAxisError, match="MOTOR_FAILED did not clear") as info:
        async with OdriveBus(rig.config):
            pass
    assert time.monotonic() - t0 < SLOW_ARM_S / 2
    assert info.value.axis_error == cs.AxisError.MOTOR_FAILED
    assert rig.emu.axis(0).state is IDLE


async def test_an_error_on_entering_closed_loop_fails_the_arming_at_once(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig(arm_timeout_s=SLOW_ARM_S)
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        await leg.stop()
        rig.emu.fail_closed_loop(0, cs.AxisError.MOTOR_FAILED)
        t0 = time.monotonic()
        with pytest.raises(LegAxisError, match="MOTOR_FAILED while entering closed loop"):
            await leg.excavate()
        assert time.monotonic() - t0 < SLOW_ARM_S / 2
        rig.emu.restore()  # mended: a reset clears the error and the next excavation arms
        await bus.reset()
        await leg.excavate()
        assert leg.armed


async def test_reset_refuses_an_error_that_does_not_clear(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(arm_timeout_s=SLOW_ARM_S)
    async with OdriveBus(rig.config) as bus:
        rig.emu.set_axis_error(0, cs.AxisError.ENCODER_FAILED, persists=True)
        await until(lambda: bus.fault is not None, what="the fault latched")
        with pytest.raises(LegAxisError, match="ENCODER_FAILED did not clear"):
            await bus.reset()
        assert isinstance(bus.fault, LegAxisError)  # latched again: no motion
        with pytest.raises(LegAxisError):
            await bus.leg(0).excavate()
        assert rig.emu.axis(0).state is IDLE


async def test_reset_names_the_error_that_did_not_clear_not_the_idle_watchdog(
    make_rig: Callable[..., Rig],
) -> None:
    # Heartbeats 0.25 s apart against the 0.2 s watchdog: every heartbeat a period after
    # the reset's Clear_Errors shows the idle leg's watchdog expired again, as one does
    # on a busy host whose heartbeat arrives late.
    period = 0.25
    rig = make_rig(
        arm_timeout_s=SLOW_ARM_S,
        heartbeat_period_s=period,
        heartbeat_timeout_s=3 * period,
        emulator_kw={"heartbeat_period_s": period},
    )
    assert period > rig.config.watchdog_timeout_s
    async with OdriveBus(rig.config) as bus:
        rig.emu.set_axis_error(0, cs.AxisError.ENCODER_FAILED, persists=True)
        await until(lambda: bus.fault is not None, 2 * period, "the fault latched")
        with pytest.raises(LegAxisError, match="0x00000900 ENCODER_FAILED did not clear"):
            await bus.reset()
        assert isinstance(bus.fault, LegAxisError)
        with pytest.raises(LegAxisError):
            await bus.leg(0).excavate()


# --- excavation -----------------------------------------------------------------------


async def test_excavation_turns_one_revolution_and_holds(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(speedup=10.0)
    tol = rig.config.end_tolerance_deg
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        start = leg.position_rev
        assert start is not None
        result = await leg.excavate()
        assert result.target_rev == pytest.approx(start + 1.0)
        assert abs(result.end_error_deg) <= tol
        assert leg.position_rev == pytest.approx(start + 1.0, abs=tol / 360.0)
        if rig.world is not None:
            assert rig.world.leg_rev[0] == pytest.approx(1.0, abs=tol / 360.0)
        # Holding: three watchdog timeouts later still in closed loop at that angle.
        await asyncio.sleep(3 * rig.config.watchdog_timeout_s)
        assert leg.armed
        assert leg.state is CLOSED
        assert leg.position_rev == pytest.approx(start + 1.0, abs=1.0 / 360.0)
        if rig.emulator is not None:
            assert rig.emulator.axis(0).watchdog_trips == 0
            assert rig.emulator.axis(0).state is CLOSED
        back = await leg.excavate(-1)
        assert back.target_rev == pytest.approx(start)  # exactly the start angle again
        assert leg.position_rev == pytest.approx(start, abs=tol / 360.0)


async def test_period_at_real_speed_and_watchdog_fed_while_moving(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig(speedup=1.0)
    async with OdriveBus(rig.config) as bus:
        t0 = time.monotonic()
        result = await bus.leg(0).excavate()
        assert result.period_s == pytest.approx(1.0 / rig.config.rev_per_s, rel=0.02)
        assert abs(result.end_error_deg) <= rig.config.end_tolerance_deg
        if rig.emulator is not None:
            times = [f.t for f in rig.emulator.received(since=t0) if f.node_id == 0]
            times = [t for t in times if t <= t0 + result.duration_s]
            gaps = [b - a for a, b in itertools.pairwise(times)]
            assert len(times) >= 2 * result.duration_s / rig.config.watchdog_timeout_s
            # Fed about 4x per watchdog timeout (the median gap); a loaded CI box may
            # stretch a few gaps, but none may reach the timeout.
            assert statistics.median(gaps) <= rig.config.watchdog_timeout_s / 3
            assert max(gaps) < rig.config.watchdog_timeout_s
            assert rig.emulator.axis(0).watchdog_trips == 0


async def test_watchdog_trips_when_the_control_path_freezes(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(speedup=10.0)
    emu = rig.emu
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        await leg.excavate()
        freeze_event_loop(2.5 * rig.config.watchdog_timeout_s)
        snap = emu.axis(0)
        assert snap.state is IDLE
        assert snap.axis_error & cs.AxisError.WATCHDOG_TIMER_EXPIRED
        assert snap.watchdog_trips == 1
        await until(lambda: bus.fault is not None, 0.3, "the driver noticing")
        assert isinstance(bus.fault, LegAxisError)
        assert bus.fault.axis_error & cs.AxisError.WATCHDOG_TIMER_EXPIRED
        with pytest.raises(LegAxisError):
            await leg.excavate()


async def test_a_heartbeat_is_as_old_as_its_arrival_not_its_reading(
    make_rig: Callable[..., Rig],
) -> None:
    # A board's silence is judged by when its frames arrived (the bus's stamp), not by
    # when the host read them: a heartbeat read now that arrived past the timeout ago
    # shows a board silent since, and one that arrived just now a live board.
    rig = make_rig(speedup=10.0)
    emu = rig.emu
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        await leg.stop()  # idle: the board's watchdog is not armed
        emu.stop_heartbeats(0)
        frame = cs.encode(0, cs.Heartbeat(axis_state=IDLE))

        def read_now(arrived_s_ago: float) -> None:
            stamp = time.time() - arrived_s_ago  # python-can stamps with time.time()
            msg = can.Message(
                timestamp=stamp, arbitration_id=frame.arbitration_id, data=frame.data,
                is_extended_id=False,
            )  # fmt: skip
            bus._on_frame(msg)

        read_now(0.0)
        assert leg.last_heartbeat is not None
        fresh = leg.last_heartbeat
        read_now(0.0)
        await asyncio.sleep(rig.config.heartbeat_period_s)
        assert bus.fault is None, bus.fault  # read at once: alive
        # heartbeats read now and again, each arrived past the timeout ago: silent
        deadline = time.monotonic() + 2.0 * rig.config.stale_after_s
        while bus.fault is None and time.monotonic() < deadline:
            read_now(rig.config.stale_after_s + 0.1)
            assert leg.last_heartbeat is not None and leg.last_heartbeat < fresh + 0.2
            await asyncio.sleep(0.02)
        assert isinstance(bus.fault, LegSilent), bus.fault


async def test_a_board_silent_while_the_loop_was_late_is_found_after_it(
    make_rig: Callable[..., Rig],
) -> None:
    # The loop's lateness is not left out of a board's silence: a board that stopped
    # while the loop was held up is a silent leg at the first tick after, not a whole
    # heartbeat timeout later.
    rig = make_rig(speedup=10.0)
    emu = rig.emu
    faults: list[float] = []
    async with OdriveBus(rig.config, on_fault=lambda f: faults.append(time.monotonic())) as bus:
        leg = bus.leg(0)
        await leg.stop()
        await asyncio.sleep(0.05)
        emu.stop_heartbeats(0)
        freeze_event_loop(2.0 * rig.config.stale_after_s)
        resumed = time.monotonic()
        await until(lambda: bus.fault is not None, 2.0 * rig.config.stale_after_s, "LegSilent")
        assert isinstance(bus.fault, LegSilent)
        # within a fraction of the timeout that a discounted lateness would have added
        assert faults[0] - resumed < rig.config.stale_after_s / 2, faults[0] - resumed


async def test_a_cancel_that_comes_with_the_reply_is_not_lost(
    make_rig: Callable[..., Rig],
) -> None:
    # Python 3.11's asyncio.wait_for returned the result when both came in the same
    # pass of the loop, and an aborted trial went on.
    rig = make_rig()
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        await leg.stop()  # requests are refused while the leg moves
        task = asyncio.create_task(leg.request(cs.CmdId.GET_ENCODER_ESTIMATES))
        await asyncio.sleep(0)  # sent; the reply is awaited
        now = time.monotonic()
        leg._on_message(cs.GetEncoderEstimates(0.5, 0.0), now, now)  # the reply
        task.cancel()  # and the cancel, in the same pass
        with pytest.raises(asyncio.CancelledError):
            await task


async def test_cancelled_excavation_leaves_the_leg_idle(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(speedup=1.0)
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        task = asyncio.create_task(leg.excavate())
        await moving(leg)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert not leg.armed
        await until(lambda: leg.state is IDLE, 0.3, "IDLE heartbeat")
        if rig.emulator is not None:
            assert rig.emulator.axis(0).state is IDLE


# --- faults ---------------------------------------------------------------------------


async def test_stale_heartbeats_are_a_silent_leg(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(speedup=1.0)
    emu = rig.emu
    faults: list[tuple[float, LegFault]] = []
    async with OdriveBus(
        rig.config, on_fault=lambda f: faults.append((time.monotonic(), f))
    ) as bus:
        leg = bus.leg(0)
        task = asyncio.create_task(leg.excavate())
        await moving(leg)
        async with loop_stalls() as stalls:
            emu.stop_heartbeats(0)
            with pytest.raises(LegSilent) as info:
                await task
        assert info.value.device == "leg0"
        t_fault, fault = faults[0]
        assert fault is info.value
        assert leg.last_heartbeat is not None
        age = t_fault - leg.last_heartbeat
        assert rig.config.stale_after_s < age <= 0.35 + sum(stalls), (age, stalls)
        await until(lambda: emu.axis(0).state is IDLE, 0.2, "the leg idled")


async def test_an_idle_board_that_falls_silent_is_named_and_an_arm_after_idling_is_fed(
    make_rig: Callable[..., Rig],
) -> None:
    """With no leg armed the bus is supervised at a quarter of the heartbeat timeout (not
    every 25 ms): a silent board is still named within 1.25 timeouts, and an arm that
    starts during such a tick is fed before the board's watchdog expires."""
    rig = make_rig(node_ids=(0, 1), speedup=1.0)
    emu = rig.emu
    faults: list[tuple[float, LegFault]] = []
    async with OdriveBus(
        rig.config, on_fault=lambda f: faults.append((time.monotonic(), f))
    ) as bus:
        leg0, leg1 = bus.leg(0), bus.leg(1)
        await leg0.excavate()
        await leg0.stop()
        await leg1.stop()
        await until(lambda: emu.axis(0).state is IDLE, 0.3, "leg0 idle")
        await asyncio.sleep(0.3)  # the ticks are idle ones now
        trips = emu.axis(0).watchdog_trips
        await leg0.excavate()  # armed again from an idle tick
        assert emu.axis(0).watchdog_trips == trips
        await leg0.stop()
        await asyncio.sleep(0.2)
        async with loop_stalls() as stalls:
            emu.stop_heartbeats(1)
            await until(lambda: bool(faults), 1.0, "the silent board named")
    t_fault, fault = faults[0]
    assert isinstance(fault, LegSilent) and fault.device == "leg1", fault
    assert leg1.last_heartbeat is not None
    age = t_fault - leg1.last_heartbeat
    cfg = rig.config
    assert cfg.stale_after_s < age <= 1.25 * cfg.stale_after_s + 0.05 + sum(stalls), (age, stalls)


async def test_encoder_silence_during_motion_is_a_silent_leg(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(speedup=1.0)
    emu = rig.emu
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        task = asyncio.create_task(leg.excavate())
        await moving(leg)
        async with loop_stalls() as stalls:
            emu.stop_estimates(0)
            t0 = time.monotonic()
            with pytest.raises(LegSilent, match="encoder"):
                await task
            took = time.monotonic() - t0
        assert took <= rig.config.encoder_timeout_s + 0.1 + sum(stalls), (took, stalls)
        await until(lambda: emu.axis(0).state is IDLE, 0.2, "the leg idled")


async def test_drop_out_of_closed_loop_is_state_lost(make_rig: Callable[..., Rig]) -> None:
    # the heartbeat's state is what is under test: a pause of the test process must not
    # let the encoder-estimate timeout (0.1 s by default) win the race
    rig = make_rig(speedup=1.0, encoder_timeout_s=0.5)
    emu = rig.emu
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        task = asyncio.create_task(leg.excavate())
        await moving(leg)
        emu.drop_closed_loop(0)
        t0 = time.monotonic()
        with pytest.raises(LegStateLost):
            await task
        assert time.monotonic() - t0 <= rig.config.heartbeat_period_s + 0.05
        with pytest.raises(LegStateLost):  # latched
            await leg.excavate()


async def test_axis_error_is_reported_with_its_bits(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(speedup=1.0)
    emu = rig.emu
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        task = asyncio.create_task(leg.excavate())
        await moving(leg)
        emu.set_axis_error(0, cs.AxisError.MOTOR_FAILED)
        with pytest.raises(LegAxisError) as info:
            await task
        assert info.value.axis_error == cs.AxisError.MOTOR_FAILED
        assert "MOTOR_FAILED" in str(info.value)


async def test_failed_sends_are_transport_lost_and_the_watchdog_stops_the_leg(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig(speedup=1.0)
    emu = rig.emu
    faulty = FaultyBus(can.Bus(interface="virtual", channel=rig.config.channel))
    async with OdriveBus(rig.config, bus=faulty) as bus:
        leg = bus.leg(0)
        task = asyncio.create_task(leg.excavate())
        await moving(leg)
        faulty.fail_sends()
        with pytest.raises(LegTransportLost) as info:
            await task
        assert "send failed" in str(info.value)
        # Nothing reaches the ODrive now; its watchdog is what stops the leg.
        await until(
            lambda: bool(emu.axis(0).axis_error & cs.AxisError.WATCHDOG_TIMER_EXPIRED),
            rig.config.watchdog_timeout_s + 0.15,
            "the ODrive watchdog",
        )
        assert emu.axis(0).state is IDLE


async def test_a_fault_on_one_node_stops_the_other(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(node_ids=(0, 1), speedup=1.0)
    emu = rig.emu
    async with OdriveBus(rig.config) as bus:
        legs = [bus.leg(0), bus.leg(1)]
        tasks = [asyncio.create_task(leg.excavate()) for leg in legs]
        await moving(*legs)
        emu.set_axis_error(0, cs.AxisError.ENCODER_FAILED)
        results = await asyncio.gather(*tasks, return_exceptions=True)
        assert all(isinstance(r, LegAxisError) and r.device == "leg0" for r in results)
        await until(lambda: emu.axis(1).state is IDLE, 0.2, "leg1 idled")
        still = emu.axis(1).pos_rev
        await asyncio.sleep(0.1)
        assert emu.axis(1).pos_rev == still
        with pytest.raises(LegAxisError):
            await legs[1].excavate()


async def test_emergency_stop_reaches_every_node_within_50_ms(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig(node_ids=(0, 1), speedup=10.0)
    async with OdriveBus(rig.config) as bus:
        legs = [bus.leg(0), bus.leg(1)]
        tasks = [asyncio.create_task(leg.excavate()) for leg in legs]
        await moving(*legs)
        t0 = time.monotonic()
        await bus.emergency_stop()
        assert time.monotonic() - t0 <= 0.05
        results = await asyncio.gather(*tasks, return_exceptions=True)
        assert all(isinstance(r, LegFault) for r in results)
        if rig.emulator is not None:
            emu = rig.emulator

            def estops() -> dict[int, float]:
                return {
                    f.node_id: f.t for f in emu.received(since=t0) if f.cmd_id == cs.CmdId.ESTOP
                }

            await until(lambda: len(estops()) == 2, 0.2, "estop frames on the bus")
            assert max(estops().values()) - t0 <= 0.05
            for node in (0, 1):
                snap = emu.axis(node)
                assert snap.state is IDLE
                assert snap.axis_error & cs.AxisError.ESTOP_REQUESTED
        assert bus.estopped
        await bus.emergency_stop()  # idempotent
        with pytest.raises(LegRejected, match="emergency stop"):
            await legs[0].excavate()
        await bus.reset()
        assert not bus.estopped
        assert not legs[0].armed  # a reset never starts motion
        result = await legs[0].excavate()
        assert abs(result.end_error_deg) <= rig.config.end_tolerance_deg


# --- requests and lifecycle -------------------------------------------------------------


async def test_rtr_round_trip_and_refusal_while_moving(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(speedup=5.0)
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        rtts = []
        reply: cs.Message | None = None
        for _ in range(30):
            t = time.perf_counter()
            reply = await leg.request(cs.CmdId.GET_BUS_VOLTAGE_CURRENT)
            rtts.append(time.perf_counter() - t)
        assert isinstance(reply, cs.GetBusVoltageCurrent)
        assert 10.0 < reply.bus_voltage_v < 60.0
        assert statistics.median(rtts) <= 0.005
        with pytest.raises(LegRejected):
            await leg.request(cs.CmdId.HEARTBEAT)  # 0.5.6 does not answer heartbeat requests
        task = asyncio.create_task(leg.excavate())
        await moving(leg)
        with pytest.raises(LegRejected, match="control path"):
            await leg.request(cs.CmdId.GET_ENCODER_ESTIMATES)
        with pytest.raises(LegRejected, match="in flight"):
            await leg.excavate()
        await task
        estimate = await leg.request(cs.CmdId.GET_ENCODER_ESTIMATES)
        assert isinstance(estimate, cs.GetEncoderEstimates)


async def test_close_twice_idles_the_legs(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(node_ids=(0, 1), speedup=10.0)
    async with OdriveBus(rig.config) as bus:
        leg0, leg1 = bus.leg(0), bus.leg(1)
        await leg0.excavate()
        await leg0.close()
        await leg0.close()
        assert leg1.armed  # the other leg is untouched
        with pytest.raises(LegRejected):
            await leg0.excavate()
        if rig.emulator is not None:
            await until(lambda: rig.emu.axis(0).state is IDLE, 0.2, "leg0 idle")
        t_close = time.monotonic()
        await bus.close()
        await bus.close()
        assert time.monotonic() - t_close < 0.5
        with pytest.raises(LegRejected):
            await leg1.excavate()
        with pytest.raises(DeviceFault):
            bus.leg(7)
    if rig.emulator is not None:
        await until(lambda: rig.emu.axis(1).state is IDLE, 0.2, "leg1 idle")
        assert rig.emu.axis(1).watchdog_trips == 0  # idled on purpose, not by the watchdog


# --- boards as they really are (issue 21: A1-A7) ------------------------------------------

WATCHDOG = cs.AxisError.WATCHDOG_TIMER_EXPIRED


def closed_loop_requests(emu: OdriveEmulator, node: int, since: float) -> int:
    return sum(
        1
        for f in emu.received(since=since)
        if f.node_id == node
        and f.cmd_id == cs.CmdId.SET_AXIS_STATE
        and f.data[:4] == int(CLOSED).to_bytes(4, "little")
    )


@pytest.mark.parametrize(
    "board",
    [
        pytest.param({"watchdog_timeout_s": 0.0}, id="factory: enable_watchdog off"),
        pytest.param({"watchdog_timeout_s": 1.0}, id="watchdog_timeout 1 s"),
    ],
)
async def test_open_refuses_a_leg_whose_watchdog_is_not_armed(
    make_rig: Callable[..., Rig], board: dict[str, Any]
) -> None:
    # A1: a frozen host would leave the leg turning. The open falls silent toward the
    # node for longer than the configured timeout and wants 0x800 in the idle heartbeat.
    rig = make_rig(node_ids=(0, 1), emulator_kw=board)
    t0 = time.monotonic()
    with pytest.raises(LegMisconfigured) as info:
        async with OdriveBus(rig.config):
            pass
    message = str(info.value)
    assert info.value.device == "leg0" or info.value.device == "leg1"
    for setting in ("axis.config.enable_watchdog", "axis.config.watchdog_timeout", "0.2"):
        assert setting in message
    assert "odrive_setup.py" in message
    for node in (0, 1):
        assert closed_loop_requests(rig.emu, node, t0) == 0  # nothing was armed
        assert rig.emu.axis(node).state is IDLE


async def test_the_watchdog_is_verified_once_at_open_by_a_silence(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig()
    t0 = time.monotonic()
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        times = [f.t for f in rig.emu.received(since=t0) if f.node_id == 0]
        gaps = [b - a for a, b in itertools.pairwise(times)]
        assert max(gaps) > rig.config.watchdog_timeout_s  # the host fell silent toward it
        assert leg.armed
        # re-arming later needs no silence: the check is not repeated
        await leg.stop()
        t1 = time.monotonic()
        await leg.excavate()
        times = [f.t for f in rig.emu.received(since=t1) if f.node_id == 0]
        gaps = [b - a for a, b in itertools.pairwise(times)]
        assert max(gaps) < rig.config.watchdog_timeout_s
        assert rig.emu.axis(0).watchdog_trips == 0


async def test_open_refuses_firmware_0_6(make_rig: Callable[..., Rig]) -> None:
    # A7: 0.6 answers Get_Version (0x00); its 0x800 is DC_BUS_OVER_REGEN_CURRENT and its
    # e-stop 0x2000000, so 0.5.6's reading of the heartbeat would be wrong
    rig = make_rig(emulator_kw={"firmware": "0.6"})
    t0 = time.monotonic()
    with pytest.raises(LegMisconfigured, match=r"0\.6\.8.*0\.5\.6") as info:
        async with OdriveBus(rig.config):
            pass
    assert "DC_BUS_OVER_REGEN_CURRENT" in str(info.value)
    assert closed_loop_requests(rig.emu, 0, t0) == 0


async def test_two_legs_on_one_board_open_and_excavate(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(node_ids=(0, 1), boards=((0, 1),))
    async with OdriveBus(rig.config) as bus:
        results = await asyncio.gather(bus.leg(0).excavate(), bus.leg(1).excavate())
        assert all(abs(r.end_error_deg) <= rig.config.end_tolerance_deg for r in results)
        if rig.emulator is not None:
            assert rig.emulator.axis(0).watchdog_trips == rig.emulator.axis(1).watchdog_trips == 0


async def test_arming_a_leg_does_not_erase_the_error_of_the_other_axis_of_its_board(
    make_rig: Callable[..., Rig],
) -> None:
    # A3: Clear_Errors clears both axes of the board. A sibling's error that no heartbeat
    # has shown yet is read before the clear, and stops the arming.
    rig = make_rig(node_ids=(0, 1), boards=((0, 1),), emulator_kw={})
    async with OdriveBus(rig.config) as bus:
        await bus.stop()
        await asyncio.sleep(0.05)
        rig.emu.set_axis_error(1, cs.AxisError.ENCODER_FAILED)
        t0 = time.monotonic()
        with pytest.raises(LegFault) as info:
            await bus.leg(0).excavate()
        assert info.value.device == "leg1"
        assert "ENCODER_FAILED" in str(info.value)
        assert rig.emu.axis(1).axis_error & cs.AxisError.ENCODER_FAILED  # still there
        assert closed_loop_requests(rig.emu, 0, t0) == 0


async def test_a_released_sibling_with_an_error_is_not_cleared_by_arming(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig(node_ids=(0, 1), boards=((0, 1),), emulator_kw={})
    async with OdriveBus(rig.config) as bus:
        await bus.leg(1).close()  # released: no longer supervised, still on the board
        await bus.leg(0).stop()
        rig.emu.set_axis_error(1, cs.AxisError.MOTOR_FAILED)
        with pytest.raises(LegRejected, match=r"leg1.*MOTOR_FAILED.*Clear_Errors"):
            await bus.leg(0).excavate()
        assert rig.emu.axis(1).axis_error & cs.AxisError.MOTOR_FAILED
        assert bus.fault is None  # refused before anything was sent; leg0 is fine
        rig.emu.restore()


def test_a_position_is_known_only_after_the_first_closed_loop() -> None:
    # A4: estimates read 0.0 until the first closed loop after power-up
    leg = OdriveBus(OdriveConfig()).leg(0)
    now = time.monotonic()
    leg._on_message(cs.GetEncoderEstimates(0.0, 0.0), now, now)
    assert leg.position_rev is None
    idle = cs.Heartbeat(cs.AxisError.NONE, IDLE, False, False, False, True)
    leg._on_message(idle, now, now)
    leg._on_message(cs.GetEncoderEstimates(0.0, 0.0), now, now)
    assert leg.position_rev is None
    closed = cs.Heartbeat(cs.AxisError.NONE, CLOSED, False, False, False, True)
    leg._on_message(closed, now, now)
    assert leg.position_rev is None  # an estimate sent before the heartbeat may be stale
    leg._on_message(cs.GetEncoderEstimates(0.4, 0.0), now, now)
    assert leg.position_rev == pytest.approx(0.4)


def test_an_idle_drain_decodes_only_each_nodes_newest_estimate() -> None:
    from drivers.odrive import _newest_estimates

    def msg(node: int, message: cs.Message) -> can.Message:
        frame = cs.encode(node, message)
        return can.Message(
            arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False
        )

    hb = cs.Heartbeat(cs.AxisError.NONE, CLOSED, False, False, False, True)
    batch = [
        msg(0, cs.GetEncoderEstimates(0.1, 0.0)),
        msg(1, cs.GetEncoderEstimates(0.5, 0.0)),
        msg(0, hb),
        msg(0, cs.GetEncoderEstimates(0.2, 0.0)),
        msg(0, cs.GetEncoderEstimates(0.3, 0.0)),
        msg(1, hb),
    ]
    assert _newest_estimates(batch) == [batch[1], batch[2], batch[4], batch[5]]
    # the leg ends as it would have after every frame: the heartbeat, then the newest
    bus = OdriveBus(OdriveConfig(node_ids=(0, 1)))
    bus._is_open = True  # frames are taken as from an open bus
    for m in _newest_estimates(batch):
        bus._on_frame(m)
    assert bus.leg(0).position_rev == pytest.approx(0.3)
    assert bus.leg(1).position_rev is None  # its estimate came before its closed loop


async def test_the_first_excavation_starts_where_the_leg_stands(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig(emulator_kw={"power_up_pos_rev": 0.4})
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        assert leg.position_rev == pytest.approx(0.4, abs=1e-3)
        result = await leg.excavate()
        assert result.start_rev == pytest.approx(0.4, abs=1e-3)
        assert rig.world is not None
        assert rig.world.leg_rev[0] == pytest.approx(1.0, abs=rig.config.end_tolerance_deg / 360)


async def test_a_slower_velocity_ramp_than_configured_is_detected(
    make_rig: Callable[..., Rig], caplog: pytest.LogCaptureFixture
) -> None:
    # A5: factory vel_ramp_rate is 1.0 rev/s^2, the config says 10
    rig = make_rig(speedup=1.0, emulator_kw={"vel_ramp_rev_s2": 1.0})
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        assert leg.vel_ramp_rev_s2 is None
        task = asyncio.create_task(leg.excavate())
        await until(lambda: leg.vel_ramp_rev_s2 is not None, 1.5, "the ramp measured")
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert leg.vel_ramp_rev_s2 is not None
        assert 0.5 < leg.vel_ramp_rev_s2 < 1.5
        warned = [r.getMessage() for r in caplog.records if "vel_ramp_rate" in r.getMessage()]
        assert warned and "legs.vel_ramp_rev_s2" in warned[0]


async def test_reset_of_an_armed_bus_does_not_request_closed_loop_again(
    make_rig: Callable[..., Rig],
) -> None:
    # A6: closed loop requested while in closed loop re-arms (setpoints seeded anew)
    rig = make_rig(emulator_kw={})
    async with OdriveBus(rig.config) as bus:
        leg = bus.leg(0)
        await bus.reset()
        assert not leg.armed  # a reset never starts motion ...
        await leg.excavate()  # ... and the next excavation arms from IDLE
        assert rig.emu.axis(0).rearms == 0
        assert rig.emu.axis(0).watchdog_trips == 0


async def test_a_leg_found_in_closed_loop_at_open_is_idled_not_re_armed(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig(emulator_kw={})
    raw = can.Bus(interface="virtual", channel=rig.config.channel)
    try:
        for message in (
            cs.SetControllerMode(cs.ControlMode.VELOCITY_CONTROL, cs.InputMode.VEL_RAMP),
            cs.SetAxisState(CLOSED),  # another host left it armed
        ):
            frame = cs.encode(0, message)
            raw.send(
                can.Message(
                    arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False
                )
            )
        await until(lambda: rig.emu.axis(0).state is CLOSED, 0.5, "armed by the other host")
    finally:
        raw.shutdown()
    async with OdriveBus(rig.config) as bus:
        assert bus.leg(0).armed
        assert rig.emu.axis(0).rearms == 0
