"""Dependencies shared by the routers."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from grainctl.daemon import Daemon


async def get_daemon(request: Request) -> Daemon:
    # async: FastAPI runs a plain-def dependency in its thread pool, a thread hop for
    # every request
    daemon: Daemon = request.app.state.daemon
    return daemon


DaemonDep = Annotated[Daemon, Depends(get_daemon)]
