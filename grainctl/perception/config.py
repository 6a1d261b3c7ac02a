"""Settings of perception: tank geometry, camera expectations, action grid, detection.

Frames: the slope frame is ``u`` across (0 to ``tank_cm[0]``, left to right in the
image), ``v`` downhill (0 to ``tank_cm[1]``, top to bottom in the image), heights along
the slope's normal toward the camera, all in cm, origin at the uphill-left corner of
the tank's grain surface. Gantry coordinates are mm of the two linear axes:
``u = gantry_origin_cm[0] + x_mm / 10``, ``v = gantry_origin_cm[1] + y_mm / 10``.

The action grid: ``grid_cols`` x ``grid_rows`` locations around ``grid_centre_mm``,
``grid_pitch_mm`` apart (:mod:`rigspec.grid` has its layout and defaults). The
release's 20 px leg square is about 7.5 x 6.5 cm on the slope. The tank's size, the
gantry's origin and the grid's defaults are the rig's (:mod:`rigspec`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from grainctl.representations import FAR_MM, MODEL_SIZE, NEAR_MM, RELEASE_CROP, RELEASE_VIEW
from rigspec.grid import GRID_CENTRE_MM, GRID_COLS, GRID_PITCH_MM, GRID_ROWS, grid_locations_mm
from rigspec.tank import GANTRY_ORIGIN_CM, TANK_CM

# The simulated gantry seen from above, relative to the leg's axis (u0, u1, v0, v1 cm):
# the downhill-running arm left of the leg (out past the tank), the motor and hub, and
# the parked C (6 cm long, bulging uphill or downhill with the leg's mounting).
DEFAULT_GANTRY_MASK_CM = (
    -10.0, -5.0, -3.0, 200.0,
    -5.0, -1.0, -1.5, 1.5,
    -1.0, 1.0, -3.3, 3.3,
)  # fmt: skip


@dataclass(frozen=True)
class PerceptionConfig:
    # --- tank and rectified grid (slope cm) ---
    tank_cm: tuple[float, float] = (TANK_CM, TANK_CM)  # (across u, downhill v)
    roi_cm: tuple[float, float, float, float] = (0.0, 0.0, TANK_CM, TANK_CM)  # (u0, v0, u1, v1)
    cell_cm: float = 0.25  # rectified height-map resolution
    # --- camera expectations and the plane fit ---
    frame_size: tuple[int, int] = (640, 480)  # (width, height) px, the release's frame
    expected_distance_mm: float = 620.0  # camera to the slope along the optical axis
    distance_tolerance_mm: float = 150.0
    max_tilt_deg: float = 30.0  # optical axis vs slope normal
    fit_roi_px: tuple[int, int, int, int] = (170, 80, 470, 400)  # (x0, y0, x1, y1), inside the tank
    fit_inlier_mm: float = 6.0  # RANSAC inlier band around the plane
    min_valid_fraction: float = 0.2  # of the frame's pixels with depth, or the frame is bad
    # --- where the tank lies in the fitted plane ---
    # slope (u, v) where the optical axis meets the prepared surface, and the angle (deg,
    # about the normal, counter-clockwise seen from the camera) from the camera's x axis
    # projected on the plane to the tank's u axis
    axis_point_cm: tuple[float, float] = (30.0, 30.0)
    yaw_deg: float = 0.0
    # --- gantry and action grid ---
    gantry_origin_cm: tuple[float, float] = GANTRY_ORIGIN_CM  # slope (u, v) of gantry (0, 0) mm
    grid_centre_mm: tuple[float, float] = GRID_CENTRE_MM
    grid_pitch_mm: tuple[float, float] = GRID_PITCH_MM  # (across, downhill)
    grid_cols: int = GRID_COLS
    grid_rows: int = GRID_ROWS
    leg_size_cm: float = 6.0  # side of the leg's footprint square in the calibration picture
    # --- representations (the release's) ---
    near_mm: float = NEAR_MM
    far_mm: float = FAR_MM
    crop: tuple[int, int, int, int] = RELEASE_CROP  # (x0, y0, x1, y1) of the 640x480 frame
    view_size: int = RELEASE_VIEW  # crop resized to this square, px
    model_size: int = MODEL_SIZE  # then to this square, px
    label_height_cm: float = 2.0  # obstacle height whose image position labels an obstacle
    # --- obstacle detection (heights above the local surface, cm) ---
    min_height_cm: float = 1.0
    max_height_cm: float = 4.0  # taller is the gantry, never an obstacle
    min_area_cm2: float = 3.0  # of the obstacle's top half (above half its height)
    max_area_cm2: float = 30.0
    background_cm: float = 9.0  # width of the local-surface filter, wider than any obstacle
    ring_cm: float = 1.5  # band around a detection where its local surface is fitted
    max_obstacles: int = 4
    # gantry footprint (u0, u1, v0, v1) boxes relative to the leg axis, cm, flattened
    gantry_mask_cm: tuple[float, ...] = DEFAULT_GANTRY_MASK_CM
    gantry_mask_margin_cm: float = 0.6
    # --- tracking ---
    track_gate_cm: float = 8.0  # farthest a tracked obstacle may move between frames
    track_max_missed: int = 5  # frames a track lives on unseen

    def __post_init__(self) -> None:
        if not all(math.isfinite(t) and t > 0 for t in self.tank_cm):
            raise ValueError("tank_cm must be two lengths > 0")
        u0, v0, u1, v1 = self.roi_cm
        if not (u1 > u0 and v1 > v0):
            raise ValueError("roi_cm must be (u0, v0, u1, v1) with u1 > u0 and v1 > v0")
        if not 0.05 <= self.cell_cm <= 2.0:
            raise ValueError("cell_cm must be within 0.05-2")
        if (u1 - u0) / self.cell_cm > 4000 or (v1 - v0) / self.cell_cm > 4000:
            raise ValueError("roi_cm / cell_cm must stay below 4000 cells a side")
        if len(self.frame_size) != 2 or min(self.frame_size) <= 0:
            raise ValueError("frame_size must be (width, height) > 0")
        if not 100.0 <= self.expected_distance_mm <= 5000.0:
            raise ValueError("expected_distance_mm must be within 100-5000")
        if not self.distance_tolerance_mm > 0:
            raise ValueError("distance_tolerance_mm must be > 0")
        if not 0.0 < self.max_tilt_deg < 80.0:
            raise ValueError("max_tilt_deg must be within 0-80")
        fx0, fy0, fx1, fy1 = self.fit_roi_px
        if not (0 <= fx0 < fx1 <= self.frame_size[0] and 0 <= fy0 < fy1 <= self.frame_size[1]):
            raise ValueError("fit_roi_px must be (x0, y0, x1, y1) inside the frame")
        if not self.fit_inlier_mm > 0:
            raise ValueError("fit_inlier_mm must be > 0")
        if not 0.0 < self.min_valid_fraction <= 1.0:
            raise ValueError("min_valid_fraction must be within 0-1")
        if not -180.0 <= self.yaw_deg <= 180.0:
            raise ValueError("yaw_deg must be within -180..180")
        if not all(math.isfinite(p) and p > 0 for p in self.grid_pitch_mm):
            raise ValueError("grid_pitch_mm must be two lengths > 0")
        if not all(math.isfinite(c) for c in self.grid_centre_mm + self.gantry_origin_cm):
            raise ValueError("grid_centre_mm and gantry_origin_cm must be finite")
        if not 1 <= self.grid_cols <= 20:
            raise ValueError("grid_cols must be within 1-20")
        if not 1 <= self.grid_rows <= 20:
            raise ValueError("grid_rows must be within 1-20")
        if not self.leg_size_cm > 0:
            raise ValueError("leg_size_cm must be > 0")
        if not self.far_mm > self.near_mm >= 0:
            raise ValueError("far_mm must be > near_mm >= 0")
        cx0, cy0, cx1, cy1 = self.crop
        if not (0 <= cx0 < cx1 <= self.frame_size[0] and 0 <= cy0 < cy1 <= self.frame_size[1]):
            raise ValueError("crop must be (x0, y0, x1, y1) inside the frame")
        if self.view_size <= 0:
            raise ValueError("view_size must be > 0")
        if self.model_size <= 0:
            raise ValueError("model_size must be > 0")
        if not 0.0 <= self.label_height_cm <= 20.0:
            raise ValueError("label_height_cm must be within 0-20")
        if not 0.0 < self.min_height_cm < self.max_height_cm:
            raise ValueError("min_height_cm must be > 0 and below max_height_cm")
        if not 0.0 < self.min_area_cm2 < self.max_area_cm2:
            raise ValueError("min_area_cm2 must be > 0 and below max_area_cm2")
        if not self.background_cm >= 4 * self.cell_cm:
            raise ValueError("background_cm must be at least 4 cells")
        if not self.ring_cm >= 2 * self.cell_cm:
            raise ValueError("ring_cm must be at least 2 cells")
        if not 1 <= self.max_obstacles <= 32:
            raise ValueError("max_obstacles must be within 1-32")
        if len(self.gantry_mask_cm) % 4 != 0:
            raise ValueError("gantry_mask_cm must hold (u0, u1, v0, v1) boxes")
        m = self.gantry_mask_cm
        if any(m[i + 1] <= m[i] or m[i + 3] <= m[i + 2] for i in range(0, len(m), 4)):
            raise ValueError("gantry_mask_cm boxes need u1 > u0 and v1 > v0")
        if self.gantry_mask_margin_cm < 0:
            raise ValueError("gantry_mask_margin_cm must be >= 0")
        if not self.track_gate_cm > 0:
            raise ValueError("track_gate_cm must be > 0")
        if self.track_max_missed < 0:
            raise ValueError("track_max_missed must be >= 0")

    @property
    def grid_size(self) -> int:
        return self.grid_cols * self.grid_rows

    def grid_locations_mm(self) -> list[tuple[float, float]]:
        """Gantry (x, y) mm of each excavation location, index = row * cols + col."""
        return grid_locations_mm(
            self.grid_centre_mm, self.grid_pitch_mm, self.grid_cols, self.grid_rows
        )
