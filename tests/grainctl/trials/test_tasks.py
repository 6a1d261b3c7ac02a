from __future__ import annotations

import math

import numpy as np
import pytest

from grainctl.config import parse_settings
from grainctl.perception.config import PerceptionConfig
from grainctl.requests import DEFAULT_MAX_STEPS, TrialRequest
from grainctl.rig import world_config
from grainctl.trials.profiles import quadruped_legs_cm, quadruped_settings
from grainctl.trials.tasks import (
    REST_UPHILL_CM,
    SPECS,
    TASKS,
    SamplingError,
    TaskSampling,
    Workspace,
    gantry_workspace,
    quadruped_workspace,
    sample_placement,
    sample_targets,
)
from rigspec.obstacles import shape_of

GRID_CM = [(x / 10.0, y / 10.0) for x, y in PerceptionConfig().grid_locations_mm()]
GANTRY = gantry_workspace(GRID_CM)
QUAD = quadruped_workspace(quadruped_legs_cm(parse_settings({})))


def _space(task: str) -> Workspace:
    return QUAD if SPECS[task].quadruped else GANTRY


# --- the request ------------------------------------------------------------------------


def test_request_defaults_follow_the_task() -> None:
    assert TrialRequest().k == 1 and TrialRequest().max_steps == DEFAULT_MAX_STEPS
    assert TrialRequest(task="multi").k == 4
    assert TrialRequest(task="quadruped").k == 3
    r = TrialRequest(targets=[[(30.0, 33.0)], [(25.0, 31.0)]])  # k from the targets
    assert r.k == 2 and r.targets == (((30.0, 33.0),), ((25.0, 31.0),))
    r = TrialRequest(
        task="sequential", obstacles=[("star", 30, 20)], targets=[[(30, 30), (30, 35)]]
    )
    assert r.obstacles == (("star", 30.0, 20.0),)
    assert r.targets == (((30.0, 30.0), (30.0, 35.0)),)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"task": "juggle"}, "task"),
        ({"method": "magic"}, "method"),
        ({"k": 5}, "k"),
        ({"k": 0}, "k"),
        ({"max_steps": 0}, "max_steps"),
        ({"seed": -1}, "seed"),
        ({"k": 2, "obstacles": [("hemisphere", 30, 20)]}, "obstacles"),
        ({"obstacles": [("brick", 30, 20)]}, r"obstacles\[0\]"),
        ({"obstacles": [("hemisphere", 30, -5)]}, r"obstacles\[0\]"),  # the far walls: check_tank
        ({"k": 1, "targets": [[(30, 33)], [(25, 31)]]}, "targets"),
        ({"targets": [[(30, 33), (30, 35), (30, 37)]]}, r"targets\[0\]"),
        ({"targets": [[(30, float("nan"))]]}, r"targets\[0\]\[0\]"),
        ({"targets": [(30, 33)]}, r"targets\[0\]"),
    ],
)
def test_request_rejects_bad_fields_by_name(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        TrialRequest(**kwargs)  # type: ignore[arg-type]


def test_targets_outside_the_workspace_are_named() -> None:
    TrialRequest(targets=[[(30.0, 33.0)]]).check_workspace(GANTRY)
    with pytest.raises(ValueError, match=r"targets\[0\]\[1\].*outside the workspace"):
        TrialRequest(task="sequential", targets=[[(30.0, 33.0), (30.0, 45.0)]]).check_workspace(
            GANTRY
        )
    with pytest.raises(ValueError, match=r"targets\[0\]\[0\]"):
        TrialRequest(targets=[[(5.0, 33.0)]]).check_workspace(GANTRY)


# --- the action space ------------------------------------------------------------------


def test_gantry_workspace_spans_the_grid_and_the_rest_strip_above_it() -> None:
    (box,) = GANTRY.regions
    us, vs = [p[0] for p in GRID_CM], [p[1] for p in GRID_CM]
    assert box == pytest.approx((min(us), min(vs) - REST_UPHILL_CM, max(us), max(vs)))
    assert all(GANTRY.contains(p) for p in GRID_CM)
    assert GANTRY.contains((min(us), min(vs) - REST_UPHILL_CM + 0.1))
    assert not GANTRY.contains((29.7, max(vs) + 0.5))  # below the last row: unreachable
    assert not GANTRY.contains((min(us) - 0.5, 35.0))


def test_quadruped_workspace_is_a_lane_above_each_leg() -> None:
    legs = quadruped_legs_cm(parse_settings({}))
    assert len(QUAD.regions) == 2
    for (u, v), (u0, v0, u1, v1) in zip(legs, QUAD.regions, strict=True):
        assert u0 < u < u1 and v1 == pytest.approx(v - REST_UPHILL_CM) and v0 < v1
        assert QUAD.contains((u, v - REST_UPHILL_CM - 1.0))
        assert not QUAD.contains((u, v))  # at the leg itself: the leg stands there
    mid = (0.5 * (legs[0][0] + legs[1][0]), legs[0][1] - 6.0)
    assert not QUAD.contains(mid)  # between the legs: no dig reaches it
    s = quadruped_settings(parse_settings({}))
    assert s.rig.mode == "quadruped" and s.legs.node_ids == (0, 1)
    assert s.rig.leg_positions_cm == legs
    world = world_config(s)  # the simulated quadruped's legs stand there
    assert world.gantry_leg_nodes == () and world.fixed_leg_nodes == (0, 1)
    assert tuple(zip(world.fixed_leg_u_cm, world.fixed_leg_v_cm, strict=True)) == legs


# --- the draw ---------------------------------------------------------------------------


@pytest.mark.parametrize("task", TASKS)
def test_placements_are_inside_apart_and_possible(task: str) -> None:
    spec = SPECS[task]
    space = _space(task)
    cfg = TaskSampling()
    r = shape_of(spec.kind).radius_cm
    for seed in range(25):
        pl = sample_placement(spec, space, seed)
        assert len(pl.obstacles) == len(pl.targets) == spec.k
        assert all(len(t) == spec.targets_per_obstacle for t in pl.targets)
        for ts in pl.targets:
            assert all(space.contains(t) for t in ts)
        lasts = [t[-1] for t in pl.targets]
        firsts = [t[0] for t in pl.targets]
        for pts in (firsts, lasts):
            for i in range(len(pts)):
                for j in range(i + 1, len(pts)):
                    assert math.dist(pts[i], pts[j]) > 2 * r + cfg.target_gap_cm
        starts = [(u, v) for _, u, v in pl.obstacles]
        assert all(kind == spec.kind for kind, _, _ in pl.obstacles)
        for (su, sv), (tu, tv) in zip(starts, firsts, strict=True):
            lo, hi = cfg.start_upslope_cm
            assert lo - 1e-3 <= tv - sv <= hi + 1e-3  # uphill of its target: reachable
            assert abs(su - tu) <= cfg.start_across_cm + 1e-3
            assert r < su < 60 - r and r < sv < 60 - r
        for i in range(len(starts)):
            for j in range(i + 1, len(starts)):
                assert math.dist(starts[i], starts[j]) > 2 * r + cfg.start_gap_cm
                lane = abs(starts[i][0] - starts[j][0]) < 2 * r + cfg.start_gap_cm
                if lane:  # one cannot pass the other
                    assert (starts[i][1] < starts[j][1]) == (firsts[i][1] < firsts[j][1])
        if spec.targets_per_obstacle == 2:
            for p, q in pl.targets:
                assert q[1] > p[1] + 3.0 and abs(q[0] - p[0]) <= cfg.second_across_cm + 1e-3


def test_the_draw_is_seeded() -> None:
    spec = SPECS["multi"]
    a = sample_placement(spec, GANTRY, 7)
    assert sample_placement(spec, GANTRY, 7) == a
    assert sample_placement(spec, GANTRY, 8) != a
    # targets cover the region rather than a few spots
    us = [t[0][0] for s in range(40) for t in sample_placement(SPECS["single"], GANTRY, s).targets]
    (u0, _, u1, _) = GANTRY.regions[0]
    assert max(us) - min(us) > 0.7 * (u1 - u0)


def test_impossible_draws_say_so() -> None:
    tiny = Workspace(((29.0, 30.0, 31.0, 32.0),))
    with pytest.raises(SamplingError, match="targets"):
        sample_targets(SPECS["multi"], tiny, np.random.default_rng(0))


def test_targets_for_obstacles_already_placed_are_downhill_of_them() -> None:
    from grainctl.trials.tasks import sample_targets_for

    cfg = TaskSampling()
    starts = [(25.0, 22.0), (34.0, 24.0)]
    for seed in range(20):
        rng = np.random.default_rng(seed)
        targets = sample_targets_for(SPECS["multi"], starts, GANTRY, rng)
        assert len(targets) == 2
        for (su, sv), (t,) in zip(starts, targets, strict=True):
            assert GANTRY.contains(t)
            lo, hi = cfg.start_upslope_cm
            assert lo - 1e-6 <= t[1] - sv <= hi + 1e-6 and abs(t[0] - su) <= cfg.start_across_cm
        assert math.dist(targets[0][0], targets[1][0]) > 5.0
    with pytest.raises(SamplingError, match="reachable"):  # far above: nothing in reach
        sample_targets_for(SPECS["single"], [(30.0, 5.0)], GANTRY, np.random.default_rng(0))
