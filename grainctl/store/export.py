"""Export trials from the store to the release's folder format.

Writes, for each exported step ``s`` of trial ``t`` (named ``<prefix>_<trial id>``)::

    label/label.csv                         Image Name,Center X,Center Y,Action
    train_images(RawD)/<t>_<s>.png          x_t: JET of depth clipped to near..far, release view
    train_images(D)/<t>_<s>.png             Δx_t (black at step 0)
    train_images(Action)/<t>_<s>_action.png I(a_t), 128x128 1-bit

``Center X/Y`` is the obstacle centre in the 400x400 release view divided by 400. The
store holds centres in slope cm, so the export takes a map ``(x_cm, y_cm) -> (cx, cy)``;
the exact one goes through the camera (slope point -> depth pixel ``(u, v)`` of the
640x480 frame -> :func:`release_centre_from_pixel`). Without one, the release's own
convention is used: one normalized unit = ``cm_per_unit`` cm from ``origin_cm``.
``label.csv`` is written last and atomically, so a folder without it is an unfinished export.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from grainctl.representations import (
    RELEASE_CROP,
    ActionGrid,
    action_image,
    delta_image,
    depth_to_jet,
    mask_obstacles,
    release_view,
)
from grainctl.store.db import TrialStore
from grainctl.store.errors import StoreError, from_os_error
from grainctl.store.frames import FileOps, ensure_dir, write_atomic
from grainctl.store.records import ObstaclePos, StepRecord, TrialRecord

logger = logging.getLogger(__name__)

LABEL_CSV = Path("label") / "label.csv"
RAW_DIR = "train_images(RawD)"
DELTA_DIR = "train_images(D)"
ACTION_DIR = "train_images(Action)"
HEADER = ("Image Name", "Center X", "Center Y", "Action")
_PREFIX_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9.-]*(?:_[A-Za-z0-9.-]+)*$")

# (x_cm, y_cm) on the slope -> (Center X, Center Y): position in the 400x400 view / 400.
CentreMap = Callable[[float, float], tuple[float, float]]


@dataclass(frozen=True)
class ExportConfig:
    prefix: str = "grainctl"
    # Depth range of the colormap, mm (release: 550-650).
    near_mm: float = 550.0
    far_mm: float = 650.0
    # Release view: (x0, y0, x1, y1) crop of the 640x480 frame, then 400x400.
    crop: tuple[int, int, int, int] = RELEASE_CROP
    # Default centre map: Center = (position_cm - origin_cm) / cm_per_unit.
    origin_cm: tuple[float, float] = (0.0, 0.0)
    cm_per_unit: float = 40.0
    # Obstacle whose centre label.csv gives; -1: the lowest id seen in the trial's first step.
    obstacle_id: int = -1
    # Every obstacle of the trial's first step as a trial of its own (named
    # <prefix>_<trial id>-o<obstacle id>), the others masked as a decision masks them
    # (Alg. 2: the window mean in x_t, zero in Δx_t); obstacle_id is then not used.
    every_obstacle: bool = False
    # the obstacles' radius for that mask, slope cm (the standard hemisphere's)
    mask_radius_cm: float = 2.5
    overwrite: bool = False

    def __post_init__(self) -> None:
        if not _PREFIX_RE.match(self.prefix):
            raise ValueError("prefix must be letters, digits, '.', '-' or single '_' between them")
        if not self.far_mm > self.near_mm:
            raise ValueError("far_mm must be > near_mm")
        if self.near_mm < 0:
            raise ValueError("near_mm must be >= 0")
        x0, y0, x1, y1 = self.crop
        if not (0 <= x0 < x1 and 0 <= y0 < y1):
            raise ValueError("crop must be (x0, y0, x1, y1) with 0 <= x0 < x1 and 0 <= y0 < y1")
        if not self.cm_per_unit > 0:
            raise ValueError("cm_per_unit must be > 0")
        if not all(math.isfinite(v) for v in self.origin_cm):
            raise ValueError("origin_cm must be finite")
        if self.obstacle_id < -1:
            raise ValueError("obstacle_id must be >= 0, or -1 for the trial's first obstacle")


@dataclass(frozen=True)
class ExportReport:
    out_dir: str
    trials: tuple[str, ...]
    n_rows: int
    # Steps not exported, and rows exported with a centre outside the frame, one line each.
    skipped: tuple[str, ...] = field(default_factory=tuple)
    warnings: tuple[str, ...] = field(default_factory=tuple)


def release_centre_from_pixel(
    u: float, v: float, crop: tuple[int, int, int, int] = RELEASE_CROP
) -> tuple[float, float]:
    """Depth-frame pixel ``(u, v)`` (column, row of the 640x480 frame) -> ``(Center X,
    Center Y)``, its position in the cropped and resized 400x400 view divided by 400."""
    x0, y0, x1, y1 = crop
    return (u - x0) / (x1 - x0), (v - y0) / (y1 - y0)


def default_centre_map(config: ExportConfig) -> CentreMap:
    ox, oy = config.origin_cm
    k = config.cm_per_unit

    def to_release(x_cm: float, y_cm: float) -> tuple[float, float]:
        return (x_cm - ox) / k, (y_cm - oy) / k

    return to_release


def render_view(depth_mm: np.ndarray, config: ExportConfig) -> np.ndarray:
    """``(H, W)`` uint16 mm -> ``x_t`` as ``(400, 400, 3)`` RGB uint8 (the release view)."""
    return release_view(depth_to_jet(depth_mm, config.near_mm, config.far_mm), config.crop)


def render_step(
    depth_mm: np.ndarray,
    prev_x: np.ndarray | None,
    action_index: int,
    config: ExportConfig,
    grid: ActionGrid,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three release images of one step (with :func:`render_view`, the only calls
    into the representations): ``x_t`` and ``Δx_t`` as ``(400, 400, 3)`` RGB uint8,
    ``I(a_t)`` as ``(128, 128)`` uint8."""
    x = render_view(depth_mm, config)
    dx = delta_image(x, prev_x)
    act = action_image(grid.center(action_index), grid.side, grid.image_size)
    return x, dx, act


def _png(image: np.ndarray, bilevel: bool = False) -> bytes:
    params = [cv2.IMWRITE_PNG_BILEVEL, 1] if bilevel else []
    img = image if image.ndim == 2 else np.ascontiguousarray(image[:, :, ::-1])  # RGB -> BGR
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:
        raise StoreError("cannot encode an export image as PNG")
    return buf.tobytes()


def _write(path: Path, data: bytes) -> None:
    try:
        path.write_bytes(data)
    except OSError as err:
        raise from_os_error(err, f"exporting {path}") from None


def _centre(obstacles: Sequence[ObstaclePos], ident: int) -> ObstaclePos | None:
    return next((o for o in obstacles if o.id == ident), None)


def _trials(store: TrialStore, trial_ids: Sequence[int] | None) -> list[TrialRecord]:
    if trial_ids is not None:
        return [store.get_trial(int(i)) for i in trial_ids]
    out: list[TrialRecord] = []
    while batch := store.list_trials(offset=len(out), limit=500):
        out.extend(batch)
    return sorted(out, key=lambda t: t.id)


def _export_obstacle(
    store: TrialStore,
    trial: TrialRecord,
    steps: Sequence[StepRecord],
    ident: int,
    tname: str,
    out: Path,
    cfg: ExportConfig,
    grid: ActionGrid,
    centre_of: CentreMap,
    blank: np.ndarray | None,
    rows: list[tuple[str, float, float, int]],
    skipped: list[str],
    warnings: list[str],
    names: list[str],
) -> None:
    """The rows of obstacle ``ident`` of one trial, as trial ``tname`` (appended to
    ``rows``, ``skipped``, ``warnings`` and ``names``)."""
    prev_x: np.ndarray | None = None
    prev_index = -1
    n_before = len(rows)
    for st in steps:
        where = f"trial {trial.id} step {st.index}"
        if st.frame_path is None:
            skipped.append(f"{where}: no frame")
            continue
        try:
            depth = store.load_frame(st)
        except StoreError as err:
            skipped.append(f"{where}: {err}")
            continue
        if blank is not None:
            depth = np.where(blank, 0, depth).astype(depth.dtype)
        this_prev = prev_x if prev_index == st.index - 1 else None
        has_prev = st.index == 0 or this_prev is not None
        ob = _centre(st.obstacles_before, ident)
        why = None
        if st.action_index is None:
            why = "no action"
        elif ob is None:
            why = f"obstacle {ident} not detected"
        elif not has_prev:
            why = "previous frame unavailable, so Δx is unknown"
        if why is not None or ob is None or st.action_index is None:
            skipped.append(f"{where}: {why}")
            prev_x, prev_index = render_view(depth, cfg), st.index
            continue
        x, dx, act = render_step(depth, this_prev, st.action_index, cfg, grid)
        prev_x, prev_index = x, st.index  # Δx of the next step: from the unmasked view
        others = [o for o in st.obstacles_before if o.id != ident]
        if cfg.every_obstacle and others:
            x, dx = _mask_others(x, dx, others, ob, cfg, centre_of)
        name = f"{tname}_{st.index}.png"
        _write(out / RAW_DIR / name, _png(x))
        _write(out / DELTA_DIR / name, _png(dx))
        _write(out / ACTION_DIR / f"{tname}_{st.index}_action.png", _png(act, bilevel=True))
        cx, cy = centre_of(ob.x_cm, ob.y_cm)
        if not (0.0 < cx < 1.0 and 0.0 < cy < 1.0):
            warnings.append(f"{where}: centre ({cx:.4f}, {cy:.4f}) is outside the view")
        rows.append((name, float(cx), float(cy), int(st.action_index)))
    if len(rows) > n_before:
        names.append(tname)


def _mask_others(
    x: np.ndarray,
    dx: np.ndarray,
    others: Sequence[ObstaclePos],
    ob: ObstaclePos,
    cfg: ExportConfig,
    centre_of: CentreMap,
) -> tuple[np.ndarray, np.ndarray]:
    """Alg. 2 on the release view: the ``others`` hidden from ``x`` and ``dx`` (400x400)."""
    side = x.shape[1]
    cx, cy = centre_of(ob.x_cm, ob.y_cm)
    rx, ry = centre_of(ob.x_cm + cfg.mask_radius_cm, ob.y_cm + cfg.mask_radius_cm)
    radius_px = 0.5 * (abs(rx - cx) + abs(ry - cy)) * side  # view px
    centres = [tuple(c * side for c in centre_of(o.x_cm, o.y_cm)) for o in others]
    return mask_obstacles(x, dx, centres, radius_px)  # type: ignore[arg-type]


def export_release(
    store: TrialStore,
    out_dir: Path | str,
    trial_ids: Sequence[int] | None = None,
    *,
    config: ExportConfig | None = None,
    to_release: CentreMap | None = None,
    grid: ActionGrid | None = None,
    blank: np.ndarray | None = None,
) -> ExportReport:
    """Write trials (default: all, by id) of ``store`` to ``out_dir`` in the release format.

    A step is exported when it has an action, a readable frame and the chosen obstacle;
    ``Δx`` needs the frame of the previous step (black at step 0). Steps that cannot be
    exported are listed in the report and logged; they are not fatal. ``blank``, an
    ``(H, W)`` bool mask of the frames' pixels, has them rendered without depth (the
    quadruped's fixed legs, as the trials blank them before perception and the model).
    """
    cfg = config or ExportConfig()
    grid = grid or ActionGrid()
    centre_of = to_release or default_centre_map(cfg)
    out = Path(out_dir)
    if (out / LABEL_CSV).exists() and not cfg.overwrite:
        raise StoreError(f"{out / LABEL_CSV} exists; export to an empty folder or overwrite")
    ops = FileOps()
    for sub in (LABEL_CSV.parent, Path(RAW_DIR), Path(DELTA_DIR), Path(ACTION_DIR)):
        ensure_dir(out / sub, ops)

    rows: list[tuple[str, float, float, int]] = []
    skipped: list[str] = []
    warnings: list[str] = []
    names: list[str] = []
    for trial in _trials(store, trial_ids):
        steps: list[StepRecord] = store.steps(trial.id)
        first = steps[0].obstacles_before if steps else ()
        if cfg.every_obstacle or cfg.obstacle_id < 0:
            if not first:
                if steps:
                    skipped.append(f"trial {trial.id}: no obstacle in its first step; not exported")
                continue
            idents = (
                sorted(o.id for o in first) if cfg.every_obstacle else [min(o.id for o in first)]
            )
        else:
            idents = [cfg.obstacle_id]
        for ident in idents:
            tname = f"{cfg.prefix}_{trial.id}" + (f"-o{ident}" if cfg.every_obstacle else "")
            _export_obstacle(
                store,
                trial,
                steps,
                ident,
                tname,
                out,
                cfg,
                grid,
                centre_of,
                blank,
                rows,
                skipped,
                warnings,
                names,
            )

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(HEADER)
    for name, cx, cy, action in rows:
        writer.writerow((name, f"{cx:.6f}", f"{cy:.6f}", action))
    write_atomic(out / LABEL_CSV, buf.getvalue().encode("utf-8"), ops)
    for line in skipped + warnings:
        logger.warning("export: %s", line)
    logger.info("exported %d rows of %d trials to %s", len(rows), len(names), out)
    return ExportReport(
        out_dir=str(out),
        trials=tuple(names),
        n_rows=len(rows),
        skipped=tuple(skipped),
        warnings=tuple(warnings),
    )
