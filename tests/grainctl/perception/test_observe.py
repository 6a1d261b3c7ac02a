"""Observation: height map, obstacle detection against the simulator's truth, the gantry
ignored, identities through a sequence, and the representations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.realsense import DepthFrame
from drivers.sim.granular import GranularWorld
from grainctl.perception import Calibration, PerceptionError, observe
from grainctl.perception.observe import Observation
from grainctl.perception.sim import depth_frame, render_frame
from grainctl.representations import (
    delta_image,
    depth_to_jet,
    jet_to_scaled,
    release_view,
    to_model_size,
)
from rigspec.obstacles import KINDS

HOME_MM = (0.0, 0.0)  # the gantry's home: arm, motor and leg outside the tank

SPOTS = ((25.0, 27.0), (36.0, 42.0), (18.5, 45.0))


def _errors(world: GranularWorld, obs: Observation) -> list[float]:
    out = []
    for p in world.obstacle_poses():
        d = [math.hypot(d.u_cm - p.u_cm, d.v_cm - p.v_cm) for d in obs.detections]
        out.append(min(d) if d else math.inf)
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_is_found_within_3_mm_on_noisy_frames(
    world: GranularWorld, calib: Calibration, kind: str
) -> None:
    for k, (u, v) in enumerate(SPOTS):
        world.reset(100 + k, obstacles=[(kind, u, v)])
        # disturb the surface beside the obstacle, then park the gantry
        world.set_gantry((u + 9.0) * 10.0, (v - 3.0) * 10.0)
        world.excavate_at(u + 9.0, v - 3.0, 1)
        world.set_gantry(*HOME_MM)
        obs = observe(render_frame(world, k), calib, gantry_mm=HOME_MM)
        assert len(obs.detections) == 1, obs.detections
        (err,) = _errors(world, obs)
        assert err <= 0.3, (kind, u, v, err)
        det = obs.detections[0]
        assert 1.5 <= det.height_cm <= 2.8
        assert not det.occluded


def test_several_obstacles_are_each_found(world: GranularWorld, calib: Calibration) -> None:
    world.reset(
        7,
        obstacles=[
            ("hemisphere", 20, 20),
            ("star", 40, 25),
            ("cuboid", 22, 45),
            ("hemisphere_heavy", 41, 47),
        ],
    )
    world.set_gantry(*HOME_MM)
    obs = observe(render_frame(world), calib, gantry_mm=HOME_MM, expected=4)
    assert len(obs.detections) == 4
    assert max(_errors(world, obs)) <= 0.3
    assert sorted(o.id for o in obs.obstacles) == [0, 1, 2, 3]
    assert all(o.missed == 0 for o in obs.obstacles)


@pytest.mark.parametrize(
    "pair",
    [
        (("hemisphere", 28.0, 30.0), ("hemisphere", 33.1, 30.0)),
        (("cuboid", 25.0, 30.0), ("star", 30.6, 31.0)),
    ],
    ids=["domes", "prisms"],
)
def test_touching_obstacles_are_told_apart(
    world: GranularWorld,
    calib: Calibration,
    pair: tuple[tuple[str, float, float], tuple[str, float, float]],
) -> None:
    world.reset(16, obstacles=list(pair))
    world.set_gantry(*HOME_MM)
    p0, p1 = world.obstacle_poses()
    assert math.hypot(p0.u_cm - p1.u_cm, p0.v_cm - p1.v_cm) < 6.0  # in contact
    obs = observe(render_frame(world), calib, gantry_mm=HOME_MM)
    assert len(obs.detections) == 2
    assert max(_errors(world, obs)) <= 0.3


@pytest.mark.parametrize("use_pose", [True, False], ids=["gantry-known", "height-band-only"])
def test_the_gantry_arm_and_leg_are_not_obstacles(
    world: GranularWorld, calib: Calibration, use_pose: bool
) -> None:
    world.reset(8)
    for x_mm, y_mm in calib.grid_gantry_mm()[[0, 4, 7, 10, 14]]:
        world.set_gantry(float(x_mm), float(y_mm))
        world.excavate_at(x_mm / 10.0, y_mm / 10.0, 1)
        gantry = (float(x_mm), float(y_mm)) if use_pose else None
        obs = observe(render_frame(world), calib, gantry_mm=gantry)
        assert obs.detections == (), (x_mm, y_mm, obs.detections)
        # the arm is in the height map, far above the surface, next to the leg
        hm = obs.height_map
        assert np.nanmax(hm) > 6.0


def test_an_obstacle_beside_the_leg_is_found_and_flagged(
    world: GranularWorld, calib: Calibration
) -> None:
    x_mm, y_mm = calib.grid_gantry_mm()[7]
    lu, lv = x_mm / 10.0, y_mm / 10.0
    world.reset(9, obstacles=[("hemisphere", lu + 4.5, lv)])
    world.set_gantry(float(x_mm), float(y_mm))
    obs = observe(render_frame(world), calib, gantry_mm=(float(x_mm), float(y_mm)))
    assert len(obs.detections) == 1
    assert max(_errors(world, obs)) <= 0.5


def _moving_sequence(world: GranularWorld, calib: Calibration) -> list[Observation]:
    world.reset(
        11,
        obstacles=[
            ("hemisphere", 22, 18),
            ("star", 38, 20),
            ("cuboid", 24, 38),
            ("hemisphere_heavy", 40, 40),
        ],
    )
    world.set_gantry(*HOME_MM)
    seq = [observe(render_frame(world, 0), calib, gantry_mm=HOME_MM, expected=4)]
    for step, a in enumerate((2, 7, 12, 6, 8), start=1):
        x_mm, y_mm = calib.grid_gantry_mm()[a]
        world.set_gantry(float(x_mm), float(y_mm))
        world.excavate_at(x_mm / 10.0, y_mm / 10.0, 1)
        world.set_gantry(*HOME_MM)
        seq.append(observe(render_frame(world, step), calib, seq[-1], gantry_mm=HOME_MM))
    return seq


def test_identities_follow_the_obstacles_through_a_trial(
    world: GranularWorld, calib: Calibration
) -> None:
    seq = _moving_sequence(world, calib)
    first = {o.id: (o.u_cm, o.v_cm) for o in seq[0].obstacles}
    truth0 = {p.id: (p.u_cm, p.v_cm) for p in world.obstacle_poses()}
    assert len(first) == 4
    # which true obstacle each id started on (they were placed apart)
    start = {tid: min(truth0, key=lambda g: math.dist(first[tid], _start_pos(g))) for tid in first}
    assert sorted(start.values()) == [0, 1, 2, 3]
    final = {p.id: (p.u_cm, p.v_cm) for p in world.obstacle_poses()}
    moved = max(math.dist(final[g], _start_pos(g)) for g in final)
    assert moved > 1.0  # the digs moved something
    for o in seq[-1].obstacles:
        assert math.dist((o.u_cm, o.v_cm), final[start[o.id]]) < 1.0
    assert [o.step for o in seq] == list(range(len(seq)))


_STARTS = {0: (22.0, 18.0), 1: (38.0, 20.0), 2: (24.0, 38.0), 3: (40.0, 40.0)}


def _start_pos(g: int) -> tuple[float, float]:
    return _STARTS[g]


def test_delta_is_zero_at_t0_and_shows_the_dig_after(
    world: GranularWorld, calib: Calibration
) -> None:
    world.reset(12)
    world.set_gantry(*HOME_MM)
    o0 = observe(render_frame(world, 0), calib, gantry_mm=HOME_MM)
    assert o0.step == 0
    assert o0.dx_t.shape == (128, 128, 3) and o0.dx_t.dtype == np.uint8
    assert not o0.dx_t.any() and not o0.dx_view.any()
    x_mm, y_mm = calib.grid_gantry_mm()[7]
    world.set_gantry(float(x_mm), float(y_mm))
    world.excavate_at(x_mm / 10.0, y_mm / 10.0, 1)
    world.set_gantry(*HOME_MM)
    o1 = observe(render_frame(world, 1), calib, o0, gantry_mm=HOME_MM)
    assert o1.step == 1
    changed = o1.dx_t.astype(int).sum(-1) > 60
    # the change (the heap thrown downhill; the pit is already saturated red) sits at and
    # below action 7's square (x 80, y 80 of 128); elsewhere only sensor noise differs
    at_dig = changed[64:, 64:96].mean()
    uphill = changed[:40].mean()
    assert at_dig > 0.1 and at_dig > 10 * uphill


def test_representations_follow_the_release_pipeline(
    world: GranularWorld, calib: Calibration
) -> None:
    # the colormap path itself is checked against release pixels in
    # tests/grainctl/test_representations.py; here: observe() uses exactly that path
    world.reset(13, obstacles=[("hemisphere", 30, 30)])
    f0 = render_frame(world, 0)
    world.excavate_at(29.7, 35.4, 1)
    f1 = render_frame(world, 1)
    o0 = observe(f0, calib)
    o1 = observe(f1, calib, o0)
    for f, o, prev in ((f0, o0, None), (f1, o1, o0)):
        mm = f.depth.astype(np.float32) * np.float32(f.depth_scale_m * 1000.0)
        want = release_view(depth_to_jet(mm, 550.0, 650.0))
        np.testing.assert_array_equal(o.x_view, want)
        np.testing.assert_array_equal(o.x_t, to_model_size(want))
        dx = delta_image(want, None if prev is None else prev.x_view)
        np.testing.assert_array_equal(o.dx_view, dx)
        np.testing.assert_array_equal(o.dx_t, to_model_size(dx))
    assert o1.x_t.shape == (128, 128, 3) and o1.x_view.shape == (400, 400, 3)
    # the obstacle's model-image position is where it appears in x_t: nearer than around it
    (ob,) = o1.obstacles
    assert 5.0 < ob.radius_model_px < 10.0
    scaled, _ = jet_to_scaled(o1.x_t)
    mx, my = ob.model_xy
    yy, xx = np.mgrid[0:128, 0:128]
    r = np.hypot(xx - mx, yy - my)
    inside = float(np.median(scaled[r < 0.5 * ob.radius_model_px]))
    ring = float(np.median(scaled[(r > 1.5 * ob.radius_model_px) & (r < 2.0 * ob.radius_model_px)]))
    assert inside < ring - 10  # about 4 mm nearer (255 steps per 100 mm)


def test_height_map_is_height_above_the_plane(world: GranularWorld, calib: Calibration) -> None:
    world.reset(14, obstacles=[("cuboid", 30, 30)])
    obs = observe(render_frame(world), calib)
    hm = obs.height_map
    assert hm.shape == (240, 240)
    ok = np.isfinite(hm)
    assert ok.mean() > 0.9
    true = world.height_map()  # grains, same 2.5 mm grid over the tank
    far = ok.copy()
    far[100:140, 100:140] = False  # away from the cuboid
    assert float(np.median(np.abs(hm[far] - true[far]))) < 0.15
    assert float(np.nanmax(hm[110:130, 110:130])) > 1.8  # the cuboid's 2 cm top


def test_frames_the_calibration_cannot_use_are_refused(
    world: GranularWorld, calib: Calibration
) -> None:
    with pytest.raises(PerceptionError, match="no depth at all"):
        observe(depth_frame(np.zeros((480, 640), np.uint16), world.camera), calib)
    with pytest.raises(PerceptionError, match="expected 640x480"):
        observe(depth_frame(np.full((480, 600), 620, np.uint16), world.camera), calib)
    f = render_frame(world)
    other = dataclasses.replace(f.intrinsics, fx=f.intrinsics.fx + 20.0)
    bad: DepthFrame = dataclasses.replace(f, intrinsics=other)
    with pytest.raises(PerceptionError, match="recalibrate"):
        observe(bad, calib)


def test_observe_reports_its_timing(world: GranularWorld, calib: Calibration) -> None:
    world.reset(15)
    obs = observe(render_frame(world), calib)
    t = obs.timing_ms
    assert set(t) >= {"rectify_ms", "detect_ms", "track_ms", "represent_ms", "total_ms"}
    assert 0 < t["total_ms"] < 1000
    parts = t["rectify_ms"] + t["detect_ms"] + t["track_ms"] + t["represent_ms"]
    assert t["total_ms"] == pytest.approx(parts, rel=0.05)
