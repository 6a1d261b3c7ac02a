"""grain-plan: excavations chosen for the chance of placing every obstacle, looking ahead.

The paper's Eq. 3 scores progress along each obstacle's direction to its target, so an
obstacle carried past its target, or an already placed one pushed away, can score as
progress. A trial, though, succeeds only when every obstacle ends within the success
radius of its target, and an obstacle never moves uphill: one carried past its target
is lost for good. So the planner scores a state by a value of that kind:

    V(s) = 1                         every obstacle placed (the trial succeeds there)
         = 0                         an obstacle lies past its current target (lost)
         = prod_k g_k  otherwise,    g_k = 1 when placed, else gamma * exp(-r_k / horizon)

with ``r_k`` the distance the obstacle still has to travel (to its current target, then
along its later ones), and chooses the excavation whose outcome has the highest
expected value. An outcome model gives samples of where the obstacles go after each
candidate, jointly (one dig moves several): the members of a model ensemble, or copies
of the simulated world for the evaluation's oracle. With ``depth`` 2 the planner looks
one dig further: for the ``width`` best first digs and each of their outcomes, the best
second dig (or none, when stopping there is worth more), so that a far obstacle can be
brought down by two digs that one alone would not justify. A stop short of success is
a failed trial, so it digs on while some excavation's expected value is above
``min_value``, even one that lowers the value (the best chance left), and stops when
none is: every outcome lost (an obstacle past its target) or ended by the trial's rule
(ii) (three digs that move nothing end it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from grainctl.policy.base import XY, Candidate, Decision, DecisionInput, movements, still
from grainctl.policy.errors import PolicyError

SUCCESS_RADIUS_CM = 2.5


@dataclass(frozen=True)
class PlanState:
    """One possible state of the slope: where the obstacles are, which target each is
    after (an index into its targets), and what the outcome model needs to go on from
    here (``handle``: a world copy, an observation...)."""

    positions: dict[int, XY]
    stages: dict[int, int]
    handle: Any = field(default=None, compare=False)
    # how far each obstacle moved in each of the last excavations, oldest first (rule ii)
    moves: tuple[dict[int, float], ...] = ()
    # as an outcome among its candidate's samples: how likely it is (relative)
    weight: float = 1.0


class Outcomes(Protocol):
    """Where the obstacles may go: for every candidate, samples of the next state
    (positions only; the planner advances the stages)."""

    name: str

    def root(self, inp: DecisionInput, stages: dict[int, int]) -> PlanState:
        """The state a decision starts from (the obstacles of ``inp.targets``)."""
        ...

    def sample(self, state: PlanState, candidates: Sequence[Candidate]) -> list[list[PlanState]]:
        """``[candidate][sample]`` next states (stages as in ``state``), each as likely as
        its ``weight`` says."""
        ...


def expect(states: Sequence[PlanState], values: Sequence[float]) -> float:
    """The expectation of ``values`` over ``states`` by their weights."""
    w = np.array([s.weight for s in states])
    return float(np.dot(w, values) / w.sum())


@dataclass(frozen=True)
class PlanConfig:
    depth: int = 2  # digs looked ahead (1 or 2)
    width: int = 4  # first digs expanded at depth 2, the best by their one-dig value
    branch: int = 5  # outcomes of a first dig expanded at depth 2, evenly spaced among its samples
    success_cm: float = SUCCESS_RADIUS_CM
    gamma: float = 0.9  # an obstacle not yet placed is worth at most this
    horizon_cm: float = 15.0  # the distance over which an obstacle's value falls by 1/e
    min_value: float = 1e-3  # the least expected value worth a dig
    # the trial's rule (ii): it ends when every obstacle moved at most still_cm in total
    # over the last still_steps excavations (grainctl.trials.runner.RunnerOptions)
    still_cm: float = 0.5
    still_steps: int = 3

    def __post_init__(self) -> None:
        if self.depth not in (1, 2):
            raise ValueError("depth must be 1 or 2")
        if self.width < 1:
            raise ValueError("width must be >= 1")
        if self.branch < 1:
            raise ValueError("branch must be >= 1")
        if not self.success_cm > 0:
            raise ValueError("success_cm must be > 0")
        if not 0 < self.gamma < 1:
            raise ValueError("gamma must be in (0, 1)")
        if not self.horizon_cm > 0:
            raise ValueError("horizon_cm must be > 0")
        if not self.min_value >= 0:
            raise ValueError("min_value must be >= 0")
        if not self.still_cm > 0 or self.still_steps < 1:
            raise ValueError("still_cm must be > 0 and still_steps >= 1")


class PlanPolicy:
    """The planner over an :class:`Outcomes` model (see the module docstring)."""

    def __init__(
        self, outcomes: Outcomes, name: str = "grain-plan", config: PlanConfig | None = None
    ) -> None:
        self.outcomes = outcomes
        self.name = name
        self.config = config or PlanConfig()
        self._targets: dict[int, tuple[XY, ...]] = {}

    def reset(self, seed: int) -> None:
        """Stateless between decisions."""

    # --- states and their value ------------------------------------------------------

    def child(self, parent: PlanState, state: PlanState) -> PlanState:
        """An outcome ``state`` of a dig from ``parent``: each obstacle within the success
        radius of a target that is not its last goes on to the next (as the trial runner
        does), and the dig's movements are kept for rule (ii)."""
        stages = dict(parent.stages)
        for ident, p in state.positions.items():
            ts = self._targets.get(ident)
            if not ts:
                continue
            while (
                stages[ident] < len(ts) - 1
                and math.dist(p, ts[stages[ident]]) < self.config.success_cm
            ):
                stages[ident] += 1
        moved = {
            i: math.dist(parent.positions[i], p)
            for i, p in state.positions.items()
            if i in parent.positions
        }
        moves = (*parent.moves, moved)[-self.config.still_steps :]
        return replace(state, stages=stages, moves=moves)

    def value(self, state: PlanState) -> float:
        """V(s) of the module docstring; 0 also where rule (ii) ends the trial short of
        success."""
        c = self.config
        placed = self._placed(state)
        if all(placed):
            return 1.0
        if self._still(state):
            return 0.0
        v = 1.0
        for (ident, ts), done in zip(self._targets.items(), placed, strict=True):
            p = state.positions.get(ident)
            if done or p is None:
                continue
            j = state.stages[ident]
            t = ts[j]
            if p[1] > t[1] + c.success_cm:
                return 0.0  # carried past its target: obstacles do not move uphill
            rest = math.dist(p, t) + sum(math.dist(ts[i], ts[i + 1]) for i in range(j, len(ts) - 1))
            v *= c.gamma * math.exp(-rest / c.horizon_cm)
        return v

    def _placed(self, state: PlanState) -> list[bool]:
        out = []
        for ident, ts in self._targets.items():
            p = state.positions.get(ident)
            out.append(
                p is not None
                and state.stages[ident] == len(ts) - 1
                and math.dist(p, ts[-1]) < self.config.success_cm
            )
        return out

    def _still(self, state: PlanState) -> bool:
        """Rule (ii): every obstacle moved at most ``still_cm`` in total over the last
        ``still_steps`` excavations."""
        c = self.config
        return still(state.moves, self._targets, c.still_cm, c.still_steps)

    # --- deciding --------------------------------------------------------------------

    def decide(self, inp: DecisionInput) -> Decision:
        ids = [i for i in inp.targets if i in inp.positions]
        if not inp.candidates:
            return Decision(None, (), None, "no excavation is available")
        if not ids:
            return Decision(None, (), None, "no tracked obstacle has a target")
        self._targets = {}
        stages = {}
        for ident in ids:
            ts = tuple(inp.all_targets.get(ident) or (inp.targets[ident],))
            if inp.targets[ident] not in ts:
                raise PolicyError(f"obstacle {ident}'s target is not among its targets")
            self._targets[ident] = ts
            stages[ident] = ts.index(inp.targets[ident])
        root = replace(self.outcomes.root(inp, stages), moves=self._history_moves(inp))
        now = self.value(root)
        cands = tuple(inp.candidates)
        first = [[self.child(root, s) for s in row] for row in self.outcomes.sample(root, cands)]
        q1 = np.array([expect(row, [self.value(s) for s in row]) for row in first])  # (A,)
        q = q1.copy()
        if self.config.depth >= 2:
            for a in np.argsort(-q1, kind="stable")[: self.config.width]:
                picks = self._branch(first[a])
                q[a] = expect(picks, [self._best_after(s, cands) for s in picks])
        best = int(np.argmax(q))
        predictions = {
            i: np.array(
                [[expect(row, [s.positions[i][k] for s in row]) for k in (0, 1)] for row in first]
            )
            for i in ids
        }
        spread = {i: _spread(first, i, predictions[i]) for i in ids}
        scores = tuple(float(x) for x in q)
        cand = cands[best]
        what = f"expected value {q[best]:.3f} against {now:.3f} now"
        if q[best] <= self.config.min_value:
            return Decision(
                None,
                scores,
                predictions,
                f"stop: no excavation is expected to leave a chance of placing every "
                f"obstacle ({what}, best at {cand.index}; {self.outcomes.name})",
                spread,
            )
        row = first[best]
        placed = expect(row, [sum(self._placed(s)) for s in row])
        lost = expect(row, [self.value(s) <= 0.0 for s in row])
        reason = (
            f"excavate at {cand.index}: {what} (after it: {placed:.1f} placed, "
            f"{100 * lost:.0f} % lost; depth {self.config.depth}; {self.outcomes.name})"
        )
        return Decision(cand, scores, predictions, reason, spread)

    def _branch(self, outcomes: list[PlanState]) -> list[PlanState]:
        """At most ``branch`` of a dig's sampled outcomes, evenly spaced (in the model's
        order: members by level, so that each keeps a spread)."""
        n = len(outcomes)
        if n <= self.config.branch:
            return outcomes
        picks = np.linspace(0, n - 1, self.config.branch).round().astype(int)
        return [outcomes[i] for i in picks]

    def _best_after(self, state: PlanState, cands: tuple[Candidate, ...]) -> float:
        """max(V(s), the best second dig's expected value) from ``state``."""
        v = self.value(state)
        if v >= 1.0 or v <= 0.0:
            return v
        second = self.outcomes.sample(state, cands)
        best = max(expect(row, [self.value(self.child(state, s)) for s in row]) for row in second)
        return max(v, best)

    def _history_moves(self, inp: DecisionInput) -> tuple[dict[int, float], ...]:
        """The movements of the trial's last excavations (perceived)."""
        return tuple(movements(s) for s in inp.history[-self.config.still_steps :])


def _spread(first: list[list[PlanState]], ident: int, mean: np.ndarray) -> np.ndarray:
    """``(A, 2)`` cm: the weighted standard deviation of obstacle ``ident``'s sampled
    outcomes of each candidate, across and downhill, about their expectation ``mean``."""
    return np.array(
        [
            [
                math.sqrt(max(expect(row, [(s.positions[ident][k] - m[k]) ** 2 for s in row]), 0))
                for k in (0, 1)
            ]
            for row, m in zip(first, mean, strict=True)
        ]
    )


class ModelOutcomes:
    """Outcomes from a learned model: each ensemble member's quantile levels are its joint
    samples (``predictor.predict_samples``), weighted by ``predictor.sample_weights``. A
    second dig is predicted from the same observation with the obstacles at their
    predicted positions (the model's position input; the frame is not re-imagined)."""

    def __init__(self, predictor: Any, median: bool = False) -> None:
        self.predictor = predictor
        # one outcome a candidate, the model's median (the members' mean): an ablation
        self.median = median
        self.name = f"model {getattr(predictor, 'name', 'predictor')}" + (
            " (median)" if median else ""
        )

    def root(self, inp: DecisionInput, stages: dict[int, int]) -> PlanState:
        if inp.obs is None:
            raise PolicyError("grain-plan needs the observation (obs) to predict")
        return PlanState({i: inp.positions[i] for i in stages}, stages, inp.obs)

    def sample(self, state: PlanState, candidates: Sequence[Candidate]) -> list[list[PlanState]]:
        args = (state.handle, dict(state.positions), tuple(candidates))
        if self.median:
            preds = {i: p[:, None] for i, p in self.predictor.predict(*args).items()}
        else:
            preds = self.predictor.predict_samples(*args)
        ids = list(state.positions)
        missing = [i for i in ids if i not in preds]
        if missing:
            raise PolicyError(f"the predictor gave no prediction for obstacles {missing}")
        n = min(preds[i].shape[1] for i in ids)
        weights = np.ones(n)
        if not self.median and hasattr(self.predictor, "sample_weights"):
            weights = self.predictor.sample_weights()
        if len(weights) != n:
            raise PolicyError(f"the predictor gave {n} samples but {len(weights)} weights")
        return [
            [
                PlanState(
                    {i: (float(preds[i][a, s, 0]), float(preds[i][a, s, 1])) for i in ids},
                    state.stages,
                    state.handle,
                    weight=float(weights[s]),
                )
                for s in range(n)
            ]
            for a in range(len(candidates))
        ]
