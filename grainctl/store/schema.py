"""The trial store's database: its schema, how rows map to records, and what changes
it at open (the schema created, columns added since, trials a dead process left live
marked ``interrupted``).

The functions that change the database run inside the caller's write transaction
(:class:`grainctl.store.db.TrialStore` opens them).
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from grainctl.store.errors import StoreError
from grainctl.store.filters import TrialFilter
from grainctl.store.records import (
    LIVE,
    ObstaclePos,
    StepRecord,
    TrialKind,
    TrialRecord,
    TrialStatus,
    jsonable,
)

SCHEMA_VERSION = 1
DB_NAME = "trials.sqlite"
FRAMES_DIR = "frames"
LOCK_NAME = "store.lock"

_STATUSES = ", ".join(f"'{s}'" for s in TrialStatus)
_KINDS = ", ".join(f"'{k}'" for k in TrialKind)
SCHEMA_SQL = f"""
CREATE TABLE trials (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL CHECK (kind IN ({_KINDS})),
    method TEXT NOT NULL,
    task TEXT,
    config TEXT NOT NULL,
    targets TEXT NOT NULL,
    seed INTEGER,
    status TEXT NOT NULL CHECK (status IN ({_STATUSES})),
    success INTEGER CHECK (success IN (0, 1)),
    reason TEXT,
    created_at REAL NOT NULL,
    started_at REAL,
    ended_at REAL,
    CHECK ((status = 'completed') = (success IS NOT NULL))
);
CREATE INDEX trials_by_status ON trials (status, id);
CREATE TABLE steps (
    trial_id INTEGER NOT NULL REFERENCES trials (id),
    idx INTEGER NOT NULL CHECK (idx >= 0),
    started_at REAL,
    ended_at REAL,
    recorded_at REAL NOT NULL,
    action_index INTEGER CHECK (action_index >= 0),
    action_x_mm REAL,
    action_y_mm REAL,
    obstacles_before TEXT NOT NULL,
    obstacles_after TEXT NOT NULL,
    predictions TEXT NOT NULL,
    frame_path TEXT UNIQUE,
    frame_sha256 TEXT,
    ground_truth TEXT NOT NULL,
    PRIMARY KEY (trial_id, idx)
);
"""

_BASE_COLS = (
    "id, kind, method, task, config, targets, seed, status, success, reason, created_at, "
    "started_at, ended_at, (SELECT COUNT(*) FROM steps WHERE steps.trial_id = trials.id)"
)
# Columns added to ``trials`` after schema 1, nullable (what ran each trial): added at
# open when missing, so older stores gain them (their trials read None) and an older
# grainctl, which names its columns, still reads newer stores.
PROVENANCE_COLS = (
    "checkpoint",
    "checkpoint_sha256",
    "settings_sha256",
    "config_sha256",
    "code_version",
)
TRIAL_COLS = _BASE_COLS + ", " + ", ".join(PROVENANCE_COLS)
# a read-only store opened before the columns were added
TRIAL_COLS_OLD = _BASE_COLS + ", " + ", ".join("NULL" for _ in PROVENANCE_COLS)
STEP_COLS = (
    "trial_id, idx, started_at, ended_at, recorded_at, action_index, action_x_mm, "
    "action_y_mm, obstacles_before, obstacles_after, predictions, frame_path, frame_sha256, "
    "ground_truth"
)


def dumps(value: Any) -> str:
    return json.dumps(jsonable(value), allow_nan=False, separators=(",", ":"))


def checked_obstacles(values: Sequence[Any]) -> list[ObstaclePos]:
    out = [ObstaclePos.coerce(v) for v in values]
    ids = [o.id for o in out]
    if len(set(ids)) != len(ids):
        raise ValueError(f"obstacle ids repeat: {ids}")
    return out


def trial_from_row(row: Sequence[Any]) -> TrialRecord:
    return TrialRecord(
        id=int(row[0]),
        kind=str(row[1]),
        method=str(row[2]),
        task=row[3],
        config=json.loads(row[4]),
        targets=json.loads(row[5]),
        seed=row[6],
        status=TrialStatus(row[7]),
        success=None if row[8] is None else bool(row[8]),
        reason=row[9],
        created_at=float(row[10]),
        started_at=row[11],
        ended_at=row[12],
        n_steps=int(row[13]),
        **dict(zip(PROVENANCE_COLS, row[14:19], strict=True)),
    )


def where_clause(status: str | None, filters: TrialFilter | None) -> tuple[str, tuple[Any, ...]]:
    """The ``WHERE`` clause of one status and a filter (both optional) over ``trials``."""
    where, args = filters.where() if filters is not None else ("", ())
    if status is None:
        return where, args
    term = "status = ?"
    where = f"{where} AND {term}" if where else f"WHERE {term}"
    return where, (*args, str(TrialStatus(status)))


def provenance_columns(conn: sqlite3.Connection) -> bool:
    """Whether ``trials`` has every column of :data:`PROVENANCE_COLS`."""
    have = {str(r[1]) for r in conn.execute("PRAGMA table_info(trials)").fetchall()}
    return set(PROVENANCE_COLS) <= have


def add_provenance_columns(conn: sqlite3.Connection) -> list[str]:
    """Add the missing :data:`PROVENANCE_COLS` to ``trials`` (inside the caller's
    transaction); the columns added."""
    have = {str(r[1]) for r in conn.execute("PRAGMA table_info(trials)").fetchall()}
    added = [c for c in PROVENANCE_COLS if c not in have]
    for column in added:
        conn.execute(f"ALTER TABLE trials ADD COLUMN {column} TEXT")
    return added


def step_from_row(row: Sequence[Any]) -> StepRecord:
    pos = None if row[6] is None or row[7] is None else (float(row[6]), float(row[7]))
    return StepRecord(
        trial_id=int(row[0]),
        index=int(row[1]),
        started_at=row[2],
        ended_at=row[3],
        recorded_at=float(row[4]),
        action_index=row[5],
        action_pos_mm=pos,
        obstacles_before=tuple(ObstaclePos.coerce(o) for o in json.loads(row[8])),
        obstacles_after=tuple(ObstaclePos.coerce(o) for o in json.loads(row[9])),
        predictions=json.loads(row[10]),
        frame_path=row[11],
        frame_sha256=row[12],
        ground_truth=json.loads(row[13]),
    )


def create_schema(conn: sqlite3.Connection, db_path: Path) -> int:
    """Create the tables in a new database (inside the caller's transaction); the schema
    version found (0: it was new). Another version than :data:`SCHEMA_VERSION` is a
    :class:`StoreError`."""
    version = int(conn.execute("PRAGMA user_version").fetchone()[0])
    if version == 0:
        for stmt in SCHEMA_SQL.split(";"):
            if stmt.strip():
                conn.execute(stmt)
        conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
    elif version != SCHEMA_VERSION:
        raise StoreError(
            f"{db_path}: schema version {version}, this grainctl reads {SCHEMA_VERSION}"
        )
    return version


def mark_interrupted(conn: sqlite3.Connection) -> list[tuple[int, str]]:
    """Mark the trials a dead process left live (``pending``, ``running``,
    ``awaiting_reset``) ``interrupted``, inside the caller's transaction; their ids and
    the statuses they were left in."""
    now = time.time()
    live = tuple(str(s) for s in LIVE)
    marks = ",".join("?" * len(live))
    rows = conn.execute(
        f"SELECT id, status FROM trials WHERE status IN ({marks}) ORDER BY id", live
    ).fetchall()
    for trial_id, status in rows:
        reason = (
            f"the process stopped while the trial was {status}; marked interrupted "
            f"when the store was next opened ({time.strftime('%Y-%m-%d %H:%M:%S')})"
        )
        conn.execute(
            "UPDATE trials SET status = ?, success = NULL, reason = ?, ended_at = ? WHERE id = ?",
            (str(TrialStatus.INTERRUPTED), reason, now, trial_id),
        )
    return [(int(i), str(s)) for i, s in rows]
