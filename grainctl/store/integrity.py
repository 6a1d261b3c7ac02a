"""The trial store's integrity check: the database's own checks, every committed step's
frame (present, and matching its checksum), and the files no committed step names.
Reports only: nothing is repaired or deleted."""

from __future__ import annotations

import logging
import os
import sqlite3
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path

from grainctl.store.errors import StoreError
from grainctl.store.frames import TEMP_SUFFIX, read_frame

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class IntegrityReport:
    """Result of :meth:`grainctl.store.db.TrialStore.check_integrity`.

    ``problems`` are damage (database errors, committed steps whose frame is missing,
    unreadable or altered); ``warnings`` are leftovers of interrupted writes (orphan
    frames with no committed step, temp files), which lose nothing. ``ok`` means no
    problems."""

    root: str
    n_trials: int
    n_steps: int
    n_frames_checked: int
    sqlite: tuple[str, ...] = field(default_factory=tuple)
    missing_frames: tuple[str, ...] = field(default_factory=tuple)
    bad_frames: tuple[str, ...] = field(default_factory=tuple)
    orphan_frames: tuple[str, ...] = field(default_factory=tuple)
    partial_files: tuple[str, ...] = field(default_factory=tuple)

    @property
    def problems(self) -> tuple[str, ...]:
        return (
            tuple(f"database: {m}" for m in self.sqlite)
            + tuple(f"missing frame: {m}" for m in self.missing_frames)
            + tuple(f"bad frame: {m}" for m in self.bad_frames)
        )

    @property
    def warnings(self) -> tuple[str, ...]:
        return tuple(f"orphan frame (no committed step): {p}" for p in self.orphan_frames) + tuple(
            f"partial file of an interrupted write: {p}" for p in self.partial_files
        )

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass(frozen=True)
class _Database:
    """What the check reads from one snapshot of the database."""

    sqlite: list[str]  # integrity_check's and foreign_key_check's findings
    n_trials: int
    steps: list[tuple[int, int, str | None, str | None]]  # (trial, idx, frame, sha256)


def _frame_files(root: Path, frames_dir: Path) -> tuple[set[str], list[str]]:
    """The frame files under ``frames_dir`` and the temp files of interrupted writes,
    as paths relative to ``root``."""
    frames: set[str] = set()
    partial: list[str] = []
    if frames_dir.is_dir():
        for dirpath, _dirs, files in os.walk(frames_dir):
            for name in files:
                rel = (Path(dirpath) / name).relative_to(root).as_posix()
                if name.endswith(TEMP_SUFFIX):
                    partial.append(rel)
                else:
                    frames.add(rel)
    return frames, partial


def _read_database(conn: sqlite3.Connection) -> _Database:
    """Inside one read transaction."""
    sqlite_msgs = [str(r[0]) for r in conn.execute("PRAGMA integrity_check").fetchall()]
    sqlite_msgs = [m for m in sqlite_msgs if m != "ok"]
    sqlite_msgs += [
        f"step of missing trial {r[2]} in table {r[0]}"
        for r in conn.execute("PRAGMA foreign_key_check").fetchall()
    ]
    n_trials = int(conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0])
    rows = conn.execute(
        "SELECT trial_id, idx, frame_path, frame_sha256 FROM steps ORDER BY trial_id, idx"
    ).fetchall()
    return _Database(sqlite_msgs, n_trials, [tuple(r) for r in rows])


def check(
    root: Path,
    frames_dir: Path,
    snapshot: Callable[[], AbstractContextManager[sqlite3.Connection]],
    decode: bool,
) -> IntegrityReport:
    """The report of the store in ``root``; ``snapshot`` opens a read transaction.
    With ``decode``, each frame is read and its checksum verified, else only its
    presence is checked."""
    frames, partial = _frame_files(root, frames_dir)
    with snapshot() as conn:
        db = _read_database(conn)
    missing: list[str] = []
    bad: list[str] = []
    referenced: set[str] = set()
    checked = 0
    for trial_id, idx, rel, digest in db.steps:
        if rel is None:
            continue
        referenced.add(rel)
        where = f"trial {trial_id} step {idx}: {rel}"
        path = root / rel
        if not path.is_file():
            missing.append(where)
            continue
        if decode:
            checked += 1
            try:
                read_frame(path, digest)
            except StoreError as err:
                bad.append(f"{where}: {err}")
    report = IntegrityReport(
        root=str(root),
        n_trials=db.n_trials,
        n_steps=len(db.steps),
        n_frames_checked=checked,
        sqlite=tuple(db.sqlite),
        missing_frames=tuple(missing),
        bad_frames=tuple(bad),
        orphan_frames=tuple(sorted(frames - referenced)),
        partial_files=tuple(sorted(partial)),
    )
    for line in report.problems:
        logger.error("%s: %s", root, line)
    for line in report.warnings:
        logger.warning("%s: %s", root, line)
    return report
