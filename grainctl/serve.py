"""``grainctl serve``: the daemon and its API in one asyncio process (uvicorn)."""

from __future__ import annotations

from pathlib import Path

import uvicorn

from grainctl.api import create_app
from grainctl.config import DEFAULT_CONFIG, Settings


def serve(
    settings: Settings,
    *,
    host: str | None = None,
    port: int | None = None,
    config_path: Path | None = None,
) -> int:
    # a relative data_dir is relative to the config file's folder
    base = (config_path or DEFAULT_CONFIG).resolve().parent
    app = create_app(settings, data_dir=settings.data_dir(base))
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            host=host or settings.api.host,
            port=port if port is not None else settings.api.port,
            lifespan="on",
            log_level="info",
            # One process owns the devices: no reload, no workers.
            workers=1,
            # Open event streams (a dashboard tab) would hold the exit forever; the
            # lifespan's shutdown, which stops the motors, runs after this.
            timeout_graceful_shutdown=2,
        )
    )
    # uvicorn turns SIGINT/SIGTERM into a graceful exit, which runs the lifespan's
    # shutdown: every device is stopped and closed once.
    server.run()
    return 0
