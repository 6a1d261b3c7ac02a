"""``evaluate --fast``: the world excavated directly, the same trial code, reproducible."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from grainctl.config import load_settings
from grainctl.store import TrialStore
from grainctl.trials.evaluate import EvaluateConfig, evaluate
from grainctl.trials.report import wilson_interval


def _steps(store_dir: Path) -> list[list[tuple[Any, ...]]]:
    """Per trial, per step: the action, the frame's digest, and the perceived centres."""
    out = []
    with TrialStore(store_dir) as store:
        for trial in sorted(store.list_trials(), key=lambda t: t.id):
            out.append(
                [
                    (
                        s.action_index,
                        s.frame_sha256,
                        tuple((o.id, o.x_cm, o.y_cm) for o in s.obstacles_before),
                        tuple((o.id, o.x_cm, o.y_cm) for o in s.obstacles_after),
                    )
                    for s in store.steps(trial.id)
                ]
            )
    return out


@pytest.mark.slow
@pytest.mark.timeout(600)  # three evaluations and the oracle's checks, on a busy machine
async def test_two_fast_evaluations_of_a_seed_record_the_same_trials(tmp_path: Path) -> None:
    cfg = EvaluateConfig(
        tasks=("single", "quadruped"),
        methods=("grain", "baseline"),
        trials=1,
        seed=7,
        plots=False,
        fast=True,
    )
    settings = load_settings()
    a = await evaluate(settings, cfg, tmp_path / "a")
    b = await evaluate(settings, cfg, tmp_path / "b")
    assert a.summary() == b.summary()
    # every quadruped trial's placement was first completed by the oracle
    assert a.feasibility == b.feasibility and a.feasibility["quadruped"]["checked"] >= 2
    steps = _steps(tmp_path / "a" / "store")
    assert len(steps) == 4 and all(len(t) >= 2 for t in steps)  # each dug at least once
    assert steps == _steps(tmp_path / "b" / "store")
    assert [o.true_final_distances_cm for o in a.outcomes] == [
        o.true_final_distances_cm for o in b.outcomes
    ]
    # another seed draws other trials
    again = EvaluateConfig(**{**vars(cfg), "seed": 8, "tasks": ("single",)})
    other = await evaluate(settings, again, tmp_path / "c")
    assert _steps(tmp_path / "c" / "store") != steps[:2]
    assert all(o.status == "completed" for o in other.outcomes)


def test_the_wilson_interval_of_a_success_rate() -> None:
    lo, hi = wilson_interval(18, 20)
    assert (round(lo, 3), round(hi, 3)) == (0.699, 0.972)  # the textbook value for 18/20
    assert wilson_interval(0, 10)[0] == 0.0 and 0.25 < wilson_interval(0, 10)[1] < 0.35
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(1 - hi) and hi - lo < 0.2
    assert wilson_interval(0, 0) == (0.0, 1.0)


class _Outcome:
    def __init__(self, success: bool) -> None:
        self.success = success


class _Runner:
    """Completes a draw when its first obstacle starts left of the middle."""

    def __init__(self) -> None:
        from grainctl.trials.tasks import TaskSampling, gantry_workspace

        self.workspace = gantry_workspace([(23.6, 28.7), (35.8, 38.1)], (60.0, 60.0))
        self.sampling = TaskSampling()
        self.requests: list[Any] = []

    async def run(self, req: Any) -> _Outcome:
        self.requests.append(req)
        return _Outcome(req.obstacles[0][1] < 29.7)


async def test_a_draw_the_oracle_cannot_complete_is_drawn_again(tmp_path: Path) -> None:
    from grainctl.trials.evaluate import EvalRequest
    from grainctl.trials.feasible import Feasibility, FeasibilityError, draw_seed

    f = Feasibility(load_settings(), tmp_path)
    runner = _Runner()
    f._runner, f._task = runner, "single"  # type: ignore[assignment]
    f.rejected, f.checked = {"single": 0}, {"single": 0}
    req = EvalRequest(task="single", method="grain", seed=13)
    out = await f.request(req)
    assert out.obstacles[0][1] < 29.7 and out.method == "grain" and out.seed == 13
    assert all(r.method == "oracle" and r.seed == 13 for r in runner.requests)
    assert f.checked["single"] == len(runner.requests) == f.rejected["single"] + 1 >= 2
    firsts = [r.obstacles[0] for r in runner.requests]
    assert len(set(firsts)) == len(firsts)  # each attempt a draw of its own
    assert {draw_seed(11, 0), draw_seed(11, 1), draw_seed(12, 0)} == {11, 11 * 64 + 1, 12}
    f.max_draws = 1
    runner.run = lambda req: _fail()  # type: ignore[method-assign,assignment]
    with pytest.raises(FeasibilityError, match="none of 1 draws"):
        await f.request(req)


async def _fail() -> _Outcome:
    return _Outcome(False)
