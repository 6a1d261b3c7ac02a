"""The slope plane fitted to a depth frame's camera-frame points (cm): RANSAC over
point triples within ``max_tilt_deg`` of the optical axis and the expected distance,
then iteratively reweighted least squares with Tukey weights, so that the gantry's arm
and leg, heaps and holes do not pull it (:mod:`grainctl.perception.calibration`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from grainctl.perception.config import PerceptionConfig
from grainctl.perception.errors import PerceptionError

_RANSAC_HYPOTHESES = 256
_TUKEY_C = 4.685


@dataclass(frozen=True)
class PlaneFit:
    normal: tuple[float, float, float]  # unit, camera frame, pointing toward the camera
    offset_cm: float  # height of a camera-frame point P above the plane: normal . P + offset
    rms_mm: float  # of the inliers
    inlier_fraction: float


def _plane_through(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planes through point triples ``(k, 3, 3)``: unit normals ``(k, 3)`` toward the
    camera (negative z) and offsets ``(k,)`` (``n . P + c = 0`` on the plane)."""
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(n, axis=1)
    norm[norm == 0] = np.inf
    n = n / norm[:, None]
    n[n[:, 2] > 0] *= -1.0
    c = -np.einsum("ij,ij->i", n, p[:, 0])
    return n, c


def fit_plane(points: np.ndarray, config: PerceptionConfig, seed: int = 0) -> PlaneFit:
    """Robust plane through ``(N, 3)`` camera-frame points (cm)."""
    n_pts = points.shape[0]
    if n_pts < 100:
        raise PerceptionError(f"plane fit: only {n_pts} points with depth in fit_roi_px")
    rng = np.random.default_rng(seed)
    thr = config.fit_inlier_mm / 10.0
    cos_max = math.cos(math.radians(config.max_tilt_deg))
    lo = (config.expected_distance_mm - config.distance_tolerance_mm) / 10.0
    hi = (config.expected_distance_mm + config.distance_tolerance_mm) / 10.0
    probe = points[rng.choice(n_pts, size=min(n_pts, 6000), replace=False)]
    idx = rng.integers(0, n_pts, size=(_RANSAC_HYPOTHESES, 3))
    normals, offsets = _plane_through(points[idx])
    # camera at the origin looking along +z: the axis meets n . P + c = 0 at z = -c / n_z
    with np.errstate(divide="ignore", invalid="ignore"):
        axis_z = -offsets / normals[:, 2]
    ok = (-normals[:, 2] >= cos_max) & (axis_z >= lo) & (axis_z <= hi)
    if not ok.any():
        raise PerceptionError(
            "plane fit: no plane within max_tilt_deg of the optical axis at "
            f"{config.expected_distance_mm:g} +- {config.distance_tolerance_mm:g} mm"
        )
    normals, offsets = normals[ok], offsets[ok]
    dist = np.abs(probe @ normals.T + offsets[None, :])
    best = int(np.argmax((dist < thr).sum(axis=0)))
    n, c = normals[best], float(offsets[best])
    # refine: least squares on the inliers, then Tukey-weighted iterations
    resid = points @ n + c
    w = (np.abs(resid) < thr).astype(np.float64)
    for _ in range(6):
        if w.sum() < 3:
            break
        n, c = _weighted_plane(points, w)
        resid = points @ n + c
        inl = np.abs(resid) < 3 * thr
        sigma = 1.4826 * float(np.median(np.abs(resid[inl]))) if inl.any() else thr
        sigma = max(sigma, 1e-3)
        r = resid / (_TUKEY_C * sigma)
        w = np.where(np.abs(r) < 1.0, (1.0 - r * r) ** 2, 0.0)
    inliers = np.abs(resid) < thr
    frac = float(inliers.mean())
    rms = float(np.sqrt(np.mean(resid[inliers] ** 2))) * 10.0 if inliers.any() else math.inf
    return PlaneFit((float(n[0]), float(n[1]), float(n[2])), float(c), rms, frac)


def _weighted_plane(points: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    ws = w / w.sum()
    centre = ws @ points
    d = points - centre
    cov = (d * ws[:, None]).T @ d
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, 0]
    if n[2] > 0:
        n = -n
    return n, -float(n @ centre)
