"""ChunkedSlcanBus: whole frames out of the chunks a pty gives, nothing lost or joined; a
write done once the line is in the kernel's buffer, failed only when bytes are still
unwritten at the send's timeout."""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass

import can
import pytest

from drivers.slcan import ChunkedSlcanBus


@pytest.fixture
def adapter() -> Iterator[tuple[int, ChunkedSlcanBus]]:
    """The pty's master (the adapter's side) and the bus on its slave."""
    master, slave = os.openpty()
    tty.setraw(slave)
    bus = ChunkedSlcanBus(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0)
    os.close(slave)  # the bus holds its own descriptor: the master's close then hangs up
    os.read(master, 1024)  # the bus's opening commands (close, bit rate, open)
    try:
        yield master, bus
    finally:
        with contextlib.suppress(OSError):
            os.close(master)
        with contextlib.suppress(can.CanError, OSError):
            bus.shutdown()


def _arrived(bus: ChunkedSlcanBus, n: int) -> None:
    """Wait until ``n`` bytes wait in the port: a pty hands a write to the other side
    through the kernel's work queue, not at once."""
    deadline = time.monotonic() + 5.0
    while bus.serialPortOrig.in_waiting < n:
        assert time.monotonic() < deadline, "the pty did not deliver the write"
        time.sleep(0.001)


def test_frames_in_one_chunk_come_out_one_at_a_time(
    adapter: tuple[int, ChunkedSlcanBus],
) -> None:
    master, bus = adapter
    data = b"t0094" + b"01020304" + b"\rt0012AABB\rt00"  # two and a half frames
    os.write(master, data)
    _arrived(bus, len(data))
    first = bus.recv(0)
    assert first is not None
    assert (first.arbitration_id, bytes(first.data)) == (0x009, b"\x01\x02\x03\x04")
    assert bus.has_line()
    second = bus.recv(0)
    assert second is not None
    assert (second.arbitration_id, bytes(second.data)) == (0x001, b"\xaa\xbb")
    assert not bus.has_line()  # the third is not whole yet
    assert bus.recv(0) is None
    os.write(master, b"7111\r")  # id 0x007, one byte 0x11
    third = bus.recv(2.0)
    assert third is not None
    assert (third.arbitration_id, bytes(third.data)) == (0x007, b"\x11")
    assert not bus.has_line()


def test_recv_ready_takes_every_whole_frame_at_once(
    adapter: tuple[int, ChunkedSlcanBus],
) -> None:
    master, bus = adapter
    assert bus.recv_ready() == []  # nothing arrived: no wait, no frame
    data = b"t0094" + b"01020304" + b"\r\rt0012AABB\a" + b"r0010\rt00"  # OK, BEL, remote
    os.write(master, data)
    _arrived(bus, len(data))
    frames = bus.recv_ready()
    assert [(f.arbitration_id, bytes(f.data), f.is_remote_frame) for f in frames] == [
        (0x009, b"\x01\x02\x03\x04", False),
        (0x001, b"\xaa\xbb", False),
        (0x001, b"", True),
    ]
    assert bus.recv_ready() == []  # the fourth is not whole yet
    os.write(master, b"7111\r")
    _arrived(bus, 5)
    (fourth,) = bus.recv_ready()
    assert (fourth.arbitration_id, bytes(fourth.data)) == (0x007, b"\x11")


def test_recv_ready_filters_as_recv(adapter: tuple[int, ChunkedSlcanBus]) -> None:
    master, bus = adapter
    bus.set_filters([{"can_id": 0x001, "can_mask": 0x7FF}])
    data = b"t0091AA\rt0011BB\r"
    os.write(master, data)
    _arrived(bus, len(data))
    assert [f.arbitration_id for f in bus.recv_ready()] == [0x001]


@pytest.mark.parametrize("read", ["recv", "recv_ready"])
def test_a_hung_up_adapter_raises(adapter: tuple[int, ChunkedSlcanBus], read: str) -> None:
    master, bus = adapter
    os.close(master)  # the adapter's cable pulled: the port reads EIO
    with pytest.raises(can.CanError):
        bus.recv(0.1) if read == "recv" else bus.recv_ready()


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
