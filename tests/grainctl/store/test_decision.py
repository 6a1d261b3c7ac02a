"""The typed decision record of a step: the runner's document round-trips unchanged,
the older shapes still read (from a store too), a malformed one is refused by name."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from grainctl.perception.slope_view import predicted_outcomes, step_targets, trial_ids
from grainctl.policy.base import Candidate, Decision
from grainctl.store import TrialStore
from grainctl.store.decision import DecisionRecord

CANDIDATES = (Candidate(0, (10.0, 20.0)), Candidate(1, (30.0, 20.0)))


def _runner_doc() -> dict[str, Any]:
    decision = Decision(
        CANDIDATES[1],
        (0.25, 1.5),
        {7: np.array([[11.0, 21.0], [12.3456, 22.0]])},
        "closest to the target",
        spread={7: np.array([[0.5, 0.5], [0.25, 0.75]])},
    )
    rec = DecisionRecord.of_step(
        obstacle_ids=[7],
        positions={7: (12.0, 20.0)},
        targets={7: (30.0, 40.0)},
        stage=[0],
        decision=decision.to_json(),
        candidates=[(c.index, *c.at_cm) for c in CANDIDATES],
        chosen=1,
        stop=None,
    )
    return rec.to_json()


def test_the_runner_document_is_as_before_and_round_trips() -> None:
    doc = _runner_doc()
    assert doc == {
        "obstacle_ids": [7],
        "positions": {"7": [12.0, 20.0]},
        "targets": {"7": [30.0, 40.0]},
        "stage": [0],
        "decision": {
            "action": 1,
            "scores": [0.25, 1.5],
            "predictions": {"7": [[11.0, 21.0], [12.346, 22.0]]},
            "reason": "closest to the target",
            "spread": {"7": [[0.5, 0.5], [0.25, 0.75]]},
        },
        "candidates": [[0, 10.0, 20.0], [1, 30.0, 20.0]],
        "chosen": 1,
    }
    rec = DecisionRecord.read(doc)
    assert rec is not None and rec.to_json() == doc
    assert rec.chosen_predictions() == {7: (12.346, 22.0)}
    assert rec.chosen_spread() == {7: (0.25, 0.75)}


def test_a_final_step_records_why_the_trial_ended() -> None:
    doc = {"obstacle_ids": [3], "positions": {}, "targets": {}, "stage": [1], "stop": "still"}
    rec = DecisionRecord.read(doc)
    assert rec is not None and not rec.decided and rec.stop == "still"
    assert rec.chosen_predictions() == {} and rec.to_json() == doc


def test_the_older_shapes_read() -> None:
    bare = DecisionRecord.read({"predictions": {"2": [[1.0, 2.0], [3.0, 4.0]]}, "action": 0})
    assert bare is not None and bare.chosen_predictions() == {2: (1.0, 2.0)}
    direct = DecisionRecord.read({"predicted": {"5": [6.0, 7.5]}})
    assert direct is not None and direct.chosen_predictions() == {5: (6.0, 7.5)}
    assert DecisionRecord.read(None) is None


def test_a_malformed_record_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="chosen"):
        DecisionRecord.read({"obstacle_ids": [1], "chosen": "one"})
    with pytest.raises(ValueError, match="positions"):
        DecisionRecord.read({"positions": {"1": [1.0]}})


def test_an_old_shape_record_reads_from_a_store(store: TrialStore) -> None:
    tid = store.create_trial("manipulate", "grain", task="single", targets=[[[30, 40]]]).id
    old = {"obstacle_ids": [4], "targets": {"4": [30, 40]}, "predicted": {"4": [31.0, 39.0]}}
    store.add_step(tid, None, action_index=2, predictions=old)
    new = _runner_doc()
    store.add_step(tid, None, action_index=1, predictions=new)
    first, second = store.steps(tid)
    assert first.predictions == old  # the stored JSON itself is unchanged
    assert first.decision is not None
    assert first.decision.chosen_predictions() == {4: (31.0, 39.0)}
    assert second.predictions == new and second.decision == DecisionRecord.read(new)
    # the views read both through the record
    assert [(p.x_cm, p.y_cm, p.id) for p in predicted_outcomes(second.predictions)] == [
        (12.346, 22.0, 7)
    ]
    assert [(p.x_cm, p.y_cm) for p in step_targets(second.predictions)] == [(30.0, 40.0)]
    assert trial_ids(second.predictions) == [7]
