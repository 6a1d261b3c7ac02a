"""The one registry of methods: every registered method is built, named and labelled
from it, and its shipped models exist."""

from __future__ import annotations

import pytest

from grainctl.policy import make_policy
from grainctl.policy.methods import (
    METHOD_LABELS,
    METHOD_MODEL,
    METHODS,
    MODEL_ACTION_INPUT,
    REGISTRY,
    SHIPPED_FOR,
)
from grainctl.requests import TrialRequest
from grainctl.resources import SHIPPED_MODELS
from grainctl.trials.cli import EVAL_METHODS
from grainctl.trials.report import METHOD_LABELS as REPORT_LABELS
from tests.grainctl.policy.conftest import FakePredictor


@pytest.mark.parametrize("method", METHODS)
def test_every_registered_method_is_built_and_requested(method: str) -> None:
    pred = FakePredictor()
    pred.action_input = MODEL_ACTION_INPUT.get(method, "image")
    policy = make_policy(method, pred if method in METHOD_MODEL else None)
    assert policy is not None
    assert TrialRequest(method=method).method == method
    assert method in EVAL_METHODS and REPORT_LABELS[method] == METHOD_LABELS[method]


def test_a_learned_method_names_its_model_and_an_unknown_one_is_refused() -> None:
    assert {m.name for m in REGISTRY if m.model is not None} == set(METHOD_MODEL)
    assert set(MODEL_ACTION_INPUT) == set(METHOD_MODEL)
    with pytest.raises(ValueError, match="method"):
        TrialRequest(method="nope")
    with pytest.raises(ValueError, match="method"):
        make_policy("nope")


def test_every_kind_of_model_is_shipped_for_each_rig() -> None:
    kinds = set(METHOD_MODEL.values())
    for rig, names in SHIPPED_FOR.items():
        assert set(names) == kinds, rig
        assert all(n in SHIPPED_MODELS for n in names.values())
