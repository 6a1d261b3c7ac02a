"""OdriveBus over python-can's ``slcan`` interface: the ODrive emulator behind the
simulated LAWICEL adapter on a pty (:mod:`drivers.sim.slcan_pty`), the transport the
simulated rig's process uses. The bus is read by the event loop (the port's file
descriptor), as socketcan is on the robot."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import can
import pytest

from drivers.faults import LegSilent, LegTransportLost
from drivers.odrive import OdriveBus, OdriveConfig
from drivers.sim.odrive_emulator import OdriveEmulator
from drivers.sim.slcan_pty import SlcanPty
from drivers.sim.world import FlatWorld
from firmware_protocol import cansimple as cs


@dataclass
class SlcanRig:
    config: OdriveConfig
    emulator: OdriveEmulator
    adapter: SlcanPty
    world: FlatWorld


@pytest.fixture
def slcan_rig() -> Iterator[SlcanRig]:
    channel = f"slcan-test-{uuid.uuid4().hex[:8]}"
    world = FlatWorld()
    emulator = OdriveEmulator(channel=channel, node_ids=(0,), world=world, speedup=10.0).start()
    adapter = SlcanPty(can.Bus(interface="virtual", channel=channel))
    path = adapter.start()
    config = OdriveConfig(interface="slcan", channel=path, node_ids=(0,), adapter_boot_s=0.0)
    try:
        yield SlcanRig(config, emulator, adapter, world)
    finally:
        adapter.close()
        adapter.bus.shutdown()
        emulator.close()


async def until(predicate: Callable[[], bool], within_s: float, what: str) -> None:
    deadline = time.monotonic() + within_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


def settled(predicate: Callable[[], bool], within_s: float = 2.0) -> None:
    deadline = time.monotonic() + within_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.005)


def test_python_can_slcan_bus_talks_through_the_adapter() -> None:
    channel = f"slcan-test-{uuid.uuid4().hex[:8]}"
    far = can.Bus(interface="virtual", channel=channel)
    adapter = SlcanPty(can.Bus(interface="virtual", channel=channel))
    path = adapter.start()
    host = can.Bus(interface="slcan", channel=path, bitrate=250_000, sleep_after_open=0)
    try:
        # the adapter answers on its own thread: wait for the open sequence to be read
        settled(lambda: adapter.adapter.commands >= 5)
        assert adapter.adapter.is_open and adapter.adapter.bitrate == 250_000
        host.send(can.Message(arbitration_id=0x00C, is_extended_id=False, data=b"\x01\x02"))
        got = far.recv(2.0)
        assert got is not None and got.arbitration_id == 0x00C and bytes(got.data) == b"\x01\x02"
        far.send(can.Message(arbitration_id=0x1234567, is_extended_id=True, data=b"\xff"))
        far.send(can.Message(arbitration_id=0x001, is_extended_id=False, is_remote_frame=True))
        seen = []
        deadline = time.monotonic() + 2.0
        while len(seen) < 2 and time.monotonic() < deadline:
            msg = host.recv(0.1)
            if msg is not None:
                seen.append(msg)
        assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in seen] == [
            (0x1234567, True, False),
            (0x001, False, True),
        ]
        assert bytes(seen[0].data) == b"\xff"
        host.shutdown()
        settled(lambda: not adapter.adapter.is_open)
        assert not adapter.adapter.is_open  # python-can's shutdown sends C
    finally:
        if host.serialPortOrig.is_open:  # type: ignore[attr-defined]
            host.shutdown()
        adapter.close()
        adapter.bus.shutdown()
        far.shutdown()


async def test_open_arms_and_an_excavation_turns_one_revolution(slcan_rig: SlcanRig) -> None:
    async with OdriveBus(slcan_rig.config) as bus:
        assert bus._reader_fd >= 0  # read by the loop, not by a notifier thread
        leg = bus.leg(0)
        assert leg.armed and leg.state is cs.AxisState.CLOSED_LOOP_CONTROL
        start = leg.position_rev
        assert start is not None
        result = await leg.excavate(+1)
        assert result.end_rev - result.start_rev == pytest.approx(1.0, abs=0.02)
        assert slcan_rig.emulator.axis(0).pos_rev == pytest.approx(result.end_rev, abs=0.02)
        assert bus.fault is None
    assert slcan_rig.adapter.frames_to_bus > 0 and slcan_rig.adapter.frames_to_host > 0


async def test_a_silent_board_behind_the_adapter_is_leg_silent(slcan_rig: SlcanRig) -> None:
    async with OdriveBus(slcan_rig.config) as bus:
        slcan_rig.emulator.stop_heartbeats(0)
        await until(lambda: bus.fault is not None, 5.0, "LegSilent")
        assert isinstance(bus.fault, LegSilent), bus.fault


async def test_an_adapter_that_goes_away_is_a_lost_transport(slcan_rig: SlcanRig) -> None:
    faults: list[object] = []
    async with OdriveBus(slcan_rig.config, on_fault=faults.append) as bus:
        slcan_rig.adapter.close()  # the pty's master closes: the port hangs up
        await until(lambda: bus.fault is not None, 5.0, "LegTransportLost")
        assert isinstance(bus.fault, LegTransportLost), bus.fault
        assert bus._reader_fd == -1  # the dead port is not read again
        await asyncio.sleep(0.05)
        assert len(faults) == 1


async def test_an_idle_bus_is_read_at_its_ticks_and_an_answer_as_it_arrives(
    slcan_rig: SlcanRig,
) -> None:
    async with OdriveBus(slcan_rig.config) as bus:
        leg = bus.leg(0)
        # armed and still: nothing waits for a frame, so the ticks read the bus
        await until(lambda: not bus._listening, 2.0, "the loop to stop reading each frame")
        seen = leg.last_heartbeat
        await until(lambda: leg.last_heartbeat != seen, 1.0, "a heartbeat read at a tick")
        assert not bus._listening
        task = asyncio.create_task(leg.request(cs.CmdId.GET_BUS_VOLTAGE_CURRENT))
        await asyncio.sleep(0)
        assert bus._listening  # a request is answered as its reply arrives
        reply = await task
        assert isinstance(reply, cs.GetBusVoltageCurrent)
        await until(lambda: not bus._listening, 2.0, "the ticks to read the bus again")
        assert bus.fault is None
