"""GrblGantry against the GRBL emulator on a pty, and (marker ``hardware``) a real board.

The shared test bodies take a ``rig``: the emulator by default, or the board named by
``GRAINCTL_HW_SERIAL`` with ``-m hardware`` (it homes and moves within 0..150 mm).
Fault injection needs the emulator, so those tests take ``emu_rig`` only.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import statistics
import time
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass, replace

import pytest

from drivers.faults import (
    CommandRejected,
    DeviceFault,
    GantryAlarm,
    GantryError,
    GantryFault,
    GantryHomingFailed,
    GantryRejected,
    GantryReset,
    GantrySilent,
    GantryTransportLost,
)
from drivers.grbl import GrblConfig, GrblGantry
from drivers.sim.grbl_emulator import GrblBuild, GrblEmulator
from drivers.sim.world import FlatWorld

HW_PORT = os.environ.get("GRAINCTL_HW_SERIAL", "")
FEED = 3000.0  # mm/min


@dataclass
class Rig:
    config: GrblConfig
    emulator: GrblEmulator | None = None
    world: FlatWorld | None = None

    @property
    def sim(self) -> bool:
        return self.emulator is not None

    def lines(self) -> list[str]:
        return self.emulator.received_lines() if self.emulator else []

    @asynccontextmanager
    async def gantry(self, **overrides: object) -> AsyncIterator[GrblGantry]:
        g = GrblGantry(replace(self.config, **overrides))  # type: ignore[arg-type]
        await g.open()
        try:
            yield g
        finally:
            await g.close()


@contextmanager
def emulated(speedup: float, **kwargs: object) -> Iterator[Rig]:
    world = FlatWorld()
    kw: dict[str, object] = {
        "homing_time_s": 0.5,
        "start_position_mm": (50.0, 40.0),
        "alarm_pause_s": 0.2,
    }
    kw.update(kwargs)
    # At most about 1 s of wall-clock motion queued, whatever the speed-up.
    queued_s = max(1.0, 0.4 * speedup)
    with GrblEmulator(world=world, speedup=speedup, **kw) as emu:  # type: ignore[arg-type]
        cfg = GrblConfig(port=emu.path, feed_mm_min=FEED, max_queued_motion_s=queued_s)
        yield Rig(cfg, emu, world)


@pytest.fixture(params=["sim", pytest.param("hw", marks=pytest.mark.hardware)])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    """Fast rig: motion at 10x on the emulator."""
    if request.param == "hw":
        if not HW_PORT:
            pytest.skip("GRAINCTL_HW_SERIAL is not set")
        yield Rig(GrblConfig(port=HW_PORT, feed_mm_min=1500.0))
        return
    with emulated(10.0) as r:
        yield r


@pytest.fixture(params=["sim", pytest.param("hw", marks=pytest.mark.hardware)])
def live_rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    """Real-time rig: motion is continuous while a move streams (stop, e-stop)."""
    if request.param == "hw":
        if not HW_PORT:
            pytest.skip("GRAINCTL_HW_SERIAL is not set")
        yield Rig(GrblConfig(port=HW_PORT, feed_mm_min=1500.0))
        return
    with emulated(1.0, homing_time_s=0.2) as r:
        yield r


@pytest.fixture
def emu_rig() -> Iterator[Rig]:
    with emulated(10.0) as r:
        yield r


async def _until(predicate: Callable[[], bool], within_s: float = 3.0) -> None:
    deadline = time.monotonic() + within_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.005)


async def _moving(g: GrblGantry, rig: Rig) -> None:
    if rig.emulator is not None:
        emu = rig.emulator
        start = emu.position_mm
        await _until(lambda: emu.position_mm != start and emu.state == "Run")
    else:
        st0 = await g.query_status()
        await _until(lambda: (g.status() or st0).position_mm != st0.position_mm, 5.0)


async def _finish(task: asyncio.Task[None]) -> BaseException | None:
    try:
        await asyncio.wait_for(task, 5.0)
    except DeviceFault as exc:
        return exc
    return None


# --- shared bodies: emulator and hardware ------------------------------------------------------


async def test_open_homes_then_move_reaches_target(rig: Rig) -> None:
    async with rig.gantry() as g:
        assert g.homed
        st = g.status()
        assert st is not None and st.state == "Idle"
        if rig.emulator is not None:
            assert rig.lines()[:2] == ["$H", "G21 G90"]
            assert rig.emulator.homed and rig.emulator.position_mm == (0.0, 0.0)
        await g.move_to(120.0, 80.5)
        st = await g.wait_idle()
        assert st.position_mm == pytest.approx((120.0, 80.5), abs=0.01)
        assert g.position_mm == pytest.approx((120.0, 80.5), abs=0.01)
        await g.move_to(30.0, 140.0, feed_mm_min=2000.0)
        st = await g.wait_idle()
        assert st.position_mm == pytest.approx((30.0, 140.0), abs=0.01)
        if rig.emulator is not None:
            assert rig.emulator.position_mm == pytest.approx((30.0, 140.0), abs=1e-6)
            assert rig.world is not None
            assert rig.world.gantry_mm == pytest.approx((30.0, 140.0), abs=1e-6)
            assert rig.lines()[-1].endswith("F2000")


@pytest.mark.parametrize(
    ("x", "y", "feed"),
    [
        (-0.1, 10.0, None),
        (10.0, 600.5, None),
        (601.0, 10.0, None),
        (math.nan, 10.0, None),
        (10.0, math.inf, None),
        (10.0, 10.0, 0.0),
        (10.0, 10.0, -100.0),
    ],
)
async def test_soft_limit_rejections_send_nothing(
    rig: Rig, x: float, y: float, feed: float | None
) -> None:
    async with rig.gantry() as g:
        sent, lines = g.counters.lines_sent, rig.lines()
        with pytest.raises(GantryRejected) as info:
            await g.move_to(x, y, feed)
        assert isinstance(info.value, CommandRejected)
        assert g.fault is None  # a rejection does not latch
        assert g.counters.lines_sent == sent
        await asyncio.sleep(0.05)
        assert rig.lines() == lines


async def test_status_polling_is_at_most_5_hz(rig: Rig) -> None:
    async with rig.gantry() as g:
        n0 = g.counters.status_reports
        t0 = time.monotonic()
        await asyncio.sleep(1.2)
        rate = (g.counters.status_reports - n0) / (time.monotonic() - t0)
        assert 3.0 <= rate <= 5.5
        if rig.emulator is not None:
            times = rig.emulator.realtime_times(ord("?"), after=t0)
            gaps = [b - a for a, b in itertools.pairwise(times)]
            assert gaps and min(gaps) >= 0.18


async def test_query_status_round_trip(rig: Rig) -> None:
    async with rig.gantry() as g:
        rtts = []
        for _ in range(15):
            t0 = time.monotonic()
            st = await g.query_status()
            rtts.append(time.monotonic() - t0)
            assert st.received_at >= t0 and st.state == "Idle"
            await asyncio.sleep(0.01)
        if rig.sim:
            assert statistics.median(rtts) < 0.005


async def test_stop_halts_motion_and_keeps_the_position(live_rig: Rig) -> None:
    rig = live_rig
    async with rig.gantry() as g:
        move = asyncio.create_task(g.move_to(150.0, 120.0))
        await _moving(g, rig)
        await g.stop()
        exc = await _finish(move)
        assert isinstance(exc, GantryFault) and not isinstance(exc, CommandRejected)
        p1 = (await g.query_status()).position_mm
        assert p1 != pytest.approx((150.0, 120.0), abs=1.0)
        await asyncio.sleep(0.4)
        st = await g.query_status()
        assert st.state == "Idle"
        assert st.position_mm == p1  # nothing moves after stop()
        assert g.fault is None and g.homed  # hold before reset: no ALARM:3
        if rig.emulator is not None:
            assert rig.emulator.position_mm == pytest.approx(p1, abs=1e-3)
            assert rig.emulator.homed
            log = rig.emulator.wire_log()
            hold = [e.t for e in log if e.kind == "realtime" and e.data == b"!"]
            reset = [e.t for e in log if e.kind == "realtime" and e.data == b"\x18"]
            assert hold and reset and hold[-1] < reset[-1]
        await g.move_to(20.0, 20.0)
        assert (await g.wait_idle()).position_mm == pytest.approx((20.0, 20.0), abs=0.01)


async def test_emergency_stop_reaches_the_wire_first_and_latches(live_rig: Rig) -> None:
    rig = live_rig
    async with rig.gantry() as g:
        move = asyncio.create_task(g.move_to(150.0, 120.0))
        await _moving(g, rig)
        t0 = time.monotonic()
        await g.emergency_stop()
        if rig.emulator is not None:
            t_wire = rig.emulator.wait_wire(0x18, after=t0, timeout=1.0)
            assert t_wire is not None and t_wire - t0 < 0.050
        exc = await _finish(move)
        assert isinstance(exc, GantryReset)
        await g.emergency_stop()  # twice is fine
        assert isinstance(g.fault, GantryReset)
        with pytest.raises(GantryReset):
            await g.move_to(10.0, 10.0)
        with pytest.raises(GantryReset):
            await g.wait_idle()
        # Reset in motion lost the position (ALARM:3): reset() unlocks nothing and moves
        # nothing; motion is refused, before sending, until home().
        await g.reset()
        assert g.fault is None and not g.homed
        sent, lines = g.counters.lines_sent, rig.lines()
        with pytest.raises(GantryRejected, match="not homed"):
            await g.move_to(10.0, 10.0)
        assert g.counters.lines_sent == sent and rig.lines() == lines
        if rig.emulator is not None:
            assert rig.emulator.state == "Alarm"
        await g.home()
        await g.move_to(10.0, 10.0)
        assert (await g.wait_idle()).position_mm == pytest.approx((10.0, 10.0), abs=0.01)


async def test_close_twice_and_closed_driver_refuses(rig: Rig) -> None:
    g = GrblGantry(rig.config)
    async with g:
        assert g.is_open
    await g.close()
    await g.close()
    assert not g.is_open
    with pytest.raises(GantryRejected):
        await g.move_to(10.0, 10.0)
    await g.emergency_stop()  # harmless after close
    async with g:  # reopen
        assert g.homed


# --- emulator only: configuration and liveness -------------------------------------------------


async def test_long_move_is_streamed_with_at_most_about_1s_queued() -> None:
    with emulated(4.0) as rig:
        rig.config = replace(rig.config, max_queued_motion_s=1.0)
        emu = rig.emulator
        assert emu is not None
        async with rig.gantry() as g:
            max_queued = 0.0
            move = asyncio.create_task(g.move_to(400.0, 0.0, feed_mm_min=3000.0))
            while not move.done():
                max_queued = max(max_queued, emu.queued_mm)
                await asyncio.sleep(0.005)
            await move
            await g.wait_idle()
            assert emu.position_mm == pytest.approx((400.0, 0.0))
            budget = 3000.0 / 60.0 * g.config.max_queued_motion_s  # mm in 1 s
            assert 0.4 * budget < max_queued <= budget * 1.01
            segments = [ln for ln in rig.lines() if ln.startswith(("G1", "G53 G1"))]
            assert len(segments) >= 400.0 / (budget / 2.0)


async def test_no_homing_configured_unlocks_instead(emu_rig: Rig) -> None:
    async with emu_rig.gantry(homing=False) as g:
        assert g.homed
        assert "$H" not in emu_rig.lines() and "$X" in emu_rig.lines()
        with pytest.raises(GantryRejected):
            await g.home()
        await g.move_to(5.0, 5.0)
        assert (await g.wait_idle()).position_mm == pytest.approx((5.0, 5.0), abs=0.01)


async def test_board_without_homing_boots_idle_and_needs_no_unlock() -> None:
    with emulated(10.0, homing=False) as rig:
        async with rig.gantry(homing=False) as g:
            assert g.homed
            assert rig.lines() == ["G21 G90"]


async def test_silence_while_homing_is_tolerated() -> None:
    with emulated(1.0, homing_time_s=1.6) as rig:
        t0 = time.monotonic()
        async with rig.gantry() as g:
            assert time.monotonic() - t0 > 1.5
            assert g.fault is None and g.homed


async def test_open_without_a_board_answering_is_silent(emu_rig: Rig) -> None:
    assert emu_rig.emulator is not None
    emu_rig.emulator.go_silent()
    t0 = time.monotonic()
    with pytest.raises(GantrySilent):
        await emu_rig.gantry(reply_timeout_s=0.5, boot_timeout_s=0.3).__aenter__()
    assert time.monotonic() - t0 < 2.0


async def test_open_missing_port_is_transport_lost() -> None:
    g = GrblGantry(GrblConfig(port="/dev/grainctl-no-such-tty"))
    with pytest.raises(GantryTransportLost):
        await g.open()
    await g.close()


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="status_poll_hz"):
        GrblConfig(status_poll_hz=10.0)
    with pytest.raises(ValueError, match="soft_limit_x_mm"):
        GrblConfig(soft_limit_x_mm=(10.0, 0.0))
    with pytest.raises(ValueError, match="feed_mm_min"):
        GrblConfig(feed_mm_min=0.0)
    with pytest.raises(ValueError, match="silence_timeout_s"):
        GrblConfig(silence_timeout_s=0.0)
    with pytest.raises(ValueError, match="port"):
        GrblConfig(port="")


# --- emulator only: injected faults ------------------------------------------------------------


async def test_unplug_mid_move_is_transport_lost(emu_rig: Rig) -> None:
    assert emu_rig.emulator is not None
    async with emu_rig.gantry() as g:
        move = asyncio.create_task(g.move_to(500.0, 0.0, feed_mm_min=1000.0))
        await _moving(g, emu_rig)
        emu_rig.emulator.unplug()
        assert isinstance(await _finish(move), GantryTransportLost)
        with pytest.raises(GantryTransportLost):
            await asyncio.wait_for(g.wait_idle(), 2.0)
        assert isinstance(g.fault, GantryTransportLost)
        with pytest.raises(GantryTransportLost):
            await g.move_to(10.0, 10.0)
        with pytest.raises(GantryTransportLost):
            await g.reset()
        await g.emergency_stop()  # no port: still does not raise


async def test_garbage_and_truncated_lines_are_counted_not_fatal(emu_rig: Rig) -> None:
    emu = emu_rig.emulator
    assert emu is not None
    async with emu_rig.gantry() as g:
        emu.send_garbage(b"\xff\xfe\x00junk\r\n")
        emu.send_garbage(b"x" * 2000 + b"\r\n")
        emu.send_garbage(b"<Idle|MPos:1,2,nope>\r\n")
        await _until(lambda: g.counters.garbled_lines >= 3)
        emu.truncate_next_reply()
        await _until(lambda: g.counters.garbled_lines >= 4)
        assert g.counters.garbled_lines == 4
        assert g.fault is None
        await g.move_to(15.0, 25.0)
        assert (await g.wait_idle()).position_mm == pytest.approx((15.0, 25.0), abs=0.01)


@pytest.mark.parametrize(("code", "retained"), [(1, False), (2, True), (3, False), (9, False)])
async def test_alarm_latches_until_reset(emu_rig: Rig, code: int, retained: bool) -> None:
    emu = emu_rig.emulator
    assert emu is not None
    async with emu_rig.gantry() as g:
        await g.move_to(60.0, 40.0)
        emu.raise_alarm(code)
        with pytest.raises(GantryAlarm) as info:
            await asyncio.wait_for(g.wait_idle(), 2.0)
        assert info.value.code == code
        with pytest.raises(GantryAlarm):
            await g.move_to(10.0, 10.0)
        assert g.homed is retained
        await g.reset()
        assert g.fault is None and g.homed is retained
        if not retained:
            with pytest.raises(GantryRejected, match="not homed"):
                await g.move_to(10.0, 10.0)
            await g.home()
        await g.move_to(10.0, 10.0)
        assert (await g.wait_idle()).position_mm == pytest.approx((10.0, 10.0), abs=0.01)


async def test_soft_limit_alarm_from_the_board() -> None:
    # The board's travel shrank after the driver learned it ($130 written behind its
    # back): GRBL throws ALARM:2 and locks ("Reset to continue", no status replies),
    # pausing 0.5 s after the ALARM line; after the reset GRBL sends the ok of the
    # offending line before its banner.
    with emulated(10.0, alarm_pause_s=0.5) as rig:
        async with rig.gantry() as g:
            assert rig.emulator is not None
            rig.emulator.settings[130] = 300.0
            with pytest.raises(GantryAlarm) as info:
                await g.move_to(450.0, 10.0, feed_mm_min=60000.0)
                await g.wait_idle()
            assert info.value.code == 2
            with pytest.raises(GantryAlarm):
                await g.query_status()  # locked: GRBL answers no '?'
            await asyncio.sleep(0.05)
            t_lock = time.monotonic()
            await asyncio.sleep(1.2)
            # The lock answers nothing, so the driver stops polling instead of timing out.
            assert rig.emulator is not None
            assert rig.emulator.realtime_times(ord("?"), after=t_lock) == []
            assert g.fault is not None and g.fault.code == 2  # type: ignore[attr-defined]
            await g.reset()
            assert g.homed and g.counters.unexpected_replies == 0
            await g.move_to(100.0, 10.0)
            assert (await g.wait_idle()).position_mm == pytest.approx((100.0, 10.0), abs=0.01)


async def test_board_reset_mid_move_is_gantry_reset(emu_rig: Rig) -> None:
    emu = emu_rig.emulator
    assert emu is not None
    async with emu_rig.gantry() as g:
        move = asyncio.create_task(g.move_to(500.0, 500.0))
        await _moving(g, emu_rig)
        emu.board_reset()
        exc = await _finish(move)
        if exc is None:  # the move was all planned before the reset
            with pytest.raises(GantryReset):
                await g.wait_idle()
        else:
            assert isinstance(exc, GantryReset)
        assert isinstance(g.fault, GantryReset) and not g.homed
        await g.reset()
        with pytest.raises(GantryRejected, match="not homed"):
            await g.move_to(10.0, 10.0)


@pytest.mark.parametrize("mode", ["silent", "delayed"])
async def test_silence_over_1s_is_gantry_silent(emu_rig: Rig, mode: str) -> None:
    emu = emu_rig.emulator
    assert emu is not None
    async with emu_rig.gantry() as g:
        await g.move_to(100.0, 100.0)
        await g.wait_idle()
        t0 = time.monotonic()
        if mode == "silent":
            emu.go_silent()
        else:
            emu.delay_replies(1.5)
        with pytest.raises(GantrySilent):
            await asyncio.wait_for(g.move_to(200.0, 200.0), 3.0)
            await asyncio.wait_for(g.wait_idle(), 3.0)
        assert isinstance(g.fault, GantrySilent)
        elapsed = time.monotonic() - t0
        assert 0.9 < elapsed < 1.5
        emu.restore()
        await g.reset()
        assert g.fault is None
        assert (await g.query_status()).state == "Idle"


async def test_error_reply_is_gantry_error_and_latches(emu_rig: Rig) -> None:
    emu = emu_rig.emulator
    assert emu is not None
    async with emu_rig.gantry() as g:
        emu.fail_next_line(20)
        with pytest.raises(GantryError) as info:
            await g.move_to(10.0, 12.0)
        assert info.value.code == 20 and info.value.line == "G53 G1 X10 Y12 F3000"
        with pytest.raises(GantryError):
            await g.move_to(60.0, 60.0)
        await g.reset()
        await g.move_to(60.0, 60.0)
        assert (await g.wait_idle()).position_mm == pytest.approx((60.0, 60.0), abs=0.01)


async def test_lost_answer_is_recovered_from_an_idle_empty_buffer(emu_rig: Rig) -> None:
    emu = emu_rig.emulator
    assert emu is not None
    async with emu_rig.gantry() as g:
        emu.drop_next_answer()
        await asyncio.wait_for(g.move_to(40.0, 30.0), 2.0)
        assert (await g.wait_idle()).position_mm == pytest.approx((40.0, 30.0), abs=0.01)
        assert g.counters.lost_answers == 1 and g.fault is None


async def test_read_settings(emu_rig: Rig) -> None:
    async with emu_rig.gantry() as g:
        settings = await g.read_settings()
        assert settings[22] == "1" and settings[20] == "1"
        assert float(settings[110]) == 6000.0


# --- emulator only: stock GRBL 1.1h (config.h as shipped) ------------------------------------

# Stock but with the X|Y homing cycle a 2-axis gantry needs: negative machine space.
STOCK_XY = GrblBuild.stock(homing_cycles=("XY",), reset_on_open=False)


async def test_stock_negative_machine_space_is_mapped_onto_the_slope_frame() -> None:
    # Homed MPos is (-599, -599) ($130=$131=600, pull-off 1, homing toward the minimum);
    # the target is in the slope frame, the carriage homed at its origin.
    with emulated(10.0, build=STOCK_XY) as rig:
        emu = rig.emulator
        assert emu is not None
        async with rig.gantry() as g:
            assert emu.machine_position_mm == pytest.approx((-599.0, -599.0))
            assert g.position_mm == pytest.approx((0.0, 0.0), abs=0.01)
            frame = g.frame
            assert frame is not None and frame.offset == pytest.approx((-599.0, -599.0))
            await g.move_to(120.0, 80.5)
            st = await g.wait_idle()
            assert st.position_mm == pytest.approx((120.0, 80.5), abs=0.01)
            assert st.machine_mm == pytest.approx((-479.0, -518.5), abs=0.01)
            assert emu.position_mm == pytest.approx((120.0, 80.5), abs=1e-6)
            assert g.fault is None


async def test_a_target_beyond_the_boards_own_travel_is_refused_before_sending() -> None:
    # Slope 599.5 is machine +0.5: inside the configured 0..600 but past the board's
    # -600..0 (the pull-off eats a millimetre at the far end).
    with emulated(10.0, build=STOCK_XY) as rig:
        async with rig.gantry() as g:
            sent, lines = g.counters.lines_sent, rig.lines()
            with pytest.raises(GantryRejected, match="board's travel"):
                await g.move_to(599.5, 10.0)
            assert g.counters.lines_sent == sent and rig.lines() == lines and g.fault is None
            await g.move_to(599.0, 10.0)
            assert (await g.wait_idle()).position_mm == pytest.approx((599.0, 10.0), abs=0.01)


async def test_work_offsets_on_the_board_do_not_shift_targets() -> None:
    with emulated(10.0, build=STOCK_XY) as rig:
        async with rig.gantry() as g:
            await g.move_to(50.0, 60.0)
            await g.wait_idle()
            assert rig.lines()[-1].startswith("G53 G1 ")


async def test_z_first_homing_fails_naming_the_firmware_option() -> None:
    # Stock HOMING_CYCLE_0 is Z; the gantry has no Z switch: ALARM:9 after the search
    # (1.5 x $132 = 150 mm at $25 = 500 mm/min: 18 s, 0.9 s at 20x).
    with emulated(20.0, build=GrblBuild.stock(reset_on_open=False)) as rig:
        with pytest.raises(GantryHomingFailed) as info:
            await rig.gantry().__aenter__()
        assert info.value.code == 9
        assert "HOMING_CYCLE_0" in str(info.value) and "$23" in str(info.value)


async def test_a_homing_cycle_that_leaves_an_axis_out_is_named() -> None:
    build = GrblBuild.stock(homing_cycles=("X",), reset_on_open=False)
    with (
        emulated(10.0, build=build) as rig,
        pytest.raises(GantryHomingFailed, match=r"Y at 0.*HOMING_CYCLE_0/1"),
    ):
        await rig.gantry().__aenter__()


async def test_homing_timeout_names_the_homing_cycles() -> None:
    with (
        emulated(1.0, build=GrblBuild.stock(reset_on_open=False)) as rig,
        pytest.raises(GantryHomingFailed, match="HOMING_CYCLE_0"),
    ):
        await rig.gantry(homing_timeout_s=0.5).__aenter__()


@pytest.mark.parametrize("code", [1, 2])
async def test_reset_at_once_after_alarm_1_or_2_waits_out_the_boards_pause(code: int) -> None:
    # GRBL drops a 0x18 received in the 500 ms after ALARM:1/2.
    with emulated(10.0, alarm_pause_s=0.5, build=STOCK_XY) as rig:
        emu = rig.emulator
        assert emu is not None
        async with rig.gantry() as g:
            emu.raise_alarm(code)
            await _until(lambda: g.fault is not None, 1.0)
            await g.reset()
            assert g.fault is None
            if not g.homed:
                await g.home()
            await g.move_to(30.0, 30.0)
            assert (await g.wait_idle()).position_mm == pytest.approx((30.0, 30.0), abs=0.01)


async def test_estop_as_the_alarm_latches_still_resets_the_board() -> None:
    with emulated(10.0, alarm_pause_s=0.5, build=STOCK_XY) as rig:
        emu = rig.emulator
        assert emu is not None
        async with rig.gantry() as g:
            emu.raise_alarm(1)
            await _until(lambda: g.fault is not None, 1.0)
            t0 = time.monotonic()
            await g.emergency_stop()  # in the board's pause: dropped, so sent again

            def banner_after() -> bool:
                log = emu.wire_log()
                return any(
                    e.direction == "tx" and e.data.startswith(b"Grbl") and e.t > t0 for e in log
                )

            await _until(banner_after, 2.5)
            assert g.counters.resets_resent >= 1


async def test_open_right_after_an_alarm_resends_the_dropped_reset() -> None:
    # The new driver's first 0x18 may land in the board's pause (its port's flush may
    # have hidden the ALARM line): it waits for the lock message, or resends.
    with emulated(10.0, alarm_pause_s=0.5, build=STOCK_XY) as rig:
        emu = rig.emulator
        assert emu is not None
        async with rig.gantry() as g:
            await g.move_to(20.0, 20.0)
            await g.wait_idle()
        emu.raise_alarm(2)
        async with rig.gantry(boot_timeout_s=0.0) as g:
            assert g.homed and g.fault is None


@pytest.mark.parametrize("keeps_input", [True, False])
async def test_a_board_that_resets_when_the_port_opens(keeps_input: bool) -> None:
    # DTR resets the board at open; its banner comes 0.8 s later. A 0x18 sent at open
    # would be lost, or handled after that banner (a second banner: "board reset").
    build = GrblBuild(reset_on_open=True, boot_delay_s=0.8, boot_keeps_input=keeps_input)
    with emulated(10.0, build=build) as rig:
        emu = rig.emulator
        assert emu is not None
        async with rig.gantry() as g:
            assert g.homed and g.counters.boot_banners == 1
            await asyncio.sleep(0.5)
            assert g.fault is None
            await g.move_to(40.0, 30.0)
            assert (await g.wait_idle()).position_mm == pytest.approx((40.0, 30.0), abs=0.01)
            assert g.fault is None
        assert emu.boots == 1
        await asyncio.sleep(0.2)  # the emulator samples the port's state every 50 ms
        async with rig.gantry() as g:  # each open is a reset on such a board
            assert g.homed and g.fault is None
        assert emu.boots == 2


async def test_status_round_trip_takes_the_serial_byte_time() -> None:
    # 115200 baud, 8N1: 87 us a byte; a status report of ~60 bytes is >= 5 ms on the wire.
    build = GrblBuild(baudrate=115200)
    with emulated(10.0, build=build) as rig:
        async with rig.gantry() as g:
            for _ in range(3):
                t0 = time.monotonic()
                await g.query_status()
                rtt = time.monotonic() - t0
                # '?' out, then '<Idle|MPos:0.000,0.000,0.000|Bf:15,128|FS:0,0>' back
                assert rtt >= (1 + 47) * 10 / 115200
