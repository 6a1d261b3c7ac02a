"""Server-Sent Events: state changes, trial steps and faults as they happen."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse

from grainctl.api.deps import DaemonDep

router = APIRouter(prefix="/api", tags=["events"])

_KEEPALIVE_S = 15.0


@router.get("/events", response_class=StreamingResponse)
async def events(request: Request, daemon: DaemonDep) -> StreamingResponse:
    """``text/event-stream``; the first event is the current status."""

    async def stream() -> AsyncIterator[str]:
        async with daemon.events.subscribe() as sub:
            yield f"event: status\ndata: {json.dumps(daemon.status())}\n\n"
            while not await request.is_disconnected():
                event = await sub.get(timeout=_KEEPALIVE_S)
                if event is None:
                    yield ": keep-alive\n\n"
                    continue
                yield f"id: {event.id}\nevent: {event.kind}\ndata: {json.dumps(event.data)}\n\n"

    return StreamingResponse(
        stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
    )
