"""The FastAPI application; its lifespan owns the daemon."""

from __future__ import annotations

import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio.lowlevel
from fastapi import FastAPI, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from grainctl import __version__
from grainctl.api import camera, events, history, system, trials
from grainctl.api import queue as trial_queue
from grainctl.api.auth import ApiToken, resolve_token
from grainctl.api.limits import BodyLimit
from grainctl.config import Settings, config_base
from grainctl.daemon import Daemon
from grainctl.errors import Conflict, NotFound, Unavailable
from grainctl.resources import STATIC_DIR
from grainctl.tokens import TOKENS_FILE, TokenSet

logger = logging.getLogger(__name__)

MAX_BODY_BYTES = 64 * 1024


def _finite(value: Any) -> Any:
    """JSON-safe: NaN and infinities (which a body may carry) become strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    errors = exc.errors() if isinstance(exc, RequestValidationError) else [str(exc)]
    return JSONResponse(
        {"detail": _finite(jsonable_encoder(errors))},
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
    )


def _error(code: int) -> Any:
    async def handler(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=code)

    return handler


def create_app(
    settings: Settings,
    *,
    token: str | None = None,
    data_dir: Path | str | None = None,
    preload_model: bool = True,
    config_path: Path | str | None = None,
) -> FastAPI:
    """Build the API around a new :class:`Daemon`; devices open in the lifespan.
    ``data_dir`` overrides the settings' data directory (the store, the calibration and
    the generated API token, the named tokens); ``token`` is the API token (default: see
    :func:`resolve_token`); ``preload_model`` see :class:`Daemon`; ``config_path`` is
    the config file the settings were read from (None: none given), recorded by digest."""
    folder = Path(data_dir) if data_dir is not None else settings.data_dir(config_base(config_path))
    # first: a bad token file stops the start (TokenFileError) before anything is written
    named_tokens = TokenSet(folder / TOKENS_FILE)
    resolved = ApiToken(token, "given") if token else resolve_token(settings.api.token, folder)
    api_token = resolved.token

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if resolved.source != "given":
            # on stdout, before the devices' logs; the token itself only when new
            print(resolved.describe(), flush=True)
        daemon = Daemon(
            settings, data_dir=data_dir, preload_model=preload_model, config_path=config_path
        )
        app.state.daemon = daemon
        # anyio loads its asyncio backend on first use, which is the first event stream's
        # response: an import of 15-20 ms on the event loop, beside the drivers' traffic
        await anyio.lowlevel.checkpoint()
        try:
            await daemon.start()
            yield
        finally:
            await daemon.shutdown()

    # /docs is served below from the package's own Swagger UI files; ReDoc would need a CDN
    app = FastAPI(
        title="grainctl", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None
    )
    app.state.api_token = api_token
    app.state.token_path = resolved.path
    app.state.named_tokens = named_tokens
    # bodies over MAX_BODY_BYTES are refused (413) before any handler runs
    app.add_middleware(BodyLimit, max_bytes=MAX_BODY_BYTES)
    if settings.api.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.api.cors_origins),
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Conflict, _error(status.HTTP_409_CONFLICT))
    app.add_exception_handler(NotFound, _error(status.HTTP_404_NOT_FOUND))
    app.add_exception_handler(Unavailable, _error(status.HTTP_503_SERVICE_UNAVAILABLE))
    app.include_router(system.router)
    app.include_router(events.router)
    app.include_router(history.router)  # before trials': /trials/export is no trial id
    app.include_router(trials.router)
    app.include_router(camera.router)
    app.include_router(trial_queue.router)
    _mount_docs(app)
    _mount_dashboard(app)
    return app


def _mount_docs(app: FastAPI) -> None:
    """``/docs``: Swagger UI from the ``swagger-ui-bundle`` package, nothing from outside."""
    from fastapi.staticfiles import StaticFiles
    from swagger_ui_bundle import swagger_ui_path

    app.mount("/static/swagger-ui", StaticFiles(directory=swagger_ui_path), name="swagger-ui")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} API",
            swagger_js_url="/static/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url="/static/swagger-ui/swagger-ui.css",
            swagger_favicon_url="/static/swagger-ui/favicon-32x32.png",
        )


def _mount_dashboard(app: FastAPI) -> None:
    """The web dashboard (plain files under ``static/``): ``/`` is its index.html."""
    index = STATIC_DIR / "index.html"
    if not index.is_file():
        return
    from fastapi.staticfiles import StaticFiles

    @app.get("/", include_in_schema=False)
    async def dashboard() -> FileResponse:
        return FileResponse(index, headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
