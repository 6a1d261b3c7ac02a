"""Bearer-token authentication of mutating endpoints (constant-time comparison)."""

from __future__ import annotations

import hmac
import logging
import os
import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

logger = logging.getLogger(__name__)

TOKEN_ENV = "GRAINCTL_API_TOKEN"

_bearer = HTTPBearer(auto_error=False)


def resolve_token(configured: str) -> tuple[str, bool]:
    """The API token: ``$GRAINCTL_API_TOKEN``, else the config's, else a fresh one.
    The flag says whether it was generated (and so must be shown to the operator)."""
    token = os.environ.get(TOKEN_ENV) or configured
    if token:
        return token, False
    return secrets.token_urlsafe(24), True


def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    expected: str = request.app.state.api_token
    given = credentials.credentials if credentials is not None else ""
    if not (
        credentials is not None
        and credentials.scheme.lower() == "bearer"
        and hmac.compare_digest(given.encode(), expected.encode())
    ):
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )


Authorized = Annotated[None, Depends(require_token)]
