"""The daemon's pictures and geometry, pure: the depth frame drawn with the trial's
points, the slope view's scene, and how the depth picture maps to the slope.

Positions are slope cm (``x_cm`` across, ``y_cm`` downhill), points ``{id, x_cm,
y_cm}``. Nothing here touches a device or the store; the daemon's views
(:mod:`grainctl.dashboard`) run these in worker threads.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from grainctl.config import Settings
from grainctl.errors import GrainctlError
from grainctl.perception import Calibration, Observation, PerceptionError, observe
from grainctl.perception.config import PerceptionConfig
from grainctl.perception.slope_view import (
    OBSTACLE_RADIUS_CM,
    TARGET_HALF_CM,
    Point,
    SlopeLayout,
    height_map,
    predicted_outcomes,
    render_png,
    trajectories,
    view_geometry,
)
from grainctl.representations import depth_to_jet
from grainctl.store import StepRecord
from grainctl.trials.runner import leg_positions
from grainctl.trials.tasks import Workspace, gantry_workspace, quadruped_workspace

if TYPE_CHECKING:
    from drivers.realsense import DepthFrame

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DepthView:
    """What the depth picture shows: slope cm positions, each ``{id, x_cm, y_cm}``."""

    frame: DepthFrame
    calib: Calibration | None
    obstacles: tuple[dict[str, Any], ...]
    targets: tuple[dict[str, Any], ...]
    predictions: tuple[dict[str, Any], ...]


def render_depth_view(view: DepthView) -> bytes:
    """The depth frame as JET (near..far mm) with obstacles (circles and ids), targets
    (squares) and predicted positions (dots) drawn; PNG bytes."""
    cfg = view.calib.config if view.calib is not None else PerceptionConfig()
    mm = np.asarray(view.frame.depth, dtype=np.float32) * np.float32(
        view.frame.depth_scale_m * 1000.0
    )
    img = np.ascontiguousarray(depth_to_jet(mm, cfg.near_mm, cfg.far_mm)[:, :, ::-1])
    calib = view.calib
    if calib is not None:
        white, black, magenta = (255, 255, 255), (0, 0, 0), (255, 0, 255)

        def px(u: float, v: float, h: float = 0.0) -> tuple[int, int]:
            x, y = calib.slope_to_pixel(u, v, h)
            return round(float(x)), round(float(y))

        def scale(u: float, v: float) -> float:  # px per cm around (u, v)
            a, b = px(u - 0.5, v), px(u + 0.5, v)
            return max(math.hypot(b[0] - a[0], b[1] - a[1]), 1.0)

        for t in view.targets:
            c = px(t["x_cm"], t["y_cm"])
            half = round(TARGET_HALF_CM * scale(t["x_cm"], t["y_cm"]))
            cv2.rectangle(img, (c[0] - half, c[1] - half), (c[0] + half, c[1] + half), white, 2)
            if t.get("id") is not None:
                cv2.putText(
                    img, str(t["id"]), (c[0] + half + 2, c[1] + half),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, white, 1, cv2.LINE_AA,
                )  # fmt: skip
        for o in view.obstacles:
            c = px(o["x_cm"], o["y_cm"], cfg.label_height_cm)
            r = round(OBSTACLE_RADIUS_CM * scale(o["x_cm"], o["y_cm"]))
            cv2.circle(img, c, r, black, 2, cv2.LINE_AA)
            cv2.putText(
                img, str(o["id"]), (c[0] - 4, c[1] + 4),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, white, 1, cv2.LINE_AA,
            )  # fmt: skip
        for p in view.predictions:
            c = px(p["x_cm"], p["y_cm"], cfg.label_height_cm)
            cv2.circle(img, c, 4, magenta, -1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise GrainctlError("cannot encode the depth view as PNG")
    return bytes(buf.tobytes())


def rig_workspace(settings: Settings, calib: Calibration | None) -> Workspace | None:
    """Where a trial's targets may lie on this rig, as the trial runner has it (around
    the action grid, or the quadruped's legs); None without a calibration."""
    if calib is None:
        return None
    tank = calib.config.tank_cm
    if settings.rig.mode == "quadruped":
        return quadruped_workspace(list(leg_positions(settings).values()), tank)
    return gantry_workspace([(float(u), float(v)) for u, v in calib.grid_slope_cm()], tank)


def camera_geometry(settings: Settings, calib: Calibration | None) -> dict[str, Any]:
    """How the depth picture maps to the slope, for a client that places targets by
    clicking on it: 3x3 homographies between pixels and slope cm (on the prepared
    surface, h = 0), the tank, the action grid and the ``workspace`` where targets may
    lie (``regions``: ``[u0, v0, u1, v1]`` boxes, slope cm), as trials check it."""
    cam = settings.camera
    out: dict[str, Any] = {
        "width": cam.width,
        "height": cam.height,
        "calibrated": calib is not None,
        "tank_cm": list(settings.perception.tank_cm),
        # the slope view (/api/camera/slope.png): pixels <-> slope cm, affine
        "slope_view": view_geometry(
            (calib.config if calib is not None else settings.perception).tank_cm
        ),
    }
    if calib is None:
        return out
    u0, v0 = 0.0, 0.0
    u1, v1 = calib.config.tank_cm
    # the tank's corners and centre, (5, 2) slope cm, and their (5, 2) pixels
    uv = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1], [u1 / 2, v1 / 2]], np.float64)
    x, y = calib.slope_to_pixel(uv[:, 0], uv[:, 1])
    xy = np.stack([x, y], -1)
    h_px_to_cm, _ = cv2.findHomography(xy, uv)
    grid = calib.grid_slope_cm()
    gx, gy = calib.slope_to_pixel(grid[:, 0], grid[:, 1])
    workspace = rig_workspace(settings, calib)
    assert workspace is not None
    out.update(
        {
            "width": calib.width,
            "height": calib.height,
            "pixel_to_slope": np.asarray(h_px_to_cm).round(9).tolist(),
            "slope_to_pixel": np.linalg.inv(h_px_to_cm).round(9).tolist(),
            "workspace": {
                "regions": [[round(float(c), 3) for c in box] for box in workspace.regions],
                "describe": workspace.describe(),
            },
            "grid": [
                {
                    "index": i,
                    "x_cm": round(float(grid[i, 0]), 3),
                    "y_cm": round(float(grid[i, 1]), 3),
                    "px": round(float(gx[i]), 2),
                    "py": round(float(gy[i]), 2),
                }
                for i in range(len(grid))
            ],
        }
    )
    return out


def slope_layout(
    settings: Settings, calib: Calibration | None, geometry: dict[str, Any]
) -> SlopeLayout:
    """The tank, the workspace and the dig locations, as ``geometry``
    (:func:`camera_geometry`) has them (the tank alone before a calibration)."""
    cfg = calib.config if calib is not None else settings.perception
    regions = (geometry.get("workspace") or {}).get("regions") or ()
    return SlopeLayout(
        tank_cm=(float(cfg.tank_cm[0]), float(cfg.tank_cm[1])),
        roi_cm=cfg.roi_cm,
        regions=tuple((float(b[0]), float(b[1]), float(b[2]), float(b[3])) for b in regions),
        grid=tuple((int(g["index"]), g["x_cm"], g["y_cm"]) for g in geometry.get("grid", ())),
    )


def render_slope(
    frame: DepthFrame,
    calib: Calibration | None,
    layout: SlopeLayout,
    overlays: dict[str, tuple[Point, ...]],
    steps: list[StepRecord],
) -> bytes:
    """The slope view of ``frame`` (its heights, when the calibration reads it) with
    ``overlays`` (``obstacles``, ``targets``, ``predictions``) and the paths of the
    trial's ``steps`` so far; the last dig's predicted outcomes, with their spread when
    recorded, replace ``predictions``. PNG bytes."""
    heights = None
    if calib is not None:
        try:
            heights = height_map(calib.check_frame(frame), calib)
        except PerceptionError as err:
            logger.debug("slope view without heights: %s", err)
    overlays = dict(overlays)
    if steps and predicted_outcomes(steps[-1].predictions):
        overlays["predictions"] = predicted_outcomes(steps[-1].predictions)
    return render_png(layout.scene(heights=heights, paths=trajectories(steps), **overlays))


def observe_idle(
    frame: DepthFrame,
    calib: Calibration,
    prev: Observation | None,
    gantry_mm: tuple[float, ...] | None,
) -> Observation | None:
    """``frame`` observed for the views while no trial runs (None when perception
    fails: the views then draw what they had)."""
    at = (float(gantry_mm[0]), float(gantry_mm[1])) if gantry_mm is not None else None
    try:
        return observe(frame, calib, prev, gantry_mm=at)
    except PerceptionError as err:
        logger.debug("idle observation failed: %s", err)
        return None
