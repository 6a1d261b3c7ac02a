"""The simulated rig's clock, and the world holding it while an avalanche is computed."""

from __future__ import annotations

import itertools
import math
import threading
import time

import pytest

from drivers.sim.clock import SimClock
from drivers.sim.granular import GranularConfig, GranularWorld
from drivers.sim.world import LockedWorld


class Wall:
    """A wall clock the test moves by hand (seconds)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_the_clock_runs_at_its_speedup_and_stands_still_while_held() -> None:
    wall = Wall()
    clock = SimClock(50.0, wall=wall)
    assert clock.now() == 0.0
    wall.t += 0.1
    assert clock.now() == pytest.approx(5.0)
    clock.hold()
    clock.hold()  # holds nest
    wall.t += 2.0  # two wall seconds of physics computed: no simulated time passes
    assert clock.held and clock.now() == pytest.approx(5.0)
    clock.release()
    wall.t += 1.0
    assert clock.now() == pytest.approx(5.0)  # still held once
    clock.release()
    assert not clock.held and clock.held_wall_s == pytest.approx(3.0)
    wall.t += 0.02
    assert clock.now() == pytest.approx(6.0)  # on from where it stood, none skipped
    assert clock.wall_until(11.0) == pytest.approx(0.1)
    assert clock.wall_until(1.0) == 0.0
    # an instant before the clock last stood still maps to that moment, never earlier
    assert clock.at(wall.t - 10.0) == pytest.approx(5.0)
    with pytest.raises(RuntimeError):
        clock.release()
    with pytest.raises(ValueError):
        SimClock(0.0)


def test_the_clock_never_goes_back_across_threads() -> None:
    clock = SimClock(1000.0)
    seen: list[list[float]] = [[], []]

    def read(out: list[float]) -> None:
        for _ in range(2000):
            out.append(clock.now())

    def toggle() -> None:
        for _ in range(500):
            clock.hold()
            clock.release()

    threads = [threading.Thread(target=read, args=(s,)) for s in seen]
    threads.append(threading.Thread(target=toggle))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for s in seen:
        assert all(b >= a for a, b in itertools.pairwise(s))


LEG = (30.0, 34.0)


def test_the_world_holds_the_clock_from_the_dig_until_its_avalanche_has_run() -> None:
    wall = Wall()
    clock = SimClock(50.0, wall=wall)
    inner = GranularWorld(GranularConfig(), seed=31)
    world = LockedWorld(inner, clock=clock)
    u, v = LEG
    world.reset(31, [("hemisphere", u, v - 10.0)])
    world.set_gantry(u * 10.0, v * 10.0)
    world.turn_leg(0, 0.45)
    assert not clock.held
    wall.t += 0.01
    dug_at = clock.now()
    world.turn_leg(0, 0.1)  # the tip passes the bottom: the dig, its avalanche pending
    assert inner.avalanche_pending and clock.held
    wall.t += 5.0  # however long the CPU takes, the avalanche is at the dig's time
    assert clock.now() == dug_at
    with world.lock:
        inner.obstacle_poses()  # a query that needs the settled world finishes it
    assert not inner.avalanche_pending and not clock.held
    assert clock.now() == dug_at
    wall.t += 0.02
    assert clock.now() == pytest.approx(dug_at + 1.0)


def test_the_sim_world_thread_computes_a_pending_avalanche_on_its_own() -> None:
    clock = SimClock(50.0)
    inner = GranularWorld(GranularConfig(), seed=32)
    world = LockedWorld(inner, deferred=True, clock=clock)
    u, v = LEG
    world.reset(32, [("hemisphere", u, v - 10.0)])
    world.start()
    try:
        world.set_gantry(u * 10.0, v * 10.0)
        world.turn_leg(0, 0.6)  # deferred: applied by the "sim-world" thread
        deadline = time.monotonic() + 60.0  # generous: a loaded machine
        while inner.digs == 0 or inner.avalanche_pending or clock.held:
            assert time.monotonic() < deadline, "the avalanche was never computed"
            time.sleep(0.01)
    finally:
        world.close()
    ref = GranularWorld(GranularConfig(), seed=32)
    ref.reset(32, [("hemisphere", u, v - 10.0)])
    ref.set_gantry(u * 10.0, v * 10.0)
    ref.excavate_at(u, v)
    assert inner.obstacle_poses() == ref.obstacle_poses()


def test_the_world_waits_for_the_emulators_to_report_up_to_a_simulated_time() -> None:
    world = LockedWorld(GranularWorld(GranularConfig(), seed=33))
    assert world.wait_current(1e9, 0.0)  # no emulator: nothing to wait for
    world.report_current("odrive", 5.0)
    world.report_current("grbl", math.inf)  # the carriage stands: never waited for
    assert world.wait_current(5.0, 0.0)
    assert not world.wait_current(6.0, 0.01)  # the leg's reports end at 5 s

    def later() -> None:
        time.sleep(0.05)
        world.report_current("odrive", 6.5)

    t = threading.Thread(target=later)
    t.start()
    assert world.wait_current(6.0, 30.0)  # woken by the report, not by the timeout
    t.join()
