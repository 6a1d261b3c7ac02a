"""Health, status, e-stop and reset."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import JSONResponse

from grainctl.api.auth import Authorized
from grainctl.api.deps import DaemonDep
from grainctl.errors import Conflict

router = APIRouter(prefix="/api", tags=["system"])


@router.get("/health")
async def health() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/status")
async def get_status(daemon: DaemonDep) -> JSONResponse:
    """State, devices (lifecycle state, last fault), the trial under way, the gantry's
    position, obstacles, targets and predicted positions (slope cm)."""
    return JSONResponse(daemon.status())


@router.post("/estop")
async def estop(daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """E-stop every actuator. Never blocked by a running trial; idempotent."""
    await daemon.estop()
    return daemon.status()


@router.post("/reset")
async def reset(daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """Clear a latched fault or e-stop when no fault is active. Never starts motion."""
    try:
        await daemon.reset()
    except Conflict as err:
        raise HTTPException(status_code=status.HTTP_409_CONFLICT, detail=str(err)) from None
    return daemon.status()
