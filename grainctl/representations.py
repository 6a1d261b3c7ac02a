"""The paper's image representations, shared by the dataset, the model and perception.

All images are numpy arrays with rows first: ``(H, W)`` or ``(H, W, 3)``; pixel
coordinates are ``(x, y) = (column, row)``, as in the release's action images.
Colour images are RGB uint8 (the release stores them as PNG and its training code
reads them as RGB); OpenCV's BGR appears only inside this module.

- :func:`depth_to_jet`: ``x_t``, OpenCV's ``COLORMAP_JET`` of the depth clipped to
  ``[near, far]`` mm and scaled to 0-255 (near is blue, far is dark red).
- :func:`delta_image`: ``Δx_t``, the saturating difference ``x_t - x_{t-1}`` of the two
  colormapped frames, per channel (``cv2.subtract``); all zero at ``t = 0``.
- :func:`action_image`: ``I(a_t)`` of Alg. 1, a white square on black.
- :func:`mask_obstacles`: Alg. 2, hides the obstacles not being queried.
- :func:`stack_input`: the 7-channel model input in the release order
  (``Δx_t`` 3, ``x_t`` 3, action 1), float32 in ``[0, 1]``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

logger = logging.getLogger(__name__)

NEAR_MM = 550.0
FAR_MM = 650.0
MODEL_SIZE = 128
# The release's depth view: the 640x480 frame cropped to x 130-430, y 110-370, then 400x400.
RELEASE_CROP = (130, 110, 430, 370)
RELEASE_VIEW = 400
CHANNELS = ("dx_r", "dx_g", "dx_b", "x_r", "x_g", "x_b", "action")


@dataclass(frozen=True)
class ActionGrid:
    """The 5x3 grid of excavation locations in model-image pixels; index = row * 5 + col."""

    xs: tuple[int, ...] = (64, 72, 80, 88, 96)
    ys: tuple[int, ...] = (72, 80, 88)
    # Side of the leg's square in model pixels (release: 20 of 128, about 6 cm).
    side: int = 20
    image_size: int = MODEL_SIZE

    def __post_init__(self) -> None:
        if not self.xs:
            raise ValueError("xs must not be empty")
        if not self.ys:
            raise ValueError("ys must not be empty")
        if self.image_size <= 0:
            raise ValueError("image_size must be > 0")
        if self.side <= 0 or self.side > self.image_size:
            raise ValueError("side must be in 1..image_size")
        for name, values in (("xs", self.xs), ("ys", self.ys)):
            if any(v < 0 or v >= self.image_size for v in values):
                raise ValueError(f"{name} must lie inside the image (0..image_size-1)")

    @property
    def n_actions(self) -> int:
        return len(self.xs) * len(self.ys)

    def center(self, index: int) -> tuple[int, int]:
        """``(x, y)`` pixel centre of action ``index``."""
        if not 0 <= index < self.n_actions:
            raise ValueError(f"action index {index} outside 0..{self.n_actions - 1}")
        row, col = divmod(index, len(self.xs))
        return self.xs[col], self.ys[row]

    def centers(self) -> np.ndarray:
        """``(n_actions, 2)`` float32 ``(x, y)`` centres in index order."""
        return np.array([self.center(i) for i in range(self.n_actions)], dtype=np.float32)

    def mirror_symmetric(self) -> bool:
        """Whether mirroring the image across its vertical centre line maps the grid onto
        itself (the condition for left-right mirroring to be a valid augmentation)."""
        mirrored = sorted(self.image_size - 1 - x for x in self.xs)
        return mirrored == sorted(self.xs)


def _jet_lut_rgb() -> np.ndarray:
    ramp = np.arange(256, dtype=np.uint8).reshape(256, 1)
    bgr = cv2.applyColorMap(ramp, cv2.COLORMAP_JET).reshape(256, 3)
    return np.ascontiguousarray(bgr[:, ::-1])


# (256, 3) uint8 RGB: the JET colour of each scaled depth value.
JET_LUT_RGB = _jet_lut_rgb()


def scale_depth(
    depth_mm: np.ndarray, near_mm: float = NEAR_MM, far_mm: float = FAR_MM
) -> np.ndarray:
    """``(H, W)`` depth in mm -> ``(H, W)`` uint8: ``near`` -> 0, ``far`` -> 255, clipped.

    A depth of 0 (no return) is clipped to ``near`` like anything nearer.
    """
    if far_mm <= near_mm:
        raise ValueError("far_mm must be > near_mm")
    d = np.asarray(depth_mm, dtype=np.float32)
    v = (np.clip(d, near_mm, far_mm) - near_mm) * (255.0 / (far_mm - near_mm))
    return np.rint(v).astype(np.uint8)


def depth_to_jet(
    depth_mm: np.ndarray, near_mm: float = NEAR_MM, far_mm: float = FAR_MM
) -> np.ndarray:
    """``(H, W)`` depth in mm -> ``(H, W, 3)`` uint8 RGB JET colormap (``x_t``)."""
    return JET_LUT_RGB[scale_depth(depth_mm, near_mm, far_mm)]


def jet_to_scaled(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of the colormap: ``(H, W, 3)`` RGB -> ``(H, W)`` uint8 nearest JET index and
    ``(H, W)`` float32 colour distance to it (large where a pixel is not a JET colour)."""
    px = np.asarray(rgb, dtype=np.float32).reshape(-1, 1, 3)
    lut = JET_LUT_RGB.astype(np.float32)[None]
    out_idx = np.empty(px.shape[0], dtype=np.uint8)
    out_err = np.empty(px.shape[0], dtype=np.float32)
    for start in range(0, px.shape[0], 16384):
        d2 = ((px[start : start + 16384] - lut) ** 2).sum(-1)  # (n, 256)
        idx = d2.argmin(1)
        out_idx[start : start + 16384] = idx
        out_err[start : start + 16384] = np.sqrt(d2[np.arange(idx.size), idx])
    return out_idx.reshape(rgb.shape[:2]), out_err.reshape(rgb.shape[:2])


def scaled_to_depth(v: np.ndarray, near_mm: float = NEAR_MM, far_mm: float = FAR_MM) -> np.ndarray:
    """``(H, W)`` uint8 scaled depth -> ``(H, W)`` float32 mm (inverse of :func:`scale_depth`)."""
    return near_mm + np.asarray(v, dtype=np.float32) * ((far_mm - near_mm) / 255.0)


def release_view(image: np.ndarray, crop: tuple[int, int, int, int] = RELEASE_CROP) -> np.ndarray:
    """Crop a 640x480 image to the release's tank region and resize it to 400x400."""
    x0, y0, x1, y1 = crop
    if image.shape[0] < y1 or image.shape[1] < x1:
        raise ValueError(f"image {image.shape[:2]} is smaller than the crop {crop}")
    return cv2.resize(
        image[y0:y1, x0:x1], (RELEASE_VIEW, RELEASE_VIEW), interpolation=cv2.INTER_LINEAR
    )


def to_model_size(image: np.ndarray, size: int = MODEL_SIZE) -> np.ndarray:
    """Area-resize an ``(H, W[, 3])`` uint8 image to ``size x size`` (the model's input)."""
    if image.shape[0] == size and image.shape[1] == size:
        return image
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


def delta_image(x_t: np.ndarray, x_prev: np.ndarray | None) -> np.ndarray:
    """``Δx_t``: per-channel saturating ``x_t - x_{t-1}`` of two colormapped frames,
    ``(H, W, 3)`` uint8; all zero when there is no previous frame (``t = 0``).

    This is exactly how the release's ``train_images(D)`` follow from consecutive
    ``train_images(RawD)`` frames (at 400x400, before resizing for the model).
    """
    if x_prev is None:
        return np.zeros_like(x_t)
    if x_prev.shape != x_t.shape:
        raise ValueError(f"frames differ in shape: {x_t.shape} vs {x_prev.shape}")
    return cv2.subtract(x_t, x_prev)


def action_image(
    center_xy: tuple[float, float], side: int = 20, size: int = MODEL_SIZE
) -> np.ndarray:
    """Alg. 1: ``(size, size)`` uint8, 255 on the square of ``side`` around ``center_xy``.

    The loops of Alg. 1 include both ends, so the square spans ``side + 1`` pixels
    (the release's 20 px squares cover x-10..x+10), clipped to the image.
    """
    out = np.zeros((size, size), dtype=np.uint8)
    half = side / 2.0
    x, y = center_xy
    x0, y0 = max(0, round(x - half)), max(0, round(y - half))
    x1, y1 = min(size - 1, round(x + half)), min(size - 1, round(y + half))
    if x1 >= x0 and y1 >= y0:
        out[y0 : y1 + 1, x0 : x1 + 1] = 255
    return out


def action_images(grid: ActionGrid) -> np.ndarray:
    """``(n_actions, size, size)`` uint8: :func:`action_image` of every grid location."""
    return np.stack(
        [action_image(grid.center(i), grid.side, grid.image_size) for i in range(grid.n_actions)]
    )


def disk_mask(shape: tuple[int, int], center_xy: tuple[float, float], radius: float) -> np.ndarray:
    """``(H, W)`` bool disk: the pixel set of a round obstacle."""
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (xx - center_xy[0]) ** 2 + (yy - center_xy[1]) ** 2 <= radius**2


def mask_obstacles(
    x_t: np.ndarray,
    dx_t: np.ndarray,
    others_xy: Sequence[tuple[float, float]],
    radius_px: float,
    pixel_sets: Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Alg. 2: hide the obstacles that are not being queried.

    ``x_t``, ``dx_t``: ``(H, W, C)`` images. ``others_xy``: centres ``(x, y)`` in pixels of
    the obstacles to hide; ``pixel_sets``: their ``(H, W)`` bool pixel sets (default: disks
    of ``radius_px``). In ``x_t`` each obstacle's pixels inside a window ``B = 3 * radius``
    wide around its centre take the per-channel mean of that window in the *input* image;
    in ``dx_t`` they become zero. Returns new arrays; the inputs are not modified.
    """
    if x_t.shape[:2] != dx_t.shape[:2]:
        raise ValueError(f"x_t {x_t.shape} and dx_t {dx_t.shape} differ in size")
    if pixel_sets is not None and len(pixel_sets) != len(others_xy):
        raise ValueError("pixel_sets must have one mask per obstacle")
    h, w = x_t.shape[:2]
    x_out = x_t.copy()
    dx_out = dx_t.copy()
    half = 3.0 * radius_px / 2.0
    for k, (cx, cy) in enumerate(others_xy):
        xs, xe = max(0, round(cx - half)), min(w, round(cx + half))
        ys, ye = max(0, round(cy - half)), min(h, round(cy + half))
        if xe <= xs or ye <= ys:
            continue
        pix = pixel_sets[k] if pixel_sets is not None else disk_mask((h, w), (cx, cy), radius_px)
        inside = np.zeros((h, w), dtype=bool)
        inside[ys:ye, xs:xe] = pix[ys:ye, xs:xe]
        avg = x_t[ys:ye, xs:xe].reshape(-1, *x_t.shape[2:]).mean(axis=0)
        x_out[inside] = np.rint(avg).astype(x_t.dtype) if x_t.dtype == np.uint8 else avg
        dx_out[inside] = 0
    return x_out, dx_out


def stack_input(dx_rgb: np.ndarray, x_rgb: np.ndarray, action: np.ndarray | None) -> np.ndarray:
    """Release channel order: ``Δx_t`` RGB, ``x_t`` RGB, then the action image ->
    ``(7, H, W)`` float32 in ``[0, 1]`` (``(6, H, W)`` when ``action`` is None, the
    vector-action ablation)."""
    planes = [np.moveaxis(dx_rgb, -1, 0), np.moveaxis(x_rgb, -1, 0)]
    if action is not None:
        planes.append(action[None])
    return np.concatenate(planes, axis=0).astype(np.float32) / 255.0


def stack_uint8(dx_rgb: np.ndarray, x_rgb: np.ndarray, action: np.ndarray | None) -> np.ndarray:
    """As :func:`stack_input` but ``(C, H, W)`` uint8 (0-255), for compact storage."""
    planes = [np.moveaxis(dx_rgb, -1, 0), np.moveaxis(x_rgb, -1, 0)]
    if action is not None:
        planes.append(action[None])
    return np.ascontiguousarray(np.concatenate(planes, axis=0))


@dataclass(frozen=True)
class Preprocessing:
    """How observations become model inputs; stored in every checkpoint.

    Positions: ``cm = unit * cm_per_unit`` where a unit is a pixel of the
    ``view_size`` view divided by ``view_size``. ``label_to_view`` maps a position in
    cm to the model image's pixels, ``px = cm * scale + offset`` per axis
    (``(sx, ox, sy, oy)``); for the release it is measured: its labels come from the
    colour camera, whose frame is offset and scaled against the depth view.
    """

    near_mm: float = NEAR_MM
    far_mm: float = FAR_MM
    colormap: str = "opencv-jet"
    delta: str = "saturating-subtract"
    channel_order: tuple[str, ...] = CHANNELS
    crop: tuple[int, int, int, int] = RELEASE_CROP
    view_size: int = RELEASE_VIEW
    image_size: int = MODEL_SIZE
    action_xs: tuple[int, ...] = (64, 72, 80, 88, 96)
    action_ys: tuple[int, ...] = (72, 80, 88)
    action_side: int = 20
    cm_per_unit: float = 40.0
    label_to_view: tuple[float, float, float, float] = (2.845, 17.2, 3.238, 0.2)

    def __post_init__(self) -> None:
        if self.far_mm <= self.near_mm:
            raise ValueError("far_mm must be > near_mm")
        if self.image_size <= 0:
            raise ValueError("image_size must be > 0")
        if self.view_size <= 0:
            raise ValueError("view_size must be > 0")
        if self.cm_per_unit <= 0:
            raise ValueError("cm_per_unit must be > 0")
        if len(self.label_to_view) != 4:
            raise ValueError("label_to_view must be (sx, ox, sy, oy)")
        ActionGrid(self.action_xs, self.action_ys, self.action_side, self.image_size)

    @property
    def grid(self) -> ActionGrid:
        return ActionGrid(self.action_xs, self.action_ys, self.action_side, self.image_size)

    def cm_to_model_px(self, xy_cm: np.ndarray) -> np.ndarray:
        """``(..., 2)`` cm -> ``(..., 2)`` model-image pixels."""
        sx, ox, sy, oy = self.label_to_view
        xy = np.asarray(xy_cm, dtype=np.float64)
        return np.stack([xy[..., 0] * sx + ox, xy[..., 1] * sy + oy], axis=-1)
