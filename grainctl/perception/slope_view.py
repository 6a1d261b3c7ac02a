"""The slope view: a rectified top-down picture of the slope from the height map.

The picture covers the tank, ``u`` across to the right and ``v`` downhill to the bottom,
at a fixed ``px_per_cm``: pixel ``(x, y) = (u, v) * px_per_cm`` (an affine map, so a
client turns a click into slope cm with one 3x3 matrix, :func:`view_geometry`). Over
the heights it draws the workspace outline, the dig locations, the obstacles (circles
with their ids), the targets (squares, the success distance), the predicted outcomes
(dots, with an ellipse of their spread when the model gives one) and each obstacle's
trajectory over the trial.

Everything here is a pure function of its inputs; :func:`height_map` is the perception's
own rectification (:func:`grainctl.perception.observe.rectify`).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from grainctl.perception.calibration import Calibration
from grainctl.perception.errors import PerceptionError
from grainctl.perception.observe import Grid, rectify
from grainctl.store.decision import DecisionRecord
from rigspec.tank import TANK_CM

PX_PER_CM = 10.0  # a 60 cm tank is 600 px; a 2.5 cm obstacle's circle is 50 px across
OBSTACLE_RADIUS_CM = 2.5  # the hemisphere's radius
TARGET_HALF_CM = 2.5  # half the target square's side: the paper's success distance
# heights shown (cm above the prepared surface): dug pits to obstacles' tops
HEIGHT_RANGE_CM = (-3.0, 4.0)
CAPTION_PX = 26  # the strip under a captioned picture (video frames, the plot)
# per obstacle id (BGR)
COLOURS = ((40, 90, 235), (235, 150, 30), (60, 200, 60), (220, 60, 200), (30, 200, 230))
_UNSEEN = (70, 70, 70)  # cells without a depth point
_WHITE, _BLACK = (255, 255, 255), (0, 0, 0)

XY = tuple[float, float]


@dataclass(frozen=True)
class Point:
    """A slope position in cm; ``spread_cm`` (one standard deviation across, downhill) for
    a predicted outcome whose model gives one."""

    x_cm: float
    y_cm: float
    id: int | None = None
    spread_cm: XY | None = None


@dataclass(frozen=True)
class SlopeLayout:
    """What every picture of one rig shows: the tank, the height map's ``roi_cm``, the
    workspace's ``(u0, v0, u1, v1)`` boxes and the dig locations ``(index, u, v)``."""

    tank_cm: XY
    roi_cm: tuple[float, float, float, float] = (0.0, 0.0, TANK_CM, TANK_CM)
    regions: tuple[tuple[float, float, float, float], ...] = ()
    grid: tuple[tuple[int, float, float], ...] = ()

    def scene(self, **overlays: Any) -> SlopeScene:
        return SlopeScene(
            tank_cm=self.tank_cm, roi_cm=self.roi_cm, regions=self.regions, grid=self.grid,
            **overlays,
        )  # fmt: skip


@dataclass(frozen=True, eq=False)
class SlopeScene:
    """What one slope picture shows. ``heights`` is ``(nv, nu)`` cm over ``roi_cm``
    (NaN: unseen), None for overlays alone; ``regions`` are the workspace's ``(u0, v0,
    u1, v1)`` boxes; ``grid`` the dig locations ``(index, u, v)``; ``chosen`` the index of
    the location dug at this step; ``paths`` each obstacle's positions in order."""

    tank_cm: XY
    heights: np.ndarray | None = None
    roi_cm: tuple[float, float, float, float] = (0.0, 0.0, TANK_CM, TANK_CM)
    regions: tuple[tuple[float, float, float, float], ...] = ()
    grid: tuple[tuple[int, float, float], ...] = ()
    chosen: int | None = None
    obstacles: tuple[Point, ...] = ()
    targets: tuple[Point, ...] = ()
    predictions: tuple[Point, ...] = ()
    paths: Mapping[int, Sequence[XY]] = field(default_factory=dict)
    caption: str | None = None


def view_size(tank_cm: XY, px_per_cm: float = PX_PER_CM) -> tuple[int, int]:
    """``(width, height)`` px of the picture (without a caption)."""
    return max(1, round(tank_cm[0] * px_per_cm)), max(1, round(tank_cm[1] * px_per_cm))


def view_geometry(tank_cm: XY, px_per_cm: float = PX_PER_CM) -> dict[str, Any]:
    """The picture's size and its maps between slope cm and pixels (3x3, affine)."""
    w, h = view_size(tank_cm, px_per_cm)
    k = float(px_per_cm)
    return {
        "width": w,
        "height": h,
        "px_per_cm": k,
        "slope_to_pixel": [[k, 0.0, 0.0], [0.0, k, 0.0], [0.0, 0.0, 1.0]],
        "pixel_to_slope": [[1.0 / k, 0.0, 0.0], [0.0, 1.0 / k, 0.0], [0.0, 0.0, 1.0]],
    }


def height_map(depth: np.ndarray, calib: Calibration) -> np.ndarray:
    """``(H, W)`` depth in the calibration's depth units -> ``(nv, nu)`` float32 cm above
    the slope over ``roi_cm`` (NaN where no point fell), as perception rectifies it."""
    want = tuple(calib.config.frame_size)
    if depth.ndim != 2 or (depth.shape[1], depth.shape[0]) != want:
        raise PerceptionError(f"depth frame is {depth.shape[::-1]}, expected {want}")
    return rectify(depth, calib, Grid(calib.config))


def height_map_from_mm(depth_mm: np.ndarray, calib: Calibration) -> np.ndarray:
    """:func:`height_map` of a stored frame (``(H, W)`` uint16 mm)."""
    per_unit = calib.depth_scale_m * 1000.0  # mm per depth unit
    depth = depth_mm if abs(per_unit - 1.0) < 1e-12 else depth_mm.astype(np.float32) / per_unit
    return height_map(depth, calib)


def _smooth(hm: np.ndarray) -> np.ndarray:
    """The mean of each cell's seen 3x3 neighbours (0.75 cm at 0.25 cm cells, far below an
    obstacle's size): the sensor's noise smoothed, and the cells no depth pixel fell in
    between seen ones (the forward mapping leaves some) filled."""
    seen = np.isfinite(hm)
    num = cv2.blur(np.where(seen, hm, 0.0).astype(np.float32), (3, 3))
    den = cv2.blur(seen.astype(np.float32), (3, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = num / den
    return np.where(den > 0.3, mean, np.nan).astype(np.float32)


def _colour_heights(scene: SlopeScene, size: tuple[int, int], k: float) -> np.ndarray:
    w, h = size
    if scene.heights is None:
        return np.full((h, w, 3), 110, np.uint8)
    hm = _smooth(np.asarray(scene.heights, dtype=np.float32))
    nv, nu = hm.shape
    u0, v0, u1, v1 = scene.roi_cm
    cu, cv = (u1 - u0) / nu, (v1 - v0) / nv  # cm per cell
    # dst pixel centre (x + 0.5) / k cm -> src cell index, cell centres at integers
    m = np.array(
        [
            [1.0 / (k * cu), 0.0, (0.5 / k - u0) / cu - 0.5],
            [0.0, 1.0 / (k * cv), (0.5 / k - v0) / cv - 0.5],
        ],
        np.float64,
    )
    up = cv2.warpAffine(
        hm,
        m,
        (w, h),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float("nan"),
    )
    lo, hi = HEIGHT_RANGE_CM
    seen = np.isfinite(up)
    grey = np.clip((np.where(seen, up, lo) - lo) / (hi - lo), 0.0, 1.0)
    img = cv2.applyColorMap((grey * 255).astype(np.uint8), cv2.COLORMAP_BONE)
    img[~seen] = _UNSEEN
    return img


def render(scene: SlopeScene, px_per_cm: float = PX_PER_CM) -> np.ndarray:
    """The slope picture, ``(H, W, 3)`` uint8 BGR (a caption strip below when the scene
    has one)."""
    k = float(px_per_cm)
    size = view_size(scene.tank_cm, k)
    img = _colour_heights(scene, size, k)

    def px(u: float, v: float) -> tuple[int, int]:
        return round(u * k), round(v * k)

    def colour(ident: int | None) -> tuple[int, int, int]:
        return _WHITE if ident is None else COLOURS[ident % len(COLOURS)]

    def label(text: str, at: tuple[int, int], col: tuple[int, int, int]) -> None:
        for c, t in ((_BLACK, 3), (col, 1)):
            cv2.putText(img, text, at, cv2.FONT_HERSHEY_SIMPLEX, 0.5, c, t, cv2.LINE_AA)

    for u0, v0, u1, v1 in scene.regions:
        cv2.rectangle(img, px(u0, v0), px(u1, v1), (0, 230, 255), 2)
    for index, u, v in scene.grid:
        c = px(u, v)
        col = (0, 140, 255) if index == scene.chosen else (200, 200, 200)
        cv2.drawMarker(img, c, _BLACK, cv2.MARKER_CROSS, 14, 4)
        cv2.drawMarker(img, c, col, cv2.MARKER_CROSS, 14, 2)
        cv2.putText(img, str(index), (c[0] + 5, c[1] - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    col, 1, cv2.LINE_AA)  # fmt: skip
    half = round(TARGET_HALF_CM * k)
    for t in scene.targets:
        if not (math.isfinite(t.x_cm) and math.isfinite(t.y_cm)):
            continue
        c = px(t.x_cm, t.y_cm)
        a, b = (c[0] - half, c[1] - half), (c[0] + half, c[1] + half)
        cv2.rectangle(img, a, b, _BLACK, 4)
        cv2.rectangle(img, a, b, colour(t.id), 2)
        if t.id is not None:
            label(f"T{t.id}", (b[0] + 3, b[1]), colour(t.id))
    for ident, path in scene.paths.items():
        pts = [px(u, v) for u, v in path if math.isfinite(u) and math.isfinite(v)]
        if len(pts) >= 2:
            line = [np.array(pts, np.int32)]
            cv2.polylines(img, line, False, _BLACK, 5, cv2.LINE_AA)
            cv2.polylines(img, line, False, colour(ident), 2, cv2.LINE_AA)
        for dot in pts[:-1]:
            cv2.circle(img, dot, 3, colour(ident), -1, cv2.LINE_AA)
    for p in scene.predictions:
        if not (math.isfinite(p.x_cm) and math.isfinite(p.y_cm)):
            continue
        c = px(p.x_cm, p.y_cm)
        if p.spread_cm is not None and all(math.isfinite(s) for s in p.spread_cm):
            axes = (max(1, round(p.spread_cm[0] * k)), max(1, round(p.spread_cm[1] * k)))
            cv2.ellipse(img, c, axes, 0, 0, 360, (255, 0, 255), 2, cv2.LINE_AA)
        cv2.circle(img, c, 6, _BLACK, -1, cv2.LINE_AA)
        cv2.circle(img, c, 4, (255, 0, 255), -1, cv2.LINE_AA)
    r = round(OBSTACLE_RADIUS_CM * k)
    for o in scene.obstacles:
        if not (math.isfinite(o.x_cm) and math.isfinite(o.y_cm)):
            continue
        c = px(o.x_cm, o.y_cm)
        cv2.circle(img, c, r, _BLACK, 5, cv2.LINE_AA)
        cv2.circle(img, c, r, colour(o.id), 3, cv2.LINE_AA)
        if o.id is not None:
            label(str(o.id), (c[0] - 5, c[1] + 6), _WHITE)
    if scene.caption is not None:
        strip = np.full((CAPTION_PX, img.shape[1], 3), 245, np.uint8)
        cv2.putText(strip, scene.caption[:120], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (30, 30, 30), 1, cv2.LINE_AA)  # fmt: skip
        img = np.vstack([img, strip])
    return img


def encode_png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise PerceptionError("cannot encode the slope view as PNG")
    return bytes(buf.tobytes())


def render_png(scene: SlopeScene, px_per_cm: float = PX_PER_CM) -> bytes:
    return encode_png(render(scene, px_per_cm))


# --- from the records ------------------------------------------------------------------


def points(values: Any) -> tuple[Point, ...]:
    """Points from ``{id, x_cm, y_cm}`` mappings (or records with ``to_json``), malformed
    entries skipped."""
    out = []
    for v in values or ():
        with contextlib.suppress(TypeError, ValueError, KeyError):
            d = v.to_json() if hasattr(v, "to_json") else v
            ident = d.get("id")
            spread = d.get("spread_cm")
            out.append(
                Point(
                    float(d["x_cm"]),
                    float(d["y_cm"]),
                    None if ident is None else int(ident),
                    None if spread is None else (float(spread[0]), float(spread[1])),
                )
            )
    return tuple(out)


def predicted_spread(predictions: Any) -> dict[int, XY]:
    """The spread (cm, across and downhill) of each obstacle's predicted outcome for the
    chosen excavation, from a step's recorded ``predictions`` when its decision carries
    one (:class:`grainctl.store.decision.DecisionRecord`)."""
    rec = DecisionRecord.read(predictions)
    return rec.chosen_spread() if rec is not None else {}


def trial_ids(predictions: Any) -> list[int] | None:
    """The track ids of a manipulation trial's obstacles (None: every track)."""
    rec = DecisionRecord.read(predictions)
    ids = rec.obstacle_ids if rec is not None else None
    return None if ids is None else list(ids)


def trajectories(steps: Sequence[Any], upto: int | None = None) -> dict[int, list[XY]]:
    """Each obstacle's positions over a trial's steps (:class:`StepRecord`), in order:
    before every step and after the last excavation (of the trial's own obstacles when
    the steps name them). ``upto``: the steps up to and including this index, each
    step's position before its excavation only."""
    paths: dict[int, list[XY]] = {}

    def add(obstacles: Any, keep: list[int] | None) -> None:
        for o in obstacles:
            if keep is not None and o.id not in keep:
                continue
            xy = (float(o.x_cm), float(o.y_cm))
            path = paths.setdefault(int(o.id), [])
            if not path or path[-1] != xy:
                path.append(xy)

    chosen = [s for s in steps if upto is None or s.index <= upto]
    for s in chosen:
        keep = trial_ids(s.predictions)
        add(s.obstacles_before, keep)
    # a trial that ended without its final observation: where its last dig left them
    if upto is None and chosen and chosen[-1].action_index is not None:
        add(chosen[-1].obstacles_after, trial_ids(chosen[-1].predictions))
    return paths


def predicted_outcomes(predictions: Any) -> tuple[Point, ...]:
    """Each obstacle's predicted centre after the chosen excavation, with its spread when
    recorded, from a step's ``predictions``
    (:class:`grainctl.store.decision.DecisionRecord`)."""
    rec = DecisionRecord.read(predictions)
    if rec is None:
        return ()
    spread = rec.chosen_spread()
    return tuple(
        Point(u, v, ident, spread.get(ident)) for ident, (u, v) in rec.chosen_predictions().items()
    )


def step_targets(predictions: Any) -> tuple[Point, ...]:
    """The targets a manipulation step had (its record's ``targets``)."""
    rec = DecisionRecord.read(predictions)
    targets = rec.targets if rec is not None else None
    return tuple(Point(u, v, ident) for ident, (u, v) in (targets or {}).items())
