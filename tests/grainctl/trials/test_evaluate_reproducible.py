"""The full-stack evaluation (emulators, drivers, the camera's stream) is reproducible:
on the simulated rig's clock a trial depends only on its seed and the commands sent."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from grainctl.config import load_settings
from grainctl.store import TrialStore
from grainctl.trials.evaluate import DEFAULT_CHECKPOINT, EvaluateConfig, evaluate


def _steps(store_dir: Path) -> list[list[tuple[Any, ...]]]:
    """Per completed trial, per step: the action, its position, the frame's digest and the
    perceived centres before and after."""
    out = []
    with TrialStore(store_dir) as store:
        for trial in sorted(store.list_trials(), key=lambda t: t.id):
            if trial.status != "completed":
                continue
            out.append(
                [
                    (
                        s.action_index,
                        s.action_pos_mm,
                        s.frame_sha256,
                        tuple((o.id, o.x_cm, o.y_cm) for o in s.obstacles_before),
                        tuple((o.id, o.x_cm, o.y_cm) for o in s.obstacles_after),
                    )
                    for s in store.steps(trial.id)
                ]
            )
    return out


@pytest.mark.slow
@pytest.mark.timeout(600)  # two evaluations with the model, on a busy machine
@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="the model checkpoint is absent")
async def test_two_full_stack_evaluations_of_a_seed_record_the_same_trials(
    tmp_path: Path,
) -> None:
    # Speed-up 20, not the evaluation's 50: what still varies between runs is the host's
    # own latency, which the speed-up magnifies. A leg runs at its excavation speed until
    # the driver hands it over to the hold on an encoder estimate; a host stall of 30 ms
    # there carries it 0.5 rev past its end at 50x (into the next dig and back), 75 ms at
    # 20x. docs/TRIALS.md has the measurements.
    cfg = EvaluateConfig(
        tasks=("single",),
        methods=("grain",),
        trials=2,
        seed=7,
        max_steps=3,
        plots=False,
        speedup=20.0,
        max_faults=0,  # a trial that ends in a device fault fails the test, not run again
    )
    assert not cfg.fast  # the wire-level rig: GRBL on a pty, ODrive on CAN, the camera twin
    settings = load_settings()
    a = await evaluate(settings, cfg, tmp_path / "a")
    b = await evaluate(settings, cfg, tmp_path / "b")
    assert a.summary() == b.summary()  # the table grainctl evaluate prints
    steps = _steps(tmp_path / "a" / "store")
    assert len(steps) == 2 and all(len(t) >= 2 for t in steps)  # each dug at least once
    assert steps == _steps(tmp_path / "b" / "store")
    assert [o.true_final_distances_cm for o in a.outcomes] == [
        o.true_final_distances_cm for o in b.outcomes
    ]
