"""Webhooks: a trial's end, a latched fault and a latched e-stop, POSTed as signed JSON.

The notifier listens on the daemon's event bus, so nothing in the control loop or a trial
waits for it: publishing stays a list append. Each URL has its own bounded queue and
sender task, so a dead receiver delays only its own events; a full queue drops the new
event (logged). A delivery is tried ``tries`` times with doubling backoff; what still
fails is logged, never raised.

Each request's body is the JSON bytes signed: ``X-Grainctl-Signature: sha256=<hex>``
is HMAC-SHA256 of exactly those bytes with the secret. The body holds the delivery's
``id`` (the same on every try) and ``time``, so a receiver that checks the signature can
also refuse an old or repeated delivery; both are in headers too
(``X-Grainctl-Delivery``, ``X-Grainctl-Timestamp``) for receivers that route on them.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hashlib
import hmac
import json
import logging
import time
import uuid
from typing import Any

import httpx

from grainctl import __version__
from grainctl.config import NOTIFY_EVENTS, NOTIFY_SECRET_ENV, NotifySettings
from grainctl.errors import ConfigError
from grainctl.events import EventBus, Subscription

logger = logging.getLogger(__name__)

SIGNATURE_HEADER = "X-Grainctl-Signature"
# answers worth another try: the receiver is overloaded or restarting, not refusing
_RETRY_STATUS = frozenset({408, 425, 429}) | frozenset(range(500, 600))
_TRIAL_ENDS = frozenset(e.removeprefix("trial.") for e in NOTIFY_EVENTS if "." in e)
_SEEN_TRIALS = 64  # trials whose end was sent (a trial's end may be published twice)


def sign(secret: str, body: bytes) -> str:
    """The signature header's value for ``body``."""
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def verify(secret: str, body: bytes, signature: str) -> bool:
    """Whether ``signature`` (the header's value) signs ``body`` with ``secret``."""
    return hmac.compare_digest(sign(secret, body), signature)


def require_secret(settings: NotifySettings) -> str:
    """The signing secret; :class:`ConfigError` when URLs are set without one."""
    secret = settings.resolved_secret()
    if settings.urls and not secret:
        raise ConfigError(
            f"notify.urls are set but no secret: set notify.secret or ${NOTIFY_SECRET_ENV}"
        )
    return secret


class Notifier:
    """Sends the bus's trial ends, faults and e-stops to ``settings.urls``."""

    def __init__(self, settings: NotifySettings) -> None:
        self.settings = settings
        self.secret = require_secret(settings)
        self.events = frozenset(settings.events or NOTIFY_EVENTS)
        self._client: httpx.AsyncClient | None = None
        self._queues: dict[str, asyncio.Queue[tuple[str, bytes]]] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._listener: asyncio.Task[None] | None = None
        self._sub: Subscription | None = None
        self._pending = 0  # deliveries queued or under way, all URLs
        self._exit = contextlib.AsyncExitStack()
        self._sent_trials: collections.deque[int] = collections.deque(maxlen=_SEEN_TRIALS)
        self._faults: dict[str, str] = {}  # device faults published since the last state
        self.delivered = 0
        self.failed = 0
        self.dropped = 0

    @property
    def enabled(self) -> bool:
        return bool(self.settings.urls)

    async def start(self, bus: EventBus) -> None:
        """Subscribe to ``bus`` now (nothing published after this is missed) and start
        the senders; nothing at all without URLs."""
        if not self.enabled:
            return
        self._client = httpx.AsyncClient(
            timeout=self.settings.timeout_s,
            follow_redirects=False,
            # the URLs are the config's: no proxy or .netrc from the environment
            trust_env=False,
            headers={"User-Agent": f"grainctl/{__version__}"},
        )
        sub = self._sub = await self._exit.enter_async_context(bus.subscribe())
        for url in self.settings.urls:
            queue: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue(self.settings.queue_size)
            self._queues[url] = queue
            self._tasks.append(asyncio.create_task(self._sender(url, queue), name="notify"))
        self._listener = asyncio.create_task(self._listen(sub), name="notify-listen")
        logger.info(
            "notifications to %d URL(s): %s", len(self._queues), ", ".join(sorted(self.events))
        )

    # --- from the bus to the queues ---------------------------------------------------

    async def _listen(self, sub: Subscription) -> None:
        while True:
            event = await sub.get()
            if event is not None:
                try:
                    self._on_event(event.kind, event.data)
                except Exception:
                    logger.exception("notification of a %s event failed", event.kind)

    def _on_event(self, kind: str, data: dict[str, Any]) -> None:
        if kind == "trial":
            trial_id = data.get("id")
            status = data.get("status")
            if (
                status in _TRIAL_ENDS
                and isinstance(trial_id, int)
                and trial_id not in self._sent_trials
            ):
                self._sent_trials.append(trial_id)
                self.send(f"trial.{status}", {"trial": data})
        elif kind == "fault":
            self._faults[str(data.get("device"))] = str(data.get("reason"))
        elif kind == "state":
            state = data.get("state")
            if state == "fault":
                self.send("fault", {"reason": data.get("reason"), "devices": dict(self._faults)})
            elif state == "estopped":
                self.send("estop", {"reason": data.get("reason")})
            self._faults.clear()

    def send(self, event: str, data: dict[str, Any]) -> None:
        """Queue ``event`` for every URL; never waits, never raises."""
        if not self._queues or event not in self.events:
            return
        doc = {"id": uuid.uuid4().hex, "event": event, "time": time.time(), "data": data}
        try:
            body = json.dumps(doc, separators=(",", ":"), default=str).encode()
        except (TypeError, ValueError) as err:
            logger.error("notification %s not sent: %s", event, err)
            return
        for url, queue in self._queues.items():
            try:
                queue.put_nowait((event, body))
                self._pending += 1
            except asyncio.QueueFull:
                self.dropped += 1
                logger.warning("notification %s to %s dropped: its queue is full", event, url)

    # --- delivery ---------------------------------------------------------------------

    async def _sender(self, url: str, queue: asyncio.Queue[tuple[str, bytes]]) -> None:
        while True:
            event, body = await queue.get()
            try:
                await self._deliver(url, event, body)
            except Exception:
                # one bad delivery must not end this URL's sender
                logger.exception("notification %s to %s failed", event, url)
            finally:
                self._pending -= 1
                queue.task_done()

    async def _deliver(self, url: str, event: str, body: bytes) -> None:
        assert self._client is not None
        doc = json.loads(body)
        headers = {
            "Content-Type": "application/json",
            SIGNATURE_HEADER: sign(self.secret, body),
            "X-Grainctl-Event": event,
            "X-Grainctl-Delivery": doc["id"],
            "X-Grainctl-Timestamp": str(int(doc["time"])),
        }
        tries = self.settings.tries
        wait = self.settings.backoff_s
        why = ""
        for attempt in range(1, tries + 1):
            try:
                reply = await self._client.post(url, content=body, headers=headers)
            except httpx.HTTPError as err:
                why = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
            else:
                if reply.is_success:
                    self.delivered += 1
                    logger.debug("notification %s to %s: %d", event, url, reply.status_code)
                    return
                why = f"HTTP {reply.status_code}"
                if reply.status_code not in _RETRY_STATUS:
                    break  # the receiver refuses this event: another try gets the same
            if attempt < tries:
                logger.info("notification %s to %s: try %d failed (%s)", event, url, attempt, why)
                await asyncio.sleep(wait)
                wait *= 2
        self.failed += 1
        logger.warning("notification %s to %s not delivered: %s", event, url, why)

    # --- shutdown ---------------------------------------------------------------------

    async def close(self) -> None:
        """Give what is queued ``shutdown_grace_s`` to go, then drop the rest (logged)."""
        if self._listener is None:
            return
        listener, self._listener = self._listener, None
        listener.cancel()
        await asyncio.gather(listener, return_exceptions=True)
        # what the bus published just before (a trial's end at shutdown) is still sent
        while self._sub is not None:
            event = await self._sub.get(timeout=0)
            if event is None:
                break
            self._on_event(event.kind, event.data)
        await self._exit.aclose()
        pending = [q.join() for q in self._queues.values()]
        try:
            async with asyncio.timeout(self.settings.shutdown_grace_s):
                await asyncio.gather(*pending)
        except TimeoutError:
            pass
        left = self._pending
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if left:
            self.dropped += left
            logger.warning(
                "shutdown: %d notification(s) dropped, not sent within %.1f s",
                left,
                self.settings.shutdown_grace_s,
            )
        if self._client is not None:
            await self._client.aclose()
