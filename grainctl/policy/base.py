"""What every manipulation policy sees and answers.

All positions are slope coordinates in cm (``u`` across the slope, ``v`` downhill), as
perception reports them; a predictor converts to and from its model's own frame.

A decision takes the current obstacle centres, their targets (those of obstacles
already placed too), the available excavations (the 15 grid locations of the gantry
rig, or the two front legs of the quadruped) and the trial's history, and answers one
excavation or ``None`` (stop: no excavation is expected to bring the obstacles
closer), with the score and, for learned policies, the predicted next centre of every
obstacle for every candidate.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from grainctl.perception import Observation

XY = tuple[float, float]


@dataclass(frozen=True)
class Candidate:
    """One available excavation: ``index`` is the grid location (0-14, row-major as in the
    release) or, on the quadruped, the leg's CAN node id; ``at_cm`` is where it digs."""

    index: int
    at_cm: XY


@dataclass(frozen=True)
class StepSummary:
    """One earlier step of the trial: the excavation and the centres before and after."""

    action: int
    before: dict[int, XY]
    after: dict[int, XY]


def movements(step: StepSummary) -> dict[int, float]:
    """How far each obstacle seen before and after ``step`` moved in it (cm)."""
    return {i: math.dist(p, step.after[i]) for i, p in step.before.items() if i in step.after}


def still(moves: Sequence[dict[int, float]], ids: Iterable[int], still_cm: float, n: int) -> bool:
    """The trial's rule (ii): over the last ``n`` excavations (``moves``, oldest first, each
    obstacle's movement in one), every obstacle of ``ids`` moved at most ``still_cm`` in
    total; False with fewer than ``n``."""
    if len(moves) < n:
        return False
    last = moves[-n:]
    return all(sum(m.get(i, 0.0) for m in last) <= still_cm for i in ids)


@dataclass(frozen=True, eq=False)
class DecisionInput:
    positions: dict[int, XY]  # every tracked obstacle, by id
    # each obstacle's current target, by id: also of obstacles already placed on theirs
    # (a sequential obstacle's p until it is reached, then q)
    targets: dict[int, XY]
    candidates: tuple[Candidate, ...]
    history: tuple[StepSummary, ...] = ()
    obs: Observation | None = None  # the perceived frame, for policies with a model
    # every target of the trial (for sequential tasks, the later ones too), by obstacle id
    all_targets: dict[int, tuple[XY, ...]] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Decision:
    action: Candidate | None  # None: stop
    scores: tuple[float, ...]  # one per candidate, higher is better (empty: not scored)
    # predicted next centre, per obstacle id: (n_candidates, 2) cm, in candidate order
    predictions: dict[int, np.ndarray] | None
    reason: str  # why this action (or why stop), for the record and the dashboard
    # the spread of each prediction, per obstacle id: (n_candidates, 2) cm, one standard
    # deviation across and downhill (a model that gives samples of the outcome)
    spread: dict[int, np.ndarray] | None = None

    def to_json(self) -> dict[str, object]:
        doc: dict[str, object] = {
            "action": None if self.action is None else self.action.index,
            "scores": [float(s) for s in self.scores],
            "predictions": None
            if self.predictions is None
            else {str(k): np.asarray(v).round(3).tolist() for k, v in self.predictions.items()},
            "reason": self.reason,
        }
        if self.spread is not None:
            doc["spread"] = {
                str(k): np.asarray(v).round(3).tolist() for k, v in self.spread.items()
            }
        return doc


class Predictor(Protocol):
    """A dynamics model behind the policy: the next centre of every obstacle of ``obs``
    for every candidate, each obstacle predicted with the others masked (Alg. 2)."""

    name: str

    def predict(
        self, obs: Observation, positions: dict[int, XY], candidates: tuple[Candidate, ...]
    ) -> dict[int, np.ndarray]:
        """-> ``{id: (n_candidates, 2) cm}`` for every obstacle in ``positions``."""
        ...


class Policy(Protocol):
    name: str

    def reset(self, seed: int) -> None:
        """A new trial starts (policies with state forget it; random choices reseeded)."""
        ...

    def decide(self, inp: DecisionInput) -> Decision: ...
