"""ChunkedSlcanBus on a pty: whole frames out of chunks, nothing lost or joined."""

from __future__ import annotations

import contextlib
import os
import tty
from collections.abc import Iterator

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


def test_frames_in_one_chunk_come_out_one_at_a_time(
    adapter: tuple[int, ChunkedSlcanBus],
) -> None:
    master, bus = adapter
    os.write(master, b"t0094" + b"01020304" + b"\rt0012AABB\rt00")  # two and a half frames
    first = bus.recv(0)
    assert first is not None
    assert (first.arbitration_id, bytes(first.data)) == (0x009, b"\x01\x02\x03\x04")
    assert bus.pending()
    second = bus.recv(0)
    assert second is not None
    assert (second.arbitration_id, bytes(second.data)) == (0x001, b"\xaa\xbb")
    assert not bus.pending()  # the third is not whole yet
    assert bus.recv(0) is None
    os.write(master, b"7111\r")  # id 0x007, one byte 0x11
    third = bus.recv(0.5)
    assert third is not None
    assert (third.arbitration_id, bytes(third.data)) == (0x007, b"\x11")
    assert not bus.pending()


def test_a_hung_up_adapter_raises(adapter: tuple[int, ChunkedSlcanBus]) -> None:
    master, bus = adapter
    os.close(master)  # the adapter's cable pulled: the port reads EIO
    with pytest.raises(can.CanError):
        bus.recv(0.1)
