"""The trial queue: add trials or a batch, list, remove, move, pause and resume
(:mod:`grainctl.queue` runs it)."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query, status
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field

from grainctl.api.auth import Authorized
from grainctl.api.deps import DaemonDep
from grainctl.daemon import Daemon
from grainctl.errors import Unavailable
from grainctl.queue import QueueRunner
from grainctl.queue_bodies import MAX_ENTRIES, EntryInvalid, checked_bodies
from grainctl.requests import SlopePoint, TrialBody
from grainctl.trials.runner import MAX_STEPS
from grainctl.views import rig_workspace

router = APIRouter(prefix="/api", tags=["queue"])

EntryId = Annotated[int, Path(ge=1, le=2**63 - 1)]


class BatchBody(BaseModel):
    """Every method x task x seed, ``repeats`` times each; the other fields are those of
    ``POST /api/trials``, shared by every trial. ``tasks`` is required for ``manipulate``
    and absent for ``collect`` (whose ``methods`` are plan groups, null to draw one)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["manipulate", "collect"]
    methods: list[str | None] = Field(min_length=1, max_length=64)
    tasks: list[str] | None = Field(default=None, min_length=1, max_length=64)
    seeds: list[Annotated[int, Field(ge=0, le=2**63 - 1)]] = Field(
        min_length=1, max_length=MAX_ENTRIES
    )
    repeats: int = Field(default=1, ge=1, le=MAX_ENTRIES)
    obstacles: list[SlopePoint] | None = Field(default=None, max_length=64)
    targets: list[SlopePoint] | None = Field(default=None, max_length=64)
    max_steps: int | None = Field(default=None, ge=1, le=MAX_STEPS)
    obstacle: str | None = Field(default=None, max_length=64)
    n_obstacles: int | None = Field(default=None, ge=0, le=64)
    k: int | None = Field(default=None, ge=0, le=64)
    confirm_reset: bool | None = None


class QueueBody(BaseModel):
    """``POST /api/queue``: ``trials`` (each a ``POST /api/trials`` body) or ``batch``."""

    model_config = ConfigDict(extra="forbid")
    trials: list[TrialBody] | None = Field(default=None, min_length=1, max_length=MAX_ENTRIES)
    batch: BatchBody | None = None


class MoveBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    position: int = Field(ge=0, le=MAX_ENTRIES, description="0: the next to run")


def _runner(daemon: Daemon) -> QueueRunner:
    if daemon.queue is None:
        raise Unavailable("the trial queue is not open")
    return daemon.queue


def _invalid(err: EntryInvalid) -> RequestValidationError:
    loc = ("body", *err.loc)
    return RequestValidationError([{"type": "value_error", "loc": loc, "msg": str(err)}])


@router.get("/queue")
async def get_queue(
    daemon: DaemonDep, done: Annotated[int, Query(ge=0, le=100)] = 20
) -> dict[str, Any]:
    """``{state, reason, paused, pending, current, trial_id, entries, done}``: the
    running and pending entries in order, then the newest ``done`` finished ones."""
    return _runner(daemon).to_json(done)


@router.post("/queue", status_code=status.HTTP_201_CREATED)
async def add_to_queue(body: QueueBody, daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """Queue trials, or a batch; 422 (naming the entry and field) queues nothing."""
    runner = _runner(daemon)
    trials = [t.model_dump(mode="json", exclude_unset=True) for t in body.trials or ()]
    batch = body.batch.model_dump(mode="json", exclude_unset=True) if body.batch else None
    try:
        bodies = await asyncio.to_thread(
            checked_bodies,
            trials if body.trials is not None else None,
            batch,
            daemon.tasks(),
            rig_workspace(daemon.settings, daemon.calibration),
        )
    except EntryInvalid as err:
        raise _invalid(err) from None
    added = await runner.add(bodies)
    return {"entries": [e.to_json() for e in added], **runner.summary()}


@router.get("/queue/{entry_id}")
async def get_entry(entry_id: EntryId, daemon: DaemonDep) -> dict[str, Any]:
    return _runner(daemon).queue.get(entry_id).to_json()


@router.delete("/queue/{entry_id}")
async def remove_entry(entry_id: EntryId, daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """Remove a pending entry (409 for the running one: abort its trial)."""
    return (await _runner(daemon).remove(entry_id)).to_json()


@router.post("/queue/{entry_id}/move")
async def move_entry(
    entry_id: EntryId, body: MoveBody, daemon: DaemonDep, _: Authorized
) -> dict[str, Any]:
    """Move a pending entry to ``position`` among the pending ones (0: next)."""
    runner = _runner(daemon)
    try:
        await runner.move(entry_id, body.position)
    except EntryInvalid as err:
        raise _invalid(err) from None
    return runner.to_json()


@router.post("/queue/pause")
async def pause_queue(daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    """Start no further entry (the trial under way goes on) until resume."""
    runner = _runner(daemon)
    await runner.pause()
    return runner.summary()


@router.post("/queue/resume")
async def resume_queue(daemon: DaemonDep, _: Authorized) -> dict[str, Any]:
    runner = _runner(daemon)
    await runner.resume()
    return runner.summary()
