"""Export to the release folder format, read back with the release reader."""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from grainctl.data.release import ACTION_DIR, DELTA_DIR, RAW_DIR, read_release
from grainctl.store import (
    ExportConfig,
    ObstaclePos,
    StoreError,
    TrialStore,
    export_release,
    release_centre_from_pixel,
)

Depth = Callable[[int], np.ndarray]


def _ihdr(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG header."""
    head = path.read_bytes()[:26]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    w, h = struct.unpack(">II", head[16:24])
    return w, h, head[24], head[25]


def _pos(i: int) -> tuple[float, float]:
    return 12.0 + 1.5 * i, 14.0 + 0.75 * i


def _fill(store: TrialStore, depth_frame: Depth) -> tuple[int, int, int]:
    a = store.create_trial("collect", "random").id
    for i in range(12):
        x, y = _pos(i)
        nx, ny = _pos(i + 1)
        store.add_step(
            a,
            depth_frame(i),
            action_index=(i * 4) % 15,
            obstacles_before=[ObstaclePos(3, x, y), ObstaclePos(5, 30.0, 30.0)],
            obstacles_after=[ObstaclePos(3, nx, ny), ObstaclePos(5, 30.0, 30.0)],
        )
    store.set_status(a, "completed", success=True)
    b = store.create_trial("collect", "random").id
    for i in range(4):
        before = [] if i == 1 else [ObstaclePos(0, 20.0, 20.0 + i)]
        store.add_step(
            b, depth_frame(100 + i), action_index=None if i == 3 else 2, obstacles_before=before
        )
    c = store.create_trial("manipulate", "greedy").id  # no steps yet
    return a, b, c


def test_export_reads_back_with_the_release_reader(
    store: TrialStore, depth_frame: Depth, tmp_path: Path
) -> None:
    a, b, _c = _fill(store, depth_frame)
    out = tmp_path / "export"
    report = export_release(store, out)
    assert report.trials == (f"grainctl_{a}", f"grainctl_{b}")
    assert report.n_rows == 12 + 2
    assert sorted(report.skipped) == [
        f"trial {b} step 1: obstacle 0 not detected",
        f"trial {b} step 3: no action",
    ]
    lines = (out / "label" / "label.csv").read_text().splitlines()
    assert lines[0] == "Image Name,Center X,Center Y,Action"
    assert lines[1] == f"grainctl_{a}_0.png,0.300000,0.350000,0"

    data = read_release(out)
    assert data.report.n_frames == 14 and data.report.n_trials == 2
    assert data.report.rejected == () and data.report.missing == ()
    # Trial b keeps steps 0 and 2 only, so no consecutive pair: 11 samples, all from a.
    samples = data.samples
    assert [s.step for s in samples] == list(range(11))
    assert {s.trial for s in samples} == {f"grainctl_{a}"}
    for s in samples:
        assert s.pos_cm == pytest.approx(_pos(s.step), abs=1e-4)
        assert s.next_pos_cm == pytest.approx(_pos(s.step + 1), abs=1e-4)
        assert s.action == (s.step * 4) % 15
        assert s.x_rgb.shape == (128, 128, 3) and s.x_rgb.dtype == np.uint8
    # Δx is black at step 0 and not elsewhere (the frames differ).
    d0 = cv2.imread(str(out / DELTA_DIR / f"grainctl_{a}_0.png"))
    d5 = cv2.imread(str(out / DELTA_DIR / f"grainctl_{a}_5.png"))
    assert d0.shape == (400, 400, 3) and not d0.any() and d5.any()
    # Trial b step 2 follows the skipped step 1, whose frame still gives Δx.
    assert cv2.imread(str(out / DELTA_DIR / f"grainctl_{b}_2.png")).any()


def test_export_images_have_the_release_geometry_and_colours(
    store: TrialStore, tmp_path: Path
) -> None:
    near_far = np.full((480, 640), 550, np.uint16)
    near_far[:, 280:] = 650  # left of the crop centre near, right far
    tid = store.create_trial("collect", "random").id
    store.add_step(tid, near_far, action_index=0, obstacles_before=[(0, 20.0, 20.0)])
    store.add_step(tid, near_far, action_index=14, obstacles_before=[(0, 20.0, 20.0)])
    out = tmp_path / "geom"
    export_release(store, out, [tid], config=ExportConfig(prefix="lab_run"))
    raw = cv2.imread(str(out / RAW_DIR / f"lab_run_{tid}_0.png"))[:, :, ::-1]  # RGB
    assert raw.shape == (400, 400, 3)
    # Crop x 130-430 -> 400 px: depth column 280 is view column 200.
    assert raw[:, :190].reshape(-1, 3).tolist() == [[0, 0, 128]] * (400 * 190)  # JET near
    assert raw[:, 210:].reshape(-1, 3).tolist() == [[128, 0, 0]] * (400 * 190)  # JET far
    assert not cv2.imread(str(out / DELTA_DIR / f"lab_run_{tid}_1.png")).any()  # same frame
    act = cv2.imread(str(out / ACTION_DIR / f"lab_run_{tid}_1_action.png"), cv2.IMREAD_GRAYSCALE)
    assert _ihdr(out / ACTION_DIR / f"lab_run_{tid}_1_action.png") == (128, 128, 1, 0)
    ys, xs = np.nonzero(act)
    # Action 14: row 2, column 4 of the grid -> centre (96, 88), 21 px square.
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (86, 106, 78, 98)


def test_export_blanks_the_masked_pixels_of_every_frame(store: TrialStore, tmp_path: Path) -> None:
    far = np.full((480, 640), 650, np.uint16)
    tid = store.create_trial("collect", "random").id
    store.add_step(tid, far, action_index=0, obstacles_before=[(0, 20.0, 20.0)])
    blank = np.zeros((480, 640), bool)
    blank[:, 330:] = True  # view columns 267 on (crop x 130-430 -> 400 px)
    export_release(store, tmp_path / "plain", [tid])
    export_release(store, tmp_path / "blanked", [tid], blank=blank)
    name = f"grainctl_{tid}_0.png"
    plain = cv2.imread(str(tmp_path / "plain" / RAW_DIR / name))[:, :, ::-1]
    blanked = cv2.imread(str(tmp_path / "blanked" / RAW_DIR / name))[:, :, ::-1]
    assert (blanked[:, :260] == plain[:, :260]).all()
    no_depth = plain[0, 0].tolist() != blanked[0, 399].tolist()
    assert no_depth and (blanked[:, 275:] == blanked[0, 399]).all()
    assert store.load_frame(store.steps(tid)[0]).min() == 650  # the record is untouched


def test_export_matches_the_release_file_formats(
    store: TrialStore, depth_frame: Depth, tmp_path: Path, shared_dir: Path
) -> None:
    release = shared_dir / "data" / "grain-release"
    if not release.is_dir():
        pytest.skip("release data absent")
    tid = store.create_trial("collect", "random").id
    store.add_step(tid, depth_frame(0), action_index=2, obstacles_before=[(0, 20.0, 20.0)])
    out = tmp_path / "fmt"
    export_release(store, out)
    ref = "20240418_x-2y10_depth_1"
    mine = f"grainctl_{tid}_0"
    for sub, suffix in ((RAW_DIR, ""), (DELTA_DIR, ""), (ACTION_DIR, "_action")):
        assert _ihdr(out / sub / f"{mine}{suffix}.png") == _ihdr(
            release / sub / f"{ref}{suffix}.png"
        )


def test_export_centre_map_and_overwrite(
    store: TrialStore, depth_frame: Depth, tmp_path: Path
) -> None:
    tid = store.create_trial("collect", "random").id
    for i in range(3):
        store.add_step(tid, depth_frame(i), action_index=2, obstacles_before=[(0, 5.0 * i, 1.0)])
    out = tmp_path / "map"
    seen: list[tuple[float, float]] = []

    def to_release(x_cm: float, y_cm: float) -> tuple[float, float]:
        seen.append((x_cm, y_cm))
        return release_centre_from_pixel(200.0 + 10 * x_cm, 240.0)

    export_release(store, out, to_release=to_release)
    assert seen == [(0.0, 1.0), (5.0, 1.0), (10.0, 1.0)]
    samples = read_release(out).samples
    # u = 200 + 10 x -> (u - 130) / 300; v = 240 -> 0.5; 40 cm per unit in the reader.
    np.testing.assert_allclose(
        [s.pos_cm for s in samples],
        [((70 + 10 * x) / 300 * 40, 130 / 260 * 40) for x in (0.0, 5.0)],
        atol=1e-4,
    )
    with pytest.raises(StoreError, match="exists"):
        export_release(store, out)
    report = export_release(
        store, out, config=ExportConfig(origin_cm=(-20.0, -20.0), overwrite=True)
    )
    assert report.n_rows == 3
    np.testing.assert_allclose(
        [s.pos_cm for s in read_release(out).samples], [(20.0, 21.0), (25.0, 21.0)], atol=1e-4
    )
    with pytest.raises(ValueError, match="prefix"):
        ExportConfig(prefix="bad name")
    with pytest.raises(ValueError, match="far_mm"):
        ExportConfig(near_mm=650.0, far_mm=550.0)
