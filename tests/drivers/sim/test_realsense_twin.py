"""The RealSense twin read through the plain library (no driver): a sensor and a frame queue."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pyrealsense2 as rs
import pytest

from drivers.sim.realsense_twin import RealSenseTwin
from drivers.sim.world import DepthCameraModel, FlatWorld


@contextmanager
def streaming(twin: RealSenseTwin, size: int = 8) -> Iterator[Any]:
    sensor = twin.device.first_depth_sensor()
    queue = rs.frame_queue(size)
    sensor.open(twin.profile)
    sensor.start(queue)
    try:
        yield queue
    finally:
        try:
            sensor.stop()
            sensor.close()
        except RuntimeError:
            pass


def take(queue: Any, n: int) -> list[tuple[int, float, np.ndarray]]:
    out = []
    for _ in range(n):
        f = queue.wait_for_frame(1000).as_depth_frame()
        out.append((f.get_frame_number(), f.get_timestamp(), np.asanyarray(f.get_data()).copy()))
        del f
    return out


def test_device_describes_a_d435_depth_sensor() -> None:
    camera = DepthCameraModel(depth_unit_m=0.0001)
    with RealSenseTwin(camera=camera, serial="SIM-42") as twin:
        assert twin.device.get_info(rs.camera_info.serial_number) == "SIM-42"
        sensor = twin.device.first_depth_sensor()
        assert sensor.is_depth_sensor()
        assert sensor.as_depth_sensor().get_depth_scale() == pytest.approx(0.0001)
        assert sensor.is_option_read_only(rs.option.depth_units)
        with pytest.raises(RuntimeError):
            sensor.set_option(rs.option.depth_units, 0.001)
        (profile,) = sensor.get_stream_profiles()
        vp = profile.as_video_stream_profile()
        assert (vp.stream_type(), vp.format(), vp.width(), vp.height(), vp.fps()) == (
            rs.stream.depth,
            rs.format.z16,
            640,
            480,
            15,
        )
        intr = vp.get_intrinsics()
        assert (intr.fx, intr.fy, intr.ppx, intr.ppy) == (385.0, 385.0, 320.0, 240.0)
        assert intr.model == rs.distortion.brown_conrady
        assert list(intr.coeffs) == [0.0] * 5


def test_frames_carry_the_world_with_consecutive_numbers_and_clock() -> None:
    world = FlatWorld(distance_mm=432.0)
    with RealSenseTwin(world, fps=30) as twin, streaming(twin) as queue:
        got = take(queue, 6)
    numbers = [n for n, _, _ in got]
    stamps = [t for _, t, _ in got]
    assert numbers == list(range(numbers[0], numbers[0] + 6))
    periods = np.diff(stamps)
    assert np.all(periods > 0)
    assert float(np.mean(periods)) == pytest.approx(1000.0 / 30, rel=0.15)
    for _, _, depth in got:
        assert np.array_equal(depth, world.render_depth())


def test_zero_and_invalid_frames() -> None:
    with RealSenseTwin(fps=30) as twin, streaming(twin, size=1) as queue:
        twin.send_zero_frames(True)
        time.sleep(0.1)
        queue.wait_for_frame(1000)
        ((_, _, depth),) = take(queue, 1)
        assert not depth.any()
        twin.send_zero_frames(False)
        twin.send_invalid_frames(True)
        time.sleep(0.1)
        queue.wait_for_frame(1000)
        ((_, _, depth),) = take(queue, 1)
        assert np.all(depth == 0xFFFF)
        twin.send_invalid_frames(False)
        time.sleep(0.1)
        queue.wait_for_frame(1000)
        ((_, _, depth),) = take(queue, 1)
        assert np.all(depth == 600)


def test_invalid_value_is_outside_the_d435_range_at_any_unit() -> None:
    for unit in (0.001, 0.0001, 0.00005):
        twin = RealSenseTwin(camera=DepthCameraModel(depth_unit_m=unit))
        value_m = twin.invalid_counts * unit
        assert value_m > 10.0 or value_m < 0.1
        twin.close()


def test_pause_stops_frames_and_resume_restarts_them() -> None:
    with RealSenseTwin(fps=30) as twin, streaming(twin) as queue:
        take(queue, 1)
        twin.pause()
        time.sleep(0.05)
        while queue.poll_for_frame():
            pass
        ok, _ = queue.try_wait_for_frame(300)
        assert not ok
        twin.resume()
        assert take(queue, 1)


def test_unplug_closes_the_sensor() -> None:
    with RealSenseTwin(fps=30) as twin, streaming(twin) as queue:
        take(queue, 1)
        sensor = twin.device.first_depth_sensor()
        assert sensor.get_active_streams()
        twin.unplug()
        assert not sensor.get_active_streams()
        sent = twin.frames_sent
        time.sleep(0.15)
        assert twin.frames_sent == sent


def test_close_twice_joins_the_thread() -> None:
    twin = RealSenseTwin()
    twin.start()
    assert [t for t in threading.enumerate() if t.name == "sim-camera"]
    twin.close()
    twin.close()
    assert not [t for t in threading.enumerate() if t.name == "sim-camera"]
    with pytest.raises(RuntimeError):
        twin.start()


def test_rejects_bad_fps() -> None:
    with pytest.raises(ValueError, match="fps"):
        RealSenseTwin(fps=0)
