"""Manipulation policies: which excavation next, given the obstacles and their targets.

Methods (:data:`METHODS`, registered in :mod:`grainctl.policy.methods`, built by
:func:`make_policy`):

- ``grain``: the paper's greedy policy (Eq. 2 / 3) over an image-action model;
- ``vector``: the same over the vector-action ablation model;
- ``baseline``: the paper's non-learning strategy (no model);
- ``grain-plus``: greedy on the predicted reduction of the summed distance to the
  targets, protecting obstacles already placed (:mod:`grainctl.policy.plus`);
- ``grain-plan``: the excavation with the best expected chance of placing every
  obstacle, two digs ahead, over the image-action model's ensemble
  (:mod:`grainctl.policy.plan`).

The learned ones take a :class:`~grainctl.policy.predictor.ModelPredictor` (a checkpoint
and the calibration); it is imported on first use, so that the interface costs no torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from grainctl.policy.base import (
    XY,
    Candidate,
    Decision,
    DecisionInput,
    Policy,
    Predictor,
    StepSummary,
)
from grainctl.policy.baseline import BaselinePolicy
from grainctl.policy.errors import PolicyError
from grainctl.policy.greedy import GreedyPolicy
from grainctl.policy.methods import METHOD_MODEL, METHODS, MODEL_ACTION_INPUT
from grainctl.policy.plan import ModelOutcomes, PlanConfig, PlanPolicy
from grainctl.policy.plus import GrainPlusPolicy

if TYPE_CHECKING:
    from grainctl.policy.predictor import ModelPredictor


def make_policy(
    method: str,
    predictor: Predictor | None = None,
    *,
    plan: PlanConfig | None = None,
    plan_median: bool = False,
) -> Policy:
    """The policy of ``method``; raises ValueError naming an unknown method, or a learned
    one without a predictor or with a model of the wrong action input. ``plan`` and
    ``plan_median`` set ``grain-plan``'s planner and outcomes (the evaluation's ablations)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, not {method!r}")
    if method == "baseline":
        return BaselinePolicy()
    if predictor is None:
        raise ValueError(f"method {method!r} needs a predictor (a dynamics model checkpoint)")
    want = MODEL_ACTION_INPUT[method]
    got = getattr(predictor, "action_input", want)
    if got != want:
        raise ValueError(
            f"method {method!r} needs a model with {want} actions, "
            f"predictor {predictor.name!r} has {got} actions"
        )
    if method == "grain-plus":
        return GrainPlusPolicy(predictor)
    if method == "grain-plan":
        outcomes = ModelOutcomes(predictor, median=plan_median)
        return PlanPolicy(outcomes, name=method, config=plan)
    return GreedyPolicy(predictor, name=method)


def __getattr__(name: str) -> Any:
    if name == "ModelPredictor":
        from grainctl.policy.predictor import ModelPredictor

        return ModelPredictor
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "METHODS",
    "METHOD_MODEL",
    "MODEL_ACTION_INPUT",
    "XY",
    "BaselinePolicy",
    "Candidate",
    "Decision",
    "DecisionInput",
    "GrainPlusPolicy",
    "GreedyPolicy",
    "ModelOutcomes",
    "ModelPredictor",
    "PlanPolicy",
    "Policy",
    "PolicyError",
    "Predictor",
    "StepSummary",
    "make_policy",
]
