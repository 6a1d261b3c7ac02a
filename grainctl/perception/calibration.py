"""Camera-to-slope calibration from one depth frame of the empty slope.

The slope plane is fitted to the frame's deprojected points inside ``fit_roi_px``
(RANSAC, then iteratively reweighted least squares with Tukey weights), so the gantry
arm and leg, heaps and holes do not pull it. The tank is then placed in the plane: its
``u`` axis is the camera's x axis projected on the plane, turned by ``yaw_deg``, and
the optical axis meets the surface at ``axis_point_cm``. Together with the gantry's
mapping (``gantry_origin_cm``, 1 mm = 0.1 cm) this gives every map perception needs:

- depth pixel ``(x, y)`` (column, row; pixel centres at integers) <-> slope ``(u, v)``
  cm at a height ``h`` cm above the plane;
- slope cm <-> gantry mm;
- depth pixel <-> the model image (the release's crop of the 640x480 frame, resized
  to 400x400 and then 128x128) and the release's ``Center X/Y`` labels.

The 15 excavation locations are defined in gantry mm by the config; their slope,
pixel and model-image positions follow. :class:`Calibration` is a frozen record
written to and read from JSON.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.realsense import DepthFrame
from grainctl.perception.config import PerceptionConfig
from grainctl.perception.errors import PerceptionError
from grainctl.perception.plane import fit_plane
from grainctl.representations import ActionGrid, depth_to_jet
from grainctl.store.export import release_centre_from_pixel
from rigspec.tank import gantry_to_slope_array, slope_to_gantry_array

logger = logging.getLogger(__name__)

VERSION = 1
_FIT_STRIDE = 2  # px between fitted points


# --- frames ----------------------------------------------------------------------------


def depth_cm(frame: DepthFrame, expect: tuple[int, int] | None = None) -> np.ndarray:
    """``(H, W)`` float32 cm of a depth frame, NaN where there is no depth.

    Raises :class:`PerceptionError` for anything that is not a 2-D depth image of the
    expected ``(width, height)``, or a frame without any depth.
    """
    depth = getattr(frame, "depth", None)
    if not isinstance(depth, np.ndarray):
        raise PerceptionError(f"not a depth frame: {type(frame).__name__}")
    if depth.ndim != 2 or depth.dtype.kind not in "ui":
        raise PerceptionError(
            f"depth frame must be a 2-D integer image, got {depth.dtype} {depth.shape}"
        )
    h, w = depth.shape
    if expect is not None and (w, h) != tuple(expect):
        raise PerceptionError(f"depth frame is {w}x{h}, expected {expect[0]}x{expect[1]}")
    scale = float(frame.depth_scale_m)
    if not (math.isfinite(scale) and scale > 0):
        raise PerceptionError(f"depth frame has a bad depth scale {scale!r}")
    out = depth.astype(np.float32) * np.float32(scale * 100.0)
    valid = depth > 0
    if not valid.any():
        raise PerceptionError("depth frame has no depth at all (every pixel is 0)")
    out[~valid] = np.nan
    return out


def depth_mm(frame: DepthFrame) -> np.ndarray:
    """``(H, W)`` float32 mm of a depth frame, 0 where there is no depth."""
    return frame.depth.astype(np.float32) * np.float32(frame.depth_scale_m * 1000.0)


def _valid_fraction(frame: DepthFrame) -> float:
    return float(np.count_nonzero(frame.depth)) / float(frame.depth.size)


def check_frame(frame: DepthFrame, config: PerceptionConfig) -> np.ndarray:
    """The frame's ``(H, W)`` integer depth image, checked: 2-D, of ``frame_size``, with
    depth on at least ``min_valid_fraction`` of its pixels (else :class:`PerceptionError`)."""
    depth = getattr(frame, "depth", None)
    if not isinstance(depth, np.ndarray):
        raise PerceptionError(f"not a depth frame: {type(frame).__name__}")
    if depth.ndim != 2 or depth.dtype.kind not in "ui":
        raise PerceptionError(
            f"depth frame must be a 2-D integer image, got {depth.dtype} {depth.shape}"
        )
    h, w = depth.shape
    want = config.frame_size
    if (w, h) != tuple(want):
        raise PerceptionError(f"depth frame is {w}x{h}, expected {want[0]}x{want[1]}")
    scale = float(getattr(frame, "depth_scale_m", math.nan))
    if not (math.isfinite(scale) and scale > 0):
        raise PerceptionError(f"depth frame has a bad depth scale {scale!r}")
    frac = _valid_fraction(frame)
    if frac == 0.0:
        raise PerceptionError("depth frame has no depth at all (every pixel is 0)")
    if frac < config.min_valid_fraction:
        raise PerceptionError(
            f"depth frame has depth on only {frac:.0%} of its pixels "
            f"(need {config.min_valid_fraction:.0%})"
        )
    return depth


# --- the calibration -------------------------------------------------------------------


@dataclass(frozen=True)
class Calibration:
    """Camera intrinsics, the slope frame in camera coordinates, and the config."""

    width: int  # px
    height: int  # px
    fx: float  # px
    fy: float  # px
    ppx: float  # px
    ppy: float  # px
    depth_scale_m: float
    origin_cm: tuple[float, float, float]  # slope origin, camera frame
    # rows: the slope's u, v and normal axes in the camera frame (unit vectors)
    axes: tuple[tuple[float, ...], ...]
    distance_mm: float  # camera to the plane along the optical axis
    tilt_deg: float  # optical axis vs slope normal
    fit_rms_mm: float
    inlier_fraction: float
    config: PerceptionConfig
    created: str = ""
    version: int = VERSION

    # --- core transforms (vectorised over numpy arrays) -------------------------------

    @cached_property
    def _m(self) -> np.ndarray:
        return np.array(self.axes, dtype=np.float64)  # (3, 3) camera -> slope rotation

    @cached_property
    def _o(self) -> np.ndarray:
        return np.array(self.origin_cm, dtype=np.float64)

    def camera_to_slope(self, p: np.ndarray) -> np.ndarray:
        """``(..., 3)`` camera-frame cm -> ``(..., 3)`` slope ``(u, v, h)`` cm."""
        return (np.asarray(p, dtype=np.float64) - self._o) @ self._m.T

    def slope_to_camera(self, s: np.ndarray) -> np.ndarray:
        """``(..., 3)`` slope ``(u, v, h)`` cm -> ``(..., 3)`` camera-frame cm."""
        return np.asarray(s, dtype=np.float64) @ self._m + self._o

    def pixel_to_slope(self, x: Any, y: Any, h_cm: Any = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Where the ray through pixel ``(x, y)`` meets the plane ``h_cm`` above the slope."""
        x, y, h = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (x, y, h_cm)))
        ray = np.stack([(x - self.ppx) / self.fx, (y - self.ppy) / self.fy, np.ones_like(x)], -1)
        n = self._m[2]
        t = (h + n @ self._o) / (ray @ n)
        s = self.camera_to_slope(ray * t[..., None])
        return s[..., 0], s[..., 1]

    def slope_to_pixel(self, u: Any, v: Any, h_cm: Any = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Image position (x, y px) of the slope point ``(u, v)`` at height ``h_cm``."""
        u, v, h = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (u, v, h_cm)))
        p = self.slope_to_camera(np.stack([u, v, h], -1))
        return self.ppx + self.fx * p[..., 0] / p[..., 2], self.ppy + self.fy * p[..., 1] / p[
            ..., 2
        ]

    def gantry_to_slope(self, x_mm: Any, y_mm: Any) -> tuple[np.ndarray, np.ndarray]:
        return gantry_to_slope_array(self.config.gantry_origin_cm, x_mm, y_mm)

    def slope_to_gantry(self, u_cm: Any, v_cm: Any) -> tuple[np.ndarray, np.ndarray]:
        return slope_to_gantry_array(self.config.gantry_origin_cm, u_cm, v_cm)

    # --- the model image (release crop -> view -> model size) ------------------------

    def pixel_to_model(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Depth-frame pixel -> model-image pixel (pixel centres at integers; the crop is
        resized with pixel-centre alignment, as OpenCV does)."""
        x0, y0, x1, y1 = self.config.crop
        s = self.config.model_size
        mx = (np.asarray(x, dtype=np.float64) - x0 + 0.5) * (s / (x1 - x0)) - 0.5
        my = (np.asarray(y, dtype=np.float64) - y0 + 0.5) * (s / (y1 - y0)) - 0.5
        return mx, my

    def model_to_pixel(self, mx: Any, my: Any) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.config.crop
        s = self.config.model_size
        x = (np.asarray(mx, dtype=np.float64) + 0.5) * ((x1 - x0) / s) - 0.5 + x0
        y = (np.asarray(my, dtype=np.float64) + 0.5) * ((y1 - y0) / s) - 0.5 + y0
        return x, y

    def slope_to_model(self, u: Any, v: Any, h_cm: Any = 0.0) -> tuple[np.ndarray, np.ndarray]:
        return self.pixel_to_model(*self.slope_to_pixel(u, v, h_cm))

    def model_scale_px_per_cm(self) -> tuple[float, float]:
        """Model-image pixels per cm across and downhill at the middle of the grid."""
        return self._model_scale

    @cached_property
    def _model_scale(self) -> tuple[float, float]:
        u, v = self.grid_slope_cm()[self.config.grid_size // 2]
        x0, y0 = self.slope_to_model(u - 0.5, v - 0.5)
        x1, y1 = self.slope_to_model(u + 0.5, v + 0.5)
        return float(x1 - x0), float(y1 - y0)

    # --- the action grid -------------------------------------------------------------

    def grid_gantry_mm(self) -> np.ndarray:
        """``(n, 2)`` gantry (x, y) mm of the excavation locations, in index order."""
        return np.array(self.config.grid_locations_mm(), dtype=np.float64)

    def grid_slope_cm(self) -> np.ndarray:
        g = self.grid_gantry_mm()
        u, v = self.gantry_to_slope(g[:, 0], g[:, 1])
        return np.stack([u, v], -1)

    def grid_pixels(self, h_cm: float = 0.0) -> np.ndarray:
        """``(n, 2)`` depth-frame (x, y) px of the locations on the surface."""
        s = self.grid_slope_cm()
        x, y = self.slope_to_pixel(s[:, 0], s[:, 1], h_cm)
        return np.stack([x, y], -1)

    def grid_model_px(self) -> np.ndarray:
        """``(n, 2)`` model-image (x, y) px of the locations (where the leg digs)."""
        p = self.grid_pixels()
        mx, my = self.pixel_to_model(p[:, 0], p[:, 1])
        return np.stack([mx, my], -1)

    def grid_agreement_px(self, grid: ActionGrid | None = None) -> float:
        """Largest distance (model px) between a location's projection and the centre of
        its action image in ``grid`` (default: the release's)."""
        grid = grid or ActionGrid()
        if grid.n_actions != self.config.grid_size:
            raise PerceptionError(
                f"action grid has {grid.n_actions} locations, calibration {self.config.grid_size}"
            )
        d = self.grid_model_px() - grid.centers().astype(np.float64)
        return float(np.hypot(d[:, 0], d[:, 1]).max())

    # --- labels for the release format -----------------------------------------------

    def to_release(self, x_cm: float, y_cm: float) -> tuple[float, float]:
        """Slope centre (cm) -> the release's ``(Center X, Center Y)``: the depth pixel of
        the point ``label_height_cm`` above the slope, through the release's crop."""
        px, py = self.slope_to_pixel(x_cm, y_cm, self.config.label_height_cm)
        return release_centre_from_pixel(float(px), float(py), self.config.crop)

    def release_map(
        self, h_cm: float | None = None
    ) -> Callable[[float, float], tuple[float, float]]:
        """A ``(x_cm, y_cm) -> (Center X, Center Y)`` map at height ``h_cm`` (default:
        ``label_height_cm``), as :func:`grainctl.store.export.export_release` takes."""
        h = self.config.label_height_cm if h_cm is None else float(h_cm)
        crop = self.config.crop

        def to_release(x_cm: float, y_cm: float) -> tuple[float, float]:
            px, py = self.slope_to_pixel(x_cm, y_cm, h)
            return release_centre_from_pixel(float(px), float(py), crop)

        return to_release

    # --- per-pixel rays for rectification --------------------------------------------

    @cached_property
    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flat pixel indices whose surface point lies in or near the ROI, and for them
        ``k`` ``(3, n)`` float32 and ``c`` ``(3,)`` float32 with slope ``(u, v, h) = k *
        d + c`` cm for a measured depth of ``d`` depth units."""
        xs = (np.arange(self.width) - self.ppx) / self.fx
        ys = (np.arange(self.height) - self.ppy) / self.fy
        xn, yn = np.meshgrid(xs, ys)
        ray = np.stack([xn.ravel(), yn.ravel(), np.ones(xn.size)], 0)  # (3, n)
        k = self._m @ ray
        c = -(self._m @ self._o)
        # keep the pixels whose ray meets the ROI (plus a margin) at the surface
        n = self._m[2]
        t = (n @ self._o) / (n @ ray)
        s = k * t + c[:, None]
        u0, v0, u1, v1 = self.config.roi_cm
        pad = 4.0  # a point 4 cm above the slope at 40 deg off the nadir shifts ~3.4 cm
        keep = (
            (t > 0)
            & (s[0] >= u0 - pad)
            & (s[0] <= u1 + pad)
            & (s[1] >= v0 - pad)
            & (s[1] <= v1 + pad)
        )
        idx = np.flatnonzero(keep)
        k_units = k[:, idx] * (self.depth_scale_m * 100.0)
        return idx, np.ascontiguousarray(k_units, dtype=np.float32), c.astype(np.float32)

    # --- serialisation ---------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["config"] = dataclasses.asdict(self.config)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        try:
            if int(data.get("version", -1)) != VERSION:
                raise PerceptionError(
                    f"calibration version {data.get('version')!r}, this software reads {VERSION}"
                )
            cfg_fields = {f.name: f for f in dataclasses.fields(PerceptionConfig)}
            raw_cfg = dict(data["config"])
            unknown = set(raw_cfg) - set(cfg_fields)
            if unknown:
                raise PerceptionError(f"calibration config has unknown keys {sorted(unknown)}")
            kwargs: dict[str, Any] = {
                k: tuple(v) if isinstance(v, list) else v for k, v in raw_cfg.items()
            }
            cfg = PerceptionConfig(**kwargs)
            axes = tuple(tuple(float(a) for a in row) for row in data["axes"])
            if len(axes) != 3 or any(len(r) != 3 for r in axes):
                raise PerceptionError("calibration axes must be 3 rows of 3")
            return cls(
                width=int(data["width"]),
                height=int(data["height"]),
                fx=float(data["fx"]),
                fy=float(data["fy"]),
                ppx=float(data["ppx"]),
                ppy=float(data["ppy"]),
                depth_scale_m=float(data["depth_scale_m"]),
                origin_cm=_vec3(data["origin_cm"]),
                axes=axes,
                distance_mm=float(data["distance_mm"]),
                tilt_deg=float(data["tilt_deg"]),
                fit_rms_mm=float(data["fit_rms_mm"]),
                inlier_fraction=float(data["inlier_fraction"]),
                config=cfg,
                created=str(data.get("created", "")),
                version=VERSION,
            )
        except PerceptionError:
            raise
        except (KeyError, TypeError, ValueError) as err:
            raise PerceptionError(f"not a valid calibration: {err}") from None

    def write(self, path: Path | str) -> None:
        """Write as JSON, atomically (a temporary file renamed over ``path``)."""
        path = Path(path)
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True)
        _write_atomic(path, text.encode("utf-8"))

    @classmethod
    def read(cls, path: Path | str) -> Calibration:
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except OSError as err:
            raise PerceptionError(
                f"{path}: cannot read calibration: {err.strerror or err}"
            ) from None
        except json.JSONDecodeError as err:
            raise PerceptionError(f"{path}: calibration is not JSON: {err}") from None
        if not isinstance(data, dict):
            raise PerceptionError(f"{path}: calibration must be a JSON object")
        return cls.from_dict(data)

    def check_frame(self, frame: DepthFrame) -> np.ndarray:
        """The checked ``(H, W)`` integer depth image of a frame from this camera."""
        depth = check_frame(frame, self.config)
        intr = getattr(frame, "intrinsics", None)
        if intr is not None:
            got = (int(intr.width), int(intr.height), float(intr.fx), float(intr.fy))
            want = (self.width, self.height, self.fx, self.fy)
            if got[:2] != want[:2] or abs(got[2] - want[2]) > 0.5 or abs(got[3] - want[3]) > 0.5:
                raise PerceptionError(
                    f"frame intrinsics {got} differ from the calibration's {want}; recalibrate"
                )
        if abs(float(frame.depth_scale_m) - self.depth_scale_m) > 1e-9:
            raise PerceptionError(
                f"frame depth scale {frame.depth_scale_m} m differs from the calibration's "
                f"{self.depth_scale_m} m"
            )
        return depth


def _vec3(value: Any) -> tuple[float, float, float]:
    x, y, z = (float(a) for a in value)
    return (x, y, z)


def _write_atomic(path: Path, data: bytes) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as err:
        raise PerceptionError(f"{path}: cannot write: {err.strerror or err}") from None


# --- calibrate -------------------------------------------------------------------------


def calibrate(frame: DepthFrame, config: PerceptionConfig | None = None) -> Calibration:
    """Fit the slope plane in ``frame`` (the empty slope) and place the tank and grid."""
    cfg = config or PerceptionConfig()
    check_frame(frame, cfg)
    z = depth_cm(frame)
    intr = frame.intrinsics
    if intr.model not in ("none", "brown_conrady", "inverse_brown_conrady") or any(
        abs(c) > 1e-6 for c in intr.coeffs
    ):
        logger.warning(
            "depth intrinsics have distortion %s %s; it is ignored", intr.model, intr.coeffs
        )
    x0, y0, x1, y1 = cfg.fit_roi_px
    sub = z[y0:y1:_FIT_STRIDE, x0:x1:_FIT_STRIDE]
    ys, xs = np.mgrid[y0:y1:_FIT_STRIDE, x0:x1:_FIT_STRIDE]
    ok = np.isfinite(sub)
    zc = sub[ok].astype(np.float64)
    pts = np.stack([(xs[ok] - intr.ppx) / intr.fx * zc, (ys[ok] - intr.ppy) / intr.fy * zc, zc], -1)
    fit = fit_plane(pts, cfg)
    if fit.inlier_fraction < 0.5:
        raise PerceptionError(
            f"plane fit: only {fit.inlier_fraction:.0%} of fit_roi_px lies on one plane; "
            "is the slope smoothed, empty and in view?"
        )
    n = np.array(fit.normal)
    axis_z = -fit.offset_cm / n[2]
    tilt = math.degrees(math.acos(min(1.0, -n[2])))
    # tank axes: camera x projected on the plane, turned by yaw about the normal
    ex = np.array([1.0, 0.0, 0.0])
    eu = ex - (ex @ n) * n
    eu /= np.linalg.norm(eu)
    yaw = math.radians(cfg.yaw_deg)
    ev0 = np.cross(eu, n)
    eu, ev = math.cos(yaw) * eu + math.sin(yaw) * ev0, -math.sin(yaw) * eu + math.cos(yaw) * ev0
    axis_pt = np.array([0.0, 0.0, axis_z])
    au, av = cfg.axis_point_cm
    origin = axis_pt - au * eu - av * ev
    calib = Calibration(
        width=int(z.shape[1]),
        height=int(z.shape[0]),
        fx=float(intr.fx),
        fy=float(intr.fy),
        ppx=float(intr.ppx),
        ppy=float(intr.ppy),
        depth_scale_m=float(frame.depth_scale_m),
        origin_cm=(float(origin[0]), float(origin[1]), float(origin[2])),
        axes=tuple(tuple(float(a) for a in r) for r in (eu, ev, n)),
        distance_mm=float(axis_z * 10.0),
        tilt_deg=tilt,
        fit_rms_mm=fit.rms_mm,
        inlier_fraction=fit.inlier_fraction,
        config=cfg,
        created=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    )
    pix = calib.grid_pixels()
    if not (
        (pix[:, 0] >= 0).all()
        and (pix[:, 0] < calib.width).all()
        and (pix[:, 1] >= 0).all()
        and (pix[:, 1] < calib.height).all()
    ):
        raise PerceptionError("calibration: some excavation locations fall outside the frame")
    logger.info(
        "calibrated: plane %.1f mm along the axis, tilt %.2f deg, rms %.2f mm, %.0f%% inliers",
        calib.distance_mm,
        tilt,
        fit.rms_mm,
        100 * fit.inlier_fraction,
    )
    return calib


# --- the calibration picture -----------------------------------------------------------


def draw_grid(frame: DepthFrame, calib: Calibration) -> np.ndarray:
    """``(H, W, 3)`` uint8 BGR: the depth view (JET) with the tank (white), the ROI
    (black), the release's crop (magenta), the excavation locations (black dots with
    their index) and the leg's square at the corner and centre locations (grey)."""
    cfg = calib.config
    z = depth_cm(frame)
    mm = np.nan_to_num(z * 10.0, nan=0.0)
    img = np.ascontiguousarray(depth_to_jet(mm, cfg.near_mm, cfg.far_mm)[:, :, ::-1])
    white, black, magenta = (255, 255, 255), (0, 0, 0), (255, 0, 255)

    def poly(u: np.ndarray, v: np.ndarray, colour: tuple[int, int, int], thick: int = 1) -> None:
        x, y = calib.slope_to_pixel(u, v)
        pts = np.round(np.stack([x, y], -1) * 4).astype(np.int32)
        cv2.polylines(img, [pts], True, colour, thick, cv2.LINE_AA, shift=2)

    def rect_uv(u0: float, v0: float, u1: float, v1: float) -> tuple[np.ndarray, np.ndarray]:
        t = np.linspace(0.0, 1.0, 20)
        u = np.concatenate(
            [u0 + (u1 - u0) * t, np.full(20, u1), u1 - (u1 - u0) * t, np.full(20, u0)]
        )
        v = np.concatenate(
            [np.full(20, v0), v0 + (v1 - v0) * t, np.full(20, v1), v1 - (v1 - v0) * t]
        )
        return u, v

    poly(*rect_uv(0.0, 0.0, cfg.tank_cm[0], cfg.tank_cm[1]), white, 2)
    poly(*rect_uv(*cfg.roi_cm), black, 1)
    x0, y0, x1, y1 = cfg.crop
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), magenta, 1)
    half = cfg.leg_size_cm / 2.0
    locations = calib.grid_slope_cm()
    for u, v in locations[
        [0, cfg.grid_cols - 1, cfg.grid_size // 2, cfg.grid_size - cfg.grid_cols, -1]
    ]:
        poly(*rect_uv(u - half, v - half, u + half, v + half), (200, 200, 200), 1)
    for i, (u, v) in enumerate(locations):
        px, py = calib.slope_to_pixel(u, v)
        c = (round(float(px)), round(float(py)))
        cv2.circle(img, c, 3, black, -1, cv2.LINE_AA)
        cv2.putText(img, str(i), (c[0] + 4, c[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, white, 1)
    text = (
        f"plane {calib.distance_mm:.1f} mm, tilt {calib.tilt_deg:.2f} deg, "
        f"rms {calib.fit_rms_mm:.2f} mm, inliers {calib.inlier_fraction:.0%}"
    )
    cv2.putText(img, text, (8, calib.height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, white, 1)
    return img


def calibrate_command(
    frame: DepthFrame, config: PerceptionConfig | None, out_dir: Path | str
) -> Calibration:
    """``grainctl calibrate``: calibrate from ``frame`` and write ``calibration.json`` and
    ``calibration.png`` (the grid over the depth view) into ``out_dir``."""
    calib = calibrate(frame, config)
    out = Path(out_dir)
    calib.write(out / "calibration.json")
    ok, buf = cv2.imencode(".png", draw_grid(frame, calib))
    if not ok:
        raise PerceptionError("cannot encode the calibration picture")
    _write_atomic(out / "calibration.png", buf.tobytes())
    logger.info("calibration written to %s", out)
    return calib
