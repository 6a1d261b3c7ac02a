from __future__ import annotations

import asyncio
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.faults import LegSilent
from grainctl.config import parse_settings
from grainctl.perception import calibrate
from grainctl.perception.sim import render_frame
from grainctl.rig import Rig, build_world
from grainctl.stepping import (
    FaultLatch,
    RigSteps,
    blank_pixels,
    fixed_leg_pixel_mask,
    travel_s,
)
from grainctl.trials.lifecycle import durably

SIM: dict[str, Any] = {
    "sim": {"speedup": 100.0},
    "gantry": {"feed_mm_min": 6000.0},
    "legs": {"encoder_timeout_s": 0.3},
}


def test_travel_time_of_a_trapezoidal_move() -> None:
    assert travel_s(0.0, 50.0) == 0.0
    # long: 0.1 s up to 50 mm/s and 0.1 s down (5 mm in all), the rest at 50 mm/s
    assert travel_s(105.0, 50.0, 500.0) == pytest.approx(0.2 + 100.0 / 50.0)
    # short: never reaches the feed, accelerates half way
    assert travel_s(2.0, 50.0, 500.0) == pytest.approx(2 * math.sqrt(2.0 / 500.0))


async def test_fault_latch_wakes_a_wait_and_raises_the_first_fault() -> None:
    latch = FaultLatch()
    latch.check()
    waiter = asyncio.ensure_future(latch.event.wait())
    first = LegSilent("leg0", "last heartbeat 400 ms ago")
    latch(first)
    latch(LegSilent("leg1", "later"))
    await asyncio.wait_for(waiter, 1.0)
    with pytest.raises(LegSilent) as info:
        latch.check()
    assert info.value is first


async def test_durably_finishes_the_write_when_cancelled() -> None:
    started, release = threading.Event(), threading.Event()
    written: list[int] = []

    def write(x: int) -> int:
        started.set()
        release.wait(5.0)
        written.append(x)
        return x

    task = asyncio.ensure_future(durably(write, 7))
    await asyncio.to_thread(started.wait, 5.0)
    task.cancel()
    await asyncio.sleep(0.01)
    assert not task.done()  # the cancellation waits for the write
    release.set()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert written == [7]


def test_fixed_legs_are_blanked_out_of_the_frame() -> None:
    settings = parse_settings(
        {
            "world": {
                "gantry_leg_nodes": [],
                "fixed_leg_nodes": [0],
                "fixed_leg_u_cm": [30.0],
                "fixed_leg_v_cm": [35.0],
            }
        }
    )
    world = build_world(settings)
    frame = render_frame(world)
    calib = calibrate(frame, settings.perception)
    mask = fixed_leg_pixel_mask(calib, [(30.0, 35.0)])
    x, y = calib.slope_to_pixel(30.0, 35.0, 4.0)  # the leg's C, standing up
    assert mask[round(float(y)), round(float(x))]
    far_x, far_y = calib.slope_to_pixel(10.0, 10.0)
    assert not mask[round(float(far_y)), round(float(far_x))]
    assert 0.001 < mask.mean() < 0.05  # the leg, not the slope
    blanked = blank_pixels(frame, mask)
    assert (blanked.depth[mask] == 0).all() and (frame.depth[mask] > 0).any()
    assert np.array_equal(blanked.depth[~mask], frame.depth[~mask])


async def test_rig_seconds_count_motion_at_the_rigs_pace(tmp_path: Path) -> None:
    # 10x: a dig is 0.3 s of wall time, so a pause of the host (0.1 s is seen on a loaded
    # machine) cannot pass for the leg's pace
    settings = parse_settings({**SIM, "sim": {"speedup": 10.0}})
    async with Rig(settings) as rig:
        assert rig.gantry is not None
        frame = await rig.camera.next_frame()  # type: ignore[union-attr]
        calib = await asyncio.to_thread(calibrate, frame, settings.perception)
        ops = RigSteps(rig, calib)
        await ops.move((100.0, 0.0))
        await ops.settle(2.0)  # 2 s of the rig's time: 0.2 s of wall time at 10x
        await ops.excavate(rig.leg())
        assert ops.motion_s["move"] == pytest.approx(travel_s(100.0, 100.0), rel=1e-6)
        assert ops.motion_s["wait"] == pytest.approx(2.0, rel=0.5)
        assert ops.phase_s["wait"] < 0.5
        # one revolution at 0.33 rev/s takes about 3 s on the rig
        assert 2.5 < ops.motion_s["dig"] < 6.0
        wall = sum(ops.phase_s.values()) + 0.1
        assert ops.rig_seconds(wall) == pytest.approx(0.1 + sum(ops.motion_s.values()))


async def test_a_settle_on_the_simulated_rig_lasts_while_its_clock_stands_still() -> None:
    """The world holds the rig's clock while it computes an avalanche: a trial's settle
    after a dig cannot end before the avalanche has run, however slow the machine."""
    from types import SimpleNamespace

    from drivers.sim.clock import SimClock

    clock = SimClock(10.0)
    rig: Any = SimpleNamespace(
        scene=SimpleNamespace(clock=clock, speedup=10.0),
        gantry=None,
        legs=None,
        camera=None,
    )
    ops = RigSteps(rig, calib=None)  # type: ignore[arg-type]
    assert ops.clock is clock
    clock.hold()  # an avalanche being computed
    start = ops.rig_now()
    settle = asyncio.ensure_future(ops.settle(0.5))  # 50 ms of wall time at 10x
    await asyncio.sleep(0.3)
    assert not settle.done() and ops.rig_now() == start
    clock.release()
    await asyncio.wait_for(settle, timeout=30.0)
    assert ops.rig_now() - start >= 0.5
    assert ops.motion_s["wait"] >= 0.5  # the rig's seconds of the wait, off its clock
