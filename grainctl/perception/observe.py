"""One depth frame -> height map, obstacles (tracked) and the model's representations.

Steps, all on the calibrated slope frame (u across, v downhill, h along the normal, cm):

1. Rectify: every pixel's depth is deprojected to its slope point ``(u, v, h)`` and
   averaged into a ``cell_cm`` grid over ``roi_cm`` (forward mapping, so a raised
   point lands where it is, not where its ray meets the plane). Unseen cells are NaN.
2. Local surface: a grey opening (a flat ``background_cm`` square) of the smoothed map
   on a coarse grid removes everything narrower than an obstacle and keeps the grain
   surface's ramps and terraces; heights above it flag candidates.
3. Candidates (connected regions above half of ``min_height_cm``, with a cell above
   ``min_height_cm``) are measured against a plane fitted to a ring of grain around
   them. A candidate is an obstacle when its height lies within ``min_height_cm`` to
   ``max_height_cm`` (taller is the gantry) and its top half's area within the limits;
   its centre is the centroid of its cells weighted by a ramp from 30 % to 70 % of its
   height, so the side walls, the grains at its foot and one-sided occlusion carry
   little weight. A region whose top half falls apart into several parts is split.
4. The gantry (arm, motor, leg) is removed before any of this when its position is
   known (``gantry_mask_cm`` around the leg axis), and any region reaching above
   ``max_height_cm`` is rejected in any case.
5. Identities: :class:`grainctl.perception.tracking.Tracker`.
6. Representations as the release makes them (:mod:`grainctl.representations`): JET of
   the depth clipped to near/far (mm) on the release's crop, resized to 400x400, then
   to the model size; ``Δx`` is the saturating difference of the 400x400 views (zero
   at t = 0), then resized.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from drivers.realsense import DepthFrame
from grainctl.perception.calibration import Calibration
from grainctl.perception.config import PerceptionConfig
from grainctl.perception.tracking import Track, Tracker
from grainctl.representations import delta_image, depth_to_jet, release_view, to_model_size

logger = logging.getLogger(__name__)

_COARSE = 2  # coarse-grid factor of the local-surface filter
_BIG = np.float32(1e6)


@dataclass(frozen=True)
class Detection:
    """An obstacle found in one frame (no identity)."""

    u_cm: float
    v_cm: float
    height_cm: float  # top above the local grain surface
    area_cm2: float  # of the part above half its height
    occluded: bool = False  # touches the gantry mask: partly hidden, the centre is less sure


@dataclass(frozen=True)
class ObstacleObs:
    """A tracked obstacle in one observation."""

    id: int
    u_cm: float
    v_cm: float
    height_cm: float
    area_cm2: float
    missed: int  # 0: detected in this frame; n: last seen n frames ago (position held)
    model_xy: tuple[float, float]  # centre in the model image, px
    radius_model_px: float  # radius of its footprint in the model image, px


@dataclass(frozen=True, eq=False)
class Observation:
    height_map: np.ndarray  # (nv, nu) float32 cm above the plane; NaN where unseen
    obstacles: tuple[ObstacleObs, ...]
    detections: tuple[Detection, ...]
    x_view: np.ndarray  # (400, 400, 3) uint8 RGB, the release's RawD image
    dx_view: np.ndarray  # (400, 400, 3) uint8 RGB, the release's D image
    x_t: np.ndarray  # (S, S, 3) uint8 RGB, model size
    dx_t: np.ndarray  # (S, S, 3) uint8 RGB, model size
    tracker: Tracker
    frame_number: int
    step: int  # 0 for the first observation of a sequence
    timing_ms: dict[str, float] = field(default_factory=dict)

    def obstacle(self, ident: int) -> ObstacleObs | None:
        return next((o for o in self.obstacles if o.id == ident), None)

    def centres_cm(self) -> dict[int, tuple[float, float]]:
        return {o.id: (o.u_cm, o.v_cm) for o in self.obstacles}


# --- rectification ---------------------------------------------------------------------


class Grid:
    """The rectified grid over ``roi_cm``: shape, cell centres, flat-index helpers."""

    def __init__(self, cfg: PerceptionConfig) -> None:
        u0, v0, u1, v1 = cfg.roi_cm
        self.cell = cfg.cell_cm
        self.u0, self.v0 = u0, v0
        self.nu = round((u1 - u0) / self.cell)
        self.nv = round((v1 - v0) / self.cell)
        self.uc = (u0 + (np.arange(self.nu) + 0.5) * self.cell).astype(np.float32)
        self.vc = (v0 + (np.arange(self.nv) + 0.5) * self.cell).astype(np.float32)

    @property
    def shape(self) -> tuple[int, int]:
        return self.nv, self.nu


def rectify(depth: np.ndarray, calib: Calibration, grid: Grid) -> np.ndarray:
    """``(H, W)`` depth units -> ``(nv, nu)`` float32 mean height per cell (NaN: no point)."""
    idx, k, c = calib.pixel_rays
    d = depth.ravel()[idx].astype(np.float32)
    inv = np.float32(1.0 / grid.cell)
    fu = k[0] * d
    fu += c[0] - grid.u0
    fu *= inv
    fv = k[1] * d
    fv += c[1] - grid.v0
    fv *= inv
    h = k[2] * d
    h += c[2]
    iu = fu.astype(np.intp)
    iv = fv.astype(np.intp)
    n = grid.nu * grid.nv
    ok = (d > 0) & (fu >= 0) & (iu < grid.nu) & (fv >= 0) & (iv < grid.nv)
    lin = np.where(ok, iv * grid.nu + iu, n)
    cnt = np.bincount(lin, minlength=n + 1)[:n]
    tot = np.bincount(lin, weights=h, minlength=n + 1)[:n]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (tot / cnt).astype(np.float32)
    return out.reshape(grid.shape)


def gantry_mask(calib: Calibration, grid: Grid, gantry_mm: tuple[float, float]) -> np.ndarray:
    """``(nv, nu)`` bool: cells under the gantry (arm, motor, leg) at ``gantry_mm``."""
    cfg = calib.config
    lu, lv = calib.gantry_to_slope(gantry_mm[0], gantry_mm[1])
    m = cfg.gantry_mask_margin_cm
    out = np.zeros(grid.shape, dtype=bool)
    b = cfg.gantry_mask_cm
    for i in range(0, len(b), 4):
        u0, u1, v0, v1 = (
            float(lu) + b[i] - m,
            float(lu) + b[i + 1] + m,
            float(lv) + b[i + 2] - m,
            float(lv) + b[i + 3] + m,
        )
        j0, j1 = np.searchsorted(grid.uc, [u0, u1])
        i0, i1 = np.searchsorted(grid.vc, [v0, v1])
        out[i0:i1, j0:j1] = True
    return out


# --- local surface and detection -------------------------------------------------------


def _coarsen(h: np.ndarray, f: int) -> np.ndarray:
    """NaN-aware block mean by ``f`` (trailing partial blocks dropped)."""
    nv, nu = (h.shape[0] // f) * f, (h.shape[1] // f) * f
    a = h[:nv, :nu]
    ok = np.isfinite(a)
    size = (nu // f, nv // f)
    s = cv2.resize(np.where(ok, a, 0.0).astype(np.float32), size, interpolation=cv2.INTER_AREA)
    n = cv2.resize(ok.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (s / n).astype(np.float32)


def local_surface(h: np.ndarray, cfg: PerceptionConfig) -> np.ndarray:
    """``(nv, nu)`` float32 estimate of the grain surface under and around obstacles."""
    f = _COARSE
    hc = _coarsen(h, f)
    ok = np.isfinite(hc)
    hz = np.where(ok, hc, 0.0).astype(np.float32)
    w = ok.astype(np.float32)
    num = cv2.blur(hz, (3, 3), borderType=cv2.BORDER_REPLICATE)
    den = cv2.blur(w, (3, 3), borderType=cv2.BORDER_REPLICATE)
    with np.errstate(invalid="ignore", divide="ignore"):
        sm = num / den
    have = den > 0
    k = max(3, round(cfg.background_cm / (cfg.cell_cm * f)) | 1)
    kern = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    er = cv2.erode(
        np.where(have, sm, _BIG).astype(np.float32), kern, borderType=cv2.BORDER_REPLICATE
    )
    er[er >= _BIG * 0.5] = -_BIG
    op = cv2.dilate(er, kern, borderType=cv2.BORDER_REPLICATE)
    op[op <= -_BIG * 0.5] = 0.0
    full = cv2.resize(op, (op.shape[1] * f, op.shape[0] * f), interpolation=cv2.INTER_LINEAR)
    out = np.zeros(h.shape, dtype=np.float32)
    out[: full.shape[0], : full.shape[1]] = full
    if full.shape != h.shape:
        out[full.shape[0] :, :] = out[full.shape[0] - 1 : full.shape[0], :]
        out[:, full.shape[1] :] = out[:, full.shape[1] - 1 : full.shape[1]]
    return out


def _disk(radius_cells: float) -> np.ndarray:
    r = max(1, math.ceil(radius_cells))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return ((xx * xx + yy * yy) <= radius_cells * radius_cells + 1e-6).astype(np.uint8)


def _ring_plane(
    hw: np.ndarray, ring: np.ndarray, uu: np.ndarray, vv: np.ndarray
) -> np.ndarray | None:
    """Plane ``a*u + b*v + c`` fitted robustly to ``hw`` on the ``ring`` cells."""
    sel = ring & np.isfinite(hw)
    if np.count_nonzero(sel) < 12:
        return None
    z = hw[sel].astype(np.float64)
    u = uu[sel].astype(np.float64)
    v = vv[sel].astype(np.float64)
    u0, v0 = u.mean(), v.mean()
    a = np.column_stack([u - u0, v - v0, np.ones(z.size)])
    keep = np.ones(z.size, dtype=bool)
    coef = np.zeros(3)
    for _ in range(3):
        ak = a[keep]
        try:
            coef = np.linalg.solve(ak.T @ ak + 1e-9 * np.eye(3), ak.T @ z[keep])
        except np.linalg.LinAlgError:
            return None
        r = z - a @ coef
        mad = 1.4826 * float(np.median(np.abs(r[keep])))
        keep = np.abs(r) <= max(2.5 * mad, 0.15)
        if np.count_nonzero(keep) < 8:
            break
    return (coef[0] * (uu - u0) + coef[1] * (vv - v0) + coef[2]).astype(np.float32)


def detect(
    h: np.ndarray, grid: Grid, cfg: PerceptionConfig, blocked: np.ndarray | None = None
) -> list[Detection]:
    """Obstacles in a rectified height map; ``blocked`` cells (the gantry) are ignored."""
    if blocked is not None:
        h = np.where(blocked, np.nan, h)
    base = local_surface(h, cfg)
    rel = h - base
    finite = np.isfinite(rel)
    lo = np.zeros(h.shape, dtype=np.uint8)
    lo[finite] = rel[finite] > 0.5 * cfg.min_height_cm
    hi = finite & (rel > cfg.min_height_cm)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(lo, connectivity=8)
    if n <= 1:
        return []
    has_hi = np.bincount(labels[hi], minlength=n) > 0
    big = stats[:, cv2.CC_STAT_AREA] * cfg.cell_cm**2 >= 0.5 * cfg.min_area_cm2
    keep = np.flatnonzero(has_hi & big)
    keep = keep[keep > 0]
    cell2 = cfg.cell_cm**2
    ring_out = _disk((cfg.ring_cm + 0.5) / cfg.cell_cm)
    ring_in = _disk(0.5 / cfg.cell_cm)
    grow = _disk(1.0)
    pad = math.ceil((cfg.ring_cm + 1.0) / cfg.cell_cm)
    masked = blocked if blocked is not None else np.zeros(h.shape, dtype=bool)
    out: list[Detection] = []
    for k in keep:
        x, y, w, hh, _ = (int(s) for s in stats[k])
        j0, j1 = max(x - pad, 0), min(x + w + pad, grid.nu)
        i0, i1 = max(y - pad, 0), min(y + hh + pad, grid.nv)
        lab = labels[i0:i1, j0:j1]
        comp = (lab == k).astype(np.uint8)
        hw = h[i0:i1, j0:j1]
        uu, vv = np.meshgrid(grid.uc[j0:j1], grid.vc[i0:i1])
        near = cv2.dilate(comp, ring_in) > 0
        ring = (cv2.dilate(comp, ring_out) > 0) & ~near & (lab == 0)
        plane = _ring_plane(hw, ring, uu, vv)
        if plane is None:
            plane = base[i0:i1, j0:j1]
        r2 = hw - plane
        region = (cv2.dilate(comp, grow) > 0) & np.isfinite(r2)
        if not region.any():
            continue
        vals = r2[region]
        top = float(np.percentile(vals, 98))
        if top > cfg.max_height_cm or float(np.nanmax(vals)) > cfg.max_height_cm + 1.0:
            continue  # the gantry, or something standing on the slope
        if top < cfg.min_height_cm:
            continue
        core = region & (r2 > 0.5 * top)
        ncore, clab, cstats, _ = cv2.connectedComponentsWithStats(
            core.astype(np.uint8), connectivity=4
        )
        parts = [c for c in range(1, ncore) if cstats[c, 4] * cell2 >= cfg.min_area_cm2]
        if not parts:
            continue
        touches = bool((cv2.dilate(comp, ring_in) > 0)[masked[i0:i1, j0:j1]].any())
        if len(parts) == 1:
            owners = [region]
        else:
            # several tops in one region: each cell goes to the nearest top
            dists = []
            for c in parts:
                inv = (clab != c).astype(np.uint8)
                dists.append(cv2.distanceTransform(inv, cv2.DIST_L2, 3))
            nearest = np.argmin(np.stack(dists), axis=0)
            owners = [region & (nearest == i) for i in range(len(parts))]
        for own in owners:
            top_c = float(np.percentile(r2[own], 98)) if len(parts) > 1 else top
            if top_c < cfg.min_height_cm:
                continue
            a_core = float(np.count_nonzero(own & (r2 > 0.5 * top_c))) * cell2
            if not cfg.min_area_cm2 <= a_core <= cfg.max_area_cm2:
                continue
            wgt = np.clip((r2 - 0.3 * top_c) / (0.4 * top_c), 0.0, 1.0)
            wgt = np.where(own, wgt, 0.0)
            s = float(wgt.sum())
            if s <= 0:
                continue
            cu = float((wgt * uu).sum() / s)
            cv = float((wgt * vv).sum() / s)
            out.append(Detection(cu, cv, top_c, a_core, touches))
    out.sort(key=lambda d: -d.height_cm * d.area_cm2)
    return out[: 2 * cfg.max_obstacles]


# --- representations -------------------------------------------------------------------


def views(depth: np.ndarray, mm_per_unit: float, cfg: PerceptionConfig) -> np.ndarray:
    """``(H, W)`` depth (units of ``mm_per_unit`` mm) -> the release's ``x_t`` view,
    ``(400, 400, 3)`` RGB: JET of the depth in mm clipped to near/far on the crop,
    resized (colormapping is per pixel, so the crop may come first)."""
    x0, y0, x1, y1 = cfg.crop
    mm = depth[y0:y1, x0:x1].astype(np.float32) * np.float32(mm_per_unit)
    jet = depth_to_jet(mm, cfg.near_mm, cfg.far_mm)
    return release_view(jet, (0, 0, x1 - x0, y1 - y0))


# --- observe ---------------------------------------------------------------------------


def observe(
    frame: DepthFrame,
    calib: Calibration,
    prev: Observation | None = None,
    *,
    gantry_mm: tuple[float, float] | None = None,
    expected: int | None = None,
) -> Observation:
    """Perceive one frame. ``prev`` (the previous step's observation) carries ``Δx`` and
    identities; ``gantry_mm`` (where the gantry is) masks it out; ``expected`` (the
    number of obstacles, for a new sequence) lets the tracker keep every identity."""
    cfg = calib.config
    t0 = time.perf_counter()
    depth = calib.check_frame(frame)
    grid = Grid(cfg)
    hmap = rectify(depth, calib, grid)
    t1 = time.perf_counter()
    blocked = gantry_mask(calib, grid, gantry_mm) if gantry_mm is not None else None
    dets = detect(hmap, grid, cfg, blocked)
    t2 = time.perf_counter()
    if prev is None:
        tracker = Tracker(cfg.track_gate_cm, cfg.track_max_missed, cfg.max_obstacles, expected)
    else:
        tracker = prev.tracker.copy()
    tracks = tracker.update([(d.u_cm, d.v_cm, d.height_cm, d.area_cm2) for d in dets])
    obstacles = tuple(_obstacle_obs(t, calib) for t in tracks)
    t3 = time.perf_counter()
    x_view = views(depth, calib.depth_scale_m * 1000.0, cfg)
    dx_view = delta_image(x_view, prev.x_view if prev is not None else None)
    x_t = to_model_size(x_view, cfg.model_size)
    dx_t = to_model_size(dx_view, cfg.model_size)
    t4 = time.perf_counter()
    timing = {
        "rectify_ms": (t1 - t0) * 1e3,
        "detect_ms": (t2 - t1) * 1e3,
        "track_ms": (t3 - t2) * 1e3,
        "represent_ms": (t4 - t3) * 1e3,
        "total_ms": (t4 - t0) * 1e3,
    }
    return Observation(
        height_map=hmap,
        obstacles=obstacles,
        detections=tuple(dets),
        x_view=x_view,
        dx_view=dx_view,
        x_t=x_t,
        dx_t=dx_t,
        tracker=tracker,
        frame_number=int(frame.frame_number),
        step=0 if prev is None else prev.step + 1,
        timing_ms=timing,
    )


def _obstacle_obs(t: Track, calib: Calibration) -> ObstacleObs:
    h = 0.5 * t.height_cm
    mx, my = calib.slope_to_model(t.u_cm, t.v_cm, h)
    sx, sy = calib.model_scale_px_per_cm()
    r_cm = math.sqrt(max(t.area_cm2, 0.0) / math.pi) / math.sqrt(0.75)  # top half -> footprint
    return ObstacleObs(
        id=t.id,
        u_cm=t.u_cm,
        v_cm=t.v_cm,
        height_cm=t.height_cm,
        area_cm2=t.area_cm2,
        missed=t.missed,
        model_xy=(float(mx), float(my)),
        radius_model_px=r_cm * 0.5 * (abs(sx) + abs(sy)),
    )
