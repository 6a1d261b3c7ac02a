"""Calibration: plane fit, the maps between pixels, slope cm, gantry mm and the model
image, the action grid, JSON, and the refusal of frames it cannot use."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.sim.granular import GranularWorld
from drivers.sim.render import RenderConfig
from grainctl.errors import GrainctlError
from grainctl.perception import (
    Calibration,
    PerceptionConfig,
    PerceptionError,
    calibrate,
    calibrate_command,
)
from grainctl.perception.sim import depth_frame, render_frame
from grainctl.representations import ActionGrid
from grainctl.store.export import release_centre_from_pixel


def _true_plane(world: GranularWorld) -> tuple[np.ndarray, float]:
    """Unit normal (camera frame, toward the camera) and distance along the optical axis
    (mm) of the simulated prepared surface, from the renderer's public projection."""
    r, cam = world.renderer, world.camera
    pts = []
    for u, v in ((5.0, 5.0), (55.0, 8.0), (30.0, 55.0)):
        x, y = r.slope_to_pixel(u, v)
        z = r.depth_of(u, v)
        pts.append([(x - cam.ppx) / cam.fx * z, (y - cam.ppy) / cam.fy * z, z])
    p = np.array(pts)
    n = np.cross(p[1] - p[0], p[2] - p[0])
    n /= np.linalg.norm(n)
    if n[2] > 0:
        n = -n
    au, av = r.pixel_to_slope(cam.ppx, cam.ppy)
    return n, r.depth_of(au, av)


@pytest.mark.parametrize(
    "render",
    [RenderConfig(), RenderConfig(distance_mm=580.0, pitch_deg=9.0, roll_deg=3.0)],
    ids=["default", "tilted"],
)
def test_plane_fit_recovers_the_rendered_tilt_and_distance(render: RenderConfig) -> None:
    world = GranularWorld(seed=4, render=render)
    world.set_gantry(300.0, 350.0)  # arm and leg in view: the fit must ignore them
    calib = calibrate(render_frame(world), PerceptionConfig())
    n_true, dist_true = _true_plane(world)
    tilt_true = math.degrees(math.acos(-n_true[2]))
    assert calib.distance_mm == pytest.approx(dist_true, abs=2.0)
    assert calib.tilt_deg == pytest.approx(tilt_true, abs=0.3)
    angle = math.degrees(math.acos(min(1.0, float(np.dot(calib.axes[2], n_true)))))
    assert angle < 0.3
    assert calib.fit_rms_mm < 3.0
    assert calib.inlier_fraction > 0.8


def test_maps_agree_with_the_simulated_camera(world: GranularWorld, calib: Calibration) -> None:
    r = world.renderer
    for u, v, h in ((5.0, 5.0, 0.0), (30.0, 35.0, 2.5), (55.0, 52.0, 1.0), (12.0, 48.0, 4.0)):
        x, y = calib.slope_to_pixel(u, v, h)
        xr, yr = r.slope_to_pixel(u, v, h)
        assert math.hypot(float(x) - xr, float(y) - yr) < 0.5  # px
        ub, vb = calib.pixel_to_slope(xr, yr, h)
        assert math.hypot(float(ub) - u, float(vb) - v) < 0.1  # cm


def test_pixel_slope_gantry_model_round_trips(calib: Calibration) -> None:
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 60, 200)
    v = rng.uniform(0, 60, 200)
    h = rng.uniform(-3, 6, 200)
    x, y = calib.slope_to_pixel(u, v, h)
    ub, vb = calib.pixel_to_slope(x, y, h)
    np.testing.assert_allclose(ub, u, atol=1e-6)
    np.testing.assert_allclose(vb, v, atol=1e-6)
    gx, gy = calib.slope_to_gantry(u, v)
    np.testing.assert_allclose(gx, (u - calib.config.gantry_origin_cm[0]) * 10.0)
    ub, vb = calib.gantry_to_slope(gx, gy)
    np.testing.assert_allclose(ub, u, atol=1e-9)
    np.testing.assert_allclose(vb, v, atol=1e-9)
    mx, my = calib.pixel_to_model(x, y)
    xb, yb = calib.model_to_pixel(mx, my)
    np.testing.assert_allclose(xb, x, atol=1e-9)
    np.testing.assert_allclose(yb, y, atol=1e-9)
    # the crop's corners land on the model image's outer pixel edges
    x0, y0, x1, y1 = calib.config.crop
    ex, ey = calib.pixel_to_model(np.array([x0 - 0.5, x1 - 0.5]), np.array([y0 - 0.5, y1 - 0.5]))
    np.testing.assert_allclose(ex, [-0.5, 127.5])
    np.testing.assert_allclose(ey, [-0.5, 127.5])


def test_slope_axes_are_orthonormal_with_u_right_v_down(calib: Calibration) -> None:
    m = np.array(calib.axes)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-9)
    x0, y0 = calib.slope_to_pixel(30.0, 30.0)
    xu, yu = calib.slope_to_pixel(40.0, 30.0)
    xv, yv = calib.slope_to_pixel(30.0, 40.0)
    assert xu - x0 > 50 and abs(yu - y0) < 2  # +u is to the right
    assert yv - y0 > 50 and abs(xv - x0) < 2  # +v (downhill) is down the image


def test_grid_lands_on_the_release_action_images(calib: Calibration) -> None:
    grid = ActionGrid()
    model = calib.grid_model_px()
    assert model.shape == (15, 2)
    np.testing.assert_allclose(model, grid.centers(), atol=0.5)
    assert calib.grid_agreement_px(grid) < 0.5
    g = calib.grid_gantry_mm()
    # index = row * 5 + col: +x along a row, +y down the rows, pitch as configured
    assert g[1, 0] - g[0, 0] == pytest.approx(calib.config.grid_pitch_mm[0])
    assert g[5, 1] - g[0, 1] == pytest.approx(calib.config.grid_pitch_mm[1])
    assert g[7] == pytest.approx(calib.config.grid_centre_mm)
    pix = calib.grid_pixels()
    assert (np.diff(pix[:5, 0]) > 15).all() and (np.diff(pix[[0, 5, 10], 1]) > 15).all()


def test_a_square_grid_misses_the_release_positions(calib: Calibration) -> None:
    square = dataclasses.replace(calib.config, grid_pitch_mm=(25.0, 25.0))
    off = dataclasses.replace(calib, config=square)
    assert off.grid_agreement_px() > 2.0


def test_to_release_goes_through_the_label_height_pixel(
    world: GranularWorld, calib: Calibration
) -> None:
    h = calib.config.label_height_cm
    for u, v in ((30.0, 30.0), (22.0, 41.5)):
        want = release_centre_from_pixel(*world.renderer.slope_to_pixel(u, v, h))
        got = calib.to_release(u, v)
        assert got == pytest.approx(want, abs=2e-3)
        assert calib.release_map()(u, v) == pytest.approx(got)
    assert calib.release_map(0.0)(10.0, 50.0) != pytest.approx(calib.to_release(10.0, 50.0))


def test_calibration_json_round_trip(calib: Calibration, tmp_path: Path) -> None:
    path = tmp_path / "sub" / "calibration.json"
    calib.write(path)
    back = Calibration.read(path)
    assert back.to_dict() == calib.to_dict()
    assert back.config == calib.config
    np.testing.assert_allclose(back.grid_pixels(), calib.grid_pixels())
    assert [p.name for p in path.parent.iterdir()] == ["calibration.json"]  # no temp left


def test_bad_calibration_files_are_refused(calib: Calibration, tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(PerceptionError, match="not JSON"):
        Calibration.read(bad)
    with pytest.raises(PerceptionError, match="cannot read"):
        Calibration.read(tmp_path / "missing.json")
    d = calib.to_dict()
    d["config"]["colour"] = 1
    bad.write_text(json.dumps(d))
    with pytest.raises(PerceptionError, match="unknown keys"):
        Calibration.read(bad)
    d = calib.to_dict()
    d["version"] = 99
    bad.write_text(json.dumps(d))
    with pytest.raises(PerceptionError, match="version"):
        Calibration.read(bad)
    d = calib.to_dict()
    del d["axes"]
    bad.write_text(json.dumps(d))
    with pytest.raises(PerceptionError, match="not a valid calibration"):
        Calibration.read(bad)


def test_calibrate_command_writes_json_and_picture(world: GranularWorld, tmp_path: Path) -> None:
    world.reset(22)
    frame = render_frame(world)
    calib = calibrate_command(frame, PerceptionConfig(), tmp_path)
    assert Calibration.read(tmp_path / "calibration.json").to_dict() == calib.to_dict()
    img = cv2.imread(str(tmp_path / "calibration.png"))
    assert img is not None and img.shape == (480, 640, 3)
    # the grid's index 7 dot is drawn (black) at its pixel
    x, y = (round(float(c)) for c in calib.grid_pixels()[7])
    assert img[y, x].max() < 40


def _frame_like(world: GranularWorld, depth: np.ndarray) -> object:
    return depth_frame(depth, world.camera)


def test_bad_frames_raise_a_clear_perception_error(world: GranularWorld) -> None:
    cfg = PerceptionConfig()
    assert issubclass(PerceptionError, GrainctlError)
    with pytest.raises(PerceptionError, match="no depth at all"):
        calibrate(_frame_like(world, np.zeros((480, 640), np.uint16)), cfg)  # type: ignore[arg-type]
    with pytest.raises(PerceptionError, match="320x240, expected 640x480"):
        calibrate(_frame_like(world, np.full((240, 320), 600, np.uint16)), cfg)  # type: ignore[arg-type]
    with pytest.raises(PerceptionError, match="2-D integer"):
        calibrate(_frame_like(world, np.full((480, 640, 3), 600, np.uint16)), cfg)  # type: ignore[arg-type]
    with pytest.raises(PerceptionError, match="2-D integer"):
        calibrate(_frame_like(world, np.full((480, 640), 600.0)), cfg)  # type: ignore[arg-type]
    sparse = np.zeros((480, 640), np.uint16)
    sparse[::10, ::10] = 600
    with pytest.raises(PerceptionError, match="only 1%"):
        calibrate(_frame_like(world, sparse), cfg)  # type: ignore[arg-type]
    with pytest.raises(PerceptionError, match="not a depth frame"):
        calibrate(np.zeros((480, 640), np.uint16), cfg)  # type: ignore[arg-type]


def test_a_plane_far_from_the_expected_distance_is_refused(world: GranularWorld) -> None:
    world.reset(23)
    cfg = PerceptionConfig(expected_distance_mm=1200.0, distance_tolerance_mm=100.0)
    with pytest.raises(PerceptionError, match="no plane"):
        calibrate(render_frame(world), cfg)


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="cell_cm"):
        PerceptionConfig(cell_cm=0.0)
    with pytest.raises(ValueError, match="gantry_mask_cm"):
        PerceptionConfig(gantry_mask_cm=(0.0, 1.0, 2.0))
    with pytest.raises(ValueError, match="min_height_cm"):
        PerceptionConfig(min_height_cm=5.0, max_height_cm=4.0)
    with pytest.raises(ValueError, match="crop"):
        PerceptionConfig(crop=(130, 110, 700, 370))
