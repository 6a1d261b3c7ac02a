"""Errors of the trial store, under the application root :class:`GrainctlError`."""

from __future__ import annotations

import errno
import sqlite3

from grainctl.errors import GrainctlError

_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_READONLY_ERRNOS = {errno.EROFS, errno.EACCES, errno.EPERM}


class StoreError(GrainctlError):
    """The trial store cannot do what was asked; the message names the store and the file."""


class StoreFull(StoreError):
    """The disk under the trial store is full: the write failed and nothing was recorded."""


class StoreReadOnly(StoreError):
    """The trial store's files cannot be written (read-only filesystem or no permission)."""


class StoreLocked(StoreError):
    """Another process holds the trial store open for writing."""


class TrialNotFound(StoreError):
    """No trial with that id."""


class IllegalTransition(StoreError):
    """A status change that the trial life cycle does not allow."""


def from_os_error(err: OSError, what: str) -> StoreError:
    """Map an ``OSError`` raised while doing ``what`` (e.g. "writing /data/frames/3/0.png")."""
    reason = err.strerror or str(err)
    if err.errno in _FULL_ERRNOS:
        return StoreFull(f"disk full while {what}: {reason}; nothing was recorded")
    if err.errno in _READONLY_ERRNOS:
        return StoreReadOnly(f"store not writable while {what}: {reason}; nothing was recorded")
    return StoreError(f"I/O error while {what}: {reason}")


def from_sqlite_error(err: sqlite3.Error, what: str) -> StoreError:
    """Map a ``sqlite3`` error raised while doing ``what``."""
    name = getattr(err, "sqlite_errorname", "") or ""
    if name == "SQLITE_FULL":
        return StoreFull(f"disk full while {what}: {err}; nothing was recorded")
    if name.startswith("SQLITE_READONLY") or name == "SQLITE_PERM":
        return StoreReadOnly(f"store not writable while {what}: {err}; nothing was recorded")
    if name.startswith("SQLITE_IOERR"):
        return StoreError(f"I/O error while {what}: {err} ({name})")
    if name.startswith("SQLITE_CORRUPT") or name == "SQLITE_NOTADB":
        return StoreError(f"database corrupt while {what}: {err}; run the integrity check")
    if name.startswith("SQLITE_BUSY") or name.startswith("SQLITE_LOCKED"):
        return StoreError(f"database busy while {what}: {err}")
    return StoreError(f"database error while {what}: {err}" + (f" ({name})" if name else ""))
