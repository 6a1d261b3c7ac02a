"""ChunkedSlcanBus's writes: done once the line is in the kernel's buffer, failed only
when bytes are still unwritten at the send's timeout."""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from dataclasses import dataclass

import can
import pytest

from drivers.slcan import ChunkedSlcanBus


@dataclass
class _Port:
    """What the write path reads of a pyserial port: its descriptor and write timeout."""

    fd: int
    write_timeout: float | None

    def flush(self) -> None:
        raise AssertionError("a send must not wait for the adapter to take the bytes")


@pytest.fixture
def pipe() -> Iterator[tuple[int, int]]:
    r, w = os.pipe()
    fcntl.fcntl(w, fcntl.F_SETFL, fcntl.fcntl(w, fcntl.F_GETFL) | os.O_NONBLOCK)  # as pyserial
    try:
        yield r, w
    finally:
        os.close(r)
        os.close(w)


def _bus(fd: int, timeout: float | None) -> ChunkedSlcanBus:
    bus = ChunkedSlcanBus.__new__(ChunkedSlcanBus)  # no adapter to open: the write path only
    bus.serialPortOrig = _Port(fd, timeout)  # type: ignore[assignment]
    return bus


def test_a_send_ends_with_the_line_written_whoever_reads_it(pipe: tuple[int, int]) -> None:
    r, w = pipe
    bus = _bus(w, 0.01)
    bus._write("t00180102030405060708")
    assert os.read(r, 100) == b"t00180102030405060708\r"


def test_a_line_the_adapter_cannot_take_fails_at_the_timeout(pipe: tuple[int, int]) -> None:
    _, w = pipe
    with pytest.raises(BlockingIOError):  # fill the pipe: the adapter reads nothing
        while True:
            os.write(w, b"x" * 65536)
    with pytest.raises(can.CanOperationError, match="Could not write"):
        _bus(w, 0.05)._write("t0018")
