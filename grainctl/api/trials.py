"""Trials: start one, page through the history, show one, abort, continue after a reset."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from grainctl.api.auth import Authorized
from grainctl.api.deps import DaemonDep
from grainctl.api.history import TrialFilterDep
from grainctl.daemon import CollectRequest, InvalidRequest, encode_json
from grainctl.trials.runner import MAX_STEPS, TrialRequest
from grainctl.trials.tasks import spec_of

_MAX_ID = 2**63 - 1  # SQLite's integers
TrialId = Annotated[int, Path(ge=1, le=_MAX_ID)]

router = APIRouter(prefix="/api", tags=["trials"])

Finite = Annotated[float, Field(allow_inf_nan=False)]


class SlopePoint(BaseModel):
    """A position on the slope in cm (``x_cm`` across, ``y_cm`` downhill); ``id`` is the
    obstacle it belongs to (targets) or gets (placed obstacles)."""

    model_config = ConfigDict(extra="forbid")
    id: int | None = Field(default=None, ge=0, le=1000)
    x_cm: Finite
    y_cm: Finite


class TrialBody(BaseModel):
    """``POST /api/trials``. ``kind`` and ``method`` are always named, and a
    ``manipulate`` trial names its ``task``: nothing moves on a guessed default.
    ``manipulate``: ``method`` (a policy), ``task``, explicit ``targets`` or drawn ones,
    ``max_steps``; ``collect``: one trial of the collection protocol (``method`` is the
    plan group, null to draw it as the paper's proportions; ``seed`` the plan's).
    ``obstacles`` places the obstacles on the simulated rig (``obstacle`` is their
    kind)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["manipulate", "collect"]
    method: str | None = Field(max_length=64)
    task: str | None = Field(
        default=None, max_length=64, description="required for manipulate; none for collect"
    )
    obstacles: list[SlopePoint] | None = Field(default=None, max_length=64)
    targets: list[SlopePoint] | None = Field(default=None, max_length=64)
    # the one rule for both kinds (the runner's, the dashboard's form)
    max_steps: int | None = Field(default=None, ge=1, le=MAX_STEPS)
    seed: int | None = Field(default=None, ge=0, le=2**63 - 1)
    obstacle: str | None = Field(default=None, max_length=64)
    n_obstacles: int | None = Field(default=None, ge=0, le=64)
    k: int | None = Field(default=None, ge=0, le=64)
    confirm_reset: bool | None = None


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


def collect_request(body: TrialBody) -> CollectRequest:
    """The collection trial a body asks for (:class:`InvalidRequest` naming the field)."""
    if body.targets:
        raise InvalidRequest("targets", "targets: a collect trial takes no targets")
    if body.task is not None:
        raise InvalidRequest("task", "task: a collect trial takes no task")
    if body.k is not None:
        raise InvalidRequest("k", "k: a collect trial takes n_obstacles")
    placed = tuple((p.x_cm, p.y_cm) for p in body.obstacles or ())
    n = body.n_obstacles if body.n_obstacles is not None else (len(placed) or 1)
    return CollectRequest(
        method=body.method,
        max_steps=10 if body.max_steps is None else body.max_steps,
        seed=0 if body.seed is None else body.seed,
        obstacle=body.obstacle or "hemisphere",
        n_obstacles=n,
        obstacles=placed,
        confirm_reset=body.confirm_reset,
    )


def manipulate_request(body: TrialBody) -> TrialRequest:
    """The manipulation runner's ``TrialRequest`` for a body; the runner's own validation
    decides what is in range (ValueError naming the field).

    ``targets`` are grouped by ``id`` (the obstacle's index, 0 to K-1; default: its
    position in the list), in order: two targets of one obstacle are ``p`` then ``q``
    (the sequential task). ``obstacles`` are placed (simulated rig) as ``obstacle``
    (default: the task's kind)."""
    for name in ("confirm_reset", "n_obstacles"):
        if getattr(body, name) is not None:
            raise InvalidRequest(name, f"{name}: only for collect trials")
    if body.task is None:
        raise InvalidRequest("task", "task: a manipulate trial names its task")
    if body.method is None:
        raise InvalidRequest("method", "method: a manipulate trial names its method (policy)")
    kwargs: dict[str, Any] = {"method": body.method, "task": body.task}
    if body.k is not None:
        kwargs["k"] = body.k
    if body.targets is not None:
        groups: dict[int, list[tuple[float, float]]] = {}
        for i, t in enumerate(body.targets):
            groups.setdefault(i if t.id is None else t.id, []).append((t.x_cm, t.y_cm))
        if sorted(groups) != list(range(len(groups))):
            raise InvalidRequest("targets", "targets: ids must number the obstacles 0 to K-1")
        kwargs["targets"] = tuple(tuple(groups[i]) for i in range(len(groups)))
    if body.obstacles is not None:
        try:
            kind = body.obstacle or spec_of(body.task).kind
        except ValueError as err:
            raise InvalidRequest("task", str(err)) from None
        kwargs["obstacles"] = tuple((kind, o.x_cm, o.y_cm) for o in body.obstacles)
    elif body.obstacle is not None:
        raise InvalidRequest("obstacle", "obstacle: the kind of the obstacles given")
    if body.max_steps is not None:
        kwargs["max_steps"] = body.max_steps
    if body.seed is not None:
        kwargs["seed"] = body.seed
    try:
        return TrialRequest(**kwargs)
    except ValueError as err:
        name = str(err).split(" ", 1)[0].split("[", 1)[0].rstrip(":")
        if name == "k" and body.k is None:
            name = "obstacles" if body.obstacles is not None else "targets"
        raise InvalidRequest(name if name in TrialBody.model_fields else "", str(err)) from None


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
    body = await daemon.trials_page(limit=limit, offset=offset, filters=filters)
    return Response(body, media_type="application/json")


@router.get("/trials/{trial_id}")
async def get_trial(trial_id: TrialId, daemon: DaemonDep) -> Response:
    """One trial with its steps (actions, obstacle positions, predictions) and outcome."""
    return await json_response(await daemon.get_trial(trial_id))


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
    media, data = await daemon.trial_media(trial_id)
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
    return Response(await daemon.trial_plot(trial_id), media_type="image/png")


@router.post("/trials/{trial_id}/abort")
async def abort_trial(trial_id: TrialId, daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """Abort the trial under way; it is recorded ``aborted``. Answers the trial."""
    return await daemon.abort(trial_id)


@router.post("/trials/{trial_id}/continue")
async def continue_trial(trial_id: TrialId, daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """The technician has reset the tank: the trial ``awaiting_reset`` goes on."""
    return await daemon.continue_(trial_id)
