"""grain-plan's planner: the value of a state, the choice it leads to, lookahead, stops."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pytest

from grainctl.policy.base import XY, Candidate, DecisionInput, StepSummary
from grainctl.policy.plan import PlanConfig, PlanPolicy, PlanState

Move = Callable[[dict[int, XY]], list[dict[int, XY]]]  # positions -> samples after a dig


class TableOutcomes:
    """Each candidate's effect as a function of the positions (one or more samples)."""

    name = "table"

    def __init__(self, moves: dict[int, Move], weights: dict[int, list[float]] | None = None):
        self.moves = moves
        self.weights = weights or {}
        self.calls = 0

    def root(self, inp: DecisionInput, stages: dict[int, int]) -> PlanState:
        return PlanState({i: inp.positions[i] for i in stages}, stages)

    def sample(self, state: PlanState, candidates: Sequence[Candidate]) -> list[list[PlanState]]:
        self.calls += 1
        out = []
        for c in candidates:
            ps = self.moves[c.index](dict(state.positions))
            ws = self.weights.get(c.index, [1.0] * len(ps))
            out.append([PlanState(p, state.stages, weight=w) for p, w in zip(ps, ws, strict=True)])
        return out


def shift(**by: tuple[float, float]) -> Move:
    """Obstacle ``o<i>`` moves by ``by['o<i>']`` (cm); the others stay."""

    def move(pos: dict[int, XY]) -> list[dict[int, XY]]:
        out = dict(pos)
        for key, (du, dv) in by.items():
            i = int(key[1:])
            out[i] = (pos[i][0] + du, pos[i][1] + dv)
        return [out]

    return move


def _inp(
    positions: dict[int, XY],
    targets: dict[int, XY],
    n: int,
    history: tuple[StepSummary, ...] = (),
    all_targets: dict[int, tuple[XY, ...]] | None = None,
) -> DecisionInput:
    cands = tuple(Candidate(i, (20.0 + 2.5 * i, 30.0)) for i in range(n))
    return DecisionInput(positions, targets, cands, history, None, all_targets or {})


def test_a_placed_obstacle_is_kept_where_eq3_would_trade_it_for_progress() -> None:
    # 0 is placed; dig 0 brings 1 5 cm closer but carries 0 4 cm past its target, dig 1
    # brings 1 2 cm closer and leaves 0 alone
    table = TableOutcomes({0: shift(o0=(0, 4), o1=(0, 5)), 1: shift(o1=(0, 2))})
    policy = PlanPolicy(table, config=PlanConfig(depth=1))
    d = policy.decide(
        _inp({0: (20.0, 30.0), 1: (30.0, 15.0)}, {0: (20.0, 30.5), 1: (30.0, 30.0)}, 2)
    )
    assert d.action is not None and d.action.index == 1
    assert d.scores[0] == 0.0  # obstacle 0 lost
    assert "excavate at 1" in d.reason


def test_the_value_of_states() -> None:
    policy = PlanPolicy(TableOutcomes({}), config=PlanConfig(gamma=0.9, horizon_cm=10.0))
    policy._targets = {0: ((20.0, 30.0),), 1: ((30.0, 20.0), (30.0, 40.0))}
    placed = PlanState({0: (20.0, 31.0), 1: (30.0, 39.0)}, {0: 0, 1: 1})
    assert policy.value(placed) == 1.0
    lost = PlanState({0: (20.0, 33.0), 1: (30.0, 10.0)}, {0: 0, 1: 0})  # 0 past its target
    assert policy.value(lost) == 0.0
    # 1 is 10 cm above p, then 20 cm from p to q: 30 cm to go
    far = PlanState({0: (20.0, 30.0), 1: (30.0, 10.0)}, {0: 0, 1: 0})
    assert policy.value(far) == pytest.approx(0.9 * np.exp(-3.0))
    # rule (ii): three excavations that moved nothing end the trial short of success
    still = PlanState(far.positions, far.stages, moves=({0: 0.1, 1: 0.1},) * 3)
    assert policy.value(still) == 0.0
    assert policy.value(PlanState(placed.positions, placed.stages, moves=still.moves)) == 1.0


def test_sequential_targets_advance_when_p_is_reached() -> None:
    # dig 0 takes the obstacle onto p; from there dig 0 again takes it to q
    table = TableOutcomes({0: shift(o0=(0, 10)), 1: shift(o0=(0, 1))})
    policy = PlanPolicy(table, config=PlanConfig(depth=2))
    inp = _inp(
        {0: (30.0, 10.0)}, {0: (30.0, 20.0)}, 2, all_targets={0: ((30.0, 20.0), (30.0, 30.0))}
    )
    d = policy.decide(inp)
    assert d.action is not None and d.action.index == 0
    assert max(d.scores) == pytest.approx(1.0)  # p, then q: success two digs ahead


def test_lookahead_finds_two_digs_that_one_alone_would_not_choose() -> None:
    # dig 0 moves the obstacle 2 cm sideways (no closer) but sets up dig 1 to place it;
    # dig 1 from the start carries it past its target
    def setup(pos: dict[int, XY]) -> list[dict[int, XY]]:
        return [{0: (30.0, pos[0][1])}] if pos[0][0] == 28.0 else [dict(pos)]

    def place(pos: dict[int, XY]) -> list[dict[int, XY]]:
        return [{0: (30.0, 30.0)}] if pos[0][0] == 30.0 else [{0: (pos[0][0], 40.0)}]

    table = TableOutcomes({0: setup, 1: place, 2: shift(o0=(0, 0.6))})
    inp = _inp({0: (28.0, 20.0)}, {0: (30.0, 30.0)}, 3)
    greedy = PlanPolicy(table, config=PlanConfig(depth=1)).decide(inp)
    assert greedy.action is not None and greedy.action.index == 2  # the small sure gain
    ahead = PlanPolicy(table, config=PlanConfig(depth=2, width=3)).decide(inp)
    assert ahead.action is not None and ahead.action.index == 0
    assert ahead.scores[0] == pytest.approx(1.0)


def test_samples_weigh_the_risk_of_losing_a_placed_obstacle() -> None:
    # dig 0: placed in half the samples, lost in the other half; dig 1: sure progress
    def risky(pos: dict[int, XY]) -> list[dict[int, XY]]:
        return [{0: (30.0, 30.0)}, {0: (30.0, 36.0)}]

    table = TableOutcomes({0: risky, 1: shift(o0=(0, 8))})
    d = PlanPolicy(table, config=PlanConfig(depth=1)).decide(
        _inp({0: (30.0, 10.0)}, {0: (30.0, 30.0)}, 2)
    )
    assert d.scores[0] == pytest.approx(0.5)
    assert d.action is not None and d.action.index == 0  # 0.5 beats 8 cm of progress
    assert d.predictions is not None and d.predictions[0][0].tolist() == [30.0, 33.0]


def test_outcomes_count_as_likely_as_their_weights() -> None:
    # dig 0 places the obstacle, or (a long run-out) carries it 6 cm past its target;
    # dig 1 makes sure progress. Equally likely, the run-out makes dig 0 worth 0.5; as
    # the 0.995 level of a quantile model (its cell: 1.75 %) it is worth 0.9825.
    def run_out(pos: dict[int, XY]) -> list[dict[int, XY]]:
        return [{0: (30.0, 30.0)}, {0: (30.0, 36.0)}]

    inp = _inp({0: (30.0, 10.0)}, {0: (30.0, 30.0)}, 2)
    sure = shift(o0=(0, 16))  # 4 cm short: 0.9 exp(-4/15) = 0.69
    for weights, want, pick in (([1.0, 1.0], 0.5, 1), ([0.9825, 0.0175], 0.9825, 0)):
        table = TableOutcomes({0: run_out, 1: sure}, {0: weights})
        d = PlanPolicy(table, config=PlanConfig(depth=1)).decide(inp)
        assert d.scores[0] == pytest.approx(want)
        assert d.action is not None and d.action.index == pick
        assert d.predictions is not None
        assert d.predictions[0][0][1] == pytest.approx(30.0 + 6.0 * weights[1] / sum(weights))


def test_it_digs_on_while_a_chance_is_left_and_stops_before_rule_ii_ends_the_trial() -> None:
    # every dig carries the obstacle past its target: lost whatever it digs
    lost = TableOutcomes({0: shift(o0=(0, 30)), 1: shift(o0=(0, 40))})
    d = PlanPolicy(lost).decide(_inp({0: (30.0, 10.0)}, {0: (30.0, 30.0)}, 2))
    assert d.action is None and d.reason.startswith("stop:")
    # a dig that lowers the value (the obstacle stays 20 cm short) still beats a stop
    lower = TableOutcomes({0: shift(o0=(-1.5, 0)), 1: shift(o0=(0, 30))})
    d = PlanPolicy(lower, config=PlanConfig(depth=1)).decide(
        _inp({0: (30.0, 10.0)}, {0: (30.0, 30.0)}, 2)
    )
    assert d.action is not None and d.action.index == 0
    # two still digs behind: a third small nudge would end the trial by rule (ii)
    still = StepSummary(0, {0: (30.0, 10.0)}, {0: (30.0, 10.1)})
    nudge = TableOutcomes({0: shift(o0=(0, 0.2))})
    inp = _inp({0: (30.0, 10.1)}, {0: (30.0, 30.0)}, 1, history=(still, still))
    assert PlanPolicy(nudge).decide(inp).action is None
    assert (
        PlanPolicy(nudge).decide(_inp({0: (30.0, 10.1)}, {0: (30.0, 30.0)}, 1)).action is not None
    )


def test_config_rejects_bad_values() -> None:
    for bad in ({"depth": 3}, {"width": 0}, {"gamma": 1.0}, {"horizon_cm": 0}, {"still_steps": 0}):
        with pytest.raises(ValueError):
            PlanConfig(**bad)  # type: ignore[arg-type]


class FakePredictor:
    """A predictor's interface: a median, and three weighted samples around it."""

    name = "fake"

    def predict(self, obs: object, positions: dict[int, XY], cands: tuple[Candidate, ...]):
        return {
            i: np.array([[p[0], p[1] + 1.0 + c.index] for c in cands]) for i, p in positions.items()
        }

    def predict_samples(self, obs: object, positions: dict[int, XY], cands: tuple[Candidate, ...]):
        med = self.predict(obs, positions, cands)
        return {
            i: m[:, None] + np.array([[0.0, -1.0], [0.0, 0.0], [0.0, 4.0]]) for i, m in med.items()
        }

    def sample_weights(self) -> np.ndarray:
        return np.array([0.3, 0.6, 0.1])


def test_model_outcomes_give_the_samples_with_their_weights_or_the_median_alone() -> None:
    from grainctl.policy.plan import ModelOutcomes

    cands = tuple(Candidate(i, (20.0 + 2.5 * i, 30.0)) for i in range(2))
    state = PlanState({0: (30.0, 10.0)}, {0: 0}, handle="obs")
    rows = ModelOutcomes(FakePredictor()).sample(state, cands)
    assert [[s.positions[0][1] for s in row] for row in rows] == [
        [10.0, 11.0, 15.0],
        [11.0, 12.0, 16.0],
    ]
    assert [s.weight for s in rows[0]] == [0.3, 0.6, 0.1]
    median = ModelOutcomes(FakePredictor(), median=True)
    rows = median.sample(state, cands)
    assert [[(s.positions[0][1], s.weight) for s in row] for row in rows] == [
        [(11.0, 1.0)],
        [(12.0, 1.0)],
    ]
    assert "median" in median.name


def test_the_decision_records_the_spread_of_each_predicted_outcome() -> None:
    # dig 0: two equally likely outcomes 6 cm apart downhill; dig 1: one sure outcome
    def two(pos: dict[int, XY]) -> list[dict[int, XY]]:
        return [{0: (30.0, 30.0)}, {0: (30.0, 36.0)}]

    table = TableOutcomes({0: two, 1: shift(o0=(0, 8))})
    d = PlanPolicy(table, config=PlanConfig(depth=1)).decide(
        _inp({0: (30.0, 10.0)}, {0: (30.0, 30.0)}, 2)
    )
    assert d.spread is not None
    assert d.spread[0].tolist() == [[0.0, pytest.approx(3.0)], [0.0, 0.0]]
    assert d.to_json()["spread"] == {"0": [[0.0, 3.0], [0.0, 0.0]]}
