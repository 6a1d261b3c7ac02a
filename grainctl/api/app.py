"""The FastAPI application; its lifespan owns the daemon."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from grainctl import __version__
from grainctl.api import events, system
from grainctl.api.auth import resolve_token
from grainctl.config import Settings
from grainctl.daemon import Daemon

logger = logging.getLogger(__name__)


def create_app(settings: Settings, *, token: str | None = None) -> FastAPI:
    """Build the API around a new :class:`Daemon`; devices open in the lifespan."""
    api_token, generated = (token, False) if token else resolve_token(settings.api.token)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if generated:
            # Printed once, for the operator; never logged again.
            print(f"grainctl: API token (generated for this run): {api_token}", flush=True)
        daemon = Daemon(settings)
        app.state.daemon = daemon
        await daemon.start()
        try:
            yield
        finally:
            await daemon.shutdown()

    app = FastAPI(title="grainctl", version=__version__, lifespan=lifespan)
    app.state.api_token = api_token
    if settings.api.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.api.cors_origins),
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.include_router(system.router)
    app.include_router(events.router)
    return app
