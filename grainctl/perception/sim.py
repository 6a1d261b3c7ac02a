"""Depth frames from the simulated slope, shaped as the camera driver delivers them."""

from __future__ import annotations

import time

import numpy as np

from drivers.realsense import DepthFrame, DepthIntrinsics
from drivers.sim.world import DepthCameraModel, World


def intrinsics_of(camera: DepthCameraModel) -> DepthIntrinsics:
    return DepthIntrinsics(
        width=camera.width,
        height=camera.height,
        fx=camera.fx,
        fy=camera.fy,
        ppx=camera.ppx,
        ppy=camera.ppy,
        model="brown_conrady",
        coeffs=(0.0, 0.0, 0.0, 0.0, 0.0),
    )


def depth_frame(depth: np.ndarray, camera: DepthCameraModel, frame_number: int = 0) -> DepthFrame:
    """Wrap a ``(height, width)`` uint16 image in depth units as a :class:`DepthFrame`."""
    return DepthFrame(
        depth=depth,
        depth_scale_m=camera.depth_unit_m,
        intrinsics=intrinsics_of(camera),
        timestamp_ms=frame_number * 1000.0 / camera.fps,
        timestamp_domain="system_time",
        frame_number=frame_number,
        received_monotonic=time.monotonic(),
    )


def render_frame(world: World, frame_number: int = 0) -> DepthFrame:
    """The world's current depth render as a :class:`DepthFrame`."""
    return depth_frame(world.render_depth(), world.camera, frame_number)
