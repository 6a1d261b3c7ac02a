"""RealSense D435i depth stream through pyrealsense2, delivered to asyncio.

Two sources, one code path after the frame queue:

- no ``source``: the real camera via ``rs.pipeline`` (depth z16 at the configured size
  and rate, selected by serial number), started into an ``rs.frame_queue``; or, with
  ``playback`` set, a recording played by the same pipeline
  (``rs.config.enable_device_from_file``, in real time, optionally looping);
- a :class:`DepthSource` (the simulated twin, an ``rs.software_device``): its depth
  sensor is opened and started into an ``rs.frame_queue`` directly, since a software
  device is visible neither to ``rs.context().query_devices()`` nor to ``rs.pipeline``.

A reader thread ("camera-reader") waits on the queue, copies each frame into a
:class:`DepthFrame` (depth units, intrinsics and timestamps read from the frame), and
keeps it and the stream's counts itself, under a lock; it wakes the event loop
(``call_soon_threadsafe``) only for a coroutine waiting in :meth:`~RealSenseCamera.next_frame`,
so a stream nobody waits on costs the loop nothing. Liveness is judged on what
arrives: no frame within ``frame_timeout_s`` is :class:`CameraSilent`; a frame with no
usable depth is :class:`CameraBadFrame`; a device that disappears is
:class:`CameraTransportLost`. A device offering no depth stream of the configured size,
rate and format is refused at open on both paths (:class:`CameraStreamMismatch`). The
end of a recording played without looping is :class:`CameraPlaybackEnded`, raised by
every ``next_frame`` from then on (the file's device stays connected and delivers
nothing more: without it, that would be a :class:`CameraSilent` every timeout).
Frame numbers skipped between two frames received (dropped on the device, the cable or
in the library's queue) are counted in :attr:`RealSenseCamera.stats`.

``record_to`` records what is streamed through librealsense's recorder: the pipeline's
``rs.config.enable_record_to_file``, or an ``rs.recorder`` wrapping the source's device.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import numpy as np
import pyrealsense2 as rs

from drivers.faults import (
    CameraBadFrame,
    CameraFault,
    CameraPlaybackEnded,
    CameraSilent,
    CameraStreamMismatch,
    CameraTransportLost,
)

logger = logging.getLogger(__name__)

_POLL_MS = 100  # reader wait per try; also the device-presence probe period while silent
_CLOSE_JOIN_S = 5.0
_Z16_MAX = 0xFFFF
# librealsense 2.59 plays rosbag1 (.bag, written up to 2.55) and rosbag2 (.db3); its
# recorder writes .db3 only (any other suffix is refused by rs.recorder)
PLAYBACK_SUFFIXES = (".bag", ".db3")
RECORD_SUFFIX = ".db3"


@dataclass(frozen=True)
class CameraConfig:
    """Depth stream settings (a D435 depth stream at 640x480, 15 fps, by default)."""

    serial: str = ""  # empty: the first device found
    width: int = 640  # px
    height: int = 480  # px
    fps: int = 15
    frame_timeout_s: float = 2.0
    device: str = "camera"
    queue_size: int = 4  # frames held by the library queue before the oldest is dropped
    # D435 depth range: a frame with no pixel inside it carries no usable depth
    min_depth_m: float = 0.1
    max_depth_m: float = 10.0
    # a recording (.bag or .db3) played instead of the camera; empty: the live camera
    playback: str = ""
    playback_loop: bool = False  # start the recording over at its end

    def __post_init__(self) -> None:
        if self.width <= 0:
            raise ValueError("width must be > 0")
        if self.height <= 0:
            raise ValueError("height must be > 0")
        if self.fps <= 0:
            raise ValueError("fps must be > 0")
        if not self.frame_timeout_s > 0:
            raise ValueError("frame_timeout_s must be > 0")
        if not self.device:
            raise ValueError("device must not be empty")
        if self.queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        if not self.min_depth_m > 0:
            raise ValueError("min_depth_m must be > 0")
        if not self.max_depth_m > self.min_depth_m:
            raise ValueError("max_depth_m must be > min_depth_m")
        if self.playback:
            path = Path(self.playback).expanduser()
            if path.suffix.lower() not in PLAYBACK_SUFFIXES:
                raise ValueError(f"playback must be a .bag or .db3 recording, not {path.name!r}")
            if not path.is_file():
                raise ValueError(f"playback: no such recording {str(path)!r}")


@dataclass(frozen=True)
class DepthIntrinsics:
    """Pinhole model of the depth stream as the library reports it."""

    width: int  # px
    height: int  # px
    fx: float  # px
    fy: float  # px
    ppx: float  # px
    ppy: float  # px
    model: str  # rs.distortion member name, e.g. "brown_conrady"
    coeffs: tuple[float, ...]

    @classmethod
    def from_rs(cls, intr: Any) -> DepthIntrinsics:
        return cls(
            width=int(intr.width),
            height=int(intr.height),
            fx=float(intr.fx),
            fy=float(intr.fy),
            ppx=float(intr.ppx),
            ppy=float(intr.ppy),
            model=str(intr.model.name),
            coeffs=tuple(float(c) for c in intr.coeffs),
        )

    def to_rs(self) -> Any:
        intr = rs.intrinsics()
        intr.width = self.width
        intr.height = self.height
        intr.fx = self.fx
        intr.fy = self.fy
        intr.ppx = self.ppx
        intr.ppy = self.ppy
        intr.model = getattr(rs.distortion, self.model)
        intr.coeffs = list(self.coeffs)
        return intr


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One depth image, copied out of the library (read-only)."""

    depth: np.ndarray  # (height, width) uint16, depth units; 0 = no depth
    depth_scale_m: float  # metres per depth unit
    intrinsics: DepthIntrinsics
    timestamp_ms: float  # device clock
    timestamp_domain: str  # rs.timestamp_domain member name
    frame_number: int
    received_monotonic: float  # host time.monotonic() when the reader got it, s

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    def depth_m(self) -> np.ndarray:
        """``(height, width)`` float32 metres, NaN where the camera has no depth."""
        metres = self.depth.astype(np.float32) * np.float32(self.depth_scale_m)
        metres[self.depth == 0] = np.nan
        return metres

    def deproject(
        self, u: float, v: float, depth_m: float | None = None
    ) -> tuple[float, float, float]:
        """Camera-frame point (x right, y down, z forward; metres) seen at pixel ``(u, v)``.

        ``depth_m`` defaults to the depth measured at that pixel; NaNs where there is none.
        """
        if depth_m is None:
            col, row = int(u), int(v)
            if not (0 <= col < self.width and 0 <= row < self.height):
                raise ValueError(f"pixel ({u}, {v}) outside {self.width}x{self.height}")
            counts = int(self.depth[row, col])
            if counts == 0:
                return (math.nan, math.nan, math.nan)
            depth_m = counts * self.depth_scale_m
        x, y, z = rs.rs2_deproject_pixel_to_point(self.intrinsics.to_rs(), [u, v], depth_m)
        return (float(x), float(y), float(z))


@dataclass(frozen=True)
class CameraStats:
    frames_received: int  # every frame the reader got, bad ones included
    bad_frames: int
    last_frame_monotonic: float | None  # host time.monotonic() of the last frame, s
    max_gap_s: float  # the longest time between two frames since the camera opened, s
    dropped_frames: int = 0  # frame numbers skipped between frames received
    frame_gaps: int = 0  # how often the numbers skipped ahead


class DepthSource(Protocol):
    """A device opened through its depth sensor rather than ``rs.pipeline``."""

    @property
    def device(self) -> Any:
        """An ``rs.device`` (e.g. ``rs.software_device``) with a z16 depth sensor."""


@dataclass(frozen=True)
class _BadFrame:
    reason: str
    frame_number: int
    received_monotonic: float


class _Stream:
    """An open depth stream: the queue it fills, the device behind it, how to stop it."""

    def __init__(
        self, queue: Any, device: Any, stop: Callable[[], None], *, ends: bool = False
    ) -> None:
        self.queue = queue
        self.device = device
        self.depth_sensor = _depth_sensor(device)
        self.depth_scale_m = _depth_scale(self.depth_sensor)
        self.serial = _info(device, rs.camera_info.serial_number)
        self.name = _info(device, rs.camera_info.name)
        self._stop = stop
        self._playback = device.as_playback() if ends else None

    def ended(self) -> bool:
        """True once a recording played without looping is at its end."""
        if self._playback is None:
            return False
        try:
            return bool(self._playback.current_status() == rs.playback_status.stopped)
        except RuntimeError:
            return False

    def present(self) -> bool:
        """False once the device is unplugged or its depth sensor no longer streams."""
        try:
            return bool(self.device.is_connected()) and bool(self.depth_sensor.get_active_streams())
        except RuntimeError:
            return False

    def stop(self) -> None:
        self._playback = None
        self._stop()


def _depth_profiles(sensor: Any) -> list[Any]:
    return [
        p
        for p in sensor.get_stream_profiles()
        if p.stream_type() == rs.stream.depth
        and p.format() == rs.format.z16
        and p.is_video_stream_profile()
    ]


def _depth_sensor(device: Any) -> Any:
    """The sensor streaming z16 depth. An ``rs.recorder`` wrapping a software device
    hands out plain sensors (``first_depth_sensor`` finds none), so look by stream."""
    for sensor in device.query_sensors():
        if sensor.is_depth_sensor() or _depth_profiles(sensor):
            return sensor
    raise RuntimeError("the device has no depth sensor")


def _depth_scale(sensor: Any) -> float:
    """Metres per z16 unit; the recorder's plain sensor still has the option."""
    if sensor.is_depth_sensor():
        return float(sensor.as_depth_sensor().get_depth_scale())
    return float(sensor.get_option(rs.option.depth_units))


def _describe(profiles: list[Any]) -> str:
    seen = []
    for p in profiles:
        vp = p.as_video_stream_profile()
        text = f"{vp.width()}x{vp.height()}@{p.fps()}"
        if text not in seen:
            seen.append(text)
    return ", ".join(seen) or "none"


def _info(device: Any, key: Any) -> str:
    try:
        return str(device.get_info(key)) if device.supports(key) else ""
    except RuntimeError:
        return ""


def _any_within(pixels: np.ndarray, lo: int, hi: int) -> bool:
    return bool(np.any((pixels >= lo) & (pixels <= hi)))


class RealSenseCamera:
    """Async depth camera: ``async with RealSenseCamera(cfg) as cam: f = await cam.next_frame()``.

    ``source`` selects a :class:`DepthSource` (the simulated twin) instead of the real
    device found through ``rs.pipeline``.
    """

    def __init__(
        self,
        config: CameraConfig | None = None,
        source: DepthSource | None = None,
        *,
        record_to: Path | str | None = None,
    ):
        self.config = config or CameraConfig()
        self._source = source
        self._record_to = Path(record_to) if record_to is not None else None
        self._name = self.config.device
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._opened: asyncio.Future[None] | None = None
        self._closing = False
        self._closed: asyncio.Event | None = None
        self._reader_done = asyncio.Event()
        self._fault: CameraFault | None = None
        # the reader thread's frames and counts, and the waiters it wakes, under _lock
        self._lock = threading.Lock()
        self._waiters: set[asyncio.Future[None]] = set()
        self._intrinsics: tuple[int, DepthIntrinsics] | None = None  # (profile uid, ...)
        self._newest: DepthFrame | _BadFrame | None = None
        self._newest_seq = 0
        self._returned_seq = 0
        self._latest: DepthFrame | None = None
        self._frames_received = 0
        self._bad_frames = 0
        self._last_rx: float | None = None
        self._max_gap_s = 0.0
        self._last_number: int | None = None
        self._dropped_frames = 0
        self._frame_gaps = 0
        self._ended = False
        self._opened_at = 0.0
        self._silence_reported = 0.0
        self._in_bad_streak = False
        self.depth_scale_m: float | None = None
        self.serial = ""
        self.product = ""

    # --- lifecycle ---------------------------------------------------------------------

    async def __aenter__(self) -> RealSenseCamera:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def open(self) -> None:
        """Start the stream; raises :class:`CameraTransportLost` when it cannot be opened."""
        if self._thread is not None or self._closing:
            raise RuntimeError("camera already opened or closed")
        self._loop = asyncio.get_running_loop()
        self._opened = self._loop.create_future()
        self._closed = asyncio.Event()
        self._reader_done = asyncio.Event()
        self._thread = threading.Thread(
            target=self._reader, args=(self._loop,), name="camera-reader"
        )
        self._thread.start()
        try:
            await self._opened
        except BaseException:
            await self.close()
            raise
        self._opened_at = time.monotonic()
        logger.info(
            "%s: %s serial %s depth %dx%d@%d z16, %.6f m/unit%s%s",
            self._name,
            self.product or "RealSense",
            self.serial or "?",
            self.config.width,
            self.config.height,
            self.config.fps,
            self.depth_scale_m or 0.0,
            f", playing {self.config.playback}" if self.config.playback else "",
            f", recording to {self._record_to}" if self._record_to else "",
        )

    async def close(self) -> None:
        """Stop the stream and join the reader; safe to call twice."""
        if self._closing:
            if self._closed is not None:
                await self._closed.wait()
            return
        self._closing = True
        self._stop.set()
        if self._opened is not None and not self._opened.done():
            self._opened.set_exception(CameraTransportLost(self._name, "closed while opening"))
        self._wake()
        thread = self._thread
        if thread is not None:
            try:
                async with asyncio.timeout(_CLOSE_JOIN_S):
                    await self._reader_done.wait()
            except TimeoutError:
                logger.error("%s: reader thread did not stop", self._name)
            # the reader's last act is posting _reader_done
            thread.join(timeout=0.5)
        if self._closed is not None:
            self._closed.set()

    # --- frames --------------------------------------------------------------------------

    async def next_frame(self) -> DepthFrame:
        """The next frame newer than the last one returned (the newest, if several came).

        Raises :class:`CameraSilent` when nothing arrived for ``frame_timeout_s``,
        :class:`CameraBadFrame` when the newest frame carries no usable depth,
        :class:`CameraPlaybackEnded` once a recording has ended, and
        :class:`CameraTransportLost` when the device is gone or the camera is closed.
        """
        loop = asyncio.get_running_loop()
        while True:
            self._check()
            waiter: asyncio.Future[None] = loop.create_future()
            with self._lock:
                item = self._newest if self._newest_seq > self._returned_seq else None
                self._returned_seq = self._newest_seq
                last_rx = self._last_rx
                if item is None:
                    # registered with the frames looked at: a frame after this wakes it
                    self._waiters.add(waiter)
            if item is not None:
                if isinstance(item, _BadFrame):
                    raise CameraBadFrame(self._name, f"frame {item.frame_number}: {item.reason}")
                return item
            try:
                if self._ended:
                    raise CameraPlaybackEnded(
                        self._name, f"the recording ended ({self.config.playback})"
                    )
                # measured from the last frame, or from the last CameraSilent raised
                since = max(last_rx or self._opened_at, self._silence_reported)
                remaining = since + self.config.frame_timeout_s - time.monotonic()
                if remaining <= 0:
                    self._silence_reported = time.monotonic()
                    raise CameraSilent(
                        self._name,
                        f"no depth frame for {time.monotonic() - since:.2f} s "
                        f"(timeout {self.config.frame_timeout_s} s)",
                    )
                await asyncio.wait({waiter}, timeout=remaining)
            finally:
                with self._lock:
                    self._waiters.discard(waiter)
                waiter.cancel()

    def latest(self) -> DepthFrame | None:
        """The newest good frame received so far, without waiting."""
        return self._latest

    @property
    def stats(self) -> CameraStats:
        with self._lock:
            return CameraStats(
                self._frames_received,
                self._bad_frames,
                self._last_rx,
                self._max_gap_s,
                self._dropped_frames,
                self._frame_gaps,
            )

    @property
    def playback_ended(self) -> bool:
        """Whether the recording played (without looping) has reached its end."""
        return self._ended

    @property
    def fault(self) -> CameraFault | None:
        """The latched transport fault, if the device is gone."""
        return self._fault

    def _check(self) -> None:
        if self._fault is not None:
            raise self._fault
        if self._closing or self._thread is None:
            raise CameraTransportLost(self._name, "camera is closed")

    def _wake(self, _: object = None) -> None:
        with self._lock:
            waiters = list(self._waiters)
        for waiter in waiters:
            if not waiter.done():
                waiter.set_result(None)

    # --- loop-side callbacks (run on the event loop) ----------------------------------------

    def _on_opened(self, stream: _Stream) -> None:
        self.depth_scale_m = stream.depth_scale_m
        self.serial = stream.serial
        self.product = stream.name
        if self._opened is not None and not self._opened.done():
            self._opened.set_result(None)

    def _on_open_failed(self, fault: CameraFault) -> None:
        if self._opened is not None and not self._opened.done():
            self._opened.set_exception(fault)

    def _on_ended(self, _: None) -> None:
        if not self._ended:
            logger.warning("%s: the recording %s ended", self._name, self.config.playback)
        self._ended = True
        self._wake()

    def _on_lost(self, fault: CameraFault) -> None:
        if self._opened is not None and not self._opened.done():
            self._opened.set_exception(fault)
            return
        if self._fault is None and not self._closing:
            logger.error("%s", fault)
            self._fault = fault
        self._wake()

    # --- reader thread ------------------------------------------------------------------

    def _on_item(self, item: DepthFrame | _BadFrame) -> bool:
        """Keep ``item`` and count it; a waiting :meth:`next_frame` is woken through
        ``self._loop``. False once that loop is closed."""
        with self._lock:
            self._frames_received += 1
            last, self._last_number = self._last_number, item.frame_number
            # a number at or below the last: a looped recording started over (or the
            # device's counter restarted), not a gap
            skipped = item.frame_number - last - 1 if last is not None else 0
            if skipped > 0:
                self._dropped_frames += skipped
                self._frame_gaps += 1
            if self._last_rx is not None:
                self._max_gap_s = max(self._max_gap_s, item.received_monotonic - self._last_rx)
            self._last_rx = item.received_monotonic
            first_bad = False
            if isinstance(item, _BadFrame):
                self._bad_frames += 1
                first_bad = not self._in_bad_streak
                self._in_bad_streak = True
            else:
                self._in_bad_streak = False
                self._latest = item
            self._newest = item
            self._newest_seq += 1
            waited = bool(self._waiters)
        if skipped > 0:
            logger.debug(
                "%s: frames %d-%d dropped",
                self._name,
                item.frame_number - skipped,
                item.frame_number - 1,
            )
        if isinstance(item, _BadFrame):
            level = logging.WARNING if first_bad else logging.DEBUG
            logger.log(level, "%s: bad frame %d: %s", self._name, item.frame_number, item.reason)
        if waited and self._loop is not None:
            return self._post(self._loop, self._wake, None)
        return True

    def _reader(self, loop: asyncio.AbstractEventLoop) -> None:
        stream: _Stream | None = None
        try:
            try:
                stream = self._open_stream()
            except CameraFault as fault:
                self._post(loop, self._on_open_failed, fault)
                return
            except RuntimeError as exc:
                self._post(
                    loop,
                    self._on_open_failed,
                    CameraTransportLost(self._name, f"cannot open depth stream: {exc}"),
                )
                return
            if not self._post(loop, self._on_opened, stream):
                return
            self._read_loop(loop, stream)
        except Exception as exc:
            logger.exception("%s: reader failed", self._name)
            self._post(
                loop, self._on_lost, CameraTransportLost(self._name, f"stream failed: {exc}")
            )
        finally:
            if stream is not None:
                try:
                    stream.stop()
                except RuntimeError as exc:
                    logger.debug("%s: stopping the stream: %s", self._name, exc)
            self._post(loop, lambda _: self._reader_done.set(), None)

    def _read_loop(self, loop: asyncio.AbstractEventLoop, stream: _Stream) -> None:
        ended = False
        while not self._stop.is_set():
            ok, frame = stream.queue.try_wait_for_frame(_POLL_MS)
            if not ok:
                if not stream.present():
                    self._post(
                        loop, self._on_lost, CameraTransportLost(self._name, "device is gone")
                    )
                    return
                # a played file at its end stays connected and streaming, and is
                # "stopped": the queue is empty, so every frame was posted before this
                if not ended and stream.ended():
                    ended = True
                    self._post(loop, self._on_ended, None)
                continue
            item = self._convert(frame, time.monotonic())
            del frame
            if not self._on_item(item):
                return

    def _post(
        self, loop: asyncio.AbstractEventLoop, callback: Callable[..., None], arg: Any
    ) -> bool:
        try:
            loop.call_soon_threadsafe(callback, arg)
        except RuntimeError:
            return False
        return True

    def _open_stream(self) -> _Stream:
        record = self._record_to
        if record is not None:
            if record.suffix != RECORD_SUFFIX:
                raise CameraFault(
                    self._name, f"cannot record to {record.name!r}: librealsense records .db3"
                )
            if record.exists():
                raise CameraFault(self._name, f"{record} exists; record to a new file")
            if not record.parent.is_dir():
                raise CameraFault(self._name, f"no folder {str(record.parent)!r}")
        if self._source is not None:
            device = self._source.device
            if record is not None:
                # the recorder is a device wrapping the source's: what streams through
                # its sensors is written (the file is complete once the sensor stops)
                device = rs.recorder(str(record), device)
            return self._open_source(device)
        return self._open_pipeline()

    def _open_pipeline(self) -> _Stream:
        cfg = self.config
        ctx = rs.context()
        rcfg = rs.config()
        if cfg.playback:
            path = str(Path(cfg.playback).expanduser())
            if self._record_to is not None:
                raise CameraFault(self._name, "cannot record while playing a recording")
            # the file's own device, to name its streams before the pipeline refuses them
            # (held while its profiles are read: they read 0x0 once it is freed)
            played = ctx.load_device(path)
            self._pick_profile(_depth_profiles(_depth_sensor(played)))
            del played
            ctx.unload_device(path)
            rcfg.enable_device_from_file(path, cfg.playback_loop)
        else:
            # rs.pipeline waits up to 15 s for an absent device; ask the context first
            devices = {_info(d, rs.camera_info.serial_number): d for d in ctx.query_devices()}
            if not devices:
                raise CameraTransportLost(self._name, "no RealSense device connected")
            if cfg.serial and cfg.serial not in devices:
                raise CameraTransportLost(
                    self._name, f"no RealSense with serial {cfg.serial!r} (found {list(devices)})"
                )
            serial = cfg.serial or next(iter(devices))
            self._pick_profile(_depth_profiles(_depth_sensor(devices[serial])))
            rcfg.enable_device(serial)
            if self._record_to is not None:
                rcfg.enable_record_to_file(str(self._record_to))
        rcfg.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        pipe = rs.pipeline(ctx)
        queue = rs.frame_queue(cfg.queue_size)
        profile = pipe.start(rcfg, queue)
        try:
            ends = bool(cfg.playback) and not cfg.playback_loop
            return _Stream(queue, profile.get_device(), pipe.stop, ends=ends)
        except RuntimeError:
            pipe.stop()
            raise

    def _open_source(self, device: Any) -> _Stream:
        cfg = self.config
        serial = _info(device, rs.camera_info.serial_number)
        if cfg.serial and serial != cfg.serial:
            raise CameraTransportLost(self._name, f"no device with serial {cfg.serial!r}")
        sensor = _depth_sensor(device)
        profile = self._pick_profile(_depth_profiles(sensor))
        queue = rs.frame_queue(cfg.queue_size)
        sensor.open(profile)
        try:
            sensor.start(queue)
        except RuntimeError:
            sensor.close()
            raise

        def stop() -> None:
            try:
                sensor.stop()
            finally:
                sensor.close()

        return _Stream(queue, device, stop)

    def _pick_profile(self, depth: list[Any]) -> Any:
        """The z16 depth profile of the configured size and rate, else
        :class:`CameraStreamMismatch` naming what the device offers."""
        cfg = self.config
        for p in depth:
            vp = p.as_video_stream_profile()
            if (vp.width(), vp.height(), p.fps()) == (cfg.width, cfg.height, cfg.fps):
                return p
        raise CameraStreamMismatch(
            self._name,
            f"no depth stream {cfg.width}x{cfg.height}@{cfg.fps} z16: the "
            f"{'recording' if cfg.playback else 'device'} offers {_describe(depth)} "
            "(set camera.width, height and fps to one of these)",
        )

    def _intrinsics_of(self, profile: Any) -> DepthIntrinsics:
        """A stream profile's intrinsics, read once per profile (its unique id)."""
        uid = int(profile.unique_id())
        if self._intrinsics is None or self._intrinsics[0] != uid:
            intr = profile.as_video_stream_profile().get_intrinsics()
            self._intrinsics = (uid, DepthIntrinsics.from_rs(intr))
        return self._intrinsics[1]

    def _convert(self, frame: Any, received: float) -> DepthFrame | _BadFrame:
        """Copy one library frame out; every check after arrival lives here, for both sources."""
        cfg = self.config
        number = int(frame.get_frame_number())
        if frame.is_frameset():
            # rs.pipeline delivers framesets, even with depth alone enabled
            frame = frame.as_frameset().get_depth_frame()
            if not frame:
                return _BadFrame("frameset without depth", number, received)
            number = int(frame.get_frame_number())
        if not frame.is_depth_frame():
            return _BadFrame("not a depth frame", number, received)
        depth = frame.as_depth_frame()
        w, h = int(depth.get_width()), int(depth.get_height())
        if (w, h) != (cfg.width, cfg.height):
            return _BadFrame(f"size {w}x{h}, configured {cfg.width}x{cfg.height}", number, received)
        # (h, w) uint16 view of the library's buffer; copied before the frame is released
        pixels = np.array(np.asanyarray(depth.get_data()), dtype=np.uint16, copy=True)
        pixels = pixels.reshape(h, w)
        pixels.setflags(write=False)
        scale = float(depth.get_units())
        # every 8th pixel of every 8th row first: a whole frame is checked only when that
        # finds no depth (at 15-30 fps the full checks were most of the reader's time)
        sparse = pixels[::8, ::8]
        if not (sparse.any() or pixels.any()):
            return _BadFrame("all pixels zero (no depth)", number, received)
        lo = math.ceil(cfg.min_depth_m / scale)
        hi = min(math.floor(cfg.max_depth_m / scale), _Z16_MAX)
        if not (_any_within(sparse, lo, hi) or _any_within(pixels, lo, hi)):
            return _BadFrame(
                f"no pixel within {cfg.min_depth_m}-{cfg.max_depth_m} m", number, received
            )
        return DepthFrame(
            depth=pixels,
            depth_scale_m=scale,
            intrinsics=self._intrinsics_of(depth.get_profile()),
            timestamp_ms=float(depth.get_timestamp()),
            timestamp_domain=str(depth.get_frame_timestamp_domain().name),
            frame_number=number,
            received_monotonic=received,
        )
