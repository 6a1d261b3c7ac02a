"""Depth frames handed from the simulator's process to the daemon's, in shared memory.

librealsense's ``software_device`` lives in the process that streams from it, so the
simulated camera is split in two: the simulator renders and writes each frame into a
ring in :mod:`multiprocessing.shared_memory` (:class:`FrameRingWriter`), and the
daemon's half, :class:`ShmDepthTwin`, reads the ring and pushes each new frame into
its own ``software_device``, which :class:`drivers.realsense.RealSenseCamera` opens as
it opens the in-process twin. A simulator that stops writing (it crashed, it was
killed) leaves the twin with nothing to push: the driver's frame timeout
(:class:`drivers.faults.CameraSilent`) fires, as for a camera that stops streaming.

Layout (little-endian; one writer, any number of readers):

- header, 64 bytes: ``magic`` 8 s ``b"GRNDEPTH"``, ``version`` u32, ``width`` u32,
  ``height`` u32, ``slots`` u32, ``fps`` u32, pad u32, ``depth_unit_m`` f64,
  ``latest`` u64 (sequence number of the last complete frame; 0: none yet),
  ``writer_pid`` u32, pad to 64;
- ``slots`` slots, each 32 bytes of slot header, ``begin`` u64, ``frame_number`` u64,
  ``timestamp_ms`` f64 (the simulated sensor's clock), ``end`` u64, then
  ``height * width`` z16 pixels (uint16, row-major, 2 bytes each).

Frame ``n`` (sequence numbers count from 1) goes to slot ``n % slots``. The writer
sets ``begin = n``, writes the pixels and fields, sets ``end = n``, then ``latest = n``.
A reader reads ``end``, copies the slot, then reads ``begin``: both equal to ``n`` is a
whole frame; anything else is a torn read (the writer came round to that slot while it
was copied), counted and not delivered. With 4 slots at 15 fps a reader has about
200 ms to copy a frame before it can be overwritten.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import struct
import threading
import time
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from typing import Any

import numpy as np
import pyrealsense2 as rs

from drivers.sim.realsense_twin import RealSenseTwin
from drivers.sim.world import DepthCameraModel

logger = logging.getLogger(__name__)

MAGIC = b"GRNDEPTH"
VERSION = 1
HEADER = struct.Struct("<8sIIIIIId")  # magic, version, w, h, slots, fps, pad, depth unit
LATEST = struct.Struct("<Q")
LATEST_AT = 40
PID = struct.Struct("<I")
PID_AT = 48
HEADER_SIZE = 64
SLOT_HEADER = struct.Struct("<QQdQ")  # begin, frame number, timestamp ms, end
SLOT_HEADER_SIZE = 32
DEFAULT_SLOTS = 4


class RingError(RuntimeError):
    """The shared memory is missing or is not a frame ring this code reads."""


@dataclass(frozen=True)
class RingFrame:
    seq: int
    frame_number: int
    timestamp_ms: float
    depth: np.ndarray  # (height, width) uint16: a copy (read), a view of the slot (peek)


def _buf(shm: shared_memory.SharedMemory) -> memoryview:
    buf = shm.buf
    if buf is None:
        raise RingError(f"{shm.name!r} is closed")
    return buf


def _slot_size(width: int, height: int) -> int:
    return SLOT_HEADER_SIZE + width * height * 2


class FrameRingWriter:
    """The simulator's side: creates the segment (a name unique to this process) and
    unlinks it at :meth:`close`."""

    def __init__(
        self, camera: DepthCameraModel, slots: int = DEFAULT_SLOTS, name: str | None = None
    ) -> None:
        if slots < 2:
            raise ValueError("a ring needs at least 2 slots")
        self.camera = camera
        self.slots = slots
        self._slot_size = _slot_size(camera.width, camera.height)
        size = HEADER_SIZE + slots * self._slot_size
        name = name or f"grainctl-depth-{os.getpid()}-{os.urandom(4).hex()}"
        self._shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        self.name = self._shm.name
        buf = _buf(self._shm)
        HEADER.pack_into(
            buf,
            0,
            MAGIC,
            VERSION,
            camera.width,
            camera.height,
            slots,
            camera.fps,
            0,
            camera.depth_unit_m,
        )
        LATEST.pack_into(buf, LATEST_AT, 0)
        PID.pack_into(buf, PID_AT, os.getpid())
        self.seq = 0
        self._closed = False

    def write(self, depth: np.ndarray, frame_number: int, timestamp_ms: float) -> int:
        """Publish one frame; returns its sequence number."""
        cam = self.camera
        if depth.shape != (cam.height, cam.width) or depth.dtype != np.uint16:
            raise ValueError(
                f"frame is {depth.shape} {depth.dtype}, ring is {cam.height}x{cam.width} uint16"
            )
        n = self.seq + 1
        at = self.begin(n)
        buf = _buf(self._shm)
        pixels = np.ndarray((cam.height, cam.width), np.uint16, buf, at + SLOT_HEADER_SIZE)
        pixels[...] = depth
        del pixels  # no view may outlive the segment
        self.finish(n, frame_number, timestamp_ms)
        return n

    def begin(self, n: int) -> int:
        """Mark slot ``n % slots`` as being written; returns its offset."""
        at = HEADER_SIZE + (n % self.slots) * self._slot_size
        struct.pack_into("<Q", _buf(self._shm), at, n)  # begin
        return at

    def finish(self, n: int, frame_number: int, timestamp_ms: float) -> None:
        at = HEADER_SIZE + (n % self.slots) * self._slot_size
        buf = _buf(self._shm)
        struct.pack_into("<Qd", buf, at + 8, frame_number, timestamp_ms)
        struct.pack_into("<Q", buf, at + 24, n)  # end
        LATEST.pack_into(buf, LATEST_AT, n)
        self.seq = n

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._shm.close()
        with contextlib.suppress(FileNotFoundError):
            self._shm.unlink()


class FrameRingReader:
    """The daemon's side: attaches to the writer's segment by name."""

    def __init__(self, name: str) -> None:
        try:
            self._shm = shared_memory.SharedMemory(name=name, create=False)
        except FileNotFoundError:
            raise RingError(f"no shared memory {name!r}: is the simulator running?") from None
        # Python 3.11 registers an attached segment with this process's resource tracker,
        # which would unlink it (the writer's) when this process ends: only the writer
        # owns it.
        with contextlib.suppress(Exception):
            resource_tracker.unregister(self._shm._name, "shared_memory")  # type: ignore[attr-defined]
        buf = _buf(self._shm)
        if len(buf) < HEADER_SIZE:
            self._shm.close()
            raise RingError(f"{name!r} is too small for a frame ring")
        magic, version, w, h, slots, fps, _, unit = HEADER.unpack_from(buf, 0)
        if magic != MAGIC or version != VERSION:
            self._shm.close()
            raise RingError(f"{name!r} is not a version-{VERSION} frame ring")
        self.width, self.height, self.slots, self.fps, self.depth_unit_m = w, h, slots, fps, unit
        self._slot_size = _slot_size(w, h)
        if len(buf) < HEADER_SIZE + slots * self._slot_size:
            self._shm.close()
            raise RingError(f"{name!r} is smaller than its header says")
        self.name = name
        self.writer_pid = int(PID.unpack_from(buf, PID_AT)[0])
        self.torn = 0  # reads the writer overtook
        self._closed = False

    @property
    def latest(self) -> int:
        return int(LATEST.unpack_from(_buf(self._shm), LATEST_AT)[0])

    def read(self, after: int = 0) -> RingFrame | None:
        """The newest whole frame if its sequence number is above ``after``, else None
        (nothing new, or a torn read: counted in :attr:`torn`)."""
        got = self.peek(after)
        if got is None:
            return None
        frame = RingFrame(got.seq, got.frame_number, got.timestamp_ms, got.depth.copy())
        del got  # the view of the slot
        return frame if self.intact(frame) else None

    def peek(self, after: int = 0) -> RingFrame | None:
        """As :meth:`read`, but ``depth`` is a view of the slot, not a copy: whatever is
        taken from it is whole only if :meth:`intact` says so afterwards, and no view may
        be kept past :meth:`close`."""
        n = self.latest
        if n <= after:
            return None
        at = HEADER_SIZE + (n % self.slots) * self._slot_size
        buf = _buf(self._shm)
        _, frame_number, timestamp_ms, end = SLOT_HEADER.unpack_from(buf, at)
        if end != n:  # the writer came round to this slot already
            self.torn += 1
            return None
        pixels = np.ndarray((self.height, self.width), np.uint16, buf, at + SLOT_HEADER_SIZE)
        return RingFrame(n, int(frame_number), float(timestamp_ms), pixels)

    def intact(self, frame: RingFrame) -> bool:
        """Whether the writer left ``frame``'s slot alone since :meth:`peek` (else a torn
        read, counted)."""
        at = HEADER_SIZE + (frame.seq % self.slots) * self._slot_size
        if struct.unpack_from("<Q", _buf(self._shm), at)[0] == frame.seq:  # begin
            return True
        self.torn += 1
        return False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._shm.close()


def camera_model_of(reader: FrameRingReader, base: DepthCameraModel) -> DepthCameraModel:
    """``base`` (the intrinsics) with the ring's size, rate and depth unit."""
    import dataclasses

    return dataclasses.replace(
        base,
        width=reader.width,
        height=reader.height,
        fps=reader.fps,
        depth_unit_m=reader.depth_unit_m,
    )


class ShmDepthTwin(RealSenseTwin):
    """The daemon's half of the simulated camera: a ``software_device`` (the same as
    :class:`RealSenseTwin`'s) fed from a :class:`FrameRingReader`. Each frame keeps the
    simulator's frame number and sensor timestamp.

    The thread "sim-camera" looks at the ring (the header's 8 bytes) on the frame clock:
    ``_EARLY`` of a period after a frame came, then every ``_DUE`` of a period until the
    next comes (one or two looks a frame, each pushed within ``_DUE`` of a period of its
    writing); once none came for two periods (the simulator stopped, or its camera is
    paused), every ``_IDLE`` of a period. ``software_video_frame.pixels`` copies what
    it is given (pyrealsense2 2.59), so a frame goes from its slot into the library
    without a copy of its own, and is dropped if the writer came round to the slot
    meanwhile."""

    _EARLY = 0.9
    _DUE = 0.125
    _IDLE = 0.25

    def __init__(self, ring_name: str, camera: DepthCameraModel, serial: str = "SIM-D435") -> None:
        self.ring = FrameRingReader(ring_name)
        model = camera_model_of(self.ring, camera)
        super().__init__(None, camera=model, fps=model.fps, serial=serial)
        self._seen = self.ring.latest  # frames written before the twin started are old

    def close(self) -> None:
        super().close()
        self.ring.close()

    def _run(self) -> None:
        period = 1.0 / self.fps  # s
        came = -math.inf  # when the last new frame was found (monotonic, s)
        wait = self._IDLE * period
        while not self._stop.wait(wait):
            now = time.monotonic()
            if self._take():
                came, wait = now, self._EARLY * period
            elif now - came < 2.0 * period:
                wait = self._DUE * period
            else:
                wait = self._IDLE * period

    def _take(self) -> bool:
        """Push the ring's newest frame if it is new (and whole); whether there was one."""
        try:
            got = self.ring.peek(self._seen)
            if got is None:
                return False
            self._seen = got.seq
            self._push(got)
        except Exception:
            logger.exception("camera twin: ring read failed")
            return False
        return True

    def _push(self, got: RingFrame) -> None:
        cam = self.camera
        with self._lock:
            self._frame_number = got.frame_number
            if self._paused or self._unplugged:
                return
            if self._drop > 0:
                self._drop -= 1
                return
            frame = rs.software_video_frame()
            frame.pixels = got.depth  # copied here, out of the slot
            if not self.ring.intact(got):
                return
            frame.bpp = 2
            frame.stride = cam.width * 2  # bytes per row
            frame.timestamp = got.timestamp_ms  # ms, the simulated sensor's clock
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = got.frame_number
            frame.depth_units = cam.depth_unit_m
            frame.profile = self.profile
            self.sensor.on_video_frame(frame)
            self.frames_sent += 1


class RingFeeder:
    """The simulator's half: streams an in-process :class:`RealSenseTwin` (its
    ``software_device``, as a driver would) and writes every frame into a
    :class:`FrameRingWriter`. Thread "sim-camera-ring"."""

    def __init__(self, twin: RealSenseTwin, writer: FrameRingWriter) -> None:
        self.twin = twin
        self.writer = writer
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._queue: Any = None

    def start(self) -> None:
        sensor = self.twin.sensor
        self._queue = rs.frame_queue(4)
        sensor.open(self.twin.profile)
        sensor.start(self._queue)
        self._thread = threading.Thread(target=self._run, name="sim-camera-ring", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for step in (self.twin.sensor.stop, self.twin.sensor.close):
            with contextlib.suppress(RuntimeError):
                step()

    def _run(self) -> None:
        while not self._stop.is_set():
            ok, frame = self._queue.try_wait_for_frame(100)  # ms
            if not ok:
                continue
            try:
                depth = np.asanyarray(frame.get_data()).reshape(
                    self.writer.camera.height, self.writer.camera.width
                )
                self.writer.write(
                    np.ascontiguousarray(depth, dtype=np.uint16),
                    int(frame.get_frame_number()),
                    float(frame.get_timestamp()),
                )
            except Exception:
                logger.exception("camera ring: frame not written")
            finally:
                del frame
