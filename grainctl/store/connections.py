"""The trial store's SQLite connections.

One writer connection, serialised by a lock, so writes may come from the daemon's
event loop or from a worker thread; each write is one ``BEGIN IMMEDIATE`` .. ``COMMIT``
transaction. Reads use one read-only connection per thread; under WAL they never wait
for the writer and each read transaction sees one committed snapshot.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from grainctl.store.errors import StoreError, StoreReadOnly, from_sqlite_error

logger = logging.getLogger(__name__)


class Connections:
    """The connections to the database ``db_path`` of the store in ``root`` (named in
    errors). :meth:`open_writer` once for a store that writes; readers open on first
    use in each thread."""

    def __init__(self, root: Path, db_path: Path) -> None:
        self.root = root
        self.db_path = db_path
        self.wlock = threading.RLock()  # held by every write
        self.writer: sqlite3.Connection | None = None
        self.closed = False
        # committed write transactions so far: equal versions, equal contents (a
        # reader's cache key; this process is the store's only writer)
        self.version = 0
        self.default_max_pages = 0  # the writer's PRAGMA max_page_count as opened
        self._local = threading.local()
        self._readers: list[sqlite3.Connection] = []
        self._readers_lock = threading.Lock()

    def open_writer(self) -> None:
        """Open the writer: WAL journal, ``synchronous=FULL`` (the WAL is fsynced at each
        commit), foreign keys on."""
        try:
            conn = sqlite3.connect(
                self.db_path, isolation_level=None, check_same_thread=False, timeout=5.0
            )
        except sqlite3.Error as err:
            raise from_sqlite_error(err, f"opening {self.db_path}") from None
        self.writer = conn
        try:
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StoreError(f"{self.db_path}: cannot use WAL journal (got {mode!r})")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            self.default_max_pages = int(conn.execute("PRAGMA max_page_count").fetchone()[0])
        except sqlite3.Error as err:
            raise from_sqlite_error(err, f"opening {self.db_path}") from None

    def close(self) -> None:
        """Close every connection. Safe to call twice."""
        self.closed = True
        with self._readers_lock:
            readers, self._readers = self._readers, []
        for conn in readers:
            try:
                conn.close()
            except sqlite3.Error as err:
                logger.warning("closing a reader of %s: %s", self.db_path, err)
        with self.wlock:
            if self.writer is not None:
                try:
                    self.writer.close()
                except sqlite3.Error as err:
                    logger.warning("closing %s: %s", self.db_path, err)
                self.writer = None

    def check_open(self) -> None:
        if self.closed:
            raise StoreError(f"{self.root}: trial store is closed")

    @contextmanager
    def tx(self, what: str) -> Iterator[sqlite3.Connection]:
        """One write transaction (``BEGIN IMMEDIATE`` .. ``COMMIT``) under the writer lock."""
        self.check_open()
        if self.writer is None:
            raise StoreReadOnly(f"{self.root}: trial store opened read-only; cannot {what}")
        with self.wlock:
            with self._transaction(self.writer, "BEGIN IMMEDIATE", what) as conn:
                yield conn
            self.version += 1

    @contextmanager
    def _transaction(
        self, conn: sqlite3.Connection, begin: str, what: str
    ) -> Iterator[sqlite3.Connection]:
        """``begin`` .. ``COMMIT`` on ``conn``; rolled back on any error, an SQLite one
        raised as the store's error naming ``what``."""
        try:
            conn.execute(begin)
            yield conn
            conn.execute("COMMIT")
        except sqlite3.Error as err:
            self._rollback(conn)
            raise from_sqlite_error(err, what) from None
        except BaseException:
            self._rollback(conn)
            raise

    def _rollback(self, conn: sqlite3.Connection) -> None:
        if conn.in_transaction:
            try:
                conn.execute("ROLLBACK")
            except sqlite3.Error as err:
                logger.warning("rollback on %s failed: %s", self.db_path, err)

    def reader(self) -> sqlite3.Connection:
        """This thread's read-only connection."""
        self.check_open()
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if conn is not None:
            return conn
        uri = self.db_path.resolve().as_uri() + "?mode=ro"
        try:
            conn = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA query_only=ON")
        except sqlite3.Error as err:
            raise from_sqlite_error(err, f"opening {self.db_path} for reading") from None
        with self._readers_lock:
            if self.closed:
                conn.close()
                raise StoreError(f"{self.root}: trial store is closed")
            self._readers.append(conn)
        self._local.conn = conn
        return conn

    @contextmanager
    def snapshot(self, what: str) -> Iterator[sqlite3.Connection]:
        """A read transaction: every query inside sees the same committed state."""
        with self._transaction(self.reader(), "BEGIN", what) as conn:
            yield conn
