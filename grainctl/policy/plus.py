"""grain-plus: the greedy policy scored by what the trial is judged on.

The paper's failure: moving one obstacle pushes an already placed one away, because
Eq. 3 scores each obstacle by its displacement projected on the direction to its
target. A displacement across that direction scores zero however far it goes, and one
that carries an obstacle past its target scores as progress; with several obstacles
the sum lets a gain on one hide the loss of another's place.

grain-plus scores a candidate by the predicted reduction of the total distance to the
targets, and protects obstacles already placed:

    score(a) = sum_k (d_k - d_k(a))  -  penalty * sum_{k placed} max(0, d_k(a) - keep_cm)

with ``d_k = |p_k - s_k|`` now and ``d_k(a) = |p_k - pred_k(a)|`` after ``a``, over every
obstacle with a target. Every centimetre an obstacle is predicted to end farther from
its target costs a centimetre, whichever direction it goes. An obstacle is *placed*
when it lies within the success radius (2.5 cm, the trial's criterion); predicted to
end beyond ``keep_cm`` (2.0 cm: half a centimetre inside the radius, for the model's
error) it costs ``penalty`` (1.0) more per centimetre, so leaving the success disc
counts double: a success lost is what the score should avoid most, since the trial
succeeds only if every obstacle ends inside it. For K = 1 far from the target the score
is Eq. 2's to first order (``d - d(a)`` is the projection for moves small against
``d``).

**Digging on.** One excavation rarely moves an obstacle far upslope of it: the pit has
to grow upslope over several excavations at the same place before its avalanche
reaches the obstacle (the paper's "consecutive excavations at the same location"). A
model of one excavation's outcome rightly predicts a move of millimetres for each, so
the greedy stop (best score at most ``min_progress_cm``) ends trials with obstacles
still far above their targets. Where the greedy would stop, grain-plus digs on for an
obstacle that is *short* (at least the success radius from its target, the target
downhill of it) at the available location closest to its target below it (where the
baseline digs), provided the model predicts that this excavation keeps every placed
obstacle within ``keep_cm`` of its target and takes no other obstacle more than
``harm_cm`` (0.1 cm) farther from its own; among several such, the one of highest
score. The trial's rule (ii) (obstacles still over three excavations) ends digging
that moves nothing. ``dig_on=False`` is the plain greedy stop.
"""

from __future__ import annotations

import math

import numpy as np

from grainctl.policy.base import Decision, DecisionInput, Predictor
from grainctl.policy.greedy import DEFAULT_MIN_PROGRESS_CM, GreedyPolicy

SUCCESS_RADIUS_CM = 2.5


class GrainPlusPolicy(GreedyPolicy):
    """Greedy on the predicted reduction of the summed distance to the targets, with a
    penalty for a placed obstacle predicted to leave its target's success disc."""

    def __init__(
        self,
        predictor: Predictor,
        name: str = "grain-plus",
        min_progress_cm: float = DEFAULT_MIN_PROGRESS_CM,
        success_radius_cm: float = SUCCESS_RADIUS_CM,
        keep_cm: float = 2.0,
        penalty: float = 1.0,
        dig_on: bool = True,
        harm_cm: float = 0.1,
    ) -> None:
        super().__init__(predictor, name, min_progress_cm)
        if not success_radius_cm > 0:
            raise ValueError("success_radius_cm must be > 0")
        if not 0 < keep_cm <= success_radius_cm:
            raise ValueError("keep_cm must be > 0 and at most success_radius_cm")
        if not penalty >= 0:
            raise ValueError("penalty must be >= 0")
        if not harm_cm >= 0:
            raise ValueError("harm_cm must be >= 0")
        self.success_radius_cm = float(success_radius_cm)
        self.keep_cm = float(keep_cm)
        self.penalty = float(penalty)
        self.dig_on = bool(dig_on)
        self.harm_cm = float(harm_cm)

    def _distances(
        self, inp: DecisionInput, preds: dict[int, np.ndarray], ids: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Each obstacle's distance to its target now ``(K,)`` and after each candidate
        ``(K, A)`` (cm)."""
        d_now = np.zeros(len(ids))
        d_after = np.zeros((len(ids), len(inp.candidates)))
        for k, ident in enumerate(ids):
            target = np.asarray(inp.targets[ident], dtype=np.float64)
            d_now[k] = math.dist(inp.positions[ident], inp.targets[ident])
            after = np.asarray(preds[ident], dtype=np.float64) - target  # (A, 2)
            d_after[k] = np.hypot(after[:, 0], after[:, 1])
        return d_now, d_after

    def contributions(
        self, inp: DecisionInput, preds: dict[int, np.ndarray], ids: list[int]
    ) -> np.ndarray:
        d_now, d_after = self._distances(inp, preds, ids)
        out = d_now[:, None] - d_after  # (K, A)
        placed = d_now < self.success_radius_cm
        out[placed] -= self.penalty * np.maximum(d_after[placed] - self.keep_cm, 0.0)
        return out

    def _what(self) -> str:
        return "reduction of the distance to the targets"

    def decide(self, inp: DecisionInput) -> Decision:
        d = super().decide(inp)
        if d.action is not None or not self.dig_on or d.predictions is None:
            return d
        ids = [i for i in inp.targets if i in inp.positions]
        d_now, d_after = self._distances(inp, d.predictions, ids)
        placed = d_now < self.success_radius_cm
        # (A,): no placed obstacle predicted out of keep_cm, no other one farther by harm_cm
        harmless = np.all(
            np.where(
                placed[:, None],
                d_after <= self.keep_cm,
                d_now[:, None] - d_after >= -self.harm_cm,
            ),
            axis=0,
        )
        best: tuple[float, int, int] | None = None  # (score, candidate, obstacle)
        for k, ident in enumerate(ids):
            sv, (tu, tv) = inp.positions[ident][1], inp.targets[ident]
            if placed[k] or tv <= sv:
                continue  # placed, or the target is not downhill of it
            below = [a for a, c in enumerate(inp.candidates) if c.at_cm[1] > sv]
            if not below:
                continue
            a = min(below, key=lambda j: math.dist(inp.candidates[j].at_cm, (tu, tv)))
            if harmless[a] and (best is None or d.scores[a] > best[0]):
                best = (d.scores[a], a, ident)
        if best is None:
            return d
        score, a, ident = best
        cand = inp.candidates[a]
        moves = ", ".join(
            f"obstacle {i} {d_now[k]:.1f} -> {d_after[k, a]:.1f} cm" for k, i in enumerate(ids)
        )
        reason = (
            f"excavate at {cand.index}: dig on for obstacle {ident}, short of its target; no "
            f"excavation is predicted to bring the obstacles closer, and this one to harm "
            f"none (score {score:.2f} cm; predicted distances to the targets: {moves})"
        )
        return Decision(cand, d.scores, d.predictions, reason)
