"""The paper's baseline: which obstacle, where to dig, and when to move on."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from grainctl.policy import BaselinePolicy, Candidate, DecisionInput, StepSummary

XY = tuple[float, float]


def _step(before: dict[int, XY], after: dict[int, XY], action: int = 0) -> StepSummary:
    return StepSummary(action, dict(before), dict(after))


def _first_pick(seed: int, positions: dict[int, XY], targets: dict[int, XY]) -> int:
    pol = BaselinePolicy()
    pol.reset(seed)
    d = pol.decide(DecisionInput(positions, targets, _cands()))
    assert pol.current is not None and d.action is not None
    return pol.current


def _cands() -> tuple[Candidate, ...]:
    return tuple(
        Candidate(r * 5 + c, (24.0 + 3.0 * c, 30.0 + 3.0 * r)) for r in range(3) for c in range(5)
    )


TWO = {0: (25.0, 15.0), 1: (40.0, 15.0)}
TWO_TARGETS = {0: (27.0, 33.0), 1: (36.0, 36.0)}


def test_digs_at_the_location_closest_to_the_picked_obstacles_target(
    grid: tuple[Candidate, ...],
) -> None:
    pol = BaselinePolicy()
    d = pol.decide(DecisionInput({0: (30.0, 15.0)}, {0: (31.0, 33.5)}, grid))
    assert d.action == grid[7]  # (30, 33), 1.1 cm from the target
    assert d.predictions is None
    assert len(d.scores) == len(grid)
    best = max(range(len(grid)), key=lambda i: d.scores[i])
    assert grid[best] == d.action
    assert d.scores[best] == pytest.approx(-math.dist(grid[best].at_cm, (31.0, 33.5)))


def test_the_pick_is_random_but_reproducible_by_seed() -> None:
    picks = [_first_pick(s, TWO, TWO_TARGETS) for s in range(12)]
    assert set(picks) == {0, 1}
    assert picks == [_first_pick(s, TWO, TWO_TARGETS) for s in range(12)]


def _start(seed: int = 0) -> tuple[BaselinePolicy, int, int]:
    pol = BaselinePolicy()
    pol.reset(seed)
    pol.decide(DecisionInput(TWO, TWO_TARGETS, _cands()))
    first = pol.current
    assert first is not None
    return pol, first, 1 - first


def test_keeps_at_the_obstacle_while_it_gets_closer() -> None:
    pol, first, _ = _start()
    closer = dict(TWO)
    closer[first] = (TWO[first][0], TWO[first][1] + 2.0)
    hist = (_step(TWO, closer),)
    d = pol.decide(DecisionInput(closer, TWO_TARGETS, _cands(), history=hist))
    assert pol.current == first
    target = TWO_TARGETS[first]
    assert d.action is not None
    assert d.action.at_cm == min((c.at_cm for c in _cands()), key=lambda p: math.dist(p, target))


def test_moves_on_when_the_last_excavation_took_it_away() -> None:
    pol, first, other = _start()
    away = dict(TWO)
    away[first] = (TWO[first][0] + 3.0, TWO[first][1] - 0.5)
    hist = (_step(TWO, away),)
    d = pol.decide(DecisionInput(away, TWO_TARGETS, _cands(), history=hist))
    assert pol.current == other
    assert "taken away" in d.reason and f"picked obstacle {other}" in d.reason
    assert d.action is not None
    assert math.dist(d.action.at_cm, TWO_TARGETS[other]) < 2.2


def test_jitter_within_the_tolerance_is_not_a_move_away() -> None:
    pol, first, _ = _start()
    jitter = dict(TWO)
    jitter[first] = (TWO[first][0], TWO[first][1] - 0.05)  # 0.5 mm farther
    d = pol.decide(DecisionInput(jitter, TWO_TARGETS, _cands(), history=(_step(TWO, jitter),)))
    assert pol.current == first and d.action is not None


def test_moves_on_when_it_reached_its_target_then_stops_when_all_are_handled() -> None:
    pol, first, other = _start()
    reached = dict(TWO)
    reached[first] = (TWO_TARGETS[first][0] + 1.0, TWO_TARGETS[first][1] - 1.5)
    hist = [_step(TWO, reached)]
    d = pol.decide(DecisionInput(reached, TWO_TARGETS, _cands(), history=tuple(hist)))
    assert pol.current == other and "reached its target" in d.reason
    # the second one is taken away (uphill) at once: nothing is left
    away = dict(reached)
    away[other] = (reached[other][0], reached[other][1] - 2.0)
    hist.append(_step(reached, away))
    d = pol.decide(DecisionInput(away, TWO_TARGETS, _cands(), history=tuple(hist)))
    assert d.action is None and pol.current is None
    assert "every obstacle was handled" in d.reason
    # and it stays stopped, even though obstacle `other` is far from its target
    hist.append(_step(away, away))
    assert (
        pol.decide(DecisionInput(away, TWO_TARGETS, _cands(), history=tuple(hist))).action is None
    )


def test_moves_on_when_the_obstacle_stalls_over_three_excavations() -> None:
    pol, first, other = _start()
    pos = dict(TWO)
    hist: list[StepSummary] = []
    for k in range(3):
        nxt = dict(pos)
        nxt[first] = (pos[first][0], pos[first][1] + 0.15)  # 0.45 cm in 3 steps
        hist.append(_step(pos, nxt))
        pos = nxt
        d = pol.decide(DecisionInput(pos, TWO_TARGETS, _cands(), history=tuple(hist)))
        assert pol.current == (first if k < 2 else other), k
    assert "over its last 3 excavations" in d.reason


def test_only_the_excavations_since_the_pick_count() -> None:
    # a stalled history before the pick does not end the new obstacle's turn
    pol = BaselinePolicy()
    pos = {0: (30.0, 15.0)}
    old = tuple(_step(pos, pos) for _ in range(4))
    d = pol.decide(DecisionInput(pos, {0: (30.0, 33.0)}, _cands(), history=old))
    assert d.action is not None and pol.current == 0


def test_an_obstacle_already_at_its_target_is_handled_without_digging() -> None:
    pol = BaselinePolicy()
    pos = {0: (30.0, 32.0)}
    d = pol.decide(DecisionInput(pos, {0: (30.0, 33.0)}, _cands()))
    assert d.action is None and "already at its target" in d.reason


def test_a_new_target_for_the_same_obstacle_is_pursued_again() -> None:
    pol = BaselinePolicy()
    p, q = (30.0, 33.0), (33.0, 36.0)
    at_p = {0: (30.5, 32.0)}
    pol.decide(DecisionInput({0: (30.0, 15.0)}, {0: p}, _cands()))
    hist = (_step({0: (30.0, 15.0)}, at_p),)
    assert pol.decide(DecisionInput(at_p, {0: p}, _cands(), history=hist)).action is None
    d = pol.decide(DecisionInput(at_p, {0: q}, _cands(), history=hist))  # the runner moved on to q
    assert d.action is not None and pol.current == 0
    assert d.action.at_cm == (33.0, 36.0)


def test_reset_forgets_the_trial_and_reseeds() -> None:
    pol, first, _ = _start(seed=5)
    pol.decide(DecisionInput(TWO, TWO_TARGETS, _cands()))
    pol.reset(5)
    assert pol.current is None
    pol.decide(DecisionInput(TWO, TWO_TARGETS, _cands()))
    assert pol.current == first


def test_closed_loop_on_the_toy_world(toy: Callable[..., StepSummary]) -> None:
    pol = BaselinePolicy()
    pos = {0: (30.0, 22.0)}
    targets = {0: (30.0, 34.0)}
    hist: list[StepSummary] = []
    for _ in range(20):
        d = pol.decide(DecisionInput(pos, targets, _cands(), history=tuple(hist)))
        if d.action is None:
            break
        hist.append(toy(pos, d.action))
        pos = hist[-1].after
    assert d.action is None
    assert math.dist(pos[0], targets[0]) < 2.5
    assert {s.action for s in hist} == {7}  # (30, 33): the location closest to the target
