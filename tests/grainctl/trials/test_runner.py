"""The trial runner on the simulated rig, through the real drivers, with simple policies."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.faults import GantryFault, LegAxisError
from firmware_protocol import cansimple as cs
from grainctl.config import Settings, parse_settings
from grainctl.errors import TrialError
from grainctl.policy.base import Decision, DecisionInput
from grainctl.requests import TrialRequest
from grainctl.rig import Rig
from grainctl.store import TrialStatus, TrialStore
from grainctl.trials.calibrate import calibrate_on_rig
from grainctl.trials.outcome import TrialOutcome, outcome_from_store
from grainctl.trials.profiles import quadruped_settings
from grainctl.trials.runner import TrialRunner
from tests.sim_pool import shared_sim

# Fast simulated rig, as in the collection's tests: time runs 100x, the gantry at its
# fastest feed, the legs' encoder deadline relaxed for a busy 2-core machine.
SIM: dict[str, Any] = {
    "sim": {"speedup": 100.0},
    "gantry": {"feed_mm_min": 6000.0},
    "legs": {"encoder_timeout_s": 0.3},
}


def _settings(*, quadruped: bool = False, in_process: bool = False) -> Settings:
    """The fast simulated rig, reached in the module's shared simulator process;
    ``in_process``: its emulators in this interpreter (a test that injects a fault)."""
    settings = parse_settings({**SIM, "rig": {"backend": "sim-in-process"}} if in_process else SIM)
    if quadruped:
        settings = quadruped_settings(settings)
    return settings if in_process else shared_sim(settings)


@dataclass
class Ran:
    out: TrialOutcome
    store_dir: Path
    calib: Any
    estopped: bool
    runner: TrialRunner


MakeRunner = Callable[[Rig, TrialStore, Any], TrialRunner]


async def _run_trial(
    tmp: Path,
    make: MakeRunner,
    request: TrialRequest,
    settings: Settings | None = None,
) -> Ran:
    """Open the rig, calibrate, run ``request`` with ``make(rig, store, calib)``."""
    async with Rig(settings or _settings()) as rig:
        calib = await calibrate_on_rig(rig)
        store_dir = tmp / "store"
        with TrialStore(store_dir) as store:
            runner = make(rig, store, calib)
            out = await runner.run(request)
        estopped = rig.legs is not None and rig.legs.estopped
    return Ran(out, store_dir, calib, estopped, runner)


class RestPoint:
    """Dig where the first pursued obstacle would come to rest on its target (4 cm above
    the leg); predicts every obstacle 1 cm downhill of where it is, for every candidate."""

    name = "rest-point"

    def __init__(self) -> None:
        self.seen: list[DecisionInput] = []

    def reset(self, seed: int) -> None:
        self.seen = []

    def decide(self, inp: DecisionInput) -> Decision:
        self.seen.append(inp)
        ident, (tu, tv) = next(iter(inp.targets.items()))
        v = inp.positions[ident][1]
        if v >= tv:
            return Decision(None, (), None, "past its target")
        want = (tu, tv + 4.0)
        d = [math.dist(c.at_cm, want) for c in inp.candidates]
        i = int(np.argmin(d))
        preds = {
            k: np.array([[p[0], p[1] + 1.0]] * len(inp.candidates))
            for k, p in inp.positions.items()
        }
        return Decision(inp.candidates[i], tuple(-x for x in d), preds, "rest point")


class Always:
    """Always digs candidate ``index``; keeps what it was asked."""

    name = "always"

    def __init__(self, index: int) -> None:
        self.index = index
        self.seen: list[DecisionInput] = []

    def reset(self, seed: int) -> None:
        pass

    def decide(self, inp: DecisionInput) -> Decision:
        self.seen.append(inp)
        cand = next(c for c in inp.candidates if c.index == self.index)
        return Decision(cand, (), None, "always")


async def test_a_trial_records_every_step_with_its_predictions(tmp_path: Path) -> None:
    policy = RestPoint()
    events: list[tuple[int, bool]] = []

    def make(rig: Rig, store: TrialStore, calib: Any) -> TrialRunner:
        events.clear()

        def hook(trial: Any, step: Any, decision: Any, obs: Any) -> None:
            # the step is committed before the hook runs (and before the next motion)
            assert store.steps(trial.id)[-1].index == step.index
            events.append((step.index, decision is None))

        return TrialRunner(rig, store, calib, policy, on_step=hook)

    req = TrialRequest(
        task="single",
        method="baseline",
        obstacles=[("hemisphere", 29.7, 22.0)],
        targets=[[(29.7, 30.0)]],
        seed=3,
        max_steps=6,
    )
    ran = await _run_trial(tmp_path, make, req)
    out = ran.out
    assert out.status == "completed" and out.stop in ("reached", "no_action", "still")
    assert 1 <= out.steps <= 6
    with TrialStore(ran.store_dir) as store:
        trial = store.get_trial(out.trial_id)
        assert trial.kind == "manipulate" and trial.method == "baseline"
        assert trial.task == "single" and trial.seed == 3
        assert trial.targets == [[[29.7, 30.0]]]
        assert trial.config["manipulate"]["request"]["max_steps"] == 6
        assert trial.success is out.success
        steps = store.steps(out.trial_id)
        assert len(steps) == out.steps + 1  # the excavations, then the final frame
        assert [s.action_index is None for s in steps] == [False] * out.steps + [True]
        assert steps[-1].predictions["decision"]["reason"].startswith("stop: ")
        grid = ran.calib.grid_gantry_mm()
        for s in steps[:-1]:
            assert s.action_pos_mm == pytest.approx(tuple(grid[s.action_index]))
            doc = s.predictions
            assert doc["decision"]["action"] == s.action_index
            assert len(doc["decision"]["scores"]) == 15 and len(doc["candidates"]) == 15
            (ident,) = doc["obstacle_ids"]
            rows = doc["decision"]["predictions"][str(ident)]
            assert len(rows) == 15
            before = s.obstacles_before[0]
            assert rows[doc["chosen"]] == pytest.approx([before.x_cm, before.y_cm + 1.0], abs=1e-3)
            assert s.ground_truth["before"] and s.ground_truth["after"]
            assert store.load_frame(s).shape == (480, 640)
        # the obstacle went downhill toward its target
        first, last = steps[0].ground_truth["before"][0], steps[-1].ground_truth["before"][0]
        assert last["v_cm"] > first["v_cm"] + 1.0
        # perceived and true final distances agree; success is the 2.5 cm rule
        (d,) = out.final_distances_cm
        assert d is not None and out.true_final_distances_cm is not None
        assert abs(d - out.true_final_distances_cm[0]) < 0.5
        assert out.success == (d < 2.5)
        # the measures can be recomputed from the store
        again = outcome_from_store(store, out.trial_id)
        assert again["steps"] == out.steps
        assert again["mae_pred_cm"] == pytest.approx(out.mae_pred_cm)
        assert again["final_distances_cm"][0] == pytest.approx(d)
        assert store.check_integrity().ok
    assert events == [(i, i == out.steps) for i in range(out.steps + 1)]
    assert len(policy.seen) >= out.steps
    (ident,) = policy.seen[0].positions
    assert policy.seen[0].all_targets == {ident: ((29.7, 30.0),)}


async def test_rule_ii_stops_when_nothing_moves(tmp_path: Path) -> None:
    # the dig far across and below the obstacle moves nothing
    req = TrialRequest(
        obstacles=[("hemisphere", 12.0, 12.0)],
        targets=[[(25.0, 33.0)]],
        method="baseline",
        max_steps=10,
    )
    ran = await _run_trial(
        tmp_path, lambda rig, store, calib: TrialRunner(rig, store, calib, Always(14)), req
    )
    out = ran.out
    assert out.status == "completed" and out.stop == "still" and out.steps == 3
    assert out.success is False
    with TrialStore(ran.store_dir) as store:
        final = store.steps(out.trial_id)[-1]
    assert final.predictions["decision"]["reason"] == (
        "stop: the obstacles moved at most 0.5 cm in total over the last 3 excavations"
    )


async def test_the_policy_sees_the_targets_of_placed_obstacles_too(tmp_path: Path) -> None:
    # obstacle A starts on its target, B far from its own: the trial is not reached, and
    # the policy is asked with both targets, so that it can keep A placed
    policy = Always(14)
    on_target, far = (26.0, 31.0), (34.0, 37.0)
    req = TrialRequest(
        task="multi",
        method="baseline",
        obstacles=[("hemisphere", *on_target), ("hemisphere", 34.0, 20.0)],
        targets=[[on_target], [far]],
        max_steps=1,
    )
    ran = await _run_trial(
        tmp_path, lambda rig, store, calib: TrialRunner(rig, store, calib, policy), req
    )
    assert ran.out.status == "completed" and ran.out.stop == "step_cap"
    inp = policy.seen[0]
    assert sorted(inp.targets.values()) == [on_target, far]
    placed = next(i for i, t in inp.targets.items() if t == on_target)
    assert math.dist(inp.positions[placed], on_target) < 2.5
    with TrialStore(ran.store_dir) as store:
        (step, final) = store.steps(ran.out.trial_id)
    assert sorted(map(tuple, step.predictions["targets"].values())) == [on_target, far]
    assert final.predictions["decision"]["reason"] == "stop: the trial's cap of 1 excavation"


class Stops:
    """Stops at once, with its scores and a reason."""

    name = "stops"

    def reset(self, seed: int) -> None:
        pass

    def decide(self, inp: DecisionInput) -> Decision:
        scores = tuple(-0.5 for _ in inp.candidates)
        return Decision(None, scores, None, "stop: nothing is predicted to help")


async def test_the_policy_s_stop_is_recorded_with_its_reason(tmp_path: Path) -> None:
    req = TrialRequest(
        obstacles=[("hemisphere", 29.7, 22.0)], targets=[[(29.7, 30.0)]], method="baseline"
    )
    ran = await _run_trial(
        tmp_path, lambda rig, store, calib: TrialRunner(rig, store, calib, Stops()), req
    )
    assert ran.out.status == "completed" and ran.out.stop == "no_action" and ran.out.steps == 0
    with TrialStore(ran.store_dir) as store:
        (final,) = store.steps(ran.out.trial_id)
    doc = final.predictions
    assert final.action_index is None and doc["stop"] == "no_action" and "chosen" not in doc
    assert doc["decision"]["action"] is None
    assert doc["decision"]["reason"] == "stop: nothing is predicted to help"
    assert doc["decision"]["scores"] == [-0.5] * 15 and len(doc["candidates"]) == 15
    assert list(doc["targets"].values()) == [[29.7, 30.0]]


async def test_sequential_target_switches_to_q(tmp_path: Path) -> None:
    policy = RestPoint()
    p, q = (29.7, 29.0), (29.7, 34.0)
    req = TrialRequest(
        task="sequential",
        method="baseline",
        obstacles=[("hemisphere", 29.7, 19.0)],
        targets=[[p, q]],
        max_steps=8,
        seed=5,
    )
    ran = await _run_trial(
        tmp_path, lambda rig, store, calib: TrialRunner(rig, store, calib, policy), req
    )
    assert ran.out.status == "completed"
    with TrialStore(ran.store_dir) as store:
        steps = store.steps(ran.out.trial_id)
    pursued = [next(iter(inp.targets.values())) for inp in policy.seen]
    assert pursued[0] == p
    assert q in pursued  # once p was reached, q is pursued
    k = pursued.index(q)
    assert all(t == q for t in pursued[k:])
    stages = [s.predictions["stage"] for s in steps]
    assert stages[0] == [0] and stages[-1] == [1]
    # the switch happened where the obstacle came within 2.5 cm of p
    (pos,) = steps[k].predictions["positions"].values()
    assert math.dist(pos, p) < 2.5


async def test_a_fault_mid_trial_ends_it_fault_with_its_steps(tmp_path: Path) -> None:
    def make(rig: Rig, store: TrialStore, calib: Any) -> TrialRunner:
        assert rig.sim is not None and rig.sim.odrive is not None
        sim = rig.sim

        def inject(trial: Any, step: Any, decision: Any, obs: Any) -> None:
            if step.index == 0:
                sim.odrive.set_axis_error(0, cs.AxisError.MOTOR_FAILED)  # type: ignore[union-attr]

        return TrialRunner(rig, store, calib, Always(2), on_step=inject)

    req = TrialRequest(
        obstacles=[("hemisphere", 29.7, 15.0)],
        targets=[[(29.7, 30.0)]],
        method="baseline",
        max_steps=6,
    )
    ran = await _run_trial(tmp_path, make, req, _settings(in_process=True))
    out = ran.out
    assert out.status == "fault" and out.success is None
    assert out.reason is not None and "MOTOR_FAILED" in out.reason
    assert out.reason.startswith(LegAxisError.__name__)
    with TrialStore(ran.store_dir) as store:
        trial = store.get_trial(out.trial_id)
        assert trial.status == TrialStatus.FAULT and "MOTOR_FAILED" in (trial.reason or "")
        assert trial.n_steps == 1 == out.steps  # the step before the fault is kept
        assert store.steps(out.trial_id)[0].action_index == 2
        assert store.check_integrity().ok
    assert ran.estopped  # everything was stopped


async def test_a_trial_records_the_first_fault_not_what_stopping_made_fail(
    tmp_path: Path,
) -> None:
    """A leg fault latched while the gantry moves stops everything, and the stop makes the
    move fail too; that failure can reach the trial first. The trial records the leg's
    fault, the cause."""

    def make(rig: Rig, store: TrialStore, calib: Any) -> TrialRunner:
        gantry = rig.gantry
        assert gantry is not None
        move_to = gantry.move_to
        armed: list[bool] = []
        runner: TrialRunner

        async def failing_move_to(x: float, y: float) -> None:
            if armed:  # the fault comes mid-move: latched first, then the move is stopped
                runner.faults(LegAxisError("leg0", int(cs.AxisError.MOTOR_FAILED), "MOTOR_FAILED"))
                raise GantryFault(gantry.device, "move interrupted by stop()")
            await move_to(x, y)

        def arm(trial: Any, step: Any, decision: Any, obs: Any) -> None:
            armed.append(True)

        gantry.move_to = failing_move_to  # type: ignore[method-assign]
        runner = TrialRunner(rig, store, calib, RestPoint(), on_step=arm)
        return runner

    req = TrialRequest(
        obstacles=[("hemisphere", 29.7, 15.0)],
        targets=[[(29.7, 35.0)]],
        method="baseline",
        max_steps=6,
    )
    out = (await _run_trial(tmp_path, make, req)).out
    assert out.status == "fault"
    assert out.reason is not None and out.reason.startswith(LegAxisError.__name__), out.reason
    assert "MOTOR_FAILED" in out.reason and "interrupted" not in out.reason


async def test_cancel_ends_the_trial_aborted(tmp_path: Path) -> None:
    store_dir = tmp_path / "store"
    async with Rig(_settings()) as rig:
        calib = await calibrate_on_rig(rig)
        tasks: list[asyncio.Task[Any]] = []

        def stop(trial: Any, step: Any, decision: Any, obs: Any) -> None:
            if step.index == 1:
                tasks[0].cancel()

        with TrialStore(store_dir) as store:
            runner = TrialRunner(rig, store, calib, Always(7), on_step=stop)
            req = TrialRequest(
                obstacles=[("hemisphere", 29.7, 15.0)], targets=[[(29.7, 30.0)]], method="grain"
            )
            tasks.append(asyncio.ensure_future(runner.run(req)))
            with contextlib.suppress(asyncio.CancelledError):
                await tasks[0]
            (trial,) = store.list_trials()
            assert tasks[0].cancelled()
            assert trial.status == TrialStatus.ABORTED and trial.n_steps == 2
            # a request outside the workspace, or for the other rig, records nothing
            with pytest.raises(ValueError, match=r"targets\[0\]\[0\]"):
                await runner.run(TrialRequest(targets=[[(29.7, 45.0)]], method="grain"))
            with pytest.raises(TrialError, match="quadruped"):
                await runner.run(TrialRequest(task="quadruped", method="grain"))
            assert store.count_trials() == 1


class LegUnder:
    """Quadruped: the leg across the slope nearest the first pursued target."""

    name = "leg-under"

    def reset(self, seed: int) -> None:
        pass

    def decide(self, inp: DecisionInput) -> Decision:
        ident, (tu, tv) = next(iter(inp.targets.items()))
        if inp.positions[ident][1] >= tv:
            return Decision(None, (), None, "past its target")
        d = [abs(c.at_cm[0] - tu) for c in inp.candidates]
        return Decision(inp.candidates[int(np.argmin(d))], tuple(-x for x in d), None, "under")


async def test_a_quadruped_trial_runs_end_to_end(tmp_path: Path) -> None:
    def make(rig: Rig, store: TrialStore, calib: Any) -> TrialRunner:
        assert rig.gantry is None and rig.legs is not None
        assert sorted(leg.node_id for leg in rig.legs.legs) == [0, 1]  # one CAN bus
        return TrialRunner(rig, store, calib, LegUnder())

    req = TrialRequest(task="quadruped", method="baseline", seed=2, max_steps=6)
    ran = await _run_trial(tmp_path, make, req, _settings(quadruped=True))
    out = ran.out
    assert [c.index for c in ran.runner.candidates] == [0, 1]
    assert out.status == "completed" and out.steps >= 1
    with TrialStore(ran.store_dir) as store:
        steps = store.steps(out.trial_id)
        assert len(steps) == out.steps + 1
        assert {s.action_index for s in steps[:-1]} <= {0, 1}
        assert all(s.action_pos_mm is None for s in steps)
        # every obstacle is seen in every frame: the legs are blanked out, not detected
        assert all(len(s.obstacles_before) == 3 for s in steps)
        before = steps[0].ground_truth["before"]
        after = steps[-1].ground_truth["before"]
        assert max(b["v_cm"] - a["v_cm"] for a, b in zip(before, after, strict=True)) > 1.0
        assert store.get_trial(out.trial_id).config["manipulate"]["mode"] == "quadruped"
