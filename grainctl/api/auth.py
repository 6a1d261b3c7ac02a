"""Bearer-token authentication of mutating endpoints (constant-time comparison), with
failed checks rate-limited per client address."""

from __future__ import annotations

import hmac
import logging
import math
import os
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

logger = logging.getLogger(__name__)

TOKEN_ENV = "GRAINCTL_API_TOKEN"
MAX_FAILURES = 10
WINDOW_S = 60.0
MAX_CLIENTS = 4096

_bearer = HTTPBearer(auto_error=False)


def resolve_token(configured: str) -> tuple[str, bool]:
    """The API token: ``$GRAINCTL_API_TOKEN``, else the config's, else a fresh one.
    The flag says whether it was generated (and so must be shown to the operator)."""
    token = os.environ.get(TOKEN_ENV) or configured
    if token:
        return token, False
    return secrets.token_urlsafe(24), True


class FailedAuthLimiter:
    """Counts failed bearer checks per client address in a fixed window that opens at the
    address's first failure; after ``max_failures`` in it, the address's checks are
    refused until the window closes. At most ``max_clients`` addresses are tracked
    (expired ones go first, then the oldest). Thread-safe."""

    def __init__(
        self,
        max_failures: int = MAX_FAILURES,
        window_s: float = WINDOW_S,
        max_clients: int = MAX_CLIENTS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_failures < 1:
            raise ValueError("max_failures must be >= 1")
        if window_s <= 0:
            raise ValueError("window_s must be > 0")
        if max_clients < 1:
            raise ValueError("max_clients must be >= 1")
        self.max_failures = max_failures
        self.window_s = window_s
        self.max_clients = max_clients
        self._clock = clock
        self._lock = threading.Lock()
        # address -> (window start in s of ``clock``, failures in the window)
        self._clients: OrderedDict[str, tuple[float, int]] = OrderedDict()

    def __len__(self) -> int:
        with self._lock:
            return len(self._clients)

    def retry_after(self, address: str) -> float:
        """Seconds until ``address`` may try again; 0 when it is not blocked."""
        now = self._clock()
        with self._lock:
            entry = self._clients.get(address)
            if entry is None:
                return 0.0
            start, count = entry
            if now - start >= self.window_s:
                del self._clients[address]
                return 0.0
            return start + self.window_s - now if count >= self.max_failures else 0.0

    def failed(self, address: str) -> None:
        now = self._clock()
        with self._lock:
            entry = self._clients.pop(address, None)
            if entry is None or now - entry[0] >= self.window_s:
                entry = (now, 0)
            self._clients[address] = (entry[0], entry[1] + 1)
            if len(self._clients) > self.max_clients:
                self._evict(now)

    def _evict(self, now: float) -> None:
        expired = [a for a, (s, _) in self._clients.items() if now - s >= self.window_s]
        for a in expired:
            del self._clients[a]
        while len(self._clients) > self.max_clients:
            self._clients.popitem(last=False)


def limiter_of(request: Request) -> FailedAuthLimiter:
    """The app's limiter (``app.state.auth_limiter``), made on first use (on the event
    loop: no other thread makes one)."""
    state = request.app.state
    limiter: FailedAuthLimiter | None = getattr(state, "auth_limiter", None)
    if limiter is None:
        limiter = FailedAuthLimiter()
        state.auth_limiter = limiter
    return limiter


async def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    limiter = limiter_of(request)
    address = request.client.host if request.client is not None else ""
    wait_s = limiter.retry_after(address)
    if wait_s > 0:
        raise HTTPException(
            status_code=status.HTTP_429_TOO_MANY_REQUESTS,
            detail="too many failed authentication attempts; retry later",
            headers={"Retry-After": str(max(1, math.ceil(wait_s)))},
        )
    expected: str = request.app.state.api_token
    given = credentials.credentials if credentials is not None else ""
    if not (
        credentials is not None
        and credentials.scheme.lower() == "bearer"
        and hmac.compare_digest(given.encode(), expected.encode())
    ):
        limiter.failed(address)
        if limiter.retry_after(address) > 0:
            logger.warning("failed authentication from %s: rate-limited", address)
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )


Authorized = Annotated[None, Depends(require_token)]
