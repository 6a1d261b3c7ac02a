"""Depth frames of the simulated slope as a RealSense D435 above it would take them.

The scene is a height map over the slope frame (u across, v downhill, heights along
the tank's normal, all in cm) of the grains and obstacles, composed by the world,
plus solid boxes above it (the gantry arm, the leg's hub, the segments of its C),
drawn by their top faces with a z-buffer.

Each pixel's ray is precomputed once: it meets the plane at height ``H`` at
``uv0 + H * duv``, at depth ``z0 + H * dz``. Casting it into the height map is the
fixed-point iteration ``H <- scene(uv0 + H * duv)`` started at ``H = 0``; the camera
looks nearly along the normal and the grains and obstacles stand a few cm at most,
so two or three steps suffice, and only rays whose lookup moved by a third of a cell
take the next step.

The camera looks at ``look_at_cm`` on the prepared surface from ``distance_mm`` along
its optical axis, pitched by ``pitch_deg`` toward downhill (image rows run downhill,
columns across the slope), then rolled and yawed. The defaults reproduce the
released frames: the surface about 600 mm from the camera at the top of the
release's crop and about 640 mm at its bottom.

Sensor effects of a D435 (Intel's depth-camera tuning guide; Grunnet-Jepsen et al.,
"Projectors for Intel RealSense depth cameras"): RMS depth noise
``sigma = z^2 * subpixel / (fx * baseline)`` (about 1.6 mm at 620 mm, growing with the
square of the distance); an invalid band at the left edge as wide as the disparity
of the farthest range; occlusion shadows to the left of nearer objects (the right
imager cannot see what the object hides); random missing pixels. Depth is quantised
to the camera's depth unit; 0 means no depth.

Everything is vectorised numpy over the precomputed rays; a 640x480 frame costs a
few milliseconds. Noise and missing pixels come from banks drawn once and read at a
random offset, so a frame draws only two integers from the generator.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.sim.world import DepthCameraModel

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RenderConfig:
    """Pose of the depth camera over the slope and its sensor imperfections."""

    distance_mm: float = 620.0  # camera centre to the look-at point, along the optical axis
    look_at_cm: tuple[float, float] = (30.0, 30.0)  # (u, v) on the prepared surface
    pitch_deg: float = 5.5  # optical axis tilted toward downhill
    roll_deg: float = 0.0  # about the optical axis
    yaw_deg: float = 0.0  # about the slope normal
    baseline_mm: float = 50.0  # D435 stereo baseline
    subpixel: float = 0.08  # stereo matching RMS error, px
    dropout_rate: float = 0.001  # fraction of pixels randomly missing
    shadows: bool = True  # occlusion shadows left of nearer objects
    left_band: bool = True  # invalid band at the left edge
    noise: bool = True  # depth noise and dropouts; False renders the exact depth
    min_depth_mm: float = 105.0  # nearer than this reads 0 (D435 min-z at 640x480)
    max_depth_mm: float = 10000.0
    iterations: int = 3  # ray-casting fixed-point steps

    def __post_init__(self) -> None:
        if not 100.0 <= self.distance_mm <= 3000.0:
            raise ValueError("distance_mm must be within 100-3000")
        if not -45.0 <= self.pitch_deg <= 45.0:
            raise ValueError("pitch_deg must be within -45..45")
        if not -45.0 <= self.roll_deg <= 45.0:
            raise ValueError("roll_deg must be within -45..45")
        if not -180.0 <= self.yaw_deg <= 180.0:
            raise ValueError("yaw_deg must be within -180..180")
        if self.baseline_mm <= 0.0:
            raise ValueError("baseline_mm must be > 0")
        if self.subpixel < 0.0:
            raise ValueError("subpixel must be >= 0")
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError("dropout_rate must be within 0-1")
        if not 0.0 <= self.min_depth_mm < self.max_depth_mm:
            raise ValueError("min_depth_mm must be >= 0 and below max_depth_mm")
        if not 1 <= self.iterations <= 8:
            raise ValueError("iterations must be within 1-8")


_NOISE_BANK = 1 << 20

SceneBox = tuple[float, float, float, float, float]  # u0, u1, v0, v1 (cm), top (cm)


class DepthRenderer:
    """Renders a scene height map into ``(height, width)`` uint16 depth frames.

    ``origin_cm`` is the slope-frame position of the scene grid's first cell corner
    and ``cell_cm`` its cell size; scene arrays are indexed ``[v, u]``.
    """

    def __init__(
        self,
        camera: DepthCameraModel,
        config: RenderConfig,
        scene_shape: tuple[int, int],
        origin_cm: tuple[float, float],
        cell_cm: float,
        seed: int = 0,
    ) -> None:
        self.camera = camera
        self.config = config
        self.scene_shape = scene_shape
        self.origin_cm = origin_cm
        self.cell_cm = cell_cm
        self._rot, self._centre = _pose(config)
        w, h = camera.width, camera.height
        xs = (np.arange(w, dtype=np.float64) - camera.ppx) / camera.fx
        ys = (np.arange(h, dtype=np.float64) - camera.ppy) / camera.fy
        xn, yn = np.meshgrid(xs, ys)
        # ray directions in the slope frame (u, v, n): R @ (xn, yn, 1)
        r = self._rot
        du = r[0, 0] * xn + r[0, 1] * yn + r[0, 2]
        dv = r[1, 0] * xn + r[1, 1] * yn + r[1, 2]
        dn = r[2, 0] * xn + r[2, 1] * yn + r[2, 2]
        if np.any(dn >= 0.0):
            raise ValueError("camera pose: some pixels look away from the slope")
        cu, cv, cn = self._centre
        # point at normal height H: centre + t * dir with t = (H - cn) / dn (cm, t is z_cam)
        self._u0 = (cu - cn * du / dn).astype(np.float32).ravel()
        self._v0 = (cv - cn * dv / dn).astype(np.float32).ravel()
        self._dudh = (du / dn).astype(np.float32).ravel()
        self._dvdh = (dv / dn).astype(np.float32).ravel()
        self._z0 = (-cn / dn * 10.0).astype(np.float32).ravel()  # mm
        self._dz = (1.0 / dn * 10.0).astype(np.float32).ravel()  # mm per cm of height
        # grid index of the H = 0 hit, and how many cells one cm of height shifts it
        self._inv_cell = np.float32(1.0 / cell_cm)
        self._idx0 = self._index(self._u0, self._v0)
        shift = np.maximum(np.abs(self._dudh), np.abs(self._dvdh)) * self._inv_cell
        self._refine_h = (np.float32(0.33) / np.maximum(shift, np.float32(1e-6))).astype(np.float32)
        rng = np.random.default_rng(seed)
        n = w * h
        self._gauss = rng.standard_normal(_NOISE_BANK + n, dtype=np.float32)
        # missing pixels: a bank of random pixel indices read at a random offset
        self._n_drop = round(config.dropout_rate * n)
        self._drop = rng.integers(0, n, _NOISE_BANK + self._n_drop).astype(np.int32)
        self._k_noise = np.float32(config.subpixel / (camera.fx * config.baseline_mm))
        self._unit_mm = camera.depth_unit_m * 1000.0

    # --- geometry helpers ----------------------------------------------------------

    def _index(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        ny, nx = self.scene_shape
        iu = ((u - np.float32(self.origin_cm[0])) * self._inv_cell).astype(np.int32)
        iv = ((v - np.float32(self.origin_cm[1])) * self._inv_cell).astype(np.int32)
        np.clip(iu, 0, nx - 1, out=iu)
        np.clip(iv, 0, ny - 1, out=iv)
        iv *= nx
        iv += iu
        return iv

    def slope_to_pixel(self, u_cm: float, v_cm: float, h_cm: float = 0.0) -> tuple[float, float]:
        """Image position (x, y px) of the slope point ``(u, v)`` at normal height ``h``."""
        p = np.array([u_cm, v_cm, h_cm]) - self._centre
        c = self._rot.T @ p
        cam = self.camera
        return (cam.ppx + cam.fx * c[0] / c[2], cam.ppy + cam.fy * c[1] / c[2])

    def pixel_to_slope(self, x: float, y: float, h_cm: float = 0.0) -> tuple[float, float]:
        """Where the ray through pixel ``(x, y)`` meets the plane at normal height ``h``."""
        cam = self.camera
        d = self._rot @ np.array([(x - cam.ppx) / cam.fx, (y - cam.ppy) / cam.fy, 1.0])
        t = (h_cm - self._centre[2]) / d[2]
        return (float(self._centre[0] + t * d[0]), float(self._centre[1] + t * d[1]))

    def depth_of(self, u_cm: float, v_cm: float, h_cm: float = 0.0) -> float:
        """Camera z (mm) of the slope point ``(u, v)`` at normal height ``h``."""
        p = np.array([u_cm, v_cm, h_cm]) - self._centre
        return float((self._rot.T @ p)[2] * 10.0)

    # --- rendering -------------------------------------------------------------------

    def exact_depth_mm(self, scene: np.ndarray, boxes: Sequence[SceneBox] = ()) -> np.ndarray:
        """Noise-free depth (mm, float32, shape ``(height, width)``) of a scene."""
        if scene.shape != self.scene_shape:
            raise ValueError(f"scene shape {scene.shape} != {self.scene_shape}")
        flat = np.ascontiguousarray(scene, dtype=np.float32).ravel()
        hgt = flat[self._idx0]
        sel: np.ndarray | None = None
        for _ in range(self.config.iterations - 1):
            # only rays whose lookup moves by a third of a cell or more need another step
            if sel is None:
                sel = np.flatnonzero(np.abs(hgt) > self._refine_h)
            else:
                sel = sel[np.abs(hgt[sel]) > self._refine_h[sel]]
            if sel.size == 0:
                break
            hs = hgt[sel]
            idx = self._index(
                self._u0[sel] + hs * self._dudh[sel], self._v0[sel] + hs * self._dvdh[sel]
            )
            hgt[sel] = flat[idx]
        z = hgt
        z *= self._dz
        z += self._z0
        z = z.reshape(self.camera.height, self.camera.width)
        for box in boxes:
            self._draw_box(z, box)
        return z

    def _draw_box(self, z: np.ndarray, box: SceneBox) -> None:
        """Z-buffer the top face of an axis-aligned box (u0, u1, v0, v1, top) into ``z``."""
        u0, u1, v0, v1, top = box
        if u1 <= u0 or v1 <= v0:
            return
        cam = self.camera
        xs, ys = [], []
        for u in (u0, u1):
            for v in (v0, v1):
                x, y = self.slope_to_pixel(u, v, top)
                xs.append(x)
                ys.append(y)
        x0 = max(math.floor(min(xs)), 0)
        x1 = min(math.ceil(max(xs)) + 1, cam.width)
        y0 = max(math.floor(min(ys)), 0)
        y1 = min(math.ceil(max(ys)) + 1, cam.height)
        if x1 <= x0 or y1 <= y0:
            return
        w = cam.width
        sel = (slice(y0, y1), slice(x0, x1))
        t = np.float32(top)
        uu = self._u0.reshape(-1, w)[sel] + t * self._dudh.reshape(-1, w)[sel]
        vv = self._v0.reshape(-1, w)[sel] + t * self._dvdh.reshape(-1, w)[sel]
        inside = (uu >= u0) & (uu < u1) & (vv >= v0) & (vv < v1)
        if not inside.any():
            return
        face = self._z0.reshape(-1, w)[sel] + t * self._dz.reshape(-1, w)[sel]
        win = z[sel]
        np.minimum(win, np.where(inside, face, np.float32(np.inf)), out=win)

    def render(
        self, scene: np.ndarray, rng: np.random.Generator, boxes: Sequence[SceneBox] = ()
    ) -> np.ndarray:
        """One depth frame (uint16 counts of the camera's depth unit; 0 = no depth).

        ``boxes`` are solid parts above the grains (the gantry arm, the leg), drawn by
        their top faces in front of the height map.
        """
        cfg = self.config
        cam = self.camera
        z = self.exact_depth_mm(scene, boxes)
        n = z.size
        flat = z.ravel()
        if cfg.noise:
            off = int(rng.integers(0, _NOISE_BANK))
            noise = flat * self._gauss[off : off + n]
            noise *= flat
            noise *= self._k_noise
            flat += noise
        lo, hi = float(flat.min()), float(flat.max())
        counts = flat * np.float32(1.0 / self._unit_mm) if self._unit_mm != 1.0 else flat.copy()
        counts += np.float32(0.5)
        if hi / self._unit_mm >= 0xFFFF:
            np.minimum(counts, np.float32(0xFFFF), out=counts)
        out = counts.astype(np.uint16).reshape(z.shape)
        if lo < cfg.min_depth_mm or hi > cfg.max_depth_mm:
            out[(z < cfg.min_depth_mm) | (z > cfg.max_depth_mm)] = 0
        if cfg.noise and self._n_drop:
            off = int(rng.integers(0, _NOISE_BANK))
            out.ravel()[self._drop[off : off + self._n_drop]] = 0
        if cfg.shadows:
            _shadow(out, z, cam.fx * cfg.baseline_mm)
        if cfg.left_band:
            band = math.ceil(cam.fx * cfg.baseline_mm / max(hi, 1.0))
            out[:, : min(band, cam.width)] = 0
        return out


def _shadow(out: np.ndarray, z: np.ndarray, fb: float) -> None:
    """Zero the pixels left of a nearer surface: the right imager cannot see them.

    ``fb`` is focal length times baseline (px mm): disparity is ``fb / z``.
    """
    # a disparity rise of more than a pixel needs a depth drop of about z^2 / fb
    zl = z[:, :-1]
    zr = z[:, 1:]
    rows, cols = np.nonzero(zl - zr > zl * zl * np.float32(1.0 / fb))
    if rows.size == 0:
        return
    jump = fb / z[rows, cols + 1] - fb / z[rows, cols]
    width = np.ceil(jump).astype(np.int64)
    total = int(width.sum())
    starts = np.repeat(np.cumsum(width) - width, width)
    k = np.arange(total) - starts
    r = np.repeat(rows, width)
    c = np.repeat(cols, width) - k
    keep = c >= 0
    out[r[keep], c[keep]] = 0


def _pose(cfg: RenderConfig) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-slope rotation (columns: camera x, y, z in (u, v, n)) and centre (cm)."""
    p = math.radians(cfg.pitch_deg)
    r = math.radians(cfg.roll_deg)
    y = math.radians(cfg.yaw_deg)
    # looking straight down the normal: x = +u, y = +v, z = -n
    base = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    # pitch about camera x tilts the optical axis toward +v
    rp = np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(p), math.sin(p)], [0.0, -math.sin(p), math.cos(p)]]
    )
    rr = np.array(
        [[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]]
    )
    ry = np.array(
        [[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]]
    )
    rot = ry @ base @ rp @ rr
    axis = rot[:, 2]
    look = np.array([cfg.look_at_cm[0], cfg.look_at_cm[1], 0.0])
    centre = look - axis * (cfg.distance_mm / 10.0)
    return rot, centre
