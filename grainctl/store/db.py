"""The durable trial store: SQLite (WAL) for trials and steps, 16-bit PNG frames beside it.

Layout of the store's folder::

    trials.sqlite (+ -wal, -shm)   trials and steps, ``PRAGMA user_version`` = schema
    frames/<trial id>/<step>.png   raw depth of each step, uint16 mm
    store.lock                     held (flock) by the one process that writes

Durability: every write is one short transaction committed with ``synchronous=FULL``
(the WAL is fsynced at each commit). ``add_step`` writes and fsyncs the frame file
before the step row is committed, inside the same transaction, so a committed row
never points at a missing frame; a crash between the two leaves an orphan frame that
:meth:`TrialStore.check_integrity` reports (it is never deleted). At open, trials left
``pending``, ``running`` or ``awaiting_reset`` by a dead process become ``interrupted``.

Threads: one writer connection, serialised by a lock, so writes may come from the
daemon's event loop (each is a few ms: PNG encode, two fsyncs, one commit) or from a
worker thread (``asyncio.to_thread``). Reads use one read-only connection per thread;
under WAL they never wait for the writer and each read sees one committed snapshot.
Only one process may open a store for writing (``StoreLocked`` otherwise); any number
may open it with ``readonly=True`` (no recovery, no writes).
"""

from __future__ import annotations

import errno
import fcntl
import logging
import math
import os
import sqlite3
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from grainctl.store import integrity
from grainctl.store.connections import Connections
from grainctl.store.errors import (
    IllegalTransition,
    StoreError,
    StoreLocked,
    StoreReadOnly,
    TrialNotFound,
    from_os_error,
    from_sqlite_error,
)
from grainctl.store.filters import TrialFilter
from grainctl.store.frames import (
    DepthLike,
    FileOps,
    encode_png,
    ensure_dir,
    read_frame,
    sha256,
    to_mm,
    write_atomic,
)
from grainctl.store.integrity import IntegrityReport
from grainctl.store.records import (
    TERMINAL,
    StepRecord,
    TrialKind,
    TrialRecord,
    TrialStatus,
    allowed,
)
from grainctl.store.schema import (
    DB_NAME,
    FRAMES_DIR,
    LOCK_NAME,
    PROVENANCE_COLS,
    SCHEMA_VERSION,
    STEP_COLS,
    TRIAL_COLS,
    TRIAL_COLS_OLD,
    add_provenance_columns,
    checked_obstacles,
    create_schema,
    dumps,
    mark_interrupted,
    provenance_columns,
    step_from_row,
    trial_from_row,
    where_clause,
)

logger = logging.getLogger(__name__)

Fault = Literal["full", "readonly"]


class TrialStore:
    """The trial store in folder ``root`` (created when absent, unless ``readonly``).

    ``file_ops`` is the filesystem layer frames are written through (tests pass one
    that fails on demand; :meth:`inject_fault` drives the default one).
    """

    def __init__(
        self, root: Path | str, *, readonly: bool = False, file_ops: FileOps | None = None
    ) -> None:
        self.root = Path(root)
        self.readonly = readonly
        self._ops = file_ops or FileOps()
        self._db = Connections(self.root, self.db_path)
        self._lock_fd: int | None = None
        self._trial_cols = TRIAL_COLS
        self.recovered: tuple[int, ...] = ()
        # (kind, method) -> the provenance of a new trial created without one (a
        # command's own store sets it: what runs its trials); runs in create_trial's thread
        self.provenance_of: Callable[[str, str], Mapping[str, str | None]] | None = None
        # trial id -> the (status, reason) an outside stop gives it (a daemon's abort,
        # e-stop or shutdown), or None: a terminal set_status of that trial records it
        # instead of the end asked for, whatever the trial's code records then; runs in
        # set_status's thread
        self.end_override: Callable[[int], tuple[str, str] | None] | None = None
        # a trial's row as committed by create_trial or set_status; runs in the writing
        # thread, after the commit (a daemon publishes its live trial's changes)
        self.on_commit: Callable[[TrialRecord], None] | None = None
        try:
            if readonly:
                if not self.db_path.is_file():
                    raise StoreError(f"{self.db_path}: no trial store here")
                self._check_schema(self._db.reader())
                if not provenance_columns(self._db.reader()):
                    self._trial_cols = TRIAL_COLS_OLD
            else:
                self._open_writer()
        except BaseException:
            self.close()
            raise

    @property
    def db_path(self) -> Path:
        return self.root / DB_NAME

    @property
    def frames_dir(self) -> Path:
        return self.root / FRAMES_DIR

    @property
    def version(self) -> int:
        """Committed write transactions so far: equal versions, equal contents (a
        reader's cache key; this process is the store's only writer)."""
        return self._db.version

    def __repr__(self) -> str:
        mode = "readonly" if self.readonly else "writer"
        return f"TrialStore({str(self.root)!r}, {mode}{', closed' if self._db.closed else ''})"

    def __enter__(self) -> TrialStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ open / close

    def _open_writer(self) -> None:
        ensure_dir(self.root, self._ops)
        ensure_dir(self.frames_dir, self._ops)
        lock_path = self.root / LOCK_NAME
        try:
            self._lock_fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise from_os_error(err, f"opening {lock_path}") from None
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreLocked(
                f"{self.root}: trial store is open for writing by another process"
            ) from None
        created = not self.db_path.exists()
        self._db.open_writer()
        if created:
            try:
                self._ops.fsync_dir(self.root)
            except OSError as err:
                raise from_os_error(err, f"syncing folder {self.root}") from None
        with self._db.tx("creating the schema") as c:
            version = create_schema(c, self.db_path)
        if version == 0:
            logger.info("%s: new trial store (schema %d)", self.root, SCHEMA_VERSION)
        with self._db.tx("adding the provenance columns") as c:
            added = add_provenance_columns(c)
        if added and version != 0:
            logger.info("%s: trials gained the columns %s", self.root, ", ".join(added))
        self.recovered = self._recover()

    def _check_schema(self, conn: sqlite3.Connection) -> None:
        try:
            version = int(conn.execute("PRAGMA user_version").fetchone()[0])
        except sqlite3.Error as err:
            raise from_sqlite_error(err, f"opening {self.db_path}") from None
        if version != SCHEMA_VERSION:
            raise StoreError(
                f"{self.db_path}: schema version {version}, this grainctl reads {SCHEMA_VERSION}"
            )

    def _recover(self) -> tuple[int, ...]:
        with self._db.tx("marking unfinished trials interrupted") as c:
            rows = mark_interrupted(c)
        for trial_id, status in rows:
            logger.warning("trial %d was left %s: now interrupted", trial_id, status)
        return tuple(trial_id for trial_id, _ in rows)

    def close(self) -> None:
        """Close every connection and release the write lock. Safe to call twice."""
        if self._db.closed:
            return
        self._db.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    # ------------------------------------------------------------------ writes

    def create_trial(
        self,
        kind: str,
        method: str,
        *,
        task: str | None = None,
        config: Mapping[str, Any] | None = None,
        targets: Any = None,
        seed: int | None = None,
        status: str = TrialStatus.RUNNING,
        provenance: Mapping[str, str | None] | None = None,
    ) -> TrialRecord:
        """Record a new trial as ``running`` (or ``pending``), committed before returning:
        call this before any motion. ``provenance`` gives what runs it (any of
        :data:`PROVENANCE_COLS`, text)."""
        try:
            kind_v = TrialKind(kind)
        except ValueError:
            raise ValueError(f"kind must be one of {[str(k) for k in TrialKind]}") from None
        st = TrialStatus(status)
        if st not in (TrialStatus.PENDING, TrialStatus.RUNNING):
            raise ValueError("status of a new trial must be pending or running")
        if not method:
            raise ValueError("method must not be empty")
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise ValueError("seed must be an integer or None")
        if provenance is None and self.provenance_of is not None:
            provenance = self.provenance_of(str(kind_v), str(method))
        prov = dict(provenance or {})
        unknown = sorted(set(prov) - set(PROVENANCE_COLS))
        if unknown:
            raise ValueError(f"provenance: unknown keys {unknown}")
        if not all(v is None or isinstance(v, str) for v in prov.values()):
            raise ValueError("provenance: values must be text or None")
        now = time.time()
        values = (
            str(kind_v),
            str(method),
            task,
            dumps(dict(config or {})),
            dumps(targets if targets is not None else []),
            None if seed is None else int(seed),
            str(st),
            now,
            now if st is TrialStatus.RUNNING else None,
            *(prov.get(c) for c in PROVENANCE_COLS),
        )
        with self._db.tx("recording a new trial") as c:
            cur = c.execute(
                "INSERT INTO trials (kind, method, task, config, targets, seed, status, "
                f"created_at, started_at, {', '.join(PROVENANCE_COLS)}) "
                f"VALUES ({', '.join('?' * len(values))})",
                values,
            )
            trial_id = int(cur.lastrowid or 0)
            record = self._get_trial(c, trial_id)
        logger.info("trial %d recorded (%s, %s, %s)", trial_id, kind_v, method, st)
        if self.on_commit is not None:
            self.on_commit(record)
        return record

    def set_status(
        self,
        trial_id: int,
        status: str,
        *,
        success: bool | None = None,
        reason: str | None = None,
    ) -> TrialRecord:
        """Move a trial along its life cycle; ``success`` is required for ``completed`` and
        refused otherwise. Terminal statuses are final (:class:`IllegalTransition`); a
        terminal one gives way to :attr:`end_override`'s."""
        new = TrialStatus(status)
        override = self.end_override(trial_id) if new.terminal and self.end_override else None
        if override is not None:
            new, reason, success = TrialStatus(override[0]), override[1], None
        if new is TrialStatus.COMPLETED and not isinstance(success, bool):
            raise ValueError("success must be True or False when a trial is completed")
        if new is not TrialStatus.COMPLETED and success is not None:
            raise ValueError("success is only given when a trial is completed")
        now = time.time()
        with self._db.tx(f"setting trial {trial_id} {new}") as c:
            row = c.execute(
                "SELECT status, started_at FROM trials WHERE id = ?", (trial_id,)
            ).fetchone()
            if row is None:
                raise TrialNotFound(f"trial {trial_id} not found")
            old = TrialStatus(row[0])
            if not allowed(old, new):
                final = " (terminal)" if old in TERMINAL else ""
                raise IllegalTransition(f"trial {trial_id} is {old}{final}; it cannot become {new}")
            c.execute(
                "UPDATE trials SET status = ?, success = ?, reason = COALESCE(?, reason), "
                "started_at = COALESCE(started_at, ?), ended_at = ? WHERE id = ?",
                (
                    str(new),
                    None if success is None else int(success),
                    reason,
                    now if new is TrialStatus.RUNNING else None,
                    now if new in TERMINAL else None,
                    trial_id,
                ),
            )
            record = self._get_trial(c, trial_id)
        logger.info("trial %d: %s -> %s", trial_id, old, new)
        if self.on_commit is not None:
            self.on_commit(record)
        return record

    def add_step(
        self,
        trial_id: int,
        frame: DepthLike | np.ndarray | None,
        *,
        action_index: int | None,
        action_pos_mm: tuple[float, float] | None = None,
        obstacles_before: Sequence[Any] = (),
        obstacles_after: Sequence[Any] = (),
        predictions: Any = None,
        ground_truth: Any = None,
        started_at: float | None = None,
        ended_at: float | None = None,
        depth_scale_m: float | None = None,
    ) -> StepRecord:
        """Record the next step of a running trial; durable when it returns.

        ``frame`` is the depth observed before the action: a camera frame (converted to mm
        with its own depth scale), an ``(H, W)`` array in units of ``depth_scale_m``
        (default mm), or None when there is no frame. ``action_index`` is None for an
        observation without excavation. Obstacles are ``ObstaclePos`` or
        ``{id, x_cm, y_cm}``. The step index is the trial's next one (0, 1, ...).
        If this raises, nothing of the step was committed and it can be retried.
        """
        if action_index is not None and (
            not isinstance(action_index, (int, np.integer)) or action_index < 0
        ):
            raise ValueError("action_index must be an integer >= 0 or None")
        pos: tuple[float, float] | None = None
        if action_pos_mm is not None:
            pos = (float(action_pos_mm[0]), float(action_pos_mm[1]))
            if not all(math.isfinite(v) for v in pos):
                raise ValueError("action_pos_mm must be finite")
        before = dumps(checked_obstacles(obstacles_before))
        after = dumps(checked_obstacles(obstacles_after))
        preds = dumps(predictions)
        truth = dumps(ground_truth)
        png = encode_png(to_mm(frame, depth_scale_m)) if frame is not None else None
        now = time.time()
        with self._db.tx(f"recording a step of trial {trial_id}") as c:
            row = c.execute("SELECT status FROM trials WHERE id = ?", (trial_id,)).fetchone()
            if row is None:
                raise TrialNotFound(f"trial {trial_id} not found")
            if row[0] != TrialStatus.RUNNING:
                raise IllegalTransition(f"trial {trial_id} is {row[0]}; steps need running")
            index = int(
                c.execute(
                    "SELECT COALESCE(MAX(idx) + 1, 0) FROM steps WHERE trial_id = ?", (trial_id,)
                ).fetchone()[0]
            )
            rel: str | None = None
            digest: str | None = None
            if png is not None:
                rel = f"{FRAMES_DIR}/{trial_id}/{index}.png"
                path = self.root / rel
                ensure_dir(path.parent, self._ops)
                write_atomic(path, png, self._ops)
                digest = sha256(png)
            c.execute(
                f"INSERT INTO steps ({STEP_COLS}) VALUES "
                "(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    trial_id,
                    index,
                    started_at,
                    ended_at,
                    now,
                    None if action_index is None else int(action_index),
                    None if pos is None else pos[0],
                    None if pos is None else pos[1],
                    before,
                    after,
                    preds,
                    rel,
                    digest,
                    truth,
                ),
            )
            record = self._get_step(c, trial_id, index)
        logger.debug("trial %d step %d recorded", trial_id, index)
        return record

    def inject_fault(self, fault: Fault | None) -> None:
        """Test hook: make the disk under the store ``"full"`` (frame writes fail with
        ENOSPC, the database cannot grow) or ``"readonly"`` (every write fails), or clear
        it (None). Status updates still fit on a full disk, as they rewrite existing pages."""
        if fault not in (None, "full", "readonly"):
            raise ValueError("fault must be 'full', 'readonly' or None")
        with self._db.wlock:
            self._db.check_open()
            conn = self._db.writer
            if conn is None:
                raise StoreReadOnly(f"{self.root}: trial store opened read-only")
            self._ops.inject({"full": errno.ENOSPC, "readonly": errno.EROFS, None: None}[fault])
            pages = self._db.default_max_pages
            if fault == "full":
                pages = int(conn.execute("PRAGMA page_count").fetchone()[0])
            conn.execute(f"PRAGMA max_page_count={pages}")
            conn.execute(f"PRAGMA query_only={'ON' if fault == 'readonly' else 'OFF'}")
        logger.warning("store fault injected: %s", fault)

    # ------------------------------------------------------------------ reads

    def _get_trial(self, conn: sqlite3.Connection, trial_id: int) -> TrialRecord:
        row = conn.execute(
            f"SELECT {self._trial_cols} FROM trials WHERE id = ?", (trial_id,)
        ).fetchone()
        if row is None:
            raise TrialNotFound(f"trial {trial_id} not found")
        return trial_from_row(row)

    def _get_step(self, conn: sqlite3.Connection, trial_id: int, index: int) -> StepRecord:
        row = conn.execute(
            f"SELECT {STEP_COLS} FROM steps WHERE trial_id = ? AND idx = ?", (trial_id, index)
        ).fetchone()
        if row is None:
            raise StoreError(f"trial {trial_id} has no step {index}")
        return step_from_row(row)

    def get_trial(self, trial_id: int) -> TrialRecord:
        with self._db.snapshot(f"reading trial {trial_id}") as c:
            return self._get_trial(c, trial_id)

    def list_trials(
        self,
        offset: int = 0,
        limit: int = 50,
        status: str | None = None,
        *,
        filters: TrialFilter | None = None,
    ) -> list[TrialRecord]:
        """Trials newest first, ``limit`` of them from ``offset``, optionally of one status
        and those ``filters`` select."""
        if offset < 0:
            raise ValueError("offset must be >= 0")
        if limit < 0:
            raise ValueError("limit must be >= 0")
        where, args = where_clause(status, filters)
        with self._db.snapshot("listing trials") as c:
            rows = c.execute(
                f"SELECT {self._trial_cols} FROM trials {where} ORDER BY id DESC LIMIT ? OFFSET ?",
                (*args, limit, offset),
            ).fetchall()
        return [trial_from_row(r) for r in rows]

    def last_steps(self, trial_ids: Sequence[int]) -> dict[int, StepRecord]:
        """The last committed step of each trial that has one."""
        ids = [int(i) for i in trial_ids]
        if not ids:
            return {}
        marks = ",".join("?" * len(ids))
        with self._db.snapshot("reading last steps") as c:
            rows = c.execute(
                f"SELECT {STEP_COLS} FROM steps WHERE (trial_id, idx) IN "
                f"(SELECT trial_id, MAX(idx) FROM steps WHERE trial_id IN ({marks}) "
                "GROUP BY trial_id)",
                ids,
            ).fetchall()
        return {int(r[0]): step_from_row(r) for r in rows}

    def excavations(self, trial_ids: Sequence[int]) -> dict[int, int]:
        """Steps with an action (excavations; the final observation is none) per trial."""
        ids = [int(i) for i in trial_ids]
        if not ids:
            return {}
        marks = ",".join("?" * len(ids))
        with self._db.snapshot("counting excavations") as c:
            rows = c.execute(
                f"SELECT trial_id, COUNT(*) FROM steps WHERE action_index IS NOT NULL "
                f"AND trial_id IN ({marks}) GROUP BY trial_id",
                ids,
            ).fetchall()
        counts = dict.fromkeys(ids, 0)
        counts.update({int(t): int(n) for t, n in rows})
        return counts

    def count_trials(self, status: str | None = None, *, filters: TrialFilter | None = None) -> int:
        where, args = where_clause(status, filters)
        with self._db.snapshot("counting trials") as c:
            return int(c.execute(f"SELECT COUNT(*) FROM trials {where}", args).fetchone()[0])

    def steps(self, trial_id: int) -> list[StepRecord]:
        """Every committed step of a trial, by index."""
        with self._db.snapshot(f"reading the steps of trial {trial_id}") as c:
            self._get_trial(c, trial_id)
            rows = c.execute(
                f"SELECT {STEP_COLS} FROM steps WHERE trial_id = ? ORDER BY idx", (trial_id,)
            ).fetchall()
        return [step_from_row(r) for r in rows]

    def step(self, trial_id: int, index: int) -> StepRecord:
        with self._db.snapshot(f"reading trial {trial_id} step {index}") as c:
            return self._get_step(c, trial_id, index)

    def frame_file(self, step: StepRecord) -> Path:
        if step.frame_path is None:
            raise StoreError(f"trial {step.trial_id} step {step.index} has no frame")
        path = (self.root / step.frame_path).resolve()
        if not path.is_relative_to(self.root.resolve()):
            raise StoreError(f"trial {step.trial_id} step {step.index}: frame path outside store")
        return path

    def load_frame(self, step: StepRecord) -> np.ndarray:
        """The step's raw depth, ``(H, W)`` uint16 mm (0 = no depth), checksum verified."""
        return read_frame(self.frame_file(step), step.frame_sha256)

    def check_integrity(self, decode: bool = True) -> IntegrityReport:
        """Check the database and every committed step's frame (present, and with
        ``decode``, matching its checksum and decoding); list orphan and partial files.
        Reports only: nothing is repaired or deleted."""
        self._db.check_open()
        return integrity.check(
            self.root, self.frames_dir, lambda: self._db.snapshot("checking integrity"), decode
        )
