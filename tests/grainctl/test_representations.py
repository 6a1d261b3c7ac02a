"""The paper's image representations, checked against the release's own files."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from grainctl import representations as rep

RELEASE = Path(__file__).resolve().parents[3] / "shared" / "data" / "grain-release"
needs_release = pytest.mark.skipif(not RELEASE.is_dir(), reason="../shared release data absent")


def _rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img[:, :, ::-1]


def test_jet_maps_near_to_blue_far_to_dark_red_and_clips() -> None:
    depth = np.array([[0.0, 500.0, 550.0, 600.0, 650.0, 700.0]], dtype=np.float32)
    out = rep.depth_to_jet(depth)
    assert out.shape == (1, 6, 3) and out.dtype == np.uint8
    blue, red = out[0, 2], out[0, 4]
    assert blue[2] > 100 and blue[0] == 0 and blue[1] == 0  # RGB dark blue
    assert red[0] > 100 and red[1] == 0 and red[2] == 0  # RGB dark red
    # No return (0) and anything nearer clip to near; farther clips to far.
    assert (out[0, 0] == blue).all() and (out[0, 1] == blue).all()
    assert (out[0, 5] == red).all()
    # The scale is linear: the middle of the range is the middle of the colormap.
    assert rep.scale_depth(np.array([600.0]))[0] == 128


def test_jet_round_trip_through_the_inverse() -> None:
    depth = np.linspace(550.0, 650.0, 256, dtype=np.float32).reshape(16, 16)
    v, err = rep.jet_to_scaled(rep.depth_to_jet(depth))
    assert err.max() == 0
    np.testing.assert_array_equal(v, rep.scale_depth(depth))


@needs_release
def test_release_frame_through_the_colormap_path_matches_its_pixels() -> None:
    # The lower-left 240x240 quarter holds slope, obstacle and the gantry leg.
    rgb = _rgb(RELEASE / "train_images(RawD)" / "20240418_x02y14_depth_3.png")[160:, :240]
    v, err = rep.jet_to_scaled(rgb)
    # Re-render the recovered depth with our colormap path.
    again = rep.depth_to_jet(rep.scaled_to_depth(v))
    close = np.abs(again.astype(int) - rgb.astype(int)).max(axis=-1) <= 16
    assert close.mean() > 0.95
    assert err.mean() < 6.0
    # A different colormap does not fit: the check can tell colormaps apart.
    turbo = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)
    turbo = turbo.reshape(256, 3)[:, ::-1].astype(np.float32)
    d_turbo = np.sqrt(((rgb.reshape(-1, 1, 3).astype(np.float32) - turbo[None]) ** 2).sum(-1))
    assert d_turbo.min(1).mean() > 4 * err.mean()
    # Near is blue: the gantry leg (nearest, clipped) reads as scaled depth 0.
    assert (v == 0).mean() > 0.01
    assert (v == 0).mean() > 10 * (v == 255).mean()


@needs_release
def test_delta_is_the_saturating_difference_of_consecutive_release_frames() -> None:
    raw = RELEASE / "train_images(RawD)"
    delta = RELEASE / "train_images(D)"
    for step in (1, 2, 5):
        cur = _rgb(raw / f"20240418_x-2y10_depth_{step}.png")
        prev = _rgb(raw / f"20240418_x-2y10_depth_{step - 1}.png")
        want = _rgb(delta / f"20240418_x-2y10_depth_{step}.png")
        np.testing.assert_array_equal(rep.delta_image(cur, prev), want)
    first = _rgb(raw / "20240418_x-2y10_depth_0.png")
    assert not rep.delta_image(first, None).any()
    assert not _rgb(delta / "20240418_x-2y10_depth_0.png").any()


@needs_release
def test_action_images_match_the_release_pngs_for_every_action() -> None:
    grid = rep.ActionGrid()
    by_action: dict[int, str] = {}
    with (RELEASE / "label" / "label.csv").open(newline="") as f:
        for row in list(csv.reader(f))[1:]:
            name = row[0]
            path = RELEASE / "train_images(Action)" / (name[:-4] + "_action.png")
            if name.endswith(".png") and path.is_file():
                by_action.setdefault(int(row[3]), str(path))
    assert sorted(by_action) == list(range(15))
    for action, path in by_action.items():
        png = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        mine = rep.action_image(grid.center(action), grid.side, grid.image_size)
        np.testing.assert_array_equal(png > 127, mine > 127)


def test_action_grid_index_is_row_major_and_not_mirror_symmetric() -> None:
    grid = rep.ActionGrid()
    assert grid.n_actions == 15
    assert grid.center(0) == (64, 72)
    assert grid.center(2) == (80, 72)
    assert grid.center(7) == (80, 80)
    assert grid.center(14) == (96, 88)
    # Centres 64..96 are not symmetric about the image centre: no left-right mirroring.
    assert not grid.mirror_symmetric()
    assert rep.ActionGrid(xs=(47, 63, 64, 80)).mirror_symmetric()
    with pytest.raises(ValueError, match="action index"):
        grid.center(15)
    with pytest.raises(ValueError, match="side"):
        rep.ActionGrid(side=0)


def test_action_image_is_a_clipped_white_square() -> None:
    img = rep.action_image((80, 72), 20, 128)
    ys, xs = np.nonzero(img)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (70, 90, 62, 82)
    assert set(np.unique(img)) == {0, 255}
    corner = rep.action_image((2, 125), 20, 128)
    ys, xs = np.nonzero(corner)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (0, 12, 115, 127)


def test_mask_obstacles_fills_others_with_the_window_mean_and_zeroes_delta() -> None:
    x = np.zeros((64, 64, 3), dtype=np.uint8)
    x[:, :, 0] = 100
    x[:, 32:, 0] = 200  # a step in the surface
    x[20:30, 10:20] = (250, 250, 250)  # obstacle to hide, centre (15, 25), radius 5
    x[40:50, 40:50] = (10, 10, 10)  # the queried obstacle, untouched
    dx = np.full((64, 64, 3), 7, dtype=np.uint8)
    xm, dxm = rep.mask_obstacles(x, dx, [(15.0, 25.0)], radius_px=5.0)
    hidden = rep.disk_mask((64, 64), (15.0, 25.0), 5.0)
    window = x[18:32, 8:22].reshape(-1, 3).mean(axis=0)  # B = 15 wide around the centre
    np.testing.assert_array_equal(xm[hidden], np.broadcast_to(np.rint(window), (hidden.sum(), 3)))
    assert (dxm[hidden] == 0).all()
    np.testing.assert_array_equal(xm[~hidden], x[~hidden])
    np.testing.assert_array_equal(dxm[~hidden], dx[~hidden])
    assert (xm[40:50, 40:50] == 10).all()
    # The inputs are not modified.
    assert (x[25, 15] == 250).all() and (dx == 7).all()


def test_mask_obstacles_clips_the_window_at_the_border() -> None:
    x = np.full((32, 32, 3), 50, dtype=np.uint8)
    x[0:4, 0:4] = 250
    xm, _ = rep.mask_obstacles(x, np.zeros_like(x), [(1.0, 1.0)], radius_px=3.0)
    # The window is 9 wide, clipped to 0..5 (exclusive) on both axes.
    mean = x[0:6, 0:6].reshape(-1, 3).mean(axis=0)
    assert np.abs(xm[1, 1].astype(float) - mean).max() <= 0.5
    assert (xm[20, 20] == 50).all()


def test_stack_input_uses_the_release_channel_order() -> None:
    dx = np.full((8, 8, 3), 255, dtype=np.uint8)
    x = np.zeros((8, 8, 3), dtype=np.uint8)
    x[..., 1] = 51
    act = np.zeros((8, 8), dtype=np.uint8)
    act[2:4, 2:4] = 255
    out = rep.stack_input(dx, x, act)
    assert out.shape == (7, 8, 8) and out.dtype == np.float32
    assert (out[0:3] == 1.0).all()
    assert (out[3] == 0).all() and np.allclose(out[4], 0.2) and (out[5] == 0).all()
    assert out[6].sum() == 4
    assert rep.stack_input(dx, x, None).shape == (6, 8, 8)


def test_preprocessing_validates_fields_and_maps_cm_to_pixels() -> None:
    pre = rep.Preprocessing()
    px = pre.cm_to_model_px(np.array([10.0, 10.0]))
    assert px == pytest.approx([10 * 2.845 + 17.2, 10 * 3.238 + 0.2])
    with pytest.raises(ValueError, match="far_mm"):
        rep.Preprocessing(near_mm=650.0, far_mm=600.0)
    with pytest.raises(ValueError, match="cm_per_unit"):
        rep.Preprocessing(cm_per_unit=0.0)


def test_release_view_crops_the_tank_region_and_resizes() -> None:
    frame = np.zeros((480, 640), dtype=np.uint16)
    frame[110:370, 130:430] = 600  # exactly the crop
    frame[110:240, 130:280] = 560  # its top-left quarter
    view = rep.release_view(frame)
    assert view.shape == (400, 400)
    assert (view[:190, :190] == 560).all() and (view[210:, 210:] == 600).all()
    with pytest.raises(ValueError, match="smaller than the crop"):
        rep.release_view(frame[:300, :300])
