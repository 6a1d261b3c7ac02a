"""A simulated RealSense D435(i) depth camera on ``pyrealsense2.software_device``.

The twin is a library device, not a stand-in object: one depth sensor ("Stereo
Module") with one z16 video stream carrying the world camera's intrinsics
(Brown-Conrady with zero coefficients, as a D435 depth stream reports) and a
read-only ``depth_units`` option. A thread "sim-camera" renders
``world.render_depth()`` at the stream rate (wall clock) and pushes each image as a
``software_video_frame`` with a device timestamp (ms since :meth:`start`,
``hardware_clock`` domain) and a frame number; each frame shows the world at its
simulated time, read off the rig's clock (``clock``) under the world's lock as the frame
is rendered (:meth:`sim_time_of`: while an avalanche is computed that time stands still
and the frames show the slope as it was at the dig). Whoever opens the sensor and starts it
into a frame queue receives the frames exactly as from a camera; frames pushed while
nobody streams are dropped by the library.

Pass the twin as ``source`` to :class:`drivers.realsense.RealSenseCamera`; it exposes
the ``device`` that driver opens.

Faults, injectable at run time from any thread:

- :meth:`pause` / :meth:`resume`: no frames (the driver's frame timeout);
- :meth:`send_zero_frames`: every pixel 0, "no depth" (lens covered, emitter blinded);
- :meth:`send_invalid_frames`: every pixel outside the D435 range of about 0.1-10 m,
  i.e. a frame with no valid depth anywhere: all 0xFFFF (65.5 m at 1 mm units), or,
  when the depth unit is too fine for 0xFFFF to exceed 10 m, all 1 count (below the
  minimum range);
- :meth:`drop_frames`: the next frames are numbered but never sent (lost on the cable);
- :meth:`unplug`: the depth sensor stops and closes, as when the cable is pulled.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from types import TracebackType
from typing import Any

import numpy as np
import pyrealsense2 as rs

from drivers.sim.clock import SimClock
from drivers.sim.world import DepthCameraModel, FlatWorld, World

logger = logging.getLogger(__name__)

D435_MAX_RANGE_M = 10.0
_Z16_MAX = 0xFFFF
_KEEP_BUFFERS = 8
_SIM_TIMES = 256  # frames whose simulated time is kept
# Wall seconds a frame waits for the emulators to report their motion up to its
# simulated time (a thread the OS did not run); then it is rendered as the world is.
_CURRENT_WAIT_S = 0.05


class RealSenseTwin:
    """``with RealSenseTwin() as twin: RealSenseCamera(cfg, source=twin)``."""

    def __init__(
        self,
        world: World | None = None,
        camera: DepthCameraModel | None = None,
        fps: int | None = None,
        serial: str = "SIM-D435",
        clock: SimClock | None = None,
    ) -> None:
        if world is None:
            world = FlatWorld(camera)
        self.world = world
        # the rig's clock: the world's (a LockedWorld's) unless given
        self.clock: SimClock = clock or getattr(world, "clock", None) or SimClock()
        self._sim_times: collections.OrderedDict[int, float] = collections.OrderedDict()
        self.camera = camera or world.camera
        self.fps = int(fps if fps is not None else self.camera.fps)
        if self.fps <= 0:
            raise ValueError("fps must be > 0")
        self.serial = serial
        self.frames_sent = 0
        self.frames_behind = 0  # rendered before every emulator had caught up with them
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._paused = False
        self._unplugged = False
        self._zero = False
        self._invalid = False
        self._drop = 0
        self._frame_number = 0
        self._t0 = time.monotonic()
        # the library may read a frame's pixels until it releases the frame
        self._keep: collections.deque[tuple[np.ndarray, Any]] = collections.deque(
            maxlen=_KEEP_BUFFERS
        )
        self.device, self.sensor, self.profile = self._build_device()

    def _build_device(self) -> tuple[Any, Any, Any]:
        cam = self.camera
        device = rs.software_device()
        device.register_info(rs.camera_info.name, "Intel RealSense D435I (simulated)")
        device.register_info(rs.camera_info.serial_number, self.serial)
        device.register_info(rs.camera_info.product_line, "D400")
        sensor = device.add_sensor("Stereo Module")
        intr = rs.intrinsics()
        intr.width = cam.width
        intr.height = cam.height
        intr.fx = cam.fx
        intr.fy = cam.fy
        intr.ppx = cam.ppx
        intr.ppy = cam.ppy
        intr.model = rs.distortion.brown_conrady
        intr.coeffs = [0.0, 0.0, 0.0, 0.0, 0.0]
        stream = rs.video_stream()
        stream.type = rs.stream.depth
        stream.index = 0
        stream.uid = 0
        stream.width = cam.width
        stream.height = cam.height
        stream.fps = self.fps
        stream.bpp = 2  # z16
        stream.fmt = rs.format.z16
        stream.intrinsics = intr
        profile = sensor.add_video_stream(stream).as_video_stream_profile()
        sensor.add_read_only_option(rs.option.depth_units, cam.depth_unit_m)
        return device, sensor, profile

    # --- lifecycle ---------------------------------------------------------------------

    def __enter__(self) -> RealSenseTwin:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def start(self) -> None:
        if self._closed:
            raise RuntimeError("twin is closed")
        if self._thread is not None:
            return
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop rendering, join the thread and take the device away; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            self._take_sensor_down()
            self._keep.clear()

    # --- fault injection (any thread) ------------------------------------------------------

    def pause(self) -> None:
        with self._lock:
            self._paused = True

    def resume(self) -> None:
        with self._lock:
            self._paused = False

    def send_zero_frames(self, on: bool = True) -> None:
        with self._lock:
            self._zero = on

    def send_invalid_frames(self, on: bool = True) -> None:
        with self._lock:
            self._invalid = on

    def drop_frames(self, n: int) -> None:
        """The next ``n`` frames are rendered and numbered but not sent."""
        with self._lock:
            self._drop += n

    def unplug(self) -> None:
        """The depth sensor stops and closes; no more frames until a new twin."""
        with self._lock:
            self._unplugged = True
            self._take_sensor_down()

    @property
    def invalid_counts(self) -> int:
        """The z16 value of every pixel in an invalid frame (outside the D435 range)."""
        if _Z16_MAX * self.camera.depth_unit_m > D435_MAX_RANGE_M:
            return _Z16_MAX
        return 1

    # --- rendering thread -----------------------------------------------------------------

    def _take_sensor_down(self) -> None:
        # raises when the sensor is already stopped/closed (by its client or before)
        for step in (self.sensor.stop, self.sensor.close):
            with contextlib.suppress(RuntimeError):
                step()

    def _run(self) -> None:
        period = 1.0 / self.fps  # s
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            exposure = next_t  # the sensor's clock: frames on a regular grid
            next_t += period
            now = time.monotonic()
            if now - next_t > period:
                next_t = now + period
            try:
                self._tick(exposure)
            except Exception:
                logger.exception("camera twin: frame failed")

    def sim_time_of(self, frame_number: int) -> float | None:
        """The simulated time (s, the rig's clock) of the world frame ``frame_number``
        shows; None for a frame not among the last few hundred."""
        with self._lock:
            return self._sim_times.get(frame_number)

    @property
    def frames_numbered(self) -> int:
        """The number of the last frame rendered (sent or not); read under the world's
        lock, every frame numbered above it was rendered from a later world."""
        with self._lock:
            return self._frame_number

    def _tick(self, exposure: float) -> None:
        with self._lock:
            if self._paused or self._unplugged:
                return
            zero, invalid = self._zero, self._invalid
        cam = self.camera
        # The frame shows the world at the simulated time of its exposure: first the
        # emulators report their motion up to it (a leg's last step, say), then the world
        # is rendered with those reports applied.
        sim_t = self.clock.now()
        wait_current = getattr(self.world, "wait_current", None)
        if wait_current is not None and not wait_current(sim_t, _CURRENT_WAIT_S):
            self.frames_behind += 1
        # Rendered and numbered under the world's lock (a LockedWorld's): whoever reads
        # frames_numbered under that lock knows every later number shows a later world.
        with getattr(self.world, "lock", None) or contextlib.nullcontext():
            if zero:
                depth = np.zeros((cam.height, cam.width), dtype=np.uint16)
            elif invalid:
                depth = np.full((cam.height, cam.width), self.invalid_counts, dtype=np.uint16)
            else:
                depth = np.ascontiguousarray(self.world.render_depth(), dtype=np.uint16)
            with self._lock:
                self._frame_number += 1
                number = self._frame_number
                self._sim_times[number] = sim_t
                if len(self._sim_times) > _SIM_TIMES:
                    self._sim_times.popitem(last=False)
        if depth.shape != (cam.height, cam.width):
            logger.error(
                "camera twin: world rendered %s, stream is %dx%d; frame dropped",
                depth.shape,
                cam.width,
                cam.height,
            )
            return
        with self._lock:
            if self._paused or self._unplugged:
                return
            if self._drop > 0:
                self._drop -= 1
                return
            frame = rs.software_video_frame()
            frame.pixels = depth
            frame.bpp = 2
            frame.stride = cam.width * 2  # bytes per row
            frame.timestamp = (exposure - self._t0) * 1000.0  # ms, device clock
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = number
            frame.depth_units = cam.depth_unit_m
            frame.profile = self.profile
            self._keep.append((depth, frame))
            self.sensor.on_video_frame(frame)
            self.frames_sent += 1
