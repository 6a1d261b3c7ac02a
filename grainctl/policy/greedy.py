"""The paper's greedy policy (GRAIN, Eq. 2 and 3), and its vector-action ablation.

For every candidate ``a`` the predictor gives each obstacle's next centre
``F(x, Δx, I(a))`` (each obstacle predicted with the others masked, Alg. 2, all in one
model call). The score is the predicted progress along the direction to the target,
summed over the obstacles that have one:

    score(a) = sum_k  e_k . (pred_k(a) - s_k),   e_k = (p_k - s_k) / |p_k - s_k|

(Eq. 2 for K = 1, Eq. 3 for K > 1), and the policy picks the argmax. As in the paper
the sum runs over every obstacle with a target, also those already within the success
radius: their ``e_k`` still points at the target, so an excavation that pushes such an
obstacle past its target scores as progress; an obstacle exactly on its target
(``|p_k - s_k|`` below 1 micrometre) has no direction and contributes nothing.

Stop (the paper's termination rule (i), "none of the excavation actions can take
obstacles closer to their targets"): when the best score is at most
``min_progress_cm``, default 0.1 cm, which is a tenth of the per-excavation resolution
of the trained models (a displacement MAE of about 1 cm) and only keeps the policy
from digging for predicted gains that are rounding noise. 0 is the paper's literal
rule.

The ``vector`` method is this same class with a vector-action model's predictor.
"""

from __future__ import annotations

import logging

import numpy as np

from grainctl.policy.base import XY, Decision, DecisionInput, Predictor
from grainctl.policy.errors import PolicyError

logger = logging.getLogger(__name__)

DEFAULT_MIN_PROGRESS_CM = 0.1
_NO_DIRECTION_CM = 1e-4


def unit_towards(frm: XY, to: XY) -> np.ndarray:
    """``(2,)`` unit vector from ``frm`` to ``to``; zero when they coincide."""
    d = np.subtract(to, frm, dtype=np.float64)
    n = float(np.hypot(d[0], d[1]))
    return d / n if n > _NO_DIRECTION_CM else np.zeros(2)


class GreedyPolicy:
    """Eq. 2 / 3 over a :class:`Predictor`: one-step greedy progress toward the targets."""

    def __init__(
        self,
        predictor: Predictor,
        name: str = "grain",
        min_progress_cm: float = DEFAULT_MIN_PROGRESS_CM,
    ) -> None:
        if not min_progress_cm >= 0:
            raise ValueError("min_progress_cm must be >= 0")
        self.predictor = predictor
        self.name = name
        self.min_progress_cm = float(min_progress_cm)

    def reset(self, seed: int) -> None:
        """Stateless: nothing to forget."""

    # --- scoring (the hook subclasses change) --------------------------------------------

    def contributions(
        self, inp: DecisionInput, preds: dict[int, np.ndarray], ids: list[int]
    ) -> np.ndarray:
        """``(K, A)`` each obstacle's share of every candidate's score (cm)."""
        out = np.zeros((len(ids), len(inp.candidates)))
        for k, ident in enumerate(ids):
            s = inp.positions[ident]
            e = unit_towards(s, inp.targets[ident])
            out[k] = (np.asarray(preds[ident], dtype=np.float64) - np.asarray(s)) @ e
        return out

    def _what(self) -> str:
        return "progress toward the targets"

    # --- deciding --------------------------------------------------------------------------

    def decide(self, inp: DecisionInput) -> Decision:
        ids = [i for i in inp.targets if i in inp.positions]
        if not inp.candidates:
            return Decision(None, (), None, "no excavation is available")
        if not ids:
            return Decision(None, (), None, "no tracked obstacle has a target")
        if inp.obs is None:
            raise PolicyError(f"the {self.name} policy needs the observation (obs) to predict")
        preds = self.predictor.predict(inp.obs, dict(inp.positions), inp.candidates)
        missing = [i for i in inp.positions if i not in preds]
        if missing:
            raise PolicyError(f"the predictor gave no prediction for obstacles {missing}")
        parts = self.contributions(inp, preds, ids)  # (K, A)
        scores = parts.sum(axis=0)  # (A,)
        best = int(np.argmax(scores))
        predictions = {i: np.asarray(p, dtype=np.float64) for i, p in preds.items()}
        score_t = tuple(float(s) for s in scores)
        cand = inp.candidates[best]
        detail = ", ".join(f"obstacle {i} {parts[k, best]:+.2f}" for k, i in enumerate(ids))
        if scores[best] <= self.min_progress_cm:
            reason = (
                f"stop: no excavation is predicted to bring the obstacles closer (best "
                f"{self._what()} {scores[best]:.2f} cm at {cand.index} <= "
                f"{self.min_progress_cm:g} cm: {detail})"
            )
            return Decision(None, score_t, predictions, reason)
        reason = (
            f"excavate at {cand.index}: predicted {self._what()} {scores[best]:.2f} cm ({detail})"
        )
        return Decision(cand, score_t, predictions, reason)
