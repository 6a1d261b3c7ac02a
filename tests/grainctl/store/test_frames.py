"""Depth frames: exact uint16 mm round trip, unit conversion, atomic writes under failure."""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from grainctl.store import StoreError, StoreFull, StoreReadOnly, TrialStore
from grainctl.store.frames import FileOps, to_mm, write_atomic


@dataclass(frozen=True)
class _CameraFrame:
    depth: np.ndarray
    depth_scale_m: float


def test_frames_round_trip_exactly(store: TrialStore) -> None:
    rng = np.random.default_rng(3)
    depth = rng.integers(0, 65536, size=(480, 640), dtype=np.uint16)
    depth[0, :4] = (0, 1, 65534, 65535)
    tid = store.create_trial("collect", "random").id
    step = store.add_step(tid, _CameraFrame(depth, 0.001), action_index=0)
    path = store.frame_file(step)
    on_disk = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # what any PNG reader gets
    assert on_disk.dtype == np.uint16 and on_disk.shape == (480, 640)
    assert np.array_equal(on_disk, depth)
    back = store.load_frame(step)
    assert back.dtype == np.uint16 and np.array_equal(back, depth)


def test_depth_units_are_converted_with_the_frames_scale(store: TrialStore) -> None:
    units = np.array([[0, 5000, 6004, 6006], [10, 14, 15, 65535]], dtype=np.uint16)
    # 100 um per unit (D4xx high-accuracy preset): mm = units / 10, rounded, 0 stays 0.
    tid = store.create_trial("collect", "random").id
    step = store.add_step(tid, _CameraFrame(units, 0.0001), action_index=0)
    expect = np.array([[0, 500, 600, 601], [1, 1, 2, 6554]], dtype=np.uint16)
    assert np.array_equal(store.load_frame(step), expect)
    # A bare array in metres-per-unit given explicitly; values past 65535 mm saturate.
    metres = np.array([[0.55, 0.6], [70.0, 0.0]], dtype=np.float32)
    assert to_mm(metres, depth_scale_m=1.0).tolist() == [[550, 600], [65535, 0]]
    with pytest.raises(ValueError, match="2-D"):
        to_mm(np.zeros((2, 2, 1), np.uint16))


class _FailingOps(FileOps):
    """Fails one named step of the atomic write."""

    def __init__(self, fail_in: str) -> None:
        super().__init__()
        self.fail_in = fail_in
        self.temp: str | None = None

    def open_temp(self, directory: Path, prefix: str) -> tuple[int, str]:
        fd, self.temp = super().open_temp(directory, prefix)
        return fd, self.temp

    def fsync(self, fd: int) -> None:
        if self.fail_in == "fsync":
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        super().fsync(fd)

    def replace(self, src: str, dst: Path) -> None:
        if self.fail_in == "replace":
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))
        super().replace(src, dst)


@pytest.mark.parametrize(
    ("ops", "error"),
    [
        (lambda: _full_after(1000), StoreFull),
        (lambda: _FailingOps("fsync"), StoreError),
        (lambda: _FailingOps("replace"), StoreReadOnly),
    ],
    ids=["enospc-mid-write", "fsync-eio", "replace-erofs"],
)
def test_atomic_write_leaves_no_partial_file(tmp_path: Path, ops, error) -> None:  # type: ignore[no-untyped-def]
    target = tmp_path / "0.png"
    old = b"old complete content"
    target.write_bytes(old)
    fops = ops()
    with pytest.raises(error):
        write_atomic(target, os.urandom(200_000), fops)
    assert target.read_bytes() == old
    assert sorted(os.listdir(tmp_path)) == ["0.png"]
    # Without a failure the same call replaces the file completely.
    data = os.urandom(200_000)
    write_atomic(tmp_path / "1.png", data, FileOps())
    assert (tmp_path / "1.png").read_bytes() == data
    assert sorted(os.listdir(tmp_path)) == ["0.png", "1.png"]


def _full_after(n: int) -> FileOps:
    ops = FileOps()
    ops.inject(errno.ENOSPC, after_bytes=n)
    return ops


def test_enospc_write_is_partial_before_failing(tmp_path: Path) -> None:
    # The injected full disk behaves as a real one: bytes go out until space runs out.
    ops = _full_after(1000)
    seen: list[int] = []

    class Watch(FileOps):
        def write(self, fd: int, data: memoryview, written_so_far: int) -> int:
            n = ops.write(fd, data, written_so_far)
            seen.append(n)
            return n

    with pytest.raises(StoreFull, match="No space left"):
        write_atomic(tmp_path / "x.png", b"\0" * 5000, Watch())
    assert seen == [1000]
    assert os.listdir(tmp_path) == []
