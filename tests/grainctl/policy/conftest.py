"""A predictor with known dynamics, and a tiny world that follows the same dynamics."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from grainctl.policy import XY, Candidate, StepSummary


def pull(s: XY, dig: XY, step_cm: float, reach_cm: float = 4.0) -> XY:
    """The toy physics: an obstacle upslope of the dig (smaller v) and at most ``reach_cm``
    across from it slides ``step_cm`` straight toward the dig point (never past it)."""
    du, dv = dig[0] - s[0], dig[1] - s[1]
    if dv <= 0 or abs(du) > reach_cm:
        return s
    d = math.hypot(du, dv)
    k = min(step_cm, d) / d
    return (s[0] + k * du, s[1] + k * dv)


class FakePredictor:
    """Predicts :func:`pull` exactly; counts its calls and remembers what it was asked."""

    name = "fake"
    action_input = "image"

    def __init__(self, step_cm: float = 2.0) -> None:
        self.step_cm = step_cm
        self.calls = 0
        self.asked: list[dict[int, XY]] = []

    def predict(
        self, obs: object, positions: dict[int, XY], candidates: tuple[Candidate, ...]
    ) -> dict[int, np.ndarray]:
        self.calls += 1
        self.asked.append(dict(positions))
        return {
            i: np.array([pull(s, c.at_cm, self.step_cm) for c in candidates], dtype=np.float64)
            for i, s in positions.items()
        }


def grid_candidates() -> tuple[Candidate, ...]:
    """A 5x3 grid 3 cm apart across and downhill, index = row * 5 + col."""
    return tuple(
        Candidate(r * 5 + c, (24.0 + 3.0 * c, 30.0 + 3.0 * r)) for r in range(3) for c in range(5)
    )


def toy_step(positions: dict[int, XY], cand: Candidate, step_cm: float = 2.0) -> StepSummary:
    """Apply :func:`pull` to every obstacle; the summary of that excavation."""
    after = {i: pull(s, cand.at_cm, step_cm) for i, s in positions.items()}
    return StepSummary(action=cand.index, before=dict(positions), after=after)


@pytest.fixture
def fake() -> Callable[..., FakePredictor]:
    return FakePredictor


@pytest.fixture
def toy() -> Callable[..., StepSummary]:
    return toy_step


@pytest.fixture
def grid() -> tuple[Candidate, ...]:
    return grid_candidates()
