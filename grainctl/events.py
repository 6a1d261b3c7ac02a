"""In-process publish/subscribe of daemon events (state changes, steps, faults).

Publishing never blocks the control loop: each subscriber has a bounded queue, and
a subscriber too slow to keep up loses its oldest events (counted in ``dropped``),
never the publisher's time.
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Event:
    id: int
    kind: str  # "state", "trial", "step", "fault"
    data: dict[str, Any]
    time: float = field(default_factory=time.time)


class Subscription:
    def __init__(self, maxsize: int) -> None:
        self._queue: collections.deque[Event] = collections.deque(maxlen=maxsize)
        self._ready = asyncio.Event()
        self.dropped = 0

    def _put(self, event: Event) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
        self._queue.append(event)
        self._ready.set()

    async def get(self, timeout: float | None = None) -> Event | None:  # noqa: ASYNC109
        """The next event, or None after ``timeout`` seconds without one."""
        while not self._queue:
            self._ready.clear()
            try:
                async with asyncio.timeout(timeout):
                    await self._ready.wait()
            except TimeoutError:
                return None
        return self._queue.popleft()


class EventBus:
    def __init__(self, maxsize: int = 1024) -> None:
        self._maxsize = maxsize
        self._subscribers: set[Subscription] = set()
        self._ids = itertools.count(1)

    @property
    def subscribers(self) -> int:
        return len(self._subscribers)

    def publish(self, kind: str, data: dict[str, Any]) -> Event:
        event = Event(next(self._ids), kind, data)
        for sub in self._subscribers:
            sub._put(event)
        return event

    @asynccontextmanager
    async def subscribe(self) -> AsyncIterator[Subscription]:
        sub = Subscription(self._maxsize)
        self._subscribers.add(sub)
        try:
            yield sub
        finally:
            self._subscribers.discard(sub)
