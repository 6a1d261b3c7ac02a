"""Shared fixtures: every test must leave no thread or asyncio task behind."""

from __future__ import annotations

import asyncio
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from grainctl.runtime import InterpreterTuning
    from tests.grainctl.served import SimProcess

SHARED = Path(__file__).resolve().parents[2] / "shared"


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    before = set(threading.enumerate())
    yield
    # The shutdown path joins each simulator thread for up to 5 s: one still ending
    # within that is slow, not leaked.
    deadline = time.monotonic() + 6.0
    while True:
        # asyncio_N threads are an event loop's default executor, shut down with the loop.
        leaked = [
            t
            for t in threading.enumerate()
            if t not in before
            and t.is_alive()
            and not t.daemon
            and not t.name.startswith("asyncio_")
        ]
        leaked += [
            t
            for t in threading.enumerate()
            if t not in before and t.is_alive() and t.name.startswith("sim-")
        ]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    frames = sys._current_frames()
    stacks = {
        t.name: "".join(traceback.format_stack(frames[t.ident])[-4:])
        for t in leaked
        if t.ident in frames
    }
    assert not leaked, f"test leaked threads: {[t.name for t in leaked]}; where: {stacks}"


@pytest.fixture(autouse=True)
async def no_leaked_tasks() -> None:
    # Runs inside the test's event loop only for async tests (asyncio_mode=auto).
    before = asyncio.all_tasks()
    yield
    await asyncio.sleep(0)
    leaked = [t for t in asyncio.all_tasks() if t not in before and not t.done()]
    leaked = [t for t in leaked if t is not asyncio.current_task()]
    assert not leaked, f"test leaked tasks: {leaked}"


@pytest.fixture(autouse=True, scope="module")
def shared_sims() -> Iterator[None]:
    """The module's simulator processes (:mod:`tests.sim_pool`), started on demand by
    :func:`tests.sim_pool.shared_sim` and stopped at the module's end."""
    from tests.sim_pool import close_pool, open_pool

    open_pool()
    try:
        yield
    finally:
        close_pool()


@pytest.fixture
def shared_dir() -> Path:
    """The read-only shared folder beside the project (paper, data, reference)."""
    if not SHARED.is_dir():
        pytest.skip("../shared is absent")
    return SHARED


@pytest.fixture(autouse=True, scope="session")
def tuned_interpreter() -> Iterator[InterpreterTuning]:
    """The test process is the entry point of the daemons and rigs it opens: the
    interpreter set up as ``grainctl serve`` sets it (:mod:`grainctl.runtime`), once
    every test module is imported, so that the collector's full passes (0.1-0.3 s with
    torch loaded) leave those objects out of the timing-sensitive device tests."""
    from grainctl.runtime import InterpreterTuning

    with InterpreterTuning() as tuning:
        yield tuning


@pytest.fixture(autouse=True)
def heap_frozen_before_each_test(tuned_interpreter: InterpreterTuning) -> None:
    """What the tests before left alive is frozen too: a full collection inside a test's
    daemon then walks only that test's objects (a session's worth took 0.15-0.3 s, a
    tripped 0.2 s watchdog)."""
    tuned_interpreter.freeze_now()


@pytest.fixture
def sim_process(tmp_path: Path) -> Iterator[Callable[[str], SimProcess]]:
    """``start(config_text)``: a ``grainctl sim`` process on that config, up; every one
    started is stopped (SIGTERM) at the test's end."""
    from tests.grainctl.served import SimProcess

    started: list[SimProcess] = []

    def start(config: str) -> SimProcess:
        path = tmp_path / f"sim-{len(started)}.toml"
        path.write_text(config)
        sim = SimProcess(path, tmp_path, tmp_path / f"sim-{len(started)}.log")
        started.append(sim)
        sim.wait_up()
        return sim

    yield start
    for sim in started:
        sim.stop()
