"""Depth frames of the simulated slope."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from drivers.sim.granular import GranularConfig, GranularWorld
from drivers.sim.render import RenderConfig
from drivers.sim.world import DepthCameraModel, LockedWorld

FLAT = replace(GranularConfig(), roughness_mm=0.0)
STRAIGHT = RenderConfig(pitch_deg=0.0, distance_mm=600.0)


def _patch(depth: np.ndarray, x: float, y: float, r: int = 3) -> np.ndarray:
    xi, yi = round(x), round(y)
    return depth[yi - r : yi + r + 1, xi - r : xi + r + 1]


def test_flat_world_renders_the_configured_distance() -> None:
    w = GranularWorld(FLAT, seed=1, render=STRAIGHT)
    w.set_gantry(550.0, 550.0)  # leg and arm out of the way, in the lower right corner
    depth = w.render_depth()
    cam = w.camera
    assert depth.shape == (cam.height, cam.width) and depth.dtype == np.uint16
    centre = _patch(depth, cam.ppx, cam.ppy, 10)
    valid = centre[centre > 0].astype(float)
    assert abs(float(np.median(valid)) - 600.0) <= 1.0
    # noise of a D435: about a millimetre or two here, growing with distance
    assert 0.5 < float(valid.std()) < 4.0
    exact = w.exact_depth_mm()
    assert float(exact[int(cam.ppy), int(cam.ppx)]) == pytest.approx(600.0, abs=0.01)


def test_noise_grows_with_distance() -> None:
    near = GranularWorld(FLAT, seed=2, render=replace(STRAIGHT, distance_mm=400.0))
    far = GranularWorld(FLAT, seed=2, render=replace(STRAIGHT, distance_mm=900.0))
    stds = []
    for w in (near, far):
        w.set_gantry(550.0, 550.0)
        patch = _patch(w.render_depth(), w.camera.ppx, w.camera.ppy, 15).astype(float)
        stds.append(float(patch[patch > 0].std()))
    assert stds[1] > 3.0 * stds[0]


def test_pitched_camera_sees_downhill_farther() -> None:
    w = GranularWorld(FLAT, seed=3)
    w.set_gantry(550.0, 550.0)
    exact = w.exact_depth_mm()
    assert float(exact[110, 320]) < float(exact[370, 320]) - 20.0  # the release's crop rows


def test_obstacles_appear_nearer_than_the_surface() -> None:
    w = GranularWorld(FLAT, seed=4, render=replace(STRAIGHT, noise=False))
    w.reset(4, [("hemisphere", 20.0, 20.0), ("cuboid", 40.0, 20.0)])
    w.set_gantry(550.0, 550.0)
    depth = w.render_depth().astype(float)
    r = w.renderer
    surface = float(np.median(_patch(depth, *r.slope_to_pixel(30.0, 12.0))))
    for pose in w.obstacle_poses():
        top = 2.5 if pose.kind == "hemisphere" else 2.0
        x, y = r.slope_to_pixel(pose.u_cm, pose.v_cm, pose.z_cm + top)
        seen = float(np.median(_patch(depth, x, y, 1)))
        assert surface - seen == pytest.approx(top * 10.0, abs=3.0)


def test_gantry_arm_and_leg_are_visible_and_follow_the_carriage() -> None:
    w = GranularWorld(FLAT, seed=5, render=replace(STRAIGHT, noise=False))
    w.set_gantry(300.0, 300.0)
    depth = w.render_depth().astype(float)
    r = w.renderer
    surface = r.depth_of(45.0, 30.0)
    # the parked leg stands up to its reach above the axis
    cfg = w.config
    x, y = r.slope_to_pixel(30.0, 30.0, cfg.leg_axis_height_cm + cfg.leg_reach_cm)
    assert float(depth[round(y), round(x)]) < surface - 50.0
    # the arm, left of the leg, running downhill out of the tank
    for v in (35.0, 45.0, 52.0):
        x, y = r.slope_to_pixel(30.0 - 1.0 - 6.5, v, 9.0)
        assert float(depth[round(y), round(x)]) < r.depth_of(30.0 - 7.5, v) - 80.0
    # moved away, the arm is gone from there and the surface shows
    w.set_gantry(100.0, 100.0)
    depth = w.render_depth().astype(float)
    x, y = r.slope_to_pixel(22.5, 50.0)
    assert float(depth[round(y), round(x)]) == pytest.approx(r.depth_of(22.5, 50.0), abs=2.0)


def test_the_rotating_leg_is_drawn_at_its_angle() -> None:
    w = GranularWorld(FLAT, seed=6, render=replace(STRAIGHT, noise=False))
    w.set_gantry(300.0, 300.0)
    up = w.exact_depth_mm()
    w.turn_leg(0, 0.25)  # tip pointing upslope, level with the axis
    quarter = w.exact_depth_mm()
    x, y = w.renderer.slope_to_pixel(30.0, 30.0 - 0.8 * w.config.leg_reach_cm, 1.0)
    assert float(quarter[round(y), round(x)]) < float(up[round(y), round(x)]) - 5.0
    assert w.digs == 0


def test_holes_are_present() -> None:
    w = GranularWorld(FLAT, seed=7)
    w.set_gantry(300.0, 300.0)
    depth = w.render_depth()
    assert np.all(depth[:, :10] == 0)  # the D435's invalid band at the left edge
    inner = depth[:, 60:]
    frac = float(np.mean(inner == 0))
    assert 0.0003 < frac < 0.05
    # occlusion shadow: just left of the arm's left edge there is no depth
    r = w.renderer
    x, y = r.slope_to_pixel(30.0 - 1.0 - 9.0, 45.0, 9.0)
    row = depth[round(y), round(x) - 8 : round(x) - 1]
    assert np.any(row == 0)
    clean = GranularWorld(
        FLAT, seed=7, render=replace(RenderConfig(), noise=False, shadows=False, left_band=False)
    )
    assert np.all(clean.render_depth() > 0)


def test_pixel_and_slope_round_trip() -> None:
    w = GranularWorld(FLAT, seed=8)
    r = w.renderer
    for u, v, h in [(30.0, 30.0, 0.0), (10.0, 50.0, 2.0), (55.0, 5.0, -1.0)]:
        x, y = r.slope_to_pixel(u, v, h)
        assert r.pixel_to_slope(x, y, h) == pytest.approx((u, v), abs=1e-6)
    x, y = r.slope_to_pixel(*RenderConfig().look_at_cm)
    assert (x, y) == pytest.approx((w.camera.ppx, w.camera.ppy), abs=1e-6)


def test_render_config_validation() -> None:
    for bad, field in [
        ({"distance_mm": 50.0}, "distance_mm"),
        ({"dropout_rate": 1.5}, "dropout_rate"),
        ({"pitch_deg": 60.0}, "pitch_deg"),
        ({"iterations": 0}, "iterations"),
    ]:
        with pytest.raises(ValueError, match=field):
            replace(RenderConfig(), **bad)  # type: ignore[arg-type]


def test_world_protocol_and_speed() -> None:
    cam = DepthCameraModel(width=424, height=240, fx=210.0, fy=210.0, ppx=212.0, ppy=120.0)
    w = LockedWorld(GranularWorld(seed=9, camera=cam))
    assert w.render_depth().shape == (240, 424)
    full = GranularWorld(seed=9)
    full.render_depth()
    t0 = time.perf_counter()
    for _ in range(10):
        full.render_depth()
    per_frame = (time.perf_counter() - t0) / 10
    assert per_frame < 0.05  # a few ms when the machine is idle; 15 fps needs < 67 ms


def test_a_frame_follows_the_seed_and_the_scene_not_the_frames_before_it() -> None:
    """The noise of a frame is drawn from the trial's seed and what the frame shows: two
    worlds that did the same things give the same frames, however many frames each
    rendered meanwhile (a streaming camera renders as many as wall time allows)."""
    u, v = 30.0, 34.0
    a, b, other = (GranularWorld(seed=s) for s in (21, 21, 22))
    for w in (a, b, other):
        w.reset(w.seed, [("hemisphere", u, v - 10.0)])
    for _ in range(4):
        a.render_depth()
    first = b.render_depth()
    assert np.array_equal(a.render_depth(), first)
    assert not np.array_equal(other.render_depth(), first)  # another seed, other noise
    for w in (a, b):
        w.set_gantry(u * 10.0, v * 10.0)
        for _ in range(50 if w is a else 2):  # one revolution, in steps of its own
            w.turn_leg(0, 1.0 / (50 if w is a else 2))
            if w is a:
                w.render_depth()
    assert a.obstacle_poses() == b.obstacle_poses()
    after = b.render_depth()
    assert np.array_equal(a.render_depth(), after)
    # the scene changed: so did the noise, also where the slope is as it was
    far = (slice(400, 470), slice(500, 620))
    assert not np.array_equal(after[far], first[far])


def test_the_leg_is_drawn_at_its_angle_within_the_turn() -> None:
    """A leg parked after 17 turns or after 3 looks the same: the frame (and its noise)
    does not depend on how many excavations came before, nor on how the turns were summed."""
    a, b = GranularWorld(seed=23), GranularWorld(seed=23)
    a._legs[0].rev = 17.0 + 3e-15  # float rounding of a sum of many small steps
    b._legs[0].rev = 3.0
    assert a.scene_boxes() == b.scene_boxes()
    assert np.array_equal(a.render_depth(), b.render_depth())
    b._legs[0].rev = 3.25  # a quarter turn on: the C is drawn elsewhere
    assert a.scene_boxes() != b.scene_boxes()
