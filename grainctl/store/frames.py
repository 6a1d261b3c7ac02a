"""Raw depth frames on disk: 16-bit PNG in mm, written atomically and durably.

Every write goes through a :class:`FileOps` object, so that tests (and the fault
injection of the simulated rig) can make the disk full or read-only at run time.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import tempfile
import threading
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from grainctl.store.errors import StoreError, from_os_error

logger = logging.getLogger(__name__)

TEMP_SUFFIX = ".tmp"
MAX_MM = 65535


class DepthLike(Protocol):
    """A camera frame (``drivers.realsense.DepthFrame`` fits): raw units and their scale."""

    @property
    def depth(self) -> np.ndarray: ...

    @property
    def depth_scale_m(self) -> float: ...


class FileOps:
    """The filesystem calls the store makes, one method each, plus a fault switch.

    ``inject(errno.ENOSPC)`` makes writes fail after ``after_bytes`` bytes (a full
    disk); ``inject(errno.EROFS)`` makes creating files and folders fail (a read-only
    mount); ``inject(None)`` clears it. Thread-safe.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._fault: tuple[int, int] | None = None

    def inject(self, err: int | None, after_bytes: int = 0) -> None:
        with self._lock:
            self._fault = None if err is None else (err, max(0, after_bytes))

    def _raise(self, err: int, path: str | Path) -> None:
        raise OSError(err, os.strerror(err), str(path))

    def _creating(self, path: str | Path) -> None:
        fault = self._fault
        if fault is not None and fault[0] in (errno.EROFS, errno.EACCES, errno.EPERM):
            self._raise(fault[0], path)

    def makedirs(self, path: Path) -> None:
        self._creating(path)
        path.mkdir(parents=True, exist_ok=True)

    def open_temp(self, directory: Path, prefix: str) -> tuple[int, str]:
        self._creating(directory)
        return tempfile.mkstemp(dir=directory, prefix=prefix, suffix=TEMP_SUFFIX)

    def write(self, fd: int, data: memoryview, written_so_far: int) -> int:
        fault = self._fault
        if fault is not None and fault[0] not in (errno.EROFS, errno.EACCES, errno.EPERM):
            room = fault[1] - written_so_far
            if room <= 0:
                self._raise(fault[0], f"fd {fd}")
            return os.write(fd, data[:room])
        return os.write(fd, data)

    def fsync(self, fd: int) -> None:
        os.fsync(fd)

    def close(self, fd: int) -> None:
        os.close(fd)

    def replace(self, src: str, dst: Path) -> None:
        os.replace(src, dst)

    def fsync_dir(self, path: Path) -> None:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def unlink(self, path: str | Path) -> None:
        os.unlink(path)


def write_atomic(path: Path, data: bytes, ops: FileOps) -> None:
    """Write ``data`` to ``path`` so that, even across a crash, ``path`` is either absent
    (or its old content) or complete and on disk: temp file in the same folder, fsync,
    ``os.replace``, fsync the folder. A failed write leaves no temp file behind.

    Raises :class:`StoreError` (``StoreFull`` / ``StoreReadOnly`` for ENOSPC / EROFS).
    """
    directory = path.parent
    what = f"writing {path}"
    try:
        fd, tmp = ops.open_temp(directory, f".{path.name}.")
    except OSError as err:
        raise from_os_error(err, what) from None
    try:
        try:
            view = memoryview(data)
            done = 0
            while done < len(view):
                n = ops.write(fd, view[done:], done)
                if n <= 0:
                    raise OSError(errno.EIO, "short write", tmp)
                done += n
            ops.fsync(fd)
        finally:
            ops.close(fd)
        ops.replace(tmp, path)
    except OSError as err:
        try:
            ops.unlink(tmp)
        except FileNotFoundError:
            pass
        except OSError as unlink_err:
            logger.warning("cannot remove temp file %s: %s", tmp, unlink_err)
        raise from_os_error(err, what) from None
    try:
        ops.fsync_dir(directory)
    except OSError as err:
        # The file is in place; without the folder fsync a power cut may still lose it.
        raise from_os_error(err, f"syncing folder {directory}") from None


def ensure_dir(path: Path, ops: FileOps) -> None:
    """Create ``path`` (and parents) and fsync the parent when it was created."""
    if path.is_dir():
        return
    try:
        ops.makedirs(path)
        ops.fsync_dir(path.parent)
    except OSError as err:
        raise from_os_error(err, f"creating folder {path}") from None


def to_mm(frame: DepthLike | np.ndarray, depth_scale_m: float | None = None) -> np.ndarray:
    """``(H, W)`` depth -> ``(H, W)`` uint16 mm (0 = no depth, saturates at 65535 mm).

    A ``DepthLike`` frame is converted with its own ``depth_scale_m`` (metres per
    unit); a bare array is in units of ``depth_scale_m`` (default: already mm).
    """
    if isinstance(frame, np.ndarray):
        raw = frame
        scale = 0.001 if depth_scale_m is None else float(depth_scale_m)
    else:
        raw = np.asarray(frame.depth)
        scale = float(frame.depth_scale_m if depth_scale_m is None else depth_scale_m)
    if raw.ndim != 2:
        raise ValueError(f"depth frame must be 2-D (H, W), got shape {raw.shape}")
    if not scale > 0:
        raise ValueError("depth_scale_m must be > 0")
    if raw.dtype == np.uint16 and abs(scale - 0.001) < 1e-12:
        return np.ascontiguousarray(raw)
    mm = np.asarray(raw, dtype=np.float64) * (scale * 1000.0)
    mm = np.nan_to_num(mm, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(mm), 0, MAX_MM).astype(np.uint16)


def encode_png(depth_mm: np.ndarray) -> bytes:
    """``(H, W)`` uint16 mm -> 16-bit grayscale PNG bytes (lossless)."""
    if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise ValueError(f"expected (H, W) uint16, got {depth_mm.dtype} {depth_mm.shape}")
    ok, buf = cv2.imencode(".png", depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise StoreError("cannot encode depth frame as PNG")
    return buf.tobytes()


def decode_png(data: bytes, source: str) -> np.ndarray:
    """16-bit PNG bytes -> ``(H, W)`` uint16 mm; StoreError if it is not one."""
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise StoreError(f"{source}: not a readable PNG")
    if arr.dtype != np.uint16 or arr.ndim != 2:
        raise StoreError(f"{source}: expected a 16-bit grayscale PNG, got {arr.dtype} {arr.shape}")
    return arr


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def read_frame(path: Path, expect_sha256: str | None = None) -> np.ndarray:
    """Read a stored frame; checks its content hash when one is given."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise StoreError(f"{path}: frame file missing") from None
    except OSError as err:
        raise from_os_error(err, f"reading {path}") from None
    if expect_sha256 is not None and sha256(data) != expect_sha256:
        raise StoreError(f"{path}: frame content does not match its recorded checksum")
    return decode_png(data, str(path))
