"""A small synthetic dataset in the release format, for smoke runs and tests.

A plane tilted downhill with a hemispherical obstacle; each excavation moves the
obstacle downhill by an amount that falls off with its distance from the action, so
that a model has something to learn from the images, the action and the position.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from grainctl.data.release import ExportFrame, write_release
from grainctl.representations import RELEASE_VIEW, ActionGrid, Preprocessing, depth_to_jet


def _view(center_px: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[0:RELEASE_VIEW, 0:RELEASE_VIEW].astype(np.float32)
    depth = 580.0 + 0.1 * yy + rng.normal(0.0, 0.5, size=yy.shape).astype(np.float32)  # mm
    r2 = (xx - center_px[0]) ** 2 + (yy - center_px[1]) ** 2
    bump = np.sqrt(np.clip(25.0**2 - r2, 0.0, None))  # hemisphere, 25 px radius
    return depth_to_jet(depth - bump)


def synthetic_release(
    root: Path | str,
    n_trials: int = 6,
    steps: int = 6,
    seed: int = 0,
    preprocessing: Preprocessing | None = None,
) -> Path:
    """Write ``n_trials`` trials of ``steps`` frames under ``root``; returns ``root``."""
    pre = preprocessing or Preprocessing()
    grid: ActionGrid = pre.grid
    rng = np.random.default_rng(seed)
    sx, ox, sy, oy = pre.label_to_view
    to_view = RELEASE_VIEW / pre.image_size
    centres = grid.centers()  # (A, 2) model px
    action_cm = np.stack([(centres[:, 0] - ox) / sx, (centres[:, 1] - oy) / sy], axis=1)
    trials: dict[str, list[ExportFrame]] = {}
    for t in range(n_trials):
        pos = np.array([rng.uniform(17.0, 27.0), rng.uniform(12.0, 22.0)])  # cm
        frames = []
        for _ in range(steps):
            action = int(rng.integers(grid.n_actions))
            view_px = ((pos[0] * sx + ox) * to_view, (pos[1] * sy + oy) * to_view)
            frames.append(
                ExportFrame(
                    _view(view_px, rng),
                    (pos[0] / pre.cm_per_unit, pos[1] / pre.cm_per_unit),
                    action,
                )
            )
            dist = float(np.linalg.norm(action_cm[action] - pos))
            pos = pos + np.array([0.0, 3.0 * np.exp(-(dist**2) / (2 * 6.0**2))])
        trials[f"20240101_synth{t}"] = frames
    return write_release(root, trials, grid)
