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
``d``). The stop rule is the greedy one: stop when the best score is at most
``min_progress_cm``.

A lookahead would need the images after an imagined excavation, which the model does
not predict; the placed-obstacle penalty is its one-step stand-in.
"""

from __future__ import annotations

import numpy as np

from grainctl.policy.base import DecisionInput, Predictor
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
    ) -> None:
        super().__init__(predictor, name, min_progress_cm)
        if not success_radius_cm > 0:
            raise ValueError("success_radius_cm must be > 0")
        if not 0 < keep_cm <= success_radius_cm:
            raise ValueError("keep_cm must be > 0 and at most success_radius_cm")
        if not penalty >= 0:
            raise ValueError("penalty must be >= 0")
        self.success_radius_cm = float(success_radius_cm)
        self.keep_cm = float(keep_cm)
        self.penalty = float(penalty)

    def contributions(
        self, inp: DecisionInput, preds: dict[int, np.ndarray], ids: list[int]
    ) -> np.ndarray:
        out = np.zeros((len(ids), len(inp.candidates)))
        for k, ident in enumerate(ids):
            target = np.asarray(inp.targets[ident], dtype=np.float64)
            d_now = float(np.hypot(*(target - np.asarray(inp.positions[ident]))))
            after = np.asarray(preds[ident], dtype=np.float64) - target  # (A, 2)
            d_after = np.hypot(after[:, 0], after[:, 1])  # (A,)
            out[k] = d_now - d_after
            if d_now < self.success_radius_cm:
                out[k] -= self.penalty * np.maximum(d_after - self.keep_cm, 0.0)
        return out

    def _what(self) -> str:
        return "reduction of the distance to the targets"
