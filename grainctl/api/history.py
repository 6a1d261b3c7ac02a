"""The trial history's filters (query parameters) and its exports (CSV, JSON, the
release format as a zip)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any, BinaryIO, Literal

from fastapi import APIRouter, Depends, Query
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response, StreamingResponse

from grainctl.api.deps import DaemonDep
from grainctl.history import MAX_RELEASE_TRIALS, export_trials
from grainctl.store.filters import FilterError, TrialFilter

router = APIRouter(prefix="/api", tags=["trials"])

_TIME = "Unix seconds or ISO 8601 (2026-12-18T04:00:00Z; no offset: UTC)"


def invalid_query(err: FilterError, value: object = None) -> RequestValidationError:
    """A 422 naming the query parameter, in FastAPI's own error shape."""
    msg = str(err).removeprefix(f"{err.field}: ")  # the loc names it
    return RequestValidationError(
        [{"type": "value_error", "loc": ("query", err.field), "msg": msg, "input": value}]
    )


async def trial_filter(
    since: Annotated[
        str | None, Query(max_length=64, description=f"created at or after: {_TIME}")
    ] = None,
    until: Annotated[
        str | None, Query(max_length=64, description=f"created before: {_TIME}")
    ] = None,
    status: Annotated[str | None, Query(max_length=512, description="comma list")] = None,
    method: Annotated[str | None, Query(max_length=512, description="comma list")] = None,
    task: Annotated[str | None, Query(max_length=512, description="comma list")] = None,
    kind: Annotated[str | None, Query(max_length=512, description="comma list")] = None,
    ids: Annotated[
        str | None, Query(max_length=10_000, description="comma list of trial ids")
    ] = None,
) -> TrialFilter:
    """The trials a query selects (422 naming the parameter for a bad value); async, so
    that it runs on the event loop, not in a thread pool hop."""
    values = {"since": since, "until": until, "status": status, "method": method,
              "task": task, "kind": kind, "ids": ids}  # fmt: skip
    try:
        return TrialFilter.parse(**values)
    except FilterError as err:
        raise invalid_query(err, values.get(err.field)) from None


TrialFilterDep = Annotated[TrialFilter, Depends(trial_filter)]
_CHUNK = 1 << 20  # bytes of a file sent at a time


def _chunks(f: BinaryIO) -> Iterator[bytes]:
    """The file's bytes, then closed (also when the client leaves: the generator is
    closed). Starlette iterates a plain generator in a worker thread."""
    with f:
        while chunk := f.read(_CHUNK):
            yield chunk


_FILES: dict[str, Any] = {"text/csv": {}, "application/json": {}, "application/zip": {}}


@router.get("/trials/export", responses={200: {"content": _FILES}})
async def export(
    daemon: DaemonDep,
    filters: TrialFilterDep,
    format: Literal["csv", "json", "release"] = "csv",
    every_obstacle: bool = False,
) -> Response:
    """The trials the filters select, by id: ``csv`` (one row per trial, with the model
    checkpoint's, settings' and config file's SHA-256 and the code version), ``json``
    (``{trials, total, filters}``), or ``release``: a zip of the release's folder format
    (at most 100 trials; ``every_obstacle``: a row per obstacle, the others masked) with
    ``trials.csv`` and ``export.json`` beside. 409 while another release export runs."""
    try:
        out = await export_trials(daemon, format, filters, every_obstacle=every_obstacle)
    except FilterError as err:
        raise invalid_query(err) from None
    if out.file is not None:
        return StreamingResponse(
            _chunks(out.file),
            media_type=out.media_type,
            headers={
                "Content-Disposition": f'attachment; filename="{out.filename}"',
                "Content-Length": str(out.size),
            },
        )
    assert out.body is not None
    return Response(
        out.body,
        media_type=out.media_type,
        headers={"Content-Disposition": f'attachment; filename="{out.filename}"'},
    )


__all__ = ["MAX_RELEASE_TRIALS", "TrialFilterDep", "router", "trial_filter"]
