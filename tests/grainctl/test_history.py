"""The history's rows: the final error of a trial, CSV cells that survive csv.DictReader."""

from __future__ import annotations

import csv
import io

from grainctl.history import CSV_FIELDS, final_error_cm, to_csv
from grainctl.store import ObstaclePos, StepRecord, TrialRecord, TrialStatus


def _trial(targets: object, kind: str = "manipulate") -> TrialRecord:
    return TrialRecord(
        id=7, kind=kind, method="grain", task="multi", config={}, targets=targets, seed=1,
        status=TrialStatus.COMPLETED, success=False, reason="a, b\n\"c\"", created_at=0.0,
        started_at=0.0, ended_at=1.5, n_steps=3,
    )  # fmt: skip


def _last(*seen: ObstaclePos, ids: list[int]) -> StepRecord:
    return StepRecord(
        trial_id=7, index=2, started_at=None, ended_at=None, recorded_at=1.0,
        action_index=None, action_pos_mm=None, obstacles_before=seen, obstacles_after=(),
        predictions={"obstacle_ids": ids}, frame_path=None, frame_sha256=None,
        ground_truth=None,
    )  # fmt: skip


def test_final_error_is_the_mean_distance_to_the_last_targets() -> None:
    # obstacle 3 has two targets (p then q): its error is to q
    trial = _trial([[[10.0, 10.0], [20.0, 10.0]], [[0.0, 0.0]]])
    last = _last(ObstaclePos(3, 23.0, 14.0), ObstaclePos(5, 0.0, 1.0), ids=[3, 5])
    assert final_error_cm(trial, last) == 3.0  # (5 + 1) / 2
    assert final_error_cm(trial, _last(ObstaclePos(3, 23.0, 14.0), ids=[3, 5])) is None
    assert final_error_cm(trial, None) is None
    assert final_error_cm(_trial([[[1.0]]]), _last(ObstaclePos(3, 0, 0), ids=[3])) is None
    assert final_error_cm(_trial([], kind="collect"), last) is None


def test_csv_cells_read_back_with_the_csv_module() -> None:
    trial = _trial([[[0.0, 0.0]]])
    row = {**trial.to_json(), "excavations": 2, "final_error_cm": 1.25}
    (back,) = csv.DictReader(io.StringIO(to_csv([row]).decode()))
    assert tuple(back) == CSV_FIELDS
    assert back["reason"] == trial.reason and back["success"] == "false"
    assert back["created_at"] == "1970-01-01T00:00:00.000Z"
    assert back["ended_at"] == "1970-01-01T00:00:01.500Z"
    assert back["steps"] == "3" and back["final_error_cm"] == "1.25"
    assert back["checkpoint_sha256"] == ""
