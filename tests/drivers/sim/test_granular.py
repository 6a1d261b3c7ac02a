"""Physics of the simulated granular slope."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from drivers.sim.granular import GranularConfig, GranularWorld
from drivers.sim.world import LockedWorld
from rigspec.obstacles import SHAPES

LEG = (30.0, 38.0)  # excavation spot used throughout (cm)


def _world(seed: int = 0, **kw: object) -> GranularWorld:
    return GranularWorld(replace(GranularConfig(), **kw), seed=seed)  # type: ignore[arg-type]


def _edge_angles(world: GranularWorld) -> dict[str, np.ndarray]:
    """Gravity-frame angle (deg) of every edge, in the direction the grains would go."""
    cfg = world.config
    h = world.height_map().astype(np.float64)
    dx = cfg.cell_cm
    t = math.radians(cfg.tilt_deg)
    drop_dn = (h[:-1] - h[1:]) / dx
    lat = np.abs(h[:, :-1] - h[:, 1:]) / dx * math.cos(t)
    return {
        "down": np.degrees(t + np.arctan(drop_dn)),  # source: upper cell
        "up": np.degrees(np.arctan(-drop_dn) - t),  # source: lower cell
        "across": np.degrees(np.arctan(np.hypot(lat, math.tan(t)))),  # source: higher cell
    }


def _upslope_reach(
    before: np.ndarray, after: np.ndarray, world: GranularWorld, u: float, v: float
) -> float:
    """How far upslope of the swept region the surface dropped by more than 0.5 mm (cm)."""
    cfg = world.config
    dx = cfg.cell_cm
    j0, j1 = int((u - 4.0) / dx), int((u + 4.0) / dx)
    chord = math.sqrt(cfg.leg_reach_cm**2 - cfg.leg_axis_height_cm**2)
    edge = int((v - chord) / dx)
    lowered = (after - before)[:edge, j0:j1] < -0.05
    rows = np.flatnonzero(lowered.any(axis=1))
    return 0.0 if rows.size == 0 else (edge - rows[0]) * dx


# --- configuration ----------------------------------------------------------------


def test_config_defaults_and_validation() -> None:
    cfg = GranularConfig()
    assert cfg.tilt_deg == 18.0
    assert cfg.cells >= 240  # 2.5 mm or finer over 60 cm
    for bad, field in [
        ({"tilt_deg": 36.0}, "tilt_deg"),
        ({"tilt_deg": -1.0}, "tilt_deg"),
        ({"cell_cm": 0.5}, "cell_cm"),
        ({"leg_reach_cm": 0.8, "leg_axis_height_cm": 1.0}, "leg_axis_height_cm"),
        ({"fixed_leg_nodes": (1,), "fixed_leg_u_cm": ()}, "fixed_leg_nodes"),
        (
            {
                "gantry_leg_nodes": (0,),
                "fixed_leg_nodes": (0,),
                "fixed_leg_u_cm": (1.0,),
                "fixed_leg_v_cm": (1.0,),
            },
            "gantry_leg_nodes",
        ),
    ]:
        with pytest.raises(ValueError, match=field):
            replace(cfg, **bad)  # type: ignore[arg-type]
    GranularConfig(tilt_deg=0.0)
    GranularConfig(tilt_deg=35.0)


def test_unknown_obstacle_kind_is_refused() -> None:
    w = _world()
    with pytest.raises(ValueError, match="kind"):
        w.reset(1, [("pyramid", 30.0, 20.0)])


# --- conservation and stability ---------------------------------------------------


def test_mass_is_conserved_to_float_precision() -> None:
    w = _world(3)
    w.reset(3, [("hemisphere", 30.0, 22.0), ("star", 20.0, 30.0)])
    m0 = w.total_mass()
    spots = [(30.0, 38.0), (22.0, 40.0), (40.0, 30.0), (30.0, 55.0), (5.0, 5.0)]
    for k in range(15):
        u, v = spots[k % len(spots)]
        report = w.excavate_at(u, v, 1 if k % 4 else -1)
        if k == 0:
            assert report.removed_cm3 > 50.0  # the leg did dig
    drift = abs(w.total_mass() - m0) / m0
    assert drift < 1e-7, drift


def test_reset_is_smooth_and_at_rest() -> None:
    w = _world(5)
    h = w.height_map()
    assert 0.02 < float(h.std()) < 0.2  # about 1 mm of roughness, in cm
    _, start = w.angles_deg()
    assert np.all(start > w.config.tilt_deg)  # the prepared slope stands
    _assert_at_rest(w)


def _assert_at_rest(w: GranularWorld, tol_deg: float = 0.02) -> None:
    _, start = w.angles_deg()
    ang = _edge_angles(w)
    down = ang["down"] - start[:-1]
    up = ang["up"] - start[1:]
    h = w.height_map()
    src_left = h[:, :-1] >= h[:, 1:]
    across = ang["across"] - np.where(src_left, start[:, :-1], start[:, 1:])
    worst = max(float(down.max()), float(up.max()), float(across.max()))
    assert worst <= tol_deg, f"an edge stands {worst:.3f} deg above its start angle"


def test_after_settling_no_slope_is_steeper_than_repose() -> None:
    w = _world(7)
    for u, v in [(30.0, 38.0), (30.0, 38.0), (25.0, 30.0), (45.0, 20.0)]:
        w.excavate_at(u, v)
        _assert_at_rest(w)


# --- avalanches -------------------------------------------------------------------


def test_pit_fills_from_upslope_and_fails_farther_at_30_degrees() -> None:
    reach: dict[float, list[float]] = {18.0: [], 30.0: []}
    for tilt in (18.0, 30.0):
        for seed in (11, 12):
            w = _world(seed, tilt_deg=tilt)
            u, v = LEG
            before = w.height_map()
            report = w.excavate_at(u, v)
            after = w.height_map()
            cfg = w.config
            dx = cfg.cell_cm
            # the pit was refilled: its floor lies above the circle the tip cut
            i, j = int(v / dx), int(u / dx)
            assert after[i, j] > cfg.leg_axis_height_cm - cfg.leg_reach_cm + 0.5
            # ... from upslope: the grains above the pit went down, more than those
            # beside it at the same distance
            up_loss = (before - after)[int((v - 15) / dx) : int((v - 6) / dx), j - 8 : j + 8].sum()
            side = (before - after)[i - 8 : i + 8, j + 24 : j + 40].sum()
            assert up_loss > 0.0
            assert up_loss > side
            assert report.moved_cm3 > 0.5 * report.removed_cm3
            reach[tilt].append(_upslope_reach(before, after, w, u, v))
    assert min(reach[18.0]) >= 4.0  # several cm upslope of the swept region
    assert np.mean(reach[30.0]) > 1.2 * np.mean(reach[18.0])


def test_repeated_digs_grow_the_avalanche() -> None:
    w = _world(13)
    u, v = LEG
    h0 = w.height_map()
    w.excavate_at(u, v)
    one = w.height_map()
    for _ in range(3):
        w.excavate_at(u, v)
    four = w.height_map()
    dx = w.config.cell_cm
    j = int(u / dx)
    pit = slice(int((v - 6) / dx), int((v + 6) / dx))
    assert four[pit, j - 4 : j + 4].min() < one[pit, j - 4 : j + 4].min()  # the pit deepens
    assert _upslope_reach(h0, four, w, u, v) > _upslope_reach(h0, one, w, u, v)


def test_two_digs_in_a_row_produce_similar_flows() -> None:
    w = _world(17)
    u, v = LEG
    h0 = w.height_map()
    w.excavate_at(u, v)
    h1 = w.height_map()
    w.excavate_at(u, v)
    h2 = w.height_map()
    d1 = (h1 - h0).ravel().astype(np.float64)
    d2 = (h2 - h1).ravel().astype(np.float64)
    corr = float(np.corrcoef(d1, d2)[0, 1])
    assert corr > 0.6, corr
    # ... and nothing alike happens at an unrelated place
    far = w.height_map()
    w.excavate_at(10.0, 15.0)
    d3 = (w.height_map() - far).ravel().astype(np.float64)
    assert float(np.corrcoef(d1, d3)[0, 1]) < 0.2


def test_throw_direction_follows_the_rotation_sign() -> None:
    u, v = LEG
    dx = GranularConfig().cell_cm
    band = slice(int((u - 2) / dx), int((u + 2) / dx))
    downhill = slice(int((v + 7) / dx), int((v + 12) / dx))
    uphill = slice(int((v - 12) / dx), int((v - 7) / dx))
    gains = {}
    for sgn in (1, -1):
        w = _world(19)
        h0 = w.height_map()
        w.excavate_at(u, v, sgn)
        d = w.height_map() - h0
        gains[sgn] = (float(d[downhill, band].sum()), float(d[uphill, band].sum()))
    assert gains[1][0] > 0.0 and gains[1][0] > gains[-1][0]  # +1: thrown downhill
    assert gains[-1][1] > gains[1][1]  # -1: thrown uphill
    with pytest.raises(ValueError, match="direction"):
        _world().excavate_at(u, v, 0)


# --- obstacles --------------------------------------------------------------------


def _moved(kind: str, du: float, dv: float, seed: int, digs: int = 3) -> float:
    w = _world(seed)
    u, v = LEG
    w.reset(seed, [(kind, u + du, v + dv)])
    p0 = w.obstacle_poses()[0]
    for _ in range(digs):
        w.excavate_at(u, v)
    p1 = w.obstacle_poses()[0]
    return math.hypot(p1.u_cm - p0.u_cm, p1.v_cm - p0.v_cm)


def test_obstacle_displacement_falls_with_distance_from_the_excavation() -> None:
    seeds = (21, 22)
    near = [_moved("hemisphere", 0.0, -10.0, s) for s in seeds]
    mid = [_moved("hemisphere", 0.0, -17.0, s) for s in seeds]
    far = [_moved("hemisphere", 0.0, -27.0, s) for s in seeds]
    side = [_moved("hemisphere", 14.0, -10.0, s) for s in seeds]
    assert np.mean(near) > np.mean(mid) > np.mean(far)
    assert np.mean(near) > 1.0
    assert np.mean(side) < 0.5 * np.mean(near)


def test_obstacles_move_mostly_downhill() -> None:
    w = _world(23)
    u, v = LEG
    w.reset(23, [("hemisphere", u + 1.0, v - 12.0)])
    p0 = w.obstacle_poses()[0]
    for _ in range(3):
        w.excavate_at(u, v)
    p1 = w.obstacle_poses()[0]
    assert p1.v_cm - p0.v_cm > 1.0
    assert abs(p1.u_cm - p0.u_cm) < p1.v_cm - p0.v_cm


def test_heavier_obstacles_move_less() -> None:
    light = [_moved("hemisphere", 0.0, -13.0, s) for s in (31, 32)]
    heavy = [_moved("hemisphere_heavy", 0.0, -13.0, s) for s in (31, 32)]
    assert SHAPES["hemisphere_heavy"].mass_rel == 4 * SHAPES["hemisphere"].mass_rel
    assert np.mean(light) > 1.0
    assert np.mean(heavy) < 0.7 * np.mean(light)


def test_obstacles_never_overlap_and_stay_in_the_tank() -> None:
    w = _world(37)
    u, v = LEG
    w.reset(
        37,
        [
            ("hemisphere", u, v - 9),
            ("star", u + 1, v - 13),
            ("cuboid", u - 2, v - 17),
            ("hemisphere_heavy", u + 2, v - 21),
        ],
    )
    for _ in range(6):
        w.excavate_at(u, v)
        poses = w.obstacle_poses()
        for a in range(len(poses)):
            pa = poses[a]
            ra = SHAPES[pa.kind].radius_cm
            assert ra <= pa.u_cm <= 60 - ra and ra <= pa.v_cm <= 60 - ra
            for pb in poses[a + 1 :]:
                gap = math.hypot(pa.u_cm - pb.u_cm, pa.v_cm - pb.v_cm)
                assert gap >= ra + SHAPES[pb.kind].radius_cm - 1e-6


def test_obstacles_rest_on_the_grains() -> None:
    w = _world(41)
    w.reset(41, [("hemisphere", 30.0, 25.0)])
    p = w.obstacle_poses()[0]
    assert abs(p.z_cm - w.surface_height_at(p.u_cm, p.v_cm)) < 0.3


# --- reproducibility and the World protocol ----------------------------------------


def test_same_seed_reproduces_a_trial_and_other_seeds_differ() -> None:
    def trial(seed: int) -> tuple[np.ndarray, list[tuple[float, float]]]:
        w = _world(seed)
        w.reset(seed, [("hemisphere", 30.0, 24.0)])
        for _ in range(3):
            w.excavate_at(*LEG)
        return w.height_map(), [(p.u_cm, p.v_cm) for p in w.obstacle_poses()]

    h_a, p_a = trial(5)
    h_b, p_b = trial(5)
    h_c, _ = trial(6)
    assert np.array_equal(h_a, h_b) and p_a == p_b
    assert not np.array_equal(h_a, h_c)
    assert float(np.abs(h_a - h_c).max()) > 0.05


def test_a_slope_prepared_beforehand_resets_as_a_reset_does() -> None:
    obstacles = [("star", 30.0, 24.0), ("hemisphere", 20.0, 30.0)]

    def trial(w: GranularWorld) -> tuple[np.ndarray, list[tuple[float, float, float]]]:
        for _ in range(2):
            w.excavate_at(*LEG)
        return w.height_map(), [(p.u_cm, p.v_cm, p.yaw) for p in w.obstacle_poses()]

    a = _world(1)
    a.reset(7, obstacles)
    b = _world(1)
    before = b.height_map()
    slope = b.prepare_slope(7)
    assert np.array_equal(b.height_map(), before)  # preparing touches nothing (no lock)
    b.reset(7, obstacles, slope=slope)
    h_a, p_a = trial(a)
    h_b, p_b = trial(b)
    assert np.array_equal(h_a, h_b) and p_a == p_b
    with pytest.raises(ValueError, match="one reset"):
        b.reset(7, slope=slope)
    with pytest.raises(ValueError, match="seed 8"):
        b.reset(9, slope=b.prepare_slope(8))


def test_turn_leg_in_small_steps_equals_one_excavation() -> None:
    u, v = LEG
    a = _world(43)
    a.reset(43, [("hemisphere", u, v - 12)])
    b = _world(43)
    b.reset(43, [("hemisphere", u, v - 12)])
    a.set_gantry(u * 10, v * 10)
    a.excavate_at(u, v)
    world = LockedWorld(b)
    world.set_gantry(u * 10, v * 10)
    steps = np.full(333, 1.0 / 333)
    steps[::7] *= 1.5
    steps *= 1.0 / steps.sum()
    for k, step in enumerate(steps):
        world.turn_leg(0, float(step))
        if k == 100:
            assert b.digs == 0  # the tip has not reached the bottom yet
    assert b.digs == 1
    assert np.array_equal(a.height_map(), b.height_map())
    assert a.obstacle_poses() == b.obstacle_poses()
    world.turn_leg(5, 3.0)  # an unknown node digs nothing
    assert b.digs == 1


def test_an_avalanche_reached_through_turn_leg_runs_in_slices() -> None:
    from drivers.sim.render import RenderConfig

    u, v = LEG
    quiet = RenderConfig(noise=False, shadows=False, left_band=False)
    w = GranularWorld(GranularConfig(), seed=59, render=quiet)
    w.reset(59, [("hemisphere", u, v - 12)])
    w.set_gantry(u * 10, v * 10)
    w.turn_leg(0, 0.49)
    before = w.render_depth()
    w.turn_leg(0, 0.02)  # the tip passes the bottom: the sweep is dug at once
    assert w.digs == 1 and w.avalanche_pending
    during = w.render_depth()  # the camera still sees the slope as before the dig
    x, y = (round(c) for c in w.renderer.slope_to_pixel(u, v - 12))
    upslope = (slice(y - 40, y + 20), slice(x - 40, x + 40))
    assert np.array_equal(before[upslope], during[upslope])
    slices = 1
    while not w.advance_avalanche(0.001):  # settled in slices, as a caller may
        slices += 1
        assert w.avalanche_pending
    assert slices > 1 and not w.avalanche_pending
    poses = w.obstacle_poses()
    assert not np.array_equal(before[upslope], w.render_depth()[upslope])
    ref = GranularWorld(GranularConfig(), seed=59, render=quiet)
    ref.reset(59, [("hemisphere", u, v - 12)])
    ref.excavate_at(u, v)
    assert poses == ref.obstacle_poses()
    assert np.array_equal(w.height_map(), ref.height_map())


def test_quadruped_legs_dig_where_they_stand() -> None:
    w = _world(
        47,
        gantry_leg_nodes=(),
        fixed_leg_nodes=(1, 2),
        fixed_leg_u_cm=(20.0, 40.0),
        fixed_leg_v_cm=(40.0, 40.0),
    )
    h0 = w.height_map()
    w.set_gantry(100.0, 100.0)  # no leg rides the gantry
    w.turn_leg(2, 1.0)
    d = w.height_map() - h0
    dx = w.config.cell_cm
    row = int(40.0 / dx)
    assert d[row, int(40.0 / dx)] < -0.5
    assert abs(float(d[row, int(20.0 / dx)])) < 0.05
    assert w.leg_position(1) == (20.0, 40.0)


def test_queries_are_copies_and_consistent() -> None:
    w = _world(53)
    h = w.height_map()
    h[:] = 99.0
    assert float(w.height_map().max()) < 5.0
    hm = w.height_map()
    dx = w.config.cell_cm
    for i, j in [(10, 20), (120, 77), (200, 230)]:
        assert w.surface_height_at((j + 0.5) * dx, (i + 0.5) * dx) == pytest.approx(
            float(hm[i, j]), abs=1e-6
        )


def test_the_gantry_leaves_a_dig_only_after_its_avalanche() -> None:
    """The leg moved away at once after a dig: the avalanche ran with the leg where it
    dug, as it does on the rig (over long before a trial moves on), so the obstacles it
    stopped stay stopped."""
    u, v = LEG
    placed = [("hemisphere", u, v - 6), ("hemisphere", u + 1.0, v - 14)]
    moved, ref = _world(61), _world(61)
    for w in (moved, ref):
        w.reset(61, placed)
        w.set_gantry(u * 10, v * 10)
    ref.excavate_at(u, v)
    moved.turn_leg(0, 1.0)
    assert moved.avalanche_pending
    away = ((u + 12.0) * 10, v * 10)
    moved.set_gantry(*away)
    assert not moved.avalanche_pending
    ref.set_gantry(*away)
    assert moved.obstacle_poses() == ref.obstacle_poses()
    assert np.array_equal(moved.height_map(), ref.height_map())
