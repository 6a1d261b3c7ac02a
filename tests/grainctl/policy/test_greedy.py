"""grain (Eq. 2 / 3) and grain-plus on a predictor whose dynamics are known."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from grainctl.policy import (
    Candidate,
    DecisionInput,
    GrainPlusPolicy,
    GreedyPolicy,
    PolicyError,
    StepSummary,
)

OBS = object()  # the fake predictor ignores the observation


def _inp(
    positions: dict[int, tuple[float, float]],
    targets: dict[int, tuple[float, float]],
    candidates: tuple[Candidate, ...],
) -> DecisionInput:
    return DecisionInput(positions, targets, candidates, obs=OBS)


def test_k1_picks_the_excavation_that_moves_the_obstacle_toward_its_target(
    fake: Callable[..., Any],
) -> None:
    cands = (
        Candidate(0, (30.0, 26.0)),  # straight downhill of the obstacle: +2 toward the target
        Candidate(1, (20.0, 26.0)),  # 10 cm across: nothing moves
        Candidate(2, (34.0, 24.0)),  # downhill and across: 2 cm at 45 deg, 1.41 along e
    )
    pol = GreedyPolicy(fake())
    d = pol.decide(_inp({0: (30.0, 20.0)}, {0: (30.0, 30.0)}, cands))
    assert d.action == cands[0]
    assert d.scores == pytest.approx((2.0, 0.0, math.sqrt(2.0)))
    assert d.predictions is not None
    np.testing.assert_allclose(d.predictions[0][0], (30.0, 22.0))
    assert "excavate at 0" in d.reason
    # a target off to the side: the diagonal pull now projects best
    d = pol.decide(_inp({0: (30.0, 20.0)}, {0: (40.0, 24.0)}, cands))
    assert d.action == cands[2]


def test_stops_when_no_excavation_brings_the_obstacle_closer(
    fake: Callable[..., Any], grid: tuple[Candidate, ...]
) -> None:
    pol = GreedyPolicy(fake())
    # the target is uphill; the toy physics only moves obstacles downhill
    d = pol.decide(_inp({0: (30.0, 25.0)}, {0: (30.0, 15.0)}, grid))
    assert d.action is None
    assert len(d.scores) == len(grid) and max(d.scores) <= 0.0
    assert d.predictions is not None and d.predictions[0].shape == (len(grid), 2)
    assert d.reason.startswith("stop")


def test_the_stop_threshold_is_configurable(fake: Callable[..., Any]) -> None:
    cands = (Candidate(0, (30.0, 26.0)),)
    inp = _inp({0: (30.0, 20.0)}, {0: (30.0, 30.0)}, cands)
    small = fake(step_cm=0.05)
    assert GreedyPolicy(small).decide(inp).action is None  # 0.05 cm <= 0.1 cm default
    assert GreedyPolicy(small, min_progress_cm=0.0).decide(inp).action == cands[0]
    with pytest.raises(ValueError, match="min_progress_cm"):
        GreedyPolicy(small, min_progress_cm=-1.0)


def test_k_obstacles_sum_their_projections_in_one_prediction(
    fake: Callable[..., Any],
) -> None:
    positions = {0: (30.0, 20.0), 1: (36.0, 20.0), 2: (50.0, 10.0)}
    targets = {0: (30.0, 30.0), 1: (36.0, 30.0)}  # obstacle 2 has no target
    cands = (
        Candidate(0, (30.0, 30.0)),  # moves obstacle 0 only: +2
        Candidate(1, (33.0, 30.0)),  # moves both diagonally: 2 * 2 * 10 / sqrt(109)
        Candidate(2, (50.0, 30.0)),  # moves only the obstacle without a target
    )
    pred = fake()
    d = GreedyPolicy(pred).decide(_inp(positions, targets, cands))
    diag = 2.0 * 10.0 / math.hypot(3.0, 10.0)
    assert d.scores == pytest.approx((2.0, 2 * diag, 0.0))
    assert d.action == cands[1]
    assert pred.calls == 1
    # the predictor sees every tracked obstacle (they are masked for each other)
    assert pred.asked[0] == positions
    assert d.predictions is not None and set(d.predictions) == {0, 1, 2}
    assert "obstacle 0 +" in d.reason and "obstacle 1 +" in d.reason


def test_reached_obstacles_still_count_as_in_the_paper(fake: Callable[..., Any]) -> None:
    # obstacle 0 sits 1 cm above its target; pulling it 2 cm down overshoots by 1 cm,
    # which Eq. 3 scores as +2 progress
    d = GreedyPolicy(fake()).decide(
        _inp({0: (30.0, 29.0)}, {0: (30.0, 30.0)}, (Candidate(0, (30.0, 33.0)),))
    )
    assert d.scores == pytest.approx((2.0,))
    assert d.action is not None


def test_no_targets_no_candidates_or_no_observation(fake: Callable[..., Any]) -> None:
    pol = GreedyPolicy(fake())
    cands = (Candidate(0, (30.0, 26.0)),)
    assert pol.decide(_inp({0: (30.0, 20.0)}, {}, cands)).action is None
    assert pol.decide(_inp({0: (30.0, 20.0)}, {0: (30.0, 30.0)}, ())).action is None
    with pytest.raises(PolicyError, match="observation"):
        pol.decide(DecisionInput({0: (30.0, 20.0)}, {0: (30.0, 30.0)}, cands))


# --- grain-plus ------------------------------------------------------------------------

# Obstacle 0 is placed (1 cm above its target); obstacle 1 is 7 cm from its target.
PLACED = {0: (30.0, 29.0), 1: (40.0, 15.0)}
PLACED_TARGETS = {0: (30.0, 30.0), 1: (40.0, 22.0)}
PUSH = Candidate(0, (30.0, 33.0))  # pulls obstacle 0 4 cm down: 3 cm past its target
HELP = Candidate(1, (43.0, 24.0))  # pulls obstacle 1 4 cm at an angle toward its target


def test_grain_pushes_a_placed_obstacle_away_where_grain_plus_does_not(
    fake: Callable[..., Any],
) -> None:
    pred = fake(step_cm=4.0)
    inp = _inp(PLACED, PLACED_TARGETS, (PUSH, HELP))
    grain = GreedyPolicy(pred).decide(inp)
    plus = GrainPlusPolicy(pred).decide(inp)
    assert grain.action == PUSH  # +4 along e_0 beats about +3.8 along e_1
    assert plus.action == HELP
    # grain-plus: PUSH takes obstacle 0 from 1 to 3 cm (-2) and past keep_cm (-1 more)
    assert plus.scores[0] == pytest.approx(-3.0)
    s1 = (40.0 + 4 * 3 / math.hypot(3, 9), 15.0 + 4 * 9 / math.hypot(3, 9))
    assert plus.scores[1] == pytest.approx(7.0 - math.dist(s1, PLACED_TARGETS[1]))
    assert plus.reason.startswith("excavate at 1")


def test_grain_plus_penalty_only_for_placed_obstacles(fake: Callable[..., Any]) -> None:
    pred = fake(step_cm=4.0)
    inp = _inp(PLACED, PLACED_TARGETS, (PUSH, HELP))
    no_penalty = GrainPlusPolicy(pred, penalty=0.0).decide(inp)
    assert no_penalty.scores[0] == pytest.approx(-2.0)  # the distance it lost, no more
    # the same push on an obstacle that is not placed costs only the distance
    far = _inp({0: (30.0, 26.0)}, {0: (30.0, 30.0)}, (Candidate(0, (30.0, 37.0)),))
    d = GrainPlusPolicy(pred).decide(far)
    assert d.scores == pytest.approx((4.0 - 0.0,))  # 4 cm away -> on target
    with pytest.raises(ValueError, match="keep_cm"):
        GrainPlusPolicy(pred, keep_cm=3.0)


def test_grain_plus_stops_when_every_move_loses_ground(fake: Callable[..., Any]) -> None:
    # both obstacles within a few mm of their targets: any pull costs
    pos = {0: (30.0, 29.8), 1: (40.0, 21.9)}
    tg = {0: (30.0, 30.0), 1: (40.0, 22.0)}
    cands = (PUSH, HELP)
    d = GrainPlusPolicy(fake(step_cm=4.0)).decide(_inp(pos, tg, cands))
    assert d.action is None and max(d.scores) < 0
    assert d.reason.startswith("stop")


def test_closed_loop_on_the_toy_world_reaches_the_targets(
    fake: Callable[..., Any],
    toy: Callable[..., StepSummary],
    grid: tuple[Candidate, ...],
) -> None:
    for policy in (GreedyPolicy(fake()), GrainPlusPolicy(fake())):
        pos = {0: (30.0, 22.0), 1: (36.0, 24.0)}
        targets = {0: (30.0, 33.0), 1: (36.0, 36.0)}
        for _ in range(20):
            d = policy.decide(_inp(pos, targets, grid))
            if d.action is None:
                break
            pos = toy(pos, d.action).after
        assert d.action is None, policy.name
        assert max(math.dist(pos[i], targets[i]) for i in pos) < 2.5, (policy.name, pos)


def test_grain_plus_digs_on_for_an_obstacle_short_of_its_target(
    fake: Callable[..., Any], grid: tuple[Candidate, ...]
) -> None:
    # every excavation moves the obstacle 0.05 cm: below the greedy stop's 0.1 cm
    pred = fake(step_cm=0.05)
    inp = _inp({0: (30.0, 20.0)}, {0: (30.0, 30.0)}, grid)
    assert GreedyPolicy(pred).decide(inp).action is None
    assert GrainPlusPolicy(pred, dig_on=False).decide(inp).action is None
    d = GrainPlusPolicy(pred).decide(inp)
    assert d.action is not None and d.action.at_cm == (30.0, 30.0)  # closest to the target
    assert "dig on for obstacle 0" in d.reason
    # a target uphill of the obstacle: digging cannot bring it there
    up = GrainPlusPolicy(pred).decide(_inp({0: (30.0, 25.0)}, {0: (30.0, 15.0)}, grid))
    assert up.action is None and up.reason.startswith("stop")
    with pytest.raises(ValueError, match="harm_cm"):
        GrainPlusPolicy(pred, harm_cm=-0.1)


class _Fixed:
    """Predicts the given next centres, ``{id: (n_candidates, 2)}``, whatever it is asked."""

    name = "fixed"

    def __init__(self, preds: dict[int, list[tuple[float, float]]]) -> None:
        self.preds = {i: np.asarray(p, dtype=np.float64) for i, p in preds.items()}

    def predict(self, obs: object, positions: object, candidates: object) -> dict[int, Any]:
        return self.preds


@pytest.mark.parametrize(("placed_after", "digs_on"), [((31.5, 29.0), True), ((31.5, 30.0), False)])
def test_grain_plus_digs_on_only_where_placed_obstacles_keep_their_place(
    placed_after: tuple[float, float], digs_on: bool
) -> None:
    # obstacle 0 far above its target; obstacle 1 placed (0.5 cm off) below it, in its lane
    cands = (Candidate(0, (30.0, 31.0)), Candidate(1, (40.0, 31.0)))
    pos = {0: (30.0, 20.0), 1: (31.5, 28.0)}
    tg = {0: (30.0, 30.0), 1: (31.5, 27.5)}
    pred = _Fixed({0: [(30.0, 20.05), (30.0, 20.0)], 1: [placed_after, (31.5, 28.0)]})
    d = GrainPlusPolicy(pred).decide(_inp(pos, tg, cands))
    # 1.5 cm from its target stays inside keep_cm (2 cm) although it loses 1 cm; 2.5 does not
    assert (d.action == cands[0]) is digs_on
    assert d.reason.startswith("excavate at 0: dig on" if digs_on else "stop")
