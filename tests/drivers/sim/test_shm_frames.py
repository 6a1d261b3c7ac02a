"""The shared-memory frame ring and the daemon's twin fed from it."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from drivers.faults import CameraSilent
from drivers.realsense import CameraConfig, RealSenseCamera
from drivers.sim.realsense_twin import RealSenseTwin
from drivers.sim.shm_frames import (
    FrameRingReader,
    FrameRingWriter,
    RingError,
    RingFeeder,
    ShmDepthTwin,
)
from drivers.sim.world import DepthCameraModel, FlatWorld

SMALL = DepthCameraModel(width=64, height=48, fps=30)


def test_frames_go_through_with_number_and_timestamp() -> None:
    writer = FrameRingWriter(SMALL, slots=3)
    try:
        reader = FrameRingReader(writer.name)
        assert (reader.width, reader.height, reader.fps) == (64, 48, 30)
        assert reader.read() is None  # nothing written yet
        for i in range(5):
            depth = np.full((48, 64), 600 + i, np.uint16)
            assert writer.write(depth, frame_number=10 + i, timestamp_ms=66.7 * i) == i + 1
        got = reader.read(after=0)
        assert got is not None
        assert (got.seq, got.frame_number) == (5, 14)
        assert got.timestamp_ms == pytest.approx(66.7 * 4)
        assert np.all(got.depth == 604)
        assert reader.read(after=5) is None  # nothing newer
        reader.close()
    finally:
        writer.close()


def test_a_slot_being_overwritten_is_a_torn_read_not_a_frame() -> None:
    writer = FrameRingWriter(SMALL, slots=2)
    try:
        reader = FrameRingReader(writer.name)
        writer.write(np.zeros((48, 64), np.uint16), 1, 0.0)
        writer.write(np.zeros((48, 64), np.uint16), 2, 0.0)
        # the writer starts frame 4 in the slot of frame 2 (4 % 2 == 2 % 2), not finished
        writer.begin(4)
        assert reader.read(after=1) is None
        assert reader.torn == 1
        writer.finish(4, 4, 0.0)
        got = reader.read(after=2)
        assert got is not None and got.frame_number == 4
        reader.close()
    finally:
        writer.close()


def test_a_missing_or_foreign_segment_is_refused() -> None:
    with pytest.raises(RingError, match="simulator running"):
        FrameRingReader("grainctl-depth-no-such-ring")
    from multiprocessing import shared_memory

    other = shared_memory.SharedMemory(create=True, size=4096)
    try:
        with pytest.raises(RingError, match="not a version"):
            FrameRingReader(other.name)
    finally:
        other.close()
        other.unlink()


def test_the_writer_unlinks_its_segment() -> None:
    writer = FrameRingWriter(SMALL)
    name = writer.name
    writer.close()
    with pytest.raises(RingError):
        FrameRingReader(name)


async def test_camera_driver_reads_the_simulators_frames_through_the_ring() -> None:
    """Simulator side (twin -> feeder -> ring) and daemon side (ring -> twin -> driver),
    here in one process; then the writer stops: the driver's frame timeout."""
    model = DepthCameraModel(fps=15)
    sim_twin = RealSenseTwin(FlatWorld(model), camera=model)
    writer = FrameRingWriter(model)
    feeder = RingFeeder(sim_twin, writer)
    feeder.start()
    sim_twin.start()
    daemon_twin = ShmDepthTwin(writer.name, model)
    daemon_twin.start()
    cam = RealSenseCamera(CameraConfig(frame_timeout_s=0.5), source=daemon_twin)
    try:
        await cam.open()
        first = await cam.next_frame()
        second = await cam.next_frame()
        assert second.frame_number > first.frame_number
        assert first.depth.shape == (480, 640)
        assert np.array_equal(first.depth, FlatWorld(model).render_depth())
        with sim_twin._lock:
            numbered = sim_twin._frame_number
        assert second.frame_number <= numbered  # the simulator's own numbers
        feeder.close()  # the simulator stops writing
        sim_twin.close()
        t0 = time.monotonic()
        with pytest.raises(CameraSilent):
            while time.monotonic() - t0 < 5.0:
                await cam.next_frame()
        await asyncio.sleep(0)
    finally:
        await cam.close()
        daemon_twin.close()
        feeder.close()
        sim_twin.close()
        writer.close()
