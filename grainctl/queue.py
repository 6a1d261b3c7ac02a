"""The trial queue: trial requests run one after another when the rig is free.

Each entry is a full trial request (the body ``POST /api/trials`` takes), validated when
it is queued. :class:`QueueRunner` (started and stopped by the daemon) starts the first
pending entry whenever the rig is ``idle``, no trial runs and the queue is not paused,
waits for the trial's end and records it on the entry (``trial_id``, ``status``: the
trial's end status, or ``refused`` for a request this rig turned down at its start).

A queued trial that ends ``fault`` or ``estopped``, or a fault or e-stop latched while
entries wait, holds the queue until the daemon is reset (``POST /api/reset``). The hold
is saved: a daemon restarted after an e-stop does not move the rig for the queue until
the operator says so (``resume``, as the restarted rig has nothing to reset). ``pause``
holds it until ``resume``, across restarts too.

Persistence: the queue is ``<data dir>/queue.json``, rewritten whole and atomically
(temp file, fsync, rename, fsync of the folder) after every change, before the change
is answered. A separate file rather than a table in the trial store: the store's schema
(and every reader of it, read-only tools and older grainctl included) stays as it is,
the queue is small (at most :data:`MAX_ENTRIES` pending, :data:`DONE_KEPT` finished),
and the file is written only by the daemon that holds the store's lock. What links the
two is the entry's ``trial_id``: an entry is marked ``running`` (saved) before its trial
starts and gets the trial's id (saved) once the trial is recorded. At start, an entry
left ``running`` by a dead process takes its trial's recorded end (``interrupted`` for
a trial the process died in, as the store marks it); one that died before its trial was
recorded is ``interrupted`` too, never run a second time. The queue then goes on with
the next entry.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from grainctl.errors import Conflict, GrainctlError, NotFound, Unavailable
from grainctl.queue_bodies import MAX_ENTRIES, EntryInvalid
from grainctl.requests import InvalidRequest, trial_request
from grainctl.rigstate import RigState
from grainctl.store import StoreError, TrialNotFound
from grainctl.store.frames import FileOps, write_atomic

if TYPE_CHECKING:
    from grainctl.daemon import Daemon
    from grainctl.events import Event, Subscription

logger = logging.getLogger(__name__)

QUEUE_FILE = "queue.json"
FORMAT_VERSION = 1
DONE_KEPT = 100  # finished entries kept, the newest
_POLL_S = 0.5  # the runner looks at the rig at least this often (events wake it sooner)
_HOLDING = (RigState.FAULT, RigState.ESTOPPED)


class QueueFileError(GrainctlError):
    """``queue.json`` cannot be read; the daemon does not start over it."""


@dataclass
class QueueEntry:
    """One queued trial. ``status``: ``pending``, ``running``, then the trial's end status
    (``completed``, ``aborted``, ``fault``, ``estopped``, ``interrupted``) or ``refused``.
    Times are Unix seconds."""

    id: int
    request: dict[str, Any]
    status: str = "pending"
    trial_id: int | None = None
    reason: str | None = None
    queued_at: float = 0.0
    started_at: float | None = None
    ended_at: float | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> QueueEntry:
        return cls(
            id=int(doc["id"]),
            request=dict(doc["request"]),
            status=str(doc["status"]),
            trial_id=None if doc.get("trial_id") is None else int(doc["trial_id"]),
            reason=doc.get("reason"),
            queued_at=float(doc.get("queued_at", 0.0)),
            started_at=doc.get("started_at"),
            ended_at=doc.get("ended_at"),
        )


class TrialQueue:
    """The queue's contents and their file; every method runs on the event loop except
    :meth:`write`, which takes the document :meth:`to_doc` made."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.entries: list[QueueEntry] = []  # running (first) and pending, in order
        self.done: list[QueueEntry] = []  # finished, oldest first
        self.next_id = 1
        self.paused = False
        self.pause_reason = ""
        self.held = ""  # why a fault or e-stop holds the queue until a reset or resume

    @classmethod
    def load(cls, path: Path) -> TrialQueue:
        queue = cls(path)
        if not path.exists():
            return queue
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if doc.get("version") != FORMAT_VERSION:
                raise ValueError(f"format version {doc.get('version')!r}, not {FORMAT_VERSION}")
            queue.entries = [QueueEntry.from_json(e) for e in doc["entries"]]
            queue.done = [QueueEntry.from_json(e) for e in doc["done"]]
            queue.next_id = int(doc["next_id"])
            queue.paused = bool(doc["paused"])
            queue.pause_reason = str(doc.get("pause_reason", ""))
            queue.held = str(doc.get("held", ""))
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise QueueFileError(
                f"{path}: cannot read the trial queue ({err}); fix or move it away"
            ) from None
        return queue

    def to_doc(self) -> bytes:
        doc = {
            "version": FORMAT_VERSION,
            "next_id": self.next_id,
            "paused": self.paused,
            "pause_reason": self.pause_reason,
            "held": self.held,
            "entries": [e.to_json() for e in self.entries],
            "done": [e.to_json() for e in self.done],
        }
        return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()

    def write(self, data: bytes) -> None:
        write_atomic(self.path, data, FileOps())

    # --- changes (on the event loop; the caller saves) ------------------------------

    def add(self, bodies: Sequence[Mapping[str, Any]]) -> list[QueueEntry]:
        pending = sum(e.status == "pending" for e in self.entries)
        if pending + len(bodies) > MAX_ENTRIES:
            raise Conflict(
                f"the queue holds {pending} pending entries; {len(bodies)} more would pass "
                f"the limit of {MAX_ENTRIES}"
            )
        now = time.time()
        added = []
        for body in bodies:
            added.append(QueueEntry(id=self.next_id, request=dict(body), queued_at=now))
            self.next_id += 1
        self.entries.extend(added)
        return added

    def get(self, entry_id: int) -> QueueEntry:
        for e in self.entries:
            if e.id == entry_id:
                return e
        for e in self.done:
            if e.id == entry_id:
                return e
        raise NotFound(f"queue entry {entry_id} not found")

    def remove(self, entry_id: int) -> QueueEntry:
        entry = self.get(entry_id)
        if entry.status == "running":
            what = f"trial {entry.trial_id}" if entry.trial_id is not None else "its trial"
            raise Conflict(f"queue entry {entry_id} is running {what}; abort the trial instead")
        if entry.status != "pending":
            raise Conflict(f"queue entry {entry_id} has ended ({entry.status})")
        self.entries.remove(entry)
        return entry

    def pending(self) -> list[QueueEntry]:
        return [e for e in self.entries if e.status == "pending"]

    def move(self, entry_id: int, position: int) -> QueueEntry:
        """Move a pending entry to ``position`` (0: the next to run) among the pending."""
        entry = self.get(entry_id)
        if entry.status != "pending":
            raise Conflict(f"queue entry {entry_id} is {entry.status}; only pending ones move")
        pending = self.pending()
        if not 0 <= position < len(pending):
            raise EntryInvalid(
                ("position",), f"position must be within 0-{len(pending) - 1} (pending entries)"
            )
        pending.remove(entry)
        pending.insert(position, entry)
        self.entries = [e for e in self.entries if e.status != "pending"] + pending
        return entry

    def finish(self, entry: QueueEntry, status: str, reason: str | None) -> None:
        entry.status, entry.reason, entry.ended_at = status, reason, time.time()
        if entry in self.entries:
            self.entries.remove(entry)
        self.done.append(entry)
        del self.done[:-DONE_KEPT]


class QueueRunner:
    """Runs the daemon's queue (see the module's doc); the daemon calls :meth:`open` once
    its store is open, :meth:`start` once its rig is, and :meth:`stop` first thing at
    shutdown."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.queue = TrialQueue(daemon.data_dir / QUEUE_FILE)
        self.current: QueueEntry | None = None
        self._trial_task: asyncio.Task[None] | None = None
        self._last_state = ""
        # a hold read from the file: the rig was reset by its restart, only resume lifts it
        self._held_before_start = False
        self._save_lock = asyncio.Lock()
        self._task: asyncio.Task[None] | None = None

    # --- life cycle -------------------------------------------------------------------

    async def open(self) -> None:
        """Read the queue's file (:class:`QueueFileError` when it cannot be) and settle
        the entries a dead process left running; once the store is open."""
        self.queue = await asyncio.to_thread(TrialQueue.load, self.queue.path)
        self._held_before_start = bool(self.queue.held)
        if await asyncio.to_thread(self._recover):
            await self.save()

    def start(self) -> None:
        """Start entries from now on (once the rig is open)."""
        self._task = asyncio.get_running_loop().create_task(self._run(), name="queue")

    async def stop(self) -> None:
        """Stop starting entries. An entry whose trial is under way stays ``running`` in
        the file: the daemon's shutdown ends the trial, and the next start records it."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None

    def _recover(self) -> bool:
        """Entries a dead process left ``running`` take their trial's recorded end (in a
        worker thread: it reads the store). Whether anything changed."""
        store = self.daemon.store
        assert store is not None
        changed = False
        for entry in [e for e in self.queue.entries if e.status == "running"]:
            changed = True
            if entry.trial_id is None:
                entry.trial_id = self._recovered_trial(entry)
            if entry.trial_id is None:
                self.queue.finish(
                    entry, "interrupted", "the daemon stopped before the trial was recorded"
                )
                continue
            try:
                record = store.get_trial(entry.trial_id)
            except TrialNotFound:
                self.queue.finish(entry, "interrupted", f"trial {entry.trial_id} is not stored")
                continue
            status = str(record.status) if record.status.terminal else "interrupted"
            self.queue.finish(entry, status, record.reason)
            logger.warning("queue entry %d: trial %d %s", entry.id, entry.trial_id, status)
        return changed

    def _recovered_trial(self, entry: QueueEntry) -> int | None:
        """The first trial stored after the entry was started: the entry's, recorded
        before its id was saved (the store marked it interrupted at this start, or the
        shutdown that stopped the queue recorded its end)."""
        store = self.daemon.store
        assert store is not None and entry.started_at is not None
        for record in reversed(store.list_trials(limit=10)):
            if record.created_at >= entry.started_at:
                return record.id
        return None

    async def save(self) -> None:
        """Write the queue as it is now (changes are answered after this returns)."""
        async with self._save_lock:
            data = self.queue.to_doc()
            try:
                await asyncio.to_thread(self.queue.write, data)
            except StoreError as err:
                logger.error("the trial queue could not be saved: %s", err)
                raise Unavailable(f"the trial queue could not be saved: {err}") from None

    def _changed(self) -> None:
        self.daemon.events.publish("queue", self.summary())

    # --- commands (the API's) ---------------------------------------------------------

    async def add(self, bodies: Sequence[Mapping[str, Any]]) -> list[QueueEntry]:
        added = self.queue.add(bodies)
        await self.save()
        self._changed()
        return added

    async def remove(self, entry_id: int) -> QueueEntry:
        entry = self.queue.remove(entry_id)
        await self.save()
        self._changed()
        return entry

    async def move(self, entry_id: int, position: int) -> QueueEntry:
        entry = self.queue.move(entry_id, position)
        await self.save()
        self._changed()
        return entry

    async def pause(self, reason: str = "paused by the operator") -> None:
        self.queue.paused, self.queue.pause_reason = True, reason
        await self.save()
        self._changed()

    async def resume(self) -> None:
        """Lift a pause, and the hold of a queued trial's fault or e-stop (the rig's own
        latched state still holds the queue until the reset)."""
        self.queue.paused, self.queue.pause_reason = False, ""
        self.queue.held = ""
        await self.save()
        self._changed()

    # --- what it shows ----------------------------------------------------------------

    def state(self) -> tuple[str, str]:
        """``running`` (a queued trial is under way), ``paused`` (until resume),
        ``held`` (a fault or e-stop: until reset), ``waiting`` (entries wait for the rig:
        another trial runs, say) or ``empty``; and why."""
        daemon = self.daemon
        if self.current is not None:
            return "running", ""
        if self.queue.paused:
            return "paused", self.queue.pause_reason
        if not self.queue.pending():
            return "empty", ""
        if self.queue.held:
            if self._held_before_start:
                return "held", f"{self.queue.held} (before a restart); resume to go on"
            return "held", f"{self.queue.held}; POST /api/reset to go on"
        if daemon.state in _HOLDING:
            return "held", f"the rig is {daemon.state}; POST /api/reset to go on"
        if daemon.trial is not None or daemon.state is not RigState.IDLE:
            return "waiting", f"the rig is {daemon.state}"
        return "waiting", ""

    def summary(self) -> dict[str, Any]:
        state, reason = self.state()
        current = self.current
        return {
            "state": state,
            "reason": reason,
            "paused": self.queue.paused,
            "pending": len(self.queue.pending()),
            "current": None if current is None else current.id,
            "trial_id": None if current is None else current.trial_id,
        }

    def to_json(self, done: int = 20) -> dict[str, Any]:
        return {
            **self.summary(),
            "entries": [e.to_json() for e in self.queue.entries],
            "done": [e.to_json() for e in self.queue.done[-done:]][::-1] if done else [],
        }

    # --- the runner -------------------------------------------------------------------

    async def _run(self) -> None:
        async with self.daemon.events.subscribe() as sub:
            self._last_state = str(self.daemon.state)
            while True:
                try:
                    await self._step(sub)
                except asyncio.CancelledError:
                    raise
                except Exception:
                    logger.exception("trial queue")
                    await asyncio.sleep(1.0)

    async def _step(self, sub: Subscription) -> None:
        changed = False
        while (event := await sub.get(timeout=0)) is not None:
            changed = self._see(event) or changed
        daemon, queue = self.daemon, self.queue
        if daemon.state in _HOLDING and queue.pending() and not queue.held:
            queue.held = f"the rig is {daemon.state}: {daemon.reason or 'no reason given'}"
            logger.warning("trial queue held: %s", queue.held)
            changed = True
        if changed:
            await self.save()
            self._changed()
        if self.current is not None:
            task = self._trial_task
            if task is None or task.done():
                await self._finish_current()
                return
        elif self._startable():
            await self._start(self.queue.pending()[0])
            return
        event = await sub.get(timeout=_POLL_S)
        if event is not None and self._see(event):
            await self.save()
            self._changed()

    def _see(self, event: Event) -> bool:
        """Follow the daemon's state changes: leaving fault or estopped for idle is a
        reset, which lifts the hold. Whether it did."""
        if event.kind != "state":
            return False
        state = str(event.data.get("state"))
        last, self._last_state = self._last_state, state
        queue = self.queue
        if state == RigState.IDLE and last in _HOLDING and queue.held:
            logger.info("trial queue: reset seen, going on")
            queue.held, self._held_before_start = "", False
            return True
        return False

    def _startable(self) -> bool:
        daemon = self.daemon
        return (
            not self.queue.paused
            and not self.queue.held
            and bool(self.queue.pending())
            and daemon.trial is None
            and daemon.state is RigState.IDLE
        )

    async def _start(self, entry: QueueEntry) -> None:
        daemon = self.daemon
        try:
            request = trial_request(entry.request)
        except (ValidationError, ValueError, TypeError) as err:
            # queued before this grainctl's rules changed, say
            self.queue.finish(entry, "refused", str(err))
            await self.save()
            self._changed()
            return
        entry.status, entry.started_at = "running", time.time()
        self.current = entry
        await self.save()
        self._changed()
        try:
            trial_id = await daemon.start_trial(request)
        except InvalidRequest as err:
            self.current = None
            self.queue.finish(entry, "refused", f"{err.field}: {err}")
            await self.save()
            self._changed()
            return
        except GrainctlError as err:
            self.current = None
            entry.status, entry.started_at = "pending", None
            if not isinstance(err, Conflict) or (
                daemon.trial is None and daemon.state is RigState.IDLE
            ):
                # not a trial or state in the way: it would fail again (no calibration,
                # a missing model); the operator resumes once it is fixed
                self.queue.paused = True
                self.queue.pause_reason = f"entry {entry.id} could not start: {err}"
                logger.error("trial queue paused: %s", self.queue.pause_reason)
            await self.save()
            self._changed()
            return
        entry.trial_id = trial_id
        live = daemon.trial
        self._trial_task = live.task if live is not None and live.id == trial_id else None
        logger.info("queue entry %d: trial %d started", entry.id, trial_id)
        await self.save()
        self._changed()

    async def _finish_current(self) -> None:
        entry = self.current
        assert entry is not None and entry.trial_id is not None
        store = self.daemon.store
        assert store is not None
        try:
            record = await asyncio.to_thread(store.get_trial, entry.trial_id)
            status, reason = str(record.status), record.reason
        except StoreError as err:
            status, reason = "interrupted", f"its end could not be read: {err}"
        if status not in ("completed", "aborted", "fault", "estopped", "interrupted"):
            status = "interrupted"  # the daemon's own settling failed (logged there)
        if status in ("fault", "estopped"):
            self.queue.held = f"trial {entry.trial_id} ended {status}"
            logger.warning("trial queue held: %s", self.queue.held)
        self.current, self._trial_task = None, None
        self.queue.finish(entry, status, reason)
        await self.save()
        self._changed()
        if not self.queue.entries:
            self.daemon.notifier.send(
                "queue.finished", {"done": [e.to_json() for e in self.queue.done[-10:]]}
            )
