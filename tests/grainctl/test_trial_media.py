"""Per-trial media from a store: one video frame a step, cached beside the store and
rebuilt when the trial has more steps, the recorded data untouched."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from grainctl import trial_media
from grainctl.perception import slope_view as sv
from grainctl.store import TrialStore
from tests.grainctl.store.conftest import synthetic_depth

LAYOUT = sv.SlopeLayout(tank_cm=(60.0, 60.0), regions=((15.0, 25.0, 45.0, 40.0),))


def _frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return out


def _add(store: TrialStore, tid: int, i: int, v_cm: float) -> None:
    store.add_step(
        tid,
        synthetic_depth(i),
        action_index=i,
        obstacles_before=[(0, 30.0, v_cm)],
        obstacles_after=[(0, 30.0, v_cm + 5.0)],
        predictions={"obstacle_ids": [0], "targets": {"0": [30.0, 45.0]}},
    )


def _recorded(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in (root / "frames").rglob("*.png")}


def test_the_video_has_a_frame_a_step_and_is_rebuilt_for_more_steps(tmp_path: Path) -> None:
    root, cache = tmp_path / "store", tmp_path / "media"
    with TrialStore(root) as store:
        tid = store.create_trial("manipulate", "baseline", task="single").id
        for i in range(2):
            _add(store, tid, i, 10.0 + 5.0 * i)
        frames_before = _recorded(root)
        media = trial_media.build_media(store, tid, None, LAYOUT, cache)
        assert media.path.name in (f"trial-{tid}-2.mp4", f"trial-{tid}-2.gif")
        if media.media_type == "video/mp4":
            video = _frames(media.path)
            assert len(video) == 2
            assert video[0].shape[:2] == (600 + sv.CAPTION_PX, 600)
            # the obstacle's circle (id 0's colour) is where step 1 saw it: (30, 15) cm
            ring = video[1][150, 300 - 25 : 300 + 25].astype(int)
            colour = np.array(sv.COLOURS[0])
            assert (np.abs(ring - colour).max(axis=1) < 60).any()
        assert trial_media.build_media(store, tid, None, LAYOUT, cache) == media  # cached
        _add(store, tid, 2, 20.0)
        (cache / f".trial-{tid}-3-killed.mp4").write_bytes(b"half")  # a killed build's
        again = trial_media.build_media(store, tid, None, LAYOUT, cache)
        assert again.path.name.startswith(f"trial-{tid}-3.")
        assert sorted(p.name for p in cache.iterdir()) == [again.path.name]  # old one gone
        after = _recorded(root)
        assert len(after) == 3 and all(after[k] == v for k, v in frames_before.items())
        assert store.check_integrity().ok


def test_without_a_video_codec_it_is_a_gif(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(trial_media, "VIDEO_CODECS", ())
    with TrialStore(tmp_path / "store") as store:
        tid = store.create_trial("manipulate", "baseline", task="single").id
        for i in range(3):
            _add(store, tid, i, 10.0 + 5.0 * i)
        media = trial_media.build_media(store, tid, None, LAYOUT, tmp_path / "media")
    assert media.media_type == "image/gif" and media.path.suffix == ".gif"
    ok, frames = cv2.imreadmulti(str(media.path))
    assert ok and len(frames) == 3


def test_a_trial_without_steps_has_no_media(tmp_path: Path) -> None:
    with TrialStore(tmp_path / "store") as store:
        tid = store.create_trial("manipulate", "baseline", task="single").id
        with pytest.raises(trial_media.MediaError, match="no recorded steps"):
            trial_media.build_media(store, tid, None, LAYOUT, tmp_path / "media")
    assert not (tmp_path / "media").exists() or not any((tmp_path / "media").iterdir())
