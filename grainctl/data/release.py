"""Reader for the release folder format (the published GRAIN data and our exports).

Layout::

    label/label.csv                      Image Name,Center X,Center Y,Action
    train_images(RawD)/<name>.png        x_t, 400x400 JET of clipped depth
    train_images(D)/<name>.png           Δx_t, saturating x_t - x_{t-1} (black at step 0)
    train_images(Action)/<stem>_action.png  I(a_t), 128x128 1-bit

Names are ``<trial>_depth_<step>.png`` or ``<trial>_<step>.png``; trial and step come
from a regex and steps sort numerically. ``Center X/Y`` is the obstacle centre in the
400x400 frame divided by 400; one unit is ``cm_per_unit`` cm (release: about 40).
The target of step ``t`` is the centre at ``t+1`` of the same trial.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import logging
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from grainctl.data.samples import DatasetError, Provenance, Sample, fingerprint
from grainctl.representations import ActionGrid, action_image, delta_image, to_model_size

logger = logging.getLogger(__name__)

NAME_RE = re.compile(r"^(?P<trial>[^\s#/\\]+?)_(?:depth_)?(?P<step>\d+)\.png$")
HEADER = ("Image Name", "Center X", "Center Y", "Action")
RAW_DIR = "train_images(RawD)"
DELTA_DIR = "train_images(D)"
ACTION_DIR = "train_images(Action)"
LABEL_CSV = Path("label") / "label.csv"


@dataclass(frozen=True)
class ReleaseConfig:
    """How to read a release folder."""

    # cm per normalized unit (Center X/Y = pixel / 400); release: 400 px span about 40 cm.
    cm_per_unit: float = 40.0
    image_size: int = 128
    # Check every action PNG against Alg. 1 at the grid centre of its csv index.
    check_action_images: bool = True
    # An obstacle only moves downhill: a frame whose centre lies more than this many cm
    # uphill of the frame before it (or a frame more than this far downhill of both
    # neighbours, the one after it back uphill) is a failed detection and rejected;
    # 0: off. The release's colour-camera labels have such jumps (9 and 21 cm).
    max_uphill_cm: float = 2.5

    def __post_init__(self) -> None:
        if self.cm_per_unit <= 0:
            raise ValueError("cm_per_unit must be > 0")
        if self.image_size <= 0:
            raise ValueError("image_size must be > 0")
        if self.max_uphill_cm < 0:
            raise ValueError("max_uphill_cm must be >= 0")


@dataclass(frozen=True)
class Frame:
    trial: str
    step: int
    name: str
    row: int
    center: tuple[float, float]
    action: int
    # False for a failed detection: the frame counts but yields no position.
    valid: bool = True


@dataclass(frozen=True)
class ReleaseReport:
    """What the reader found; ``rejected`` and ``missing`` are operator-readable lines."""

    root: str
    n_rows: int
    n_frames: int
    n_trials: int
    n_pairs: int
    n_samples: int
    rejected: tuple[str, ...] = field(default_factory=tuple)
    missing: tuple[str, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class ReleaseData:
    samples: list[Sample]
    report: ReleaseReport
    provenance: Provenance


def parse_name(name: str) -> tuple[str, int] | None:
    """``"20240511_random1_10.png"`` -> ``("20240511_random1", 10)``; None if not a frame name."""
    m = NAME_RE.match(name)
    if m is None:
        return None
    return m["trial"], int(m["step"])


def action_name(name: str) -> str:
    return name[: -len(".png")] + "_action.png"


def read_labels(root: Path, grid: ActionGrid) -> tuple[dict[str, list[Frame]], list[str], int]:
    """Parse ``label.csv`` -> (frames by trial sorted by step, rejection lines, n_rows).

    Rows that are not frames (the ``#`` separator) are rejected; failed detections (a
    centre on or outside the frame border) are kept as invalid frames, so that no pair
    uses their position, and reported."""
    path = root / LABEL_CSV
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as err:
        raise DatasetError(f"{path}: cannot read labels: {err.strerror or err}") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or tuple(c.strip() for c in rows[0][:4]) != HEADER:
        raise DatasetError(f"{path}: header must be {','.join(HEADER)}")
    rejected: list[str] = []
    by_trial: dict[str, list[Frame]] = defaultdict(list)
    seen: dict[tuple[str, int], int] = {}
    n_rows = 0
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or not any(c.strip() for c in row):
            continue
        n_rows += 1
        name = row[0].strip()
        parsed = parse_name(name)
        if parsed is None:
            what = "a separator row" if set(name) <= {"#"} else "not a frame name"
            rejected.append(f"{path} line {lineno}: {name[:40]!r} is {what}; row rejected")
            continue
        if len(row) < 4:
            raise DatasetError(f"{path} line {lineno}: expected 4 fields, got {len(row)}")
        try:
            cx, cy, action = float(row[1]), float(row[2]), int(row[3])
        except ValueError:
            raise DatasetError(
                f"{path} line {lineno}: Center X/Y must be numbers and Action an integer"
            ) from None
        if not 0 <= action < grid.n_actions:
            raise DatasetError(
                f"{path} line {lineno}: Action {action} outside 0..{grid.n_actions - 1}"
            )
        bad = [(k, v) for k, v in (("Center X", cx), ("Center Y", cy)) if not 0.0 < v < 1.0]
        if bad:
            k, v = bad[0]
            rejected.append(
                f"{path} line {lineno} ({name}): {k} = {v:g} is on or outside the frame "
                "border, a failed detection; frame rejected"
            )
        trial, step = parsed
        if (trial, step) in seen:
            raise DatasetError(
                f"{path} line {lineno}: {trial} step {step} repeats line {seen[(trial, step)]}"
            )
        seen[(trial, step)] = lineno
        by_trial[trial].append(Frame(trial, step, name, lineno, (cx, cy), action, not bad))
    for frames in by_trial.values():
        frames.sort(key=lambda f: f.step)
    return dict(by_trial), rejected, n_rows


def reject_uphill_jumps(
    by_trial: dict[str, list[Frame]], max_uphill_units: float, cm_per_unit: float
) -> list[str]:
    """Mark frames whose position no downhill motion explains invalid (in place); returns
    a rejection line per frame. In step order, a frame more than ``max_uphill_units``
    uphill (smaller y) of the last kept frame is rejected, unless that kept frame is
    itself the outlier: more than that downhill of both the frame before it and this
    one, which agrees with the frame before it (a spike), and is then rejected instead."""
    lines: list[str] = []
    t = max_uphill_units
    for trial, frames in by_trial.items():
        kept: list[int] = []  # indices into frames, valid and accepted
        bad: dict[int, str] = {}
        for i, f in enumerate(frames):
            if not f.valid:
                continue
            y = f.center[1]
            if kept and y < frames[kept[-1]].center[1] - t:
                last = frames[kept[-1]].center[1]
                before = frames[kept[-2]].center[1] if len(kept) > 1 else None
                spike = last > y + t and (before is None or (last > before + t and y >= before - t))
                if spike:
                    j = kept.pop()
                    bad[j] = f"{(last - y) * cm_per_unit:.1f} cm downhill of step {f.step}"
                    kept.append(i)
                else:
                    bad[i] = (
                        f"{(last - y) * cm_per_unit:.1f} cm uphill of step {frames[kept[-1]].step}"
                    )
                continue
            kept.append(i)
        for j in sorted(bad):
            f = frames[j]
            frames[j] = dataclasses.replace(f, valid=False)
            lines.append(
                f"{trial} step {f.step} (label.csv line {f.row}): the centre lies {bad[j]}, "
                "which an obstacle moving only downhill cannot; a failed detection, frame "
                "rejected"
            )
    return lines


def read_rgb(path: Path) -> np.ndarray:
    """A PNG as ``(H, W, 3)`` uint8 RGB; :class:`DatasetError` if unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: not a readable image")
    return np.ascontiguousarray(img[:, :, ::-1])  # (H, W, 3) RGB


def read_release(
    root: Path | str, config: ReleaseConfig | None = None, grid: ActionGrid | None = None
) -> ReleaseData:
    """Read a release-format folder into samples (one per consecutive-step pair with images).

    Rejected rows and frames without images are logged as warnings, listed in the
    report, and skipped; structural problems raise :class:`DatasetError`.
    """
    cfg = config or ReleaseConfig()
    grid = grid or ActionGrid(image_size=cfg.image_size)
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: release folder not found")
    by_trial, rejected, n_rows = read_labels(root, grid)
    if cfg.max_uphill_cm > 0:
        rejected += reject_uphill_jumps(
            by_trial, cfg.max_uphill_cm / cfg.cm_per_unit, cfg.cm_per_unit
        )
    for line in rejected:
        logger.warning("%s", line)

    # Pixel coordinates of the action images scale with the model's input size.
    scale = cfg.image_size / grid.image_size
    samples: list[Sample] = []
    missing: list[str] = []
    n_pairs = 0
    fp_parts: list[bytes] = [(root / LABEL_CSV).read_bytes()]
    for trial in sorted(by_trial):
        frames = by_trial[trial]
        for cur, nxt in itertools.pairwise(frames):
            if nxt.step != cur.step + 1:
                continue
            n_pairs += 1
            if not (cur.valid and nxt.valid):
                continue
            paths = (
                root / RAW_DIR / cur.name,
                root / DELTA_DIR / cur.name,
                root / ACTION_DIR / action_name(cur.name),
            )
            absent = [p for p in paths if not p.is_file()]
            if absent:
                line = (
                    f"{trial} step {cur.step} (label.csv line {cur.row}): no image "
                    + ", ".join(str(p.relative_to(root)) for p in absent)
                    + "; sample skipped"
                )
                missing.append(line)
                logger.warning("%s", line)
                continue
            x_rgb = to_model_size(read_rgb(paths[0]), cfg.image_size)
            dx_rgb = to_model_size(read_rgb(paths[1]), cfg.image_size)
            if cfg.check_action_images:
                act = cv2.imread(str(paths[2]), cv2.IMREAD_GRAYSCALE)
                if act is None:
                    raise DatasetError(f"{paths[2]}: not a readable image")
                cx, cy = grid.center(cur.action)
                expect = action_image((cx * scale, cy * scale), grid.side, act.shape[0])
                if act.shape != expect.shape or not np.array_equal(act > 127, expect > 127):
                    raise DatasetError(
                        f"{paths[2]}: does not show action {cur.action} of label.csv line {cur.row}"
                    )
            fp_parts.append(cur.name.encode())
            samples.append(
                Sample(
                    trial=trial,
                    step=cur.step,
                    x_rgb=x_rgb,
                    dx_rgb=dx_rgb,
                    action=cur.action,
                    pos_cm=(cur.center[0] * cfg.cm_per_unit, cur.center[1] * cfg.cm_per_unit),
                    next_pos_cm=(nxt.center[0] * cfg.cm_per_unit, nxt.center[1] * cfg.cm_per_unit),
                )
            )
    n_frames = sum(len(f) for f in by_trial.values())
    report = ReleaseReport(
        root=str(root),
        n_rows=n_rows,
        n_frames=n_frames,
        n_trials=len(by_trial),
        n_pairs=n_pairs,
        n_samples=len(samples),
        rejected=tuple(rejected),
        missing=tuple(missing),
    )
    logger.info(
        "%s: %d frames in %d trials, %d pairs, %d samples (%d rows rejected, %d missing)",
        root,
        n_frames,
        len(by_trial),
        n_pairs,
        len(samples),
        len(rejected),
        len(missing),
    )
    provenance = Provenance(
        source=str(root.resolve()),
        kind="release",
        fingerprint=fingerprint(fp_parts),
        n_samples=len(samples),
        trials=tuple(sorted({s.trial for s in samples})),
        notes=tuple(rejected) + tuple(missing),
    )
    return ReleaseData(samples=samples, report=report, provenance=provenance)


@dataclass(frozen=True)
class ExportFrame:
    """One frame to write in the release format: the ``view_size`` JET view (RGB), the
    obstacle centre in normalized units (pixel / view size) and the action index."""

    view_rgb: np.ndarray
    center: tuple[float, float]
    action: int


def write_release(
    root: Path | str,
    trials: dict[str, list[ExportFrame]],
    grid: ActionGrid | None = None,
    separator: bool = True,
) -> Path:
    """Write trials in the release folder format (``Δx`` from consecutive views, action
    images by Alg. 1), ending the csv with the release's ``#`` separator row."""
    grid = grid or ActionGrid()
    root = Path(root)
    for sub in (RAW_DIR, DELTA_DIR, ACTION_DIR, "label"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    rows = [",".join(HEADER)]
    last = None
    for trial, frames in trials.items():
        if parse_name(f"{trial}_depth_0.png") != (trial, 0):
            raise ValueError(f"trial name {trial!r} does not survive the name regex")
        prev: np.ndarray | None = None
        for step, fr in enumerate(frames):
            if not 0 <= fr.action < grid.n_actions:
                raise ValueError(f"action {fr.action} outside 0..{grid.n_actions - 1}")
            name = f"{trial}_depth_{step}.png"
            bgr = np.ascontiguousarray(fr.view_rgb[:, :, ::-1])
            delta = delta_image(bgr, None if prev is None else prev)
            for sub, img in ((RAW_DIR, bgr), (DELTA_DIR, delta)):
                if not cv2.imwrite(str(root / sub / name), img):
                    raise OSError(f"{root / sub / name}: cannot write image")
            act = action_image(grid.center(fr.action), grid.side, grid.image_size)
            cv2.imwrite(str(root / ACTION_DIR / action_name(name)), act)
            rows.append(f"{name},{fr.center[0]:.6g},{fr.center[1]:.6g},{fr.action}")
            last = rows[-1]
            prev = bgr
    if separator and last is not None:
        rows.append("#" * 34 + "," + last.split(",", 1)[1])
    (root / LABEL_CSV).write_text("\n".join(rows) + "\n", encoding="utf-8")
    return root
