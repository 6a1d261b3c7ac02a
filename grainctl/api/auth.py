"""Bearer-token authentication of mutating endpoints (constant-time comparison), with
failed checks rate-limited per client address.

A mutating endpoint takes the bootstrap token (the environment's, the config's or the
``api_token`` file's) or a named ``operator`` token (:mod:`grainctl.tokens`); a named
``viewer`` token is refused with 403 naming the role needed, a revoked or unknown one
with 401. Reads need no token.

The limiter refuses (429) the wrong tokens of an address that failed too often; the
right token is always accepted, so that a stale dashboard tab or a tunnel sharing the
loopback address can never keep the operator from an e-stop, a reset or an abort.
What it slows is guessing: a generated token has 192 random bits."""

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
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from grainctl.tokens import TokenSet

logger = logging.getLogger(__name__)

TOKEN_ENV = "GRAINCTL_API_TOKEN"
TOKEN_FILE = "api_token"  # in the data folder, mode 0600, when neither env nor config give one
MAX_FAILURES = 10
WINDOW_S = 60.0
MAX_CLIENTS = 4096

_bearer = HTTPBearer(auto_error=False)


@dataclass(frozen=True)
class ApiToken:
    """The token and where it came from: ``environment``, ``config`` or ``file`` (then
    ``path`` is the file and ``created`` says whether this start wrote it)."""

    token: str
    source: str
    path: Path | None = None
    created: bool = False

    def describe(self) -> str:
        """One line for the operator, printed at start."""
        if self.source == "environment":
            return f"grainctl: API token from ${TOKEN_ENV}"
        if self.source == "config":
            return "grainctl: API token from the config's api.token"
        if self.created:
            return (
                f"grainctl: API token generated and stored in {self.path} (mode 0600): {self.token}"
            )
        return f"grainctl: API token stored in {self.path} (set ${TOKEN_ENV} to choose one)"


def resolve_token(configured: str, data_dir: Path | None = None) -> ApiToken:
    """The API token: ``$GRAINCTL_API_TOKEN``, else the config's, else the one kept in
    ``<data_dir>/api_token``, generated there (mode 0600) the first time. Without a
    ``data_dir`` a generated token lasts for this process only."""
    env = os.environ.get(TOKEN_ENV)
    if env:
        return ApiToken(env, "environment")
    if configured:
        return ApiToken(configured, "config")
    if data_dir is None:
        return ApiToken(secrets.token_urlsafe(24), "generated", created=True)
    return _token_file(Path(data_dir) / TOKEN_FILE)


def _token_file(path: Path) -> ApiToken:
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    try:
        # O_EXCL: of two daemons starting at once, one writes and the other reads
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        kept = path.read_text(encoding="utf-8").strip()
        if not kept:
            raise OSError(f"{path} is empty: remove it to have a new token generated") from None
        if path.stat().st_mode & 0o077:
            logger.warning("%s was readable by others: now mode 0600", path)
            path.chmod(0o600)
        return ApiToken(kept, "file", path)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(token + "\n")
    return ApiToken(token, "file", path, created=True)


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


async def require_operator(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """The bootstrap token or a named operator token; ``request.state.token_name`` is
    the named token's name (None for the bootstrap one)."""
    expected: str = request.app.state.api_token
    given = credentials.credentials if credentials is not None else ""
    request.state.token_name = None
    if credentials is not None and credentials.scheme.lower() == "bearer":
        if hmac.compare_digest(given.encode(), expected.encode()):
            return  # a right token is never rate-limited (see the module's doc)
        named_tokens: TokenSet | None = getattr(request.app.state, "named_tokens", None)
        named = named_tokens.match(given) if named_tokens is not None and given else None
        if named is not None:
            request.state.token_name = named.name
            if named.role == "operator":
                return
            raise HTTPException(
                status_code=status.HTTP_403_FORBIDDEN,
                detail=f"token {named.name!r} has the role {named.role!r}; this action "
                "needs the role 'operator'",
            )
    limiter = limiter_of(request)
    address = request.client.host if request.client is not None else ""
    wait_s = limiter.retry_after(address)
    if wait_s > 0:
        raise HTTPException(
            status_code=status.HTTP_429_TOO_MANY_REQUESTS,
            detail="too many failed authentication attempts; retry later",
            headers={"Retry-After": str(max(1, math.ceil(wait_s)))},
        )
    limiter.failed(address)
    if limiter.retry_after(address) > 0:
        logger.warning("failed authentication from %s: rate-limited", address)
    raise HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED,
        detail="missing or wrong bearer token",
        headers={"WWW-Authenticate": "Bearer"},
    )


Authorized = Annotated[None, Depends(require_operator)]
