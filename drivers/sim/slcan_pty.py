"""A serial USB-CAN adapter (LAWICEL/SLCAN) on a pseudo-terminal, bridged to a CAN bus.

The device side of python-can's ``slcan`` interface: the host opens the pty's slave
path as the adapter's serial port (``can.Bus(interface="slcan", channel=path)``), and
:class:`SlcanPty` answers its commands as the adapter does
(:class:`firmware_protocol.lawicel.Adapter`), puts the frames it transmits on
``bus`` and writes the frames of ``bus`` to it while the channel is open. ``bus`` is
any python-can bus: in the simulated rig, a ``virtual`` bus shared with
:class:`drivers.sim.odrive_emulator.OdriveEmulator`, so the emulated boards cross a
process boundary on a transport python-can speaks on both sides.

Threads: "sim-slcan-rx" reads the pty (host -> adapter), "sim-slcan-tx" reads the bus
(bus -> host). The adapter keeps its own handle on the slave, so a host closing the
port sees nothing change here and a host opening it again finds it as it was (as
with a real adapter whose USB cable stays in); frames that the host does not read
fill the pty's buffer and are then dropped. :meth:`close` (or this process ending)
closes the master: the host's next read fails (EIO), as when the adapter's cable is
pulled.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import threading
import time
import tty
from types import TracebackType

import can

from firmware_protocol import lawicel

logger = logging.getLogger(__name__)

_BUS_POLL_S = 0.05  # the bus reader's wait for a frame: how soon close() is seen


class SlcanPty:
    """``with SlcanPty(bus) as path: can.Bus(interface="slcan", channel=path)``."""

    def __init__(self, bus: can.BusABC, adapter: lawicel.Adapter | None = None) -> None:
        self.bus = bus
        self.adapter = adapter if adapter is not None else lawicel.Adapter()
        self.path = ""
        self.frames_to_bus = 0
        self.frames_to_host = 0
        self.frames_dropped = 0  # the host did not read (pty buffer full)
        self._lock = threading.Lock()  # the adapter's state and the master's writes
        self._master = -1
        self._slave = -1
        self._wake_r = -1
        self._wake_w = -1
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()

    def __enter__(self) -> str:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def start(self) -> str:
        """Open the pty and start both threads; returns the host's port path."""
        if self._threads:
            return self.path
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no CR/LF translation: bytes as on a USB CDC port
        os.set_blocking(self._master, False)
        self._wake_r, self._wake_w = os.pipe()
        self.path = os.ttyname(self._slave)
        self._t0 = time.monotonic()
        for name, target in (("sim-slcan-rx", self._rx), ("sim-slcan-tx", self._tx)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        logger.info("SLCAN adapter on %s", self.path)
        return self.path

    def close(self) -> None:
        """Stop both threads and close the pty; safe to call twice."""
        self._stop.set()
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"\0")
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=5.0)
        with self._lock:
            for name in ("_master", "_slave", "_wake_r", "_wake_w"):
                fd = getattr(self, name)
                if fd >= 0:
                    with contextlib.suppress(OSError):
                        os.close(fd)
                    setattr(self, name, -1)

    # --- threads ----------------------------------------------------------------------

    def _rx(self) -> None:
        """Host -> adapter: each line answered, transmitted frames put on the bus."""
        split = lawicel.LineSplitter()
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select([self._master, self._wake_r], [], [])
            except (OSError, ValueError):
                return
            if self._wake_r in readable or self._stop.is_set():
                return
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                if exc.errno != errno.EIO:
                    logger.warning("SLCAN adapter: read failed: %s", exc)
                return
            for line in split.feed(data):
                with self._lock:
                    answer, frames = self.adapter.handle(line)
                    self._write(answer)
                for f in frames:
                    self._to_bus(f)

    def _to_bus(self, f: lawicel.Frame) -> None:
        msg = can.Message(
            arbitration_id=f.arbitration_id,
            is_extended_id=f.extended,
            is_remote_frame=f.remote,
            dlc=f.length,
            data=f.data,
        )
        try:
            self.bus.send(msg)
            self.frames_to_bus += 1
        except can.CanError as exc:
            logger.warning("SLCAN adapter: bus send failed: %s", exc)

    def _tx(self) -> None:
        """Bus -> host, while the channel is open."""
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(_BUS_POLL_S)
            except can.CanError as exc:
                logger.warning("SLCAN adapter: bus receive failed: %s", exc)
                return
            if msg is None or msg.is_error_frame or msg.is_fd:
                continue
            frame = lawicel.Frame(
                msg.arbitration_id,
                b"" if msg.is_remote_frame else bytes(msg.data),
                extended=msg.is_extended_id,
                remote=msg.is_remote_frame,
                length=msg.dlc,
            )
            now_ms = int((time.monotonic() - self._t0) * 1000.0)
            with self._lock:
                line = self.adapter.receive(frame, now_ms)
                if line is not None:
                    if self._write(line):
                        self.frames_to_host += 1
                    else:
                        self.frames_dropped += 1

    def _write(self, data: bytes) -> bool:
        """Write all of ``data`` to the host or nothing (a full buffer drops the line)."""
        if self._master < 0:
            return False
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            return False
        except OSError as exc:
            logger.debug("SLCAN adapter: write failed: %s", exc)
            return False
        # a line cut by the buffer's end is not whole: the host drops it at the next CR
        return n == len(data)
