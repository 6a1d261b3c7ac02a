"""SIGKILL a process that records steps, at random moments, and check nothing committed is lost."""

from __future__ import annotations

import importlib.util
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from grainctl.store import TrialStatus, TrialStore

ROOT = Path(__file__).resolve().parents[3]
CHILD = Path(__file__).with_name("crash_writer.py")


def _child_frame():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("crash_writer", CHILD)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.frame


def _run_and_kill(store_root: Path, seed: int, rng: random.Random, after: str) -> list[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, str(CHILD), str(store_root), str(seed)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        lines: list[str] = []
        if after == "spawn":
            time.sleep(rng.uniform(0.0, 0.6))  # may land in imports, open or recovery
        else:
            while not any(line.startswith(after) for line in lines):
                line = proc.stdout.readline()
                assert line, f"child ended early: {proc.stderr.read() if proc.stderr else ''}"
                lines.append(line.strip())
            time.sleep(rng.uniform(0.0, 0.25))
        proc.send_signal(signal.SIGKILL)
        out, _err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    # Only complete lines count: the last piece after "\n" may have been cut by the kill.
    return lines + out.split("\n")[:-1]


def test_sigkill_loses_no_committed_step(tmp_path: Path) -> None:
    frame = _child_frame()
    seed = random.randrange(1 << 30)
    rng = random.Random(seed)
    store_root = tmp_path / "store"
    printed: dict[int, int] = {}  # trial id -> steps the child saw committed
    for run, after in enumerate(["trial", "step", "step", "spawn", "step"]):
        lines = _run_and_kill(store_root, run, rng, after)
        trials = [int(line.split()[1]) for line in lines if line.startswith("trial")]
        if trials:
            printed[trials[0]] = sum(1 for line in lines if line.startswith("step"))
    assert sum(1 for n in printed.values() if n > 0) >= 3, f"seed {seed}: {printed}"

    with TrialStore(store_root) as store:
        trials = store.list_trials(0, 100)
        assert {t.id for t in trials} >= set(printed), f"seed {seed}"
        for t in trials:
            assert t.status is TrialStatus.INTERRUPTED, f"seed {seed}: trial {t.id} {t.status}"
            steps = store.steps(t.id)
            assert len(steps) >= printed.get(t.id, 0), f"seed {seed}: trial {t.id} lost steps"
            assert [s.index for s in steps] == list(range(len(steps)))
            for s in steps:
                assert np.array_equal(store.load_frame(s), frame(t.id, s.index)), f"seed {seed}"
                assert s.predictions == [s.index]
        report = store.check_integrity()
        assert report.ok, f"seed {seed}: {report.problems}"
