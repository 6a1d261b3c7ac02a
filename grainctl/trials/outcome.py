"""What a manipulation trial measured: :class:`TrialOutcome` (the runner's answer) and
the same measures recomputed from the store (:func:`outcome_from_store`).

``mae_pred_cm`` compares the prediction for the chosen action with the perceived centre
after it, per obstacle and step; ``mae_final_cm`` the final centres with their last
targets (cm).
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from grainctl.trials.tasks import XY

if TYPE_CHECKING:
    from grainctl.store import StepRecord, TrialStore


@dataclass(frozen=True)
class TrialOutcome:
    trial_id: int
    task: str
    method: str
    status: str  # a grainctl.store.TrialStatus value
    success: bool | None  # only when completed
    steps: int  # excavations
    stop: str | None  # reached, no_action, still, step_cap (completed trials)
    reason: str | None
    targets: tuple[tuple[XY, ...], ...]
    final_cm: tuple[XY | None, ...]  # perceived final centres, per obstacle
    final_distances_cm: tuple[float | None, ...]  # to each obstacle's last target
    mae_pred_cm: float | None  # mean over steps and obstacles (None: no predictions)
    mae_final_cm: float | None  # mean over obstacles
    true_final_distances_cm: tuple[float, ...] | None = None  # simulator
    wall_s: float = 0.0
    sim_s: float | None = None  # the trial's duration in the rig's seconds (simulator)
    phase_s: dict[str, float] = field(default_factory=dict)
    phase_counts: dict[str, int] = field(default_factory=dict)  # how often each phase ran
    step_timing_ms: tuple[dict[str, float], ...] = ()  # per excavation, wall ms by phase
    pred_errors_cm: tuple[float, ...] = ()  # every prediction of a chosen action vs after

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def mean(values: Sequence[float]) -> float | None:
    return float(statistics.fmean(values)) if values else None


def pred_errors(step: StepRecord) -> list[float]:
    """Distances between the chosen action's predictions and the perceived centres after."""
    rec = step.decision
    if step.action_index is None or rec is None:
        return []
    after = {o.id: (o.x_cm, o.y_cm) for o in step.obstacles_after}
    return [math.dist(p, after[i]) for i, p in rec.chosen_predictions().items() if i in after]


def mae_pred_of_steps(steps: Sequence[StepRecord]) -> float | None:
    errs = [e for s in steps for e in pred_errors(s)]
    return mean(errs)


def outcome_from_store(store: TrialStore, trial_id: int) -> dict[str, Any]:
    """The measures of a recorded manipulate trial, recomputed from its steps:
    ``{steps, mae_pred_cm, final_distances_cm, mae_final_cm, success}``."""
    trial = store.get_trial(trial_id)
    steps = store.steps(trial_id)
    targets = trial.targets or []
    final = steps[-1] if steps else None
    rec = final.decision if final is not None else None
    ids = rec.obstacle_ids if rec is not None else None
    dists: list[float | None] = []
    if final is not None and ids is not None:
        seen = {o.id: (o.x_cm, o.y_cm) for o in final.obstacles_before}
        for ident, ts in zip(ids, targets, strict=False):
            p = seen.get(ident)
            dists.append(None if p is None or not ts else math.dist(p, tuple(ts[-1])))
    known = [d for d in dists if d is not None]
    return {
        "steps": sum(1 for s in steps if s.action_index is not None),
        "mae_pred_cm": mae_pred_of_steps(steps),
        "final_distances_cm": dists,
        "mae_final_cm": mean(known),
        "success": trial.success,
    }
