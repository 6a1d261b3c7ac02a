"""The slope view: heights and overlays drawn where their slope cm say, at a fixed scale."""

from __future__ import annotations

import cv2
import numpy as np

from drivers.sim.granular import GranularWorld
from grainctl.perception import Calibration
from grainctl.perception import slope_view as sv
from grainctl.perception.sim import render_frame
from grainctl.store import ObstaclePos, StepRecord
from tests.grainctl.perception.conftest import HOME_MM

K = sv.PX_PER_CM
TANK = (60.0, 60.0)
# the obstacle circle's colour for id 0 (BGR)
RED = np.array(sv.COLOURS[0], np.int16)


def _near(img: np.ndarray, colour: np.ndarray, tol: int = 30) -> np.ndarray:
    """``(H, W)`` bool: pixels within ``tol`` of ``colour`` on every channel."""
    return np.all(np.abs(img.astype(np.int16) - colour) <= tol, axis=-1)


def test_the_geometry_is_an_affine_map_at_the_fixed_scale() -> None:
    geo = sv.view_geometry(TANK)
    assert (geo["width"], geo["height"]) == (600, 600)
    to_px, to_cm = np.array(geo["slope_to_pixel"]), np.array(geo["pixel_to_slope"])
    assert np.allclose(to_px @ [12.5, 40.0, 1.0], [125.0, 400.0, 1.0])
    assert np.allclose(to_cm @ to_px, np.eye(3))


def test_an_obstacle_is_drawn_as_a_circle_at_its_slope_cm() -> None:
    scene = sv.SlopeScene(tank_cm=TANK, obstacles=(sv.Point(20.0, 35.0, 0),))
    img = sv.render(scene)
    assert img.shape == (600, 600, 3)
    ys, xs = np.nonzero(_near(img, RED))
    assert len(xs) > 100
    # a ring around (200, 350) px of radius 2.5 cm
    assert abs(xs.mean() - 200) < 2 and abs(ys.mean() - 350) < 2
    r = np.hypot(xs - 200, ys - 350)
    assert abs(np.median(r) - sv.OBSTACLE_RADIUS_CM * K) < 2
    # nothing of that colour anywhere else
    assert r.max() < sv.OBSTACLE_RADIUS_CM * K + 4


def test_the_workspace_outline_lies_inside_the_picture() -> None:
    box = (10.0, 20.0, 50.0, 45.0)
    img = sv.render(sv.SlopeScene(tank_cm=TANK, regions=(box,)))
    outline = _near(img, np.array((0, 230, 255), np.int16), tol=10)
    ys, xs = np.nonzero(outline)
    assert len(xs) > 0
    assert abs(xs.min() - 100) <= 1 and abs(xs.max() - 500) <= 1
    assert abs(ys.min() - 200) <= 1 and abs(ys.max() - 450) <= 1
    assert not outline[300, 300]  # an outline, not a filled box


def test_a_trajectory_runs_through_the_step_positions() -> None:
    steps = [
        _step(0, [(0, 20.0, 10.0)], action=3, after=[(0, 25.0, 20.0)]),
        _step(1, [(0, 25.0, 20.0)], action=4, after=[(0, 30.0, 32.0)]),
        _step(2, [(0, 30.0, 32.0)]),
    ]
    paths = sv.trajectories(steps)
    assert paths == {0: [(20.0, 10.0), (25.0, 20.0), (30.0, 32.0)]}
    assert sv.trajectories(steps, upto=1) == {0: [(20.0, 10.0), (25.0, 20.0)]}
    img = sv.render(sv.SlopeScene(tank_cm=TANK, paths=paths))
    line = _near(img, RED)
    for (u0, v0), (u1, v1) in zip(paths[0], paths[0][1:], strict=False):
        for t in np.linspace(0.0, 1.0, 7):
            x, y = round((u0 + t * (u1 - u0)) * K), round((v0 + t * (v1 - v0)) * K)
            assert line[y - 2 : y + 3, x - 2 : x + 3].any(), (x, y)
    assert not line[100, 500]  # away from the path


def test_the_trajectory_keeps_the_trials_own_obstacles() -> None:
    ids = {"obstacle_ids": [4]}
    steps = [_step(0, [(4, 20.0, 10.0), (9, 50.0, 50.0)], predictions=ids)]
    assert sv.trajectories(steps) == {4: [(20.0, 10.0)]}


def test_a_prediction_with_spread_draws_its_ellipse() -> None:
    doc = {
        "chosen": 1,
        "decision": {
            "predictions": {"0": [[10.0, 10.0], [30.0, 30.0]]},
            "spread": {"0": [[0.5, 0.5], [3.0, 1.5]]},
        },
    }
    (p,) = sv.predicted_outcomes(doc)
    assert (p.x_cm, p.y_cm, p.id, p.spread_cm) == (30.0, 30.0, 0, (3.0, 1.5))
    img = sv.render(sv.SlopeScene(tank_cm=TANK, predictions=(p,)))
    magenta = _near(img, np.array((255, 0, 255), np.int16))
    ys, xs = np.nonzero(magenta)
    assert abs(xs.max() - 330) <= 2 and abs(ys.max() - 315) <= 2  # 3 cm across, 1.5 downhill
    assert magenta[300, 300]  # the dot


def test_the_height_map_shows_an_obstacle_where_it_lies(
    world: GranularWorld, calib: Calibration
) -> None:
    world.reset(5, obstacles=[("hemisphere", 22.0, 38.0)])
    world.set_gantry(*HOME_MM)
    frame = render_frame(world)
    heights = sv.height_map(calib.check_frame(frame), calib)
    img = sv.render(sv.SlopeScene(tank_cm=TANK, heights=heights, roi_cm=calib.config.roi_cm))
    grey = img.mean(axis=-1)
    # the obstacle's top is the brightest part of the slope around it
    patch = grey[300:460, 140:300]
    y, x = np.unravel_index(int(np.argmax(patch)), patch.shape)
    (pose,) = world.obstacle_poses()
    assert abs(x + 140 - pose.u_cm * K) < 15 and abs(y + 300 - pose.v_cm * K) < 15
    assert grey[int(pose.v_cm * K), int(pose.u_cm * K)] > grey[100, 500] + 20
    # the stored frame (mm) gives the same map
    mm = (np.asarray(frame.depth, np.float64) * frame.depth_scale_m * 1000).round()
    again = sv.height_map_from_mm(mm.astype(np.uint16), calib)
    ok = np.isfinite(heights) & np.isfinite(again)
    assert ok.mean() > 0.9 and np.abs(heights[ok] - again[ok]).max() < 0.2


def test_a_captioned_picture_is_a_png_with_the_strip_below() -> None:
    png = sv.render_png(sv.SlopeScene(tank_cm=TANK, caption="trial 1 step 0"))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (600 + sv.CAPTION_PX, 600, 3)


def _step(
    index: int,
    before: list[tuple[int, float, float]],
    *,
    action: int | None = None,
    after: list[tuple[int, float, float]] | None = None,
    predictions: dict[str, object] | None = None,
) -> StepRecord:
    return StepRecord(
        trial_id=1,
        index=index,
        started_at=None,
        ended_at=None,
        recorded_at=0.0,
        action_index=action,
        action_pos_mm=None,
        obstacles_before=tuple(ObstaclePos(*o) for o in before),
        obstacles_after=tuple(ObstaclePos(*o) for o in after or ()),
        predictions=predictions,
        frame_path=None,
        frame_sha256=None,
        ground_truth=None,
    )
