"""The registry of methods: every method a trial may name, its label in the
evaluation's tables and the model it takes. Standard library only, so that a request's
validation, the CLI and the dashboard's checks cost no model code.

A learned method takes a shipped model of a ``model`` kind (``image``: the image-action
model; ``vector``: the vector-action ablation; ``plan``: the planner's, a distribution
over outcomes where one is shipped) whose action input is ``action_input``.
:data:`SHIPPED_FOR` names the shipped model (:data:`grainctl.resources.SHIPPED_MODELS`)
of each kind per rig: on the simulated rig the models trained on its data; on
hardware the image-action model fine-tuned on the release, the vector ablation trained
on simulated data only, and for the planner the quantile model fine-tuned on the
release, its intervals scaled on the release's validation trials.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    name: str
    label: str  # in the evaluation's tables
    model: str | None = None  # the kind of shipped model it takes; None: no model
    action_input: str | None = None  # the action input that model must have


REGISTRY = (
    Method("grain", "GRAIN", "image", "image"),
    Method("vector", "Vector representation", "vector", "vector"),
    Method("baseline", "Baseline"),
    Method("grain-plus", "GRAIN+", "image", "image"),
    Method("grain-plan", "GRAIN-plan", "plan", "image"),
)
METHODS = tuple(m.name for m in REGISTRY)
METHOD_MODEL = {m.name: m.model for m in REGISTRY if m.model is not None}
MODEL_ACTION_INPUT = {m.name: m.action_input for m in REGISTRY if m.action_input is not None}
METHOD_LABELS = {m.name: m.label for m in REGISTRY}
SHIPPED_FOR = {
    "sim": {"image": "grain-sim-small", "vector": "grain-sim-vector", "plan": "grain-sim-quantile"},
    "hardware": {
        "image": "grain-release-small",
        "vector": "grain-sim-vector",
        "plan": "grain-release-quantile",
    },
}
