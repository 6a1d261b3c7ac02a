"""python-can's ``slcan`` interface (LAWICEL serial CAN adapters) reading in whole chunks.

python-can 4.6's ``slcanBus._read`` takes one byte per ``Serial.read`` call, a ``select``
and a ``read`` system call for each of a frame's ~25 characters; at the legs' idle traffic
(a board's encoder estimates at 100 Hz and its heartbeat at 10 Hz) that alone is a few
percent of a core. :class:`ChunkedSlcanBus` reads what the port holds in one call and
hands out one LAWICEL line (ended by CR, or BEL for an error reply) at a time; a reader
takes the lines already buffered while :meth:`has_line`, then waits on the descriptor;
or takes every frame to be had without waiting in one call, :meth:`recv_ready` (one
``select`` and one ``read`` for all of them, none of ``BusABC.recv``'s per-frame
bookkeeping), as :class:`drivers.odrive.OdriveBus` does at each supervision tick.

Its writes end when the line is in the kernel's buffer, as a socketcan send ends when
the frame is queued. python-can writes with pyserial's ``write`` and then ``flush``:
``flush`` is ``tcdrain``, which waits until the adapter has taken the bytes (the
caller's event loop held meanwhile by however the adapter is scheduled), and pyserial
3.5 checks its write timeout after a write that went through, so a host held up for
longer than the timeout between the call and the write's return reports a frame that
was sent as failed. Here only bytes still unwritten when the timeout ends fail a send.
Opening, bit rates and the frame parsing are python-can's.
"""

from __future__ import annotations

import contextlib
import os
import select
import time

import can
import can.interfaces.slcan as _slcan
import serial

# one read's most, bytes: a LAWICEL frame line is at most 27 (an extended id, 8 data
# bytes, CR); a 1 Mbit/s bus at full load brings about 8000 frames/s
_READ_BYTES = 65536


class ChunkedSlcanBus(_slcan.slcanBus):
    def _take_line(self) -> str | None:
        """The first whole line in the buffer (CR ends a frame or an OK, BEL an error
        reply), taken out of it; None when there is none."""
        buf = self._buffer
        end = buf.find(b"\r")
        bel = buf.find(b"\a")
        if bel >= 0 and (end < 0 or bel < end):
            end = bel
        if end < 0:
            return None
        line = buf[: end + 1].decode()
        del buf[: end + 1]
        return line

    def has_line(self) -> bool:
        """A whole line is buffered: ``recv(0)`` returns it without reading the port."""
        buf = self._buffer
        return b"\r" in buf or b"\a" in buf

    def recv_ready(self) -> list[can.Message]:
        """Every frame to be had now without waiting, in order: the lines buffered, and
        what the port holds (one read, when it is readable); filtered as :meth:`recv`
        filters. A port that is readable and gives nothing, or fails (an adapter
        unplugged, a pty whose other end closed), raises :class:`can.CanOperationError`
        as :meth:`recv` does."""
        port = self.serialPortOrig
        fd = getattr(port, "fd", None)
        with _slcan.error_check("Could not read from serial device"):
            if isinstance(fd, int):
                if select.select([fd], [], [], 0)[0]:
                    try:
                        data = os.read(fd, _READ_BYTES)
                    except BlockingIOError:  # pyserial opens it non-blocking
                        data = None
                    if data == b"":
                        raise serial.SerialException("readable, but returned no data")
                    if data:
                        self._buffer.extend(data)
            elif port.in_waiting:  # not a POSIX port: pyserial's own read
                self._buffer.extend(port.read(port.in_waiting))
        frames = []
        while self.has_line() or self._queue.qsize():
            msg, _ = self._recv_internal(0)
            if msg is not None and self._matches_filters(msg):
                frames.append(msg)
        return frames

    def _write(self, string: str) -> None:
        port = self.serialPortOrig
        fd = getattr(port, "fd", None)
        if not isinstance(fd, int):  # not a POSIX port: pyserial's own write
            super()._write(string)
            return
        timeout = port.write_timeout  # send()'s timeout, s; None: until written
        deadline = None if timeout is None else time.monotonic() + timeout
        left = memoryview(string.encode() + self.LINE_TERMINATOR)
        with _slcan.error_check("Could not write to serial device"):
            while True:
                with contextlib.suppress(BlockingIOError):  # pyserial opens it non-blocking
                    left = left[os.write(fd, left) :]
                if not left:
                    return
                wait = None if deadline is None else deadline - time.monotonic()
                if wait is not None and wait <= 0:
                    raise serial.SerialTimeoutException("Write timeout")
                _, ready, _ = select.select([], [fd], [], wait)
                if not ready:
                    raise serial.SerialTimeoutException("Write timeout")

    def _read(self, timeout: float | None) -> str | None:
        line = self._take_line()
        if line is not None:
            return line
        deadline = serial.Timeout(timeout)
        port = self.serialPortOrig
        with _slcan.error_check("Could not read from serial device"):
            while True:
                # at least one byte: a port that is readable but gives nothing (a serial
                # adapter unplugged, a pty whose other end closed) raises here
                self._buffer.extend(port.read(max(1, port.in_waiting)))
                line = self._take_line()
                if line is not None or deadline.expired():
                    return line


__all__ = ["ChunkedSlcanBus"]
