"""Trials: start one, page through the history, show one, abort, continue after a reset."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from pydantic import BaseModel

from grainctl.api.auth import Authorized
from grainctl.api.deps import DaemonDep
from grainctl.api.history import TrialFilterDep
from grainctl.presenters import encode_json
from grainctl.requests import (
    InvalidRequest,
    TrialBody,
    collect_request,
    manipulate_request,
)

_MAX_ID = 2**63 - 1  # SQLite's integers
TrialId = Annotated[int, Path(ge=1, le=_MAX_ID)]

router = APIRouter(prefix="/api", tags=["trials"])


class TrialCreated(BaseModel):
    id: int


def _invalid(err: InvalidRequest | ValueError, body: TrialBody) -> RequestValidationError:
    """A 422 naming the field, in FastAPI's own error shape."""
    field = getattr(err, "field", None) or None
    if field is None:
        first = str(err).split(" ", 1)[0].split("[", 1)[0].rstrip(":")
        field = first if first in TrialBody.model_fields else None
    loc: tuple[str, ...] = ("body", field) if field else ("body",)
    value = getattr(body, field, None) if field else None
    return RequestValidationError(
        [{"type": "value_error", "loc": loc, "msg": str(err), "input": _plain(value)}]
    )


def _plain(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump()
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


async def json_response(doc: Any) -> Response:
    """A JSON response encoded off the event loop (a trial with its steps is large)."""
    body = await asyncio.to_thread(encode_json, doc)
    return Response(body, media_type="application/json")


@router.post("/trials", status_code=status.HTTP_201_CREATED)
async def start_trial(body: TrialBody, daemon: DaemonDep, _: Authorized) -> TrialCreated:
    """Start a trial; 409 while another runs or the rig is not idle, 422 for anything
    out of range (the error's ``loc`` names the field)."""
    try:
        request = collect_request(body) if body.kind == "collect" else manipulate_request(body)
        trial_id = await daemon.start_trial(request)
    except (InvalidRequest, ValueError, TypeError) as err:
        if isinstance(err, TypeError):
            err = ValueError(str(err))
        raise _invalid(err, body) from None
    return TrialCreated(id=trial_id)


@router.get("/trials")
async def list_trials(
    daemon: DaemonDep,
    filters: TrialFilterDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=_MAX_ID)] = 0,
) -> Response:
    """Trials newest first: ``{trials: [...], total, limit, offset}``; filtered by
    creation time (``since`` inclusive, ``until`` exclusive: Unix seconds or ISO 8601),
    ``status``, ``method``, ``task``, ``kind``, ``ids`` (comma lists), ``total``
    counting what they select (422 naming a bad one)."""
    body = await daemon.dashboard.trials_page(limit=limit, offset=offset, filters=filters)
    return Response(body, media_type="application/json")


@router.get("/trials/{trial_id}")
async def get_trial(trial_id: TrialId, daemon: DaemonDep) -> Response:
    """One trial with its steps (actions, obstacle positions, predictions) and outcome."""
    return await json_response(await daemon.dashboard.get_trial(trial_id))


@router.get(
    "/trials/{trial_id}/media",
    response_class=Response,
    responses={
        200: {"content": {"video/mp4": {}, "image/gif": {}}, "description": "the video"},
        404: {"description": "no such trial, or no steps recorded"},
    },
)
async def trial_media(trial_id: TrialId, daemon: DaemonDep) -> Response:
    """The slope view over the trial, one frame a step, made from the stored frames: an
    MP4, or an animated GIF where no video codec is present."""
    media, data = await daemon.dashboard.trial_media(trial_id)
    disposition = f'attachment; filename="{media.filename}"'
    return Response(data, media_type=media.media_type, headers={"Content-Disposition": disposition})


@router.get(
    "/trials/{trial_id}/plot.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "the trajectory plot"},
        404: {"description": "no such trial, or no steps recorded"},
    },
)
async def trial_plot(trial_id: TrialId, daemon: DaemonDep) -> Response:
    """The trajectory plot: the last step's slope view with every obstacle's path."""
    return Response(await daemon.dashboard.trial_plot(trial_id), media_type="image/png")


@router.post("/trials/{trial_id}/abort")
async def abort_trial(trial_id: TrialId, daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """Abort the trial under way; it is recorded ``aborted``. Answers the trial."""
    return await daemon.abort(trial_id)


@router.post("/trials/{trial_id}/continue")
async def continue_trial(trial_id: TrialId, daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """The technician has reset the tank: the trial ``awaiting_reset`` goes on."""
    return await daemon.continue_(trial_id)
