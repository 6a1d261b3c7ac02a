"""bench trial finds the shipped checkpoints it times."""

from __future__ import annotations

from bench.trial import CHECKPOINTS, PLAN_CHECKPOINT


def test_the_checkpoints_it_times_are_shipped() -> None:
    assert any(p.is_file() for p in CHECKPOINTS), CHECKPOINTS
    assert PLAN_CHECKPOINT.is_file(), PLAN_CHECKPOINT
