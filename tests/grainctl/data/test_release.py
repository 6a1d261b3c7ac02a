"""The release-format reader, on a synthetic folder and on the real release."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from grainctl.data import DatasetError, DynamicsDataset, load_dataset, read_release, split_by_trial
from grainctl.data.release import (
    ACTION_DIR,
    DELTA_DIR,
    RAW_DIR,
    Frame,
    ReleaseConfig,
    parse_name,
    reject_uphill_jumps,
)
from grainctl.data.synthetic import synthetic_release

RELEASE = Path(__file__).resolve().parents[4] / "shared" / "data" / "grain-release"
needs_release = pytest.mark.skipif(not RELEASE.is_dir(), reason="../shared release data absent")


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 trials of 12 steps; trial 1 renamed to the ``<trial>_<step>.png`` style, a failed
    detection at trial 0 step 3, the images of trial 2 step 5 removed."""
    root = synthetic_release(tmp_path_factory.mktemp("rel") / "r", n_trials=3, steps=12, seed=1)
    csv_path = root / "label" / "label.csv"
    lines = csv_path.read_text().splitlines()
    out = []
    for line in lines:
        name = line.split(",")[0]
        if name.startswith("20240101_synth1_depth_"):
            new = name.replace("_depth_", "_")
            for sub in (RAW_DIR, DELTA_DIR):
                (root / sub / name).rename(root / sub / new)
            (root / ACTION_DIR / (name[:-4] + "_action.png")).rename(
                root / ACTION_DIR / (new[:-4] + "_action.png")
            )
            line = line.replace(name, new)
        if name == "20240101_synth0_depth_3.png":
            parts = line.split(",")
            line = ",".join([parts[0], parts[1], "1", parts[3]])
        out.append(line)
    csv_path.write_text("\n".join(out) + "\n")
    for sub in (RAW_DIR, DELTA_DIR):
        (root / sub / "20240101_synth2_depth_5.png").unlink()
    return root


def test_parse_name_takes_trial_and_numeric_step() -> None:
    assert parse_name("20240511_random1_10.png") == ("20240511_random1", 10)
    assert parse_name("20240418_x-2y10_depth_0.png") == ("20240418_x-2y10", 0)
    assert parse_name("20240511_x10y10_obx00y-5_depth_9.png") == ("20240511_x10y10_obx00y-5", 9)
    assert parse_name("##################################") is None
    assert parse_name("notes.txt") is None


def test_synthetic_folder_pairs_by_numeric_step_and_reports_problems(synth: Path) -> None:
    data = read_release(synth)
    rep = data.report
    assert (rep.n_frames, rep.n_trials, rep.n_pairs) == (36, 3, 33)
    # Failed detection at step 3 of trial 0 loses pairs 2->3 and 3->4; missing images of
    # trial 2 step 5 lose pair 5->6.
    assert rep.n_samples == 30
    assert any("separator row" in r for r in rep.rejected)
    assert any("synth0_depth_3.png" in r and "Center Y = 1" in r for r in rep.rejected)
    assert len(rep.missing) == 1 and "20240101_synth2 step 5" in rep.missing[0]
    by_key = {(s.trial, s.step): s for s in data.samples}
    # Step 9 pairs with step 10, not with "10" < "2" string order.
    assert ("20240101_synth1", 9) in by_key and ("20240101_synth1", 10) in by_key
    assert ("20240101_synth0", 2) not in by_key and ("20240101_synth0", 3) not in by_key
    assert ("20240101_synth2", 5) not in by_key
    # The target of step t is the centre at t+1 in cm.
    labels = {}
    for line in (synth / "label" / "label.csv").read_text().splitlines()[1:-1]:
        name, cx, cy, _ = line.split(",")
        labels[parse_name(name)] = (float(cx) * 40, float(cy) * 40)
    s = by_key[("20240101_synth1", 9)]
    assert s.pos_cm == pytest.approx(labels[("20240101_synth1", 9)])
    assert s.next_pos_cm == pytest.approx(labels[("20240101_synth1", 10)])
    assert s.x_rgb.shape == (128, 128, 3) and s.dx_rgb.dtype == np.uint8
    scaled = read_release(synth, ReleaseConfig(cm_per_unit=20.0)).samples[0]
    assert scaled.pos_cm == pytest.approx(tuple(v / 2 for v in data.samples[0].pos_cm))


def test_bad_folders_raise_dataset_errors_naming_the_file(synth: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not found"):
        read_release(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"label\.csv"):
        read_release(tmp_path / "empty")
    bad = tmp_path / "bad"
    shutil.copytree(synth, bad)
    csv_path = bad / "label" / "label.csv"
    text = csv_path.read_text()
    csv_path.write_text(text.replace("Image Name", "Name", 1))
    with pytest.raises(DatasetError, match="header"):
        read_release(bad)
    lines = text.splitlines()
    name, cx, cy, _ = lines[1].split(",")
    csv_path.write_text("\n".join([lines[0], f"{name},{cx},{cy},99", *lines[2:]]))
    with pytest.raises(DatasetError, match=r"line 2.*Action 99"):
        read_release(bad)
    # An action image that disagrees with its csv index.
    other = int(lines[1].split(",")[3]) ^ 1
    csv_path.write_text("\n".join([lines[0], f"{name},{cx},{cy},{other}", *lines[2:]]))
    with pytest.raises(DatasetError, match="does not show action"):
        read_release(bad)
    with pytest.raises(DatasetError, match="not a dataset folder"):
        load_dataset(tmp_path / "empty")


def test_split_is_by_trial_seeded_and_covers_everything() -> None:
    trials = [f"t{i}" for i in range(66)]
    a = split_by_trial(trials, seed=0)
    assert [len(p) for p in a] == [46, 10, 10]
    assert sorted(a[0] + a[1] + a[2]) == sorted(trials)
    assert not (set(a[0]) & set(a[1]) or set(a[0]) & set(a[2]) or set(a[1]) & set(a[2]))
    assert split_by_trial(trials, seed=0) == a
    assert split_by_trial(trials, seed=1) != a
    assert all(len(p) >= 1 for p in split_by_trial(trials[:3], seed=0))


def test_dataset_subsets_never_split_a_trial(synth: Path) -> None:
    ds = load_dataset(synth).dataset
    train, val, test = split_by_trial(ds.trial_names(), seed=0)
    parts = [ds.subset(p) for p in (train, val, test)]
    assert sum(len(p) for p in parts) == len(ds)
    for part, names in zip(parts, (train, val, test), strict=True):
        assert set(part.trials) == set(names)
    images, pos, axy, target = ds[0]
    assert images.shape == (7, 128, 128) and pos.shape == axy.shape == target.shape == (2,)
    # The action channel is Alg. 1's square at the action's grid centre.
    x, y = (int(v) for v in axy)
    assert images[6, y, x] == 255 and images[6, y, x + 11] == 0


@pytest.fixture(scope="module")
def release() -> DynamicsDataset:
    if not RELEASE.is_dir():
        pytest.skip("../shared release data absent")
    data = read_release(RELEASE)
    pytest.release_report = data.report  # type: ignore[attr-defined]
    return DynamicsDataset(data.samples)


@needs_release
def test_release_facts(release: DynamicsDataset) -> None:
    rep = pytest.release_report  # type: ignore[attr-defined]
    assert (rep.n_frames, rep.n_trials, rep.n_pairs, rep.n_samples) == (604, 66, 538, 528)
    assert len(rep.rejected) == 6
    # colour-camera detections no downhill motion explains (each costs one or two pairs)
    jumps = [r.split(" (")[0] for r in rep.rejected if "moving only downhill" in r]
    assert jumps == [
        "20240507_x00y10 step 2",
        "20240511_random2 step 9",
        "20240511_random2 step 11",
        "20240511_random3 step 1",
    ]
    assert any("separator row" in r for r in rep.rejected)
    assert any("20240418_x-2y10_depth_0.png" in r and "Center Y = 1" in r for r in rep.rejected)
    assert [m.split(" (")[0] for m in rep.missing] == [
        "20240507_x00y20 step 4",
        "20240507_x00y20 step 5",
    ]
    # Two trials (20240418_x00y10, _x00y12) have a single frame and so no pair.
    assert len(release) == 528 and len(release.trial_names()) == 64
    # No motion over the usable pairs (README: 0.98 cm over all 538, failed ones included).
    disp = release.displacement_cm()
    assert np.abs(disp).mean() == pytest.approx(0.89, abs=0.02)
    assert disp[:, 1].min() > -2.5  # nothing moves uphill any more
    assert np.abs(disp[:, 1]).mean() > 3 * np.abs(disp[:, 0]).mean()  # mostly downhill
    assert int((release.actions == 2).sum()) > 250


def test_uphill_jumps_and_downhill_spikes_are_rejected() -> None:
    def trial(ys: list[float]) -> list[Frame]:
        return [Frame("t", i, f"t_{i}.png", i + 2, (0.5, y / 40), 2) for i, y in enumerate(ys)]

    frames = {
        "up": trial([10, 12, 2, 13, 14]),  # step 2 jumps 10 cm uphill and back
        "spike": trial([8, 18, 9, 10]),  # step 1 jumps downhill and back
        "end": trial([20, 21, 17]),  # the last frame lies uphill
        "noise": trial([10, 12, 11, 13]),  # 1 cm back: detection noise, kept
    }
    lines = reject_uphill_jumps(frames, 2.5 / 40, 40.0)
    bad = {t: [f.step for f in fs if not f.valid] for t, fs in frames.items()}
    assert bad == {"up": [2], "spike": [1], "end": [2], "noise": []}
    assert len(lines) == 3 and all("failed detection" in line for line in lines)
    with pytest.raises(ValueError, match="max_uphill_cm"):
        ReleaseConfig(max_uphill_cm=-1)
