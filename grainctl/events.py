"""In-process publish/subscribe of daemon events (state changes, steps, faults).

Publishing never blocks the control loop: each subscriber has a bounded queue, and
a subscriber too slow to keep up loses its oldest events (counted in ``dropped``),
never the publisher's time.

The bus keeps its last ``keep`` events: a subscriber that names the last event it saw
(an event stream's ``Last-Event-ID``) gets those after it first; ``lost`` says whether
some of them are no longer kept (or were published by an earlier process).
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
        self.lost = False  # events after the one asked for were not kept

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
    def __init__(self, maxsize: int = 1024, keep: int = 1024) -> None:
        self._maxsize = maxsize
        self._subscribers: set[Subscription] = set()
        self._ids = itertools.count(1)
        self._recent: collections.deque[Event] = collections.deque(maxlen=keep)
        self.last_id = 0

    @property
    def subscribers(self) -> int:
        return len(self._subscribers)

    def publish(self, kind: str, data: dict[str, Any]) -> Event:
        event = Event(next(self._ids), kind, data)
        self.last_id = event.id
        self._recent.append(event)
        for sub in self._subscribers:
            sub._put(event)
        return event

    @asynccontextmanager
    async def subscribe(self, after: int | None = None) -> AsyncIterator[Subscription]:
        """Events from now on; with ``after`` (the id of the last event seen), first the
        kept events published after it."""
        sub = Subscription(self._maxsize)
        if after is not None:
            oldest = self._recent[0].id if self._recent else self.last_id + 1
            # ids count from 1 per process: one above ours was published by another
            sub.lost = after > self.last_id or oldest > after + 1
            for event in self._recent:
                if event.id > after:
                    sub._put(event)
        self._subscribers.add(sub)
        try:
            yield sub
        finally:
            self._subscribers.discard(sub)
