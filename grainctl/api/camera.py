"""The depth view: the latest frame with obstacles, targets and predictions drawn."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response

from grainctl.api.deps import DaemonDep

router = APIRouter(prefix="/api/camera", tags=["camera"])


@router.get(
    "/depth.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "the depth view"},
        503: {"description": "no camera frame yet"},
    },
)
async def depth_png(daemon: DaemonDep) -> Response:
    """The latest depth frame as a JET colormap (near to far), obstacles as circles with
    their ids, targets as squares, predicted positions as dots."""
    png = await daemon.dashboard.depth_png()
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})


@router.get(
    "/slope.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "the slope view"},
        503: {"description": "no camera frame yet"},
    },
)
async def slope_png(daemon: DaemonDep) -> Response:
    """The rectified top-down slope view of the latest frame (the height map, in slope
    cm at a fixed scale: ``slope_view`` in the geometry) with the workspace, the dig
    locations, obstacles, targets, predicted outcomes and the trial's trajectories."""
    png = await daemon.dashboard.slope_png()
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})


@router.get("/geometry")
async def geometry(daemon: DaemonDep) -> dict[str, Any]:
    """How pixels of the depth view map to slope cm (3x3 homographies on the prepared
    surface), the tank's size and the action grid."""
    return daemon.dashboard.camera_geometry()
