"""Per-trial media from the stored frames: the slope view of every step as a video, and
the trial's trajectory plot (the last step's slope view with every obstacle's path).

A video is an MP4 when OpenCV's writer has a codec for it (:data:`VIDEO_CODECS`, tried
in order), else an animated GIF. It is built from the store (never written to) into a
cache folder beside it: ``trial-<id>-<steps>.<mp4|gif>``, rebuilt when the trial has
more steps; the cache is disposable. Everything here is blocking: callers on an event
loop run it in a worker thread.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from grainctl.errors import GrainctlError
from grainctl.perception import Calibration, PerceptionError
from grainctl.perception import slope_view as sv
from grainctl.store import StepRecord, StoreError, TrialRecord, TrialStore

logger = logging.getLogger(__name__)

VIDEO_CODECS: tuple[str, ...] = ("avc1", "mp4v")  # MP4 fourccs, tried in order
FPS = 2.0  # steps a second
GIF_FRAME_MS = 500
_UNAVAILABLE: set[str] = set()  # codecs whose writer did not open: not tried again


class MediaError(GrainctlError):
    """No media can be made (no steps recorded, no encoder)."""


@dataclass(frozen=True)
class Media:
    path: Path
    media_type: str  # "video/mp4" or "image/gif"

    @property
    def filename(self) -> str:
        return self.path.name


def _heights(store: TrialStore, step: StepRecord, calib: Calibration | None) -> np.ndarray | None:
    """The step's height map, None without a frame or a calibration (overlays alone)."""
    if calib is None or step.frame_path is None:
        return None
    try:
        return sv.height_map_from_mm(store.load_frame(step), calib)
    except (StoreError, PerceptionError) as err:
        logger.warning("trial %d step %d: no height map: %s", step.trial_id, step.index, err)
        return None


def step_scene(
    layout: sv.SlopeLayout,
    steps: Sequence[StepRecord],
    i: int,
    heights: np.ndarray | None,
    *,
    final: bool = False,
    caption: str | None = None,
) -> sv.SlopeScene:
    """The slope view of step ``i``: its frame's heights, the obstacles as seen before its
    excavation, its targets, the predicted outcome of the dig chosen, the paths so far
    (``final``: the whole trial's, and the obstacles where the trial left them)."""
    step = steps[i]
    paths = sv.trajectories(steps) if final else sv.trajectories(steps, upto=i)
    obstacles = step.obstacles_before
    if final and step.action_index is not None and step.obstacles_after:
        obstacles = step.obstacles_after
    return layout.scene(
        heights=heights,
        chosen=step.action_index,
        obstacles=sv.points(obstacles),
        targets=sv.step_targets(step.predictions),
        predictions=() if final else sv.predicted_outcomes(step.predictions),
        paths=paths,
        caption=caption,
    )


def _caption(trial: TrialRecord, step: StepRecord) -> str:
    what = "final observation" if step.action_index is None else f"dig at {step.action_index}"
    return f"trial {trial.id} ({trial.method}) step {step.index}: {what}"


def trial_frames(
    store: TrialStore, trial_id: int, calib: Calibration | None, layout: sv.SlopeLayout
) -> list[np.ndarray]:
    """The slope view of every stored step, ``(H, W, 3)`` uint8 BGR each."""
    trial = store.get_trial(trial_id)
    steps = store.steps(trial_id)
    if not steps:
        raise MediaError(f"trial {trial_id} has no recorded steps")
    return [
        sv.render(
            step_scene(layout, steps, i, _heights(store, s, calib), caption=_caption(trial, s))
        )
        for i, s in enumerate(steps)
    ]


def plot_png(
    store: TrialStore, trial_id: int, calib: Calibration | None, layout: sv.SlopeLayout
) -> bytes:
    """The trajectory plot: the last step's slope view with every obstacle's path."""
    trial = store.get_trial(trial_id)
    steps = store.steps(trial_id)
    if not steps:
        raise MediaError(f"trial {trial_id} has no recorded steps")
    last = steps[-1]
    digs = sum(s.action_index is not None for s in steps)
    verdict = {True: "success", False: "no success", None: str(trial.status)}[trial.success]
    caption = f"trial {trial.id} ({trial.method}, {trial.task}): {verdict}, {digs} digs"
    scene = step_scene(
        layout, steps, len(steps) - 1, _heights(store, last, calib), final=True, caption=caption
    )
    return sv.render_png(scene)


# --- encoding ------------------------------------------------------------------------


def _even(img: np.ndarray) -> np.ndarray:
    """Padded to even sides (what H.264 and MPEG-4 writers need)."""
    h, w = img.shape[:2]
    return cv2.copyMakeBorder(img, 0, h % 2, 0, w % 2, cv2.BORDER_REPLICATE)


def write_mp4(frames: Sequence[np.ndarray], path: Path, fps: float = FPS) -> bool:
    """Write ``frames`` to ``path`` (.mp4) with the first codec of :data:`VIDEO_CODECS`
    that works; False when none does (nothing is left at ``path``)."""
    first = _even(frames[0])
    size = (first.shape[1], first.shape[0])
    for code in VIDEO_CODECS:
        if code in _UNAVAILABLE:
            continue
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*code), fps, size)
        try:
            if not writer.isOpened():
                logger.info("no %s video codec here", code)
                _UNAVAILABLE.add(code)
                continue
            for f in frames:
                writer.write(_even(f))
        finally:
            writer.release()
        if path.is_file() and path.stat().st_size > 0:
            return True
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    return False


def encode_gif(frames: Sequence[np.ndarray]) -> bytes:
    if not hasattr(cv2, "imencodeanimation"):
        raise MediaError("no video codec and no GIF encoder in this OpenCV")
    anim = cv2.Animation()
    anim.frames = list(frames)
    anim.durations = [GIF_FRAME_MS] * len(frames)
    anim.loop_count = 0
    ok, buf = cv2.imencodeanimation(".gif", anim, [])
    if not ok:
        raise MediaError("cannot encode the trial's GIF")
    return bytes(buf.tobytes())


def _cached(cache_dir: Path, stem: str) -> Media | None:
    for ext, kind in ((".mp4", "video/mp4"), (".gif", "image/gif")):
        path = cache_dir / (stem + ext)
        if path.is_file():
            return Media(path, kind)
    return None


def build_media(
    store: TrialStore,
    trial_id: int,
    calib: Calibration | None,
    layout: sv.SlopeLayout,
    cache_dir: Path,
) -> Media:
    """The trial's video, from the cache when it was made for the steps stored now."""
    n = len(store.steps(trial_id))  # TrialNotFound for no such trial
    stem = f"trial-{trial_id}-{n}"
    found = _cached(cache_dir, stem)
    if found is not None:
        return found
    frames = trial_frames(store, trial_id, calib, layout)
    cache_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{stem}-", suffix=".mp4", dir=cache_dir)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        if write_mp4(frames, tmp):
            media = Media(cache_dir / f"{stem}.mp4", "video/mp4")
        else:
            tmp.write_bytes(encode_gif(frames))
            media = Media(cache_dir / f"{stem}.gif", "image/gif")
        os.replace(tmp, media.path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    # made for fewer steps, or left half-written by a killed process
    for old in [*cache_dir.glob(f"trial-{trial_id}-*"), *cache_dir.glob(f".trial-{trial_id}-*")]:
        if old.name != media.path.name:
            with contextlib.suppress(OSError):
                old.unlink()
    return media
