"""Server-Sent Events: state changes, trial steps and faults as they happen."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Header, Request
from fastapi.responses import StreamingResponse

from grainctl.api.deps import DaemonDep

router = APIRouter(prefix="/api", tags=["events"])

_KEEPALIVE_S = 15.0


def _last_event_id(value: str | None) -> int | None:
    try:
        n = int(value) if value is not None else None
    except ValueError:
        return None
    return n if n is not None and 0 <= n < 2**63 else None


@router.get("/events", response_class=StreamingResponse)
async def events(
    request: Request,
    daemon: DaemonDep,
    last_event_id: Annotated[str | None, Header()] = None,
) -> StreamingResponse:
    """``text/event-stream``; the first event is the current status. A reconnecting
    client's ``Last-Event-ID`` gets the events it missed (the last 1024 are kept), or,
    when some are no longer kept, a ``lost`` event (``{"after": id}``) first."""
    after = _last_event_id(last_event_id)

    async def stream() -> AsyncIterator[str]:
        async with daemon.events.subscribe(after) as sub:
            yield f"event: status\ndata: {json.dumps(daemon.status())}\n\n"
            if sub.lost:
                yield f"event: lost\ndata: {json.dumps({'after': after})}\n\n"
            while not await request.is_disconnected():
                event = await sub.get(timeout=_KEEPALIVE_S)
                if event is None:
                    yield ": keep-alive\n\n"
                    continue
                yield f"id: {event.id}\nevent: {event.kind}\ndata: {json.dumps(event.data)}\n\n"

    return StreamingResponse(
        stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
    )
