"""RealSenseCamera against the software-device twin through the real library.

The bodies taking the ``rig`` fixture also run on a real D435(i):
``GRAINCTL_HW_CAMERA=<serial> pytest -m hardware tests/drivers/test_realsense.py``.
Fault-injection tests need the twin and run on it only.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import statistics
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyrealsense2 as rs
import pytest

from drivers.faults import (
    CameraBadFrame,
    CameraFault,
    CameraPlaybackEnded,
    CameraSilent,
    CameraStreamMismatch,
    CameraTransportLost,
    DeviceFault,
)
from drivers.realsense import CameraConfig, DepthFrame, RealSenseCamera
from drivers.sim.realsense_twin import RealSenseTwin
from drivers.sim.world import DepthCameraModel, FlatWorld

HW_CAMERA = os.environ.get("GRAINCTL_HW_CAMERA", "")
FAST = 0.4  # s, frame timeout for tests that do not measure the default


@dataclass
class Rig:
    twin: RealSenseTwin | None
    serial: str = ""

    def camera(self, **overrides: Any) -> RealSenseCamera:
        cfg = replace(CameraConfig(serial=self.serial, frame_timeout_s=FAST), **overrides)
        return RealSenseCamera(cfg, source=self.twin)


@pytest.fixture(params=["sim", pytest.param("hw", marks=pytest.mark.hardware)])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    if request.param == "hw":
        if not HW_CAMERA:
            pytest.skip("set GRAINCTL_HW_CAMERA to the camera's serial number")
        yield Rig(None, HW_CAMERA)
        return
    with RealSenseTwin() as twin:
        yield Rig(twin)


@pytest.fixture
def twin() -> Iterator[RealSenseTwin]:
    with RealSenseTwin() as t:
        yield t


def sim_camera(twin: RealSenseTwin, **overrides: Any) -> RealSenseCamera:
    return RealSenseCamera(replace(CameraConfig(frame_timeout_s=FAST), **overrides), source=twin)


async def frames(cam: RealSenseCamera, n: int) -> list[DepthFrame]:
    return [await cam.next_frame() for _ in range(n)]


class Ticker:
    """Counts event-loop ticks and the gaps between them."""

    def __init__(self, period_s: float = 0.005) -> None:
        self.period_s = period_s
        self.ticks = 0
        self.max_gap_s = 0.0
        self.gaps: list[float] = []
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(self.period_s)
            now = time.monotonic()
            self.max_gap_s = max(self.max_gap_s, now - last)
            self.gaps.append(now - last)
            self.ticks += 1
            last = now

    async def __aenter__(self) -> Ticker:
        self._task = asyncio.create_task(self._run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await self._task


# --- on the twin and on hardware -------------------------------------------------------


async def test_frames_arrive_at_configured_rate_and_size(rig: Rig) -> None:
    async with rig.camera() as cam:
        got = await frames(cam, 12)
    cfg = cam.config
    for f in got:
        assert f.depth.shape == (cfg.height, cfg.width)
        assert f.depth.dtype == np.uint16
        assert f.depth_scale_m == pytest.approx(cam.depth_scale_m)
    numbers = [f.frame_number for f in got]
    stamps = [f.timestamp_ms for f in got]
    received = [f.received_monotonic for f in got]
    assert all(b > a for a, b in itertools.pairwise(numbers))
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert all(b >= a for a, b in itertools.pairwise(received))
    span = numbers[-1] - numbers[0]
    host_fps = span / (received[-1] - received[0])
    device_period_ms = (stamps[-1] - stamps[0]) / span
    assert host_fps == pytest.approx(cfg.fps, rel=0.2)
    assert device_period_ms == pytest.approx(1000.0 / cfg.fps, rel=0.1)


async def test_intrinsics_and_depth_scale_are_plausible(rig: Rig) -> None:
    async with rig.camera() as cam:
        f = await cam.next_frame()
    intr = f.intrinsics
    assert (intr.width, intr.height) == (640, 480)
    assert 300.0 < intr.fx < 700.0 and 300.0 < intr.fy < 700.0
    assert 0.0 < intr.ppx < intr.width and 0.0 < intr.ppy < intr.height
    assert intr.model in {"brown_conrady", "inverse_brown_conrady", "none"}
    assert len(intr.coeffs) == 5
    assert cam.depth_scale_m is not None and 1e-5 <= cam.depth_scale_m <= 1e-2
    assert f.depth_scale_m == pytest.approx(cam.depth_scale_m)


async def test_waiting_does_not_block_the_loop(rig: Rig) -> None:
    async with rig.camera() as cam, Ticker() as ticker:
        t0 = time.monotonic()
        await frames(cam, 8)
        elapsed = time.monotonic() - t0
    assert ticker.ticks >= elapsed / 0.005 / 3
    # a blocking wait would hold the loop about a frame period (67 ms) at every frame;
    # the median, since a loaded host pauses the loop now and then whatever it runs
    assert statistics.median(ticker.gaps) < 4 * ticker.period_s, ticker.gaps


async def test_latest_and_stats_follow_the_stream(rig: Rig) -> None:
    async with rig.camera() as cam:
        got = await frames(cam, 4)
        latest = cam.latest()
        stats = cam.stats
    assert latest is not None and latest.frame_number >= got[-1].frame_number
    assert stats.frames_received >= 4
    assert stats.bad_frames == 0
    assert stats.last_frame_monotonic is not None
    assert stats.last_frame_monotonic >= got[-1].received_monotonic


async def test_close_twice_and_use_after_close(rig: Rig) -> None:
    cam = rig.camera()
    async with cam:
        await cam.next_frame()
    await cam.close()
    await cam.close()
    with pytest.raises(CameraTransportLost):
        await cam.next_frame()
    assert not [t for t in threading.enumerate() if t.name == "camera-reader"]


async def test_absent_serial_is_transport_lost_fast() -> None:
    t0 = time.monotonic()
    with pytest.raises(CameraTransportLost):
        async with RealSenseCamera(CameraConfig(serial="no-such-camera-0000")):
            pass
    assert time.monotonic() - t0 < 2.0


# --- twin only: exact values ------------------------------------------------------------


async def test_flat_world_reads_back_exactly() -> None:
    world = FlatWorld(distance_mm=600.0)
    with RealSenseTwin(world) as twin:
        async with sim_camera(twin) as cam:
            f = await cam.next_frame()
    assert np.array_equal(f.depth, world.render_depth())
    assert f.depth_scale_m == pytest.approx(0.001)
    metres = f.depth_m()
    assert metres.dtype == np.float32
    assert np.allclose(metres, 0.6)
    intr = f.intrinsics
    cam_model = world.camera
    assert (intr.fx, intr.fy, intr.ppx, intr.ppy) == (
        cam_model.fx,
        cam_model.fy,
        cam_model.ppx,
        cam_model.ppy,
    )
    assert intr.model == "brown_conrady"
    assert intr.coeffs == (0.0, 0.0, 0.0, 0.0, 0.0)
    assert f.timestamp_domain == "hardware_clock"


async def test_deprojection_of_principal_point_and_corner() -> None:
    with RealSenseTwin(FlatWorld(distance_mm=600.0)) as twin:
        async with sim_camera(twin) as cam:
            f = await cam.next_frame()
    assert f.deproject(320.0, 240.0) == pytest.approx((0.0, 0.0, 0.6), abs=1e-6)
    x, y, z = f.deproject(0.0, 0.0)
    assert (x, y, z) == pytest.approx((-320.0 / 385.0 * 0.6, -240.0 / 385.0 * 0.6, 0.6), rel=1e-5)
    assert f.deproject(100.0, 50.0, depth_m=1.0)[2] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="outside"):
        f.deproject(640.0, 0.0)


async def test_depth_units_come_from_the_device() -> None:
    camera = DepthCameraModel(depth_unit_m=0.0001)
    world = FlatWorld(camera, distance_mm=555.0)
    with RealSenseTwin(world) as twin:
        async with sim_camera(twin) as cam:
            f = await cam.next_frame()
    assert cam.depth_scale_m == pytest.approx(0.0001)
    assert f.depth_scale_m == pytest.approx(0.0001)
    assert int(f.depth[240, 320]) == 5550
    assert float(f.depth_m()[240, 320]) == pytest.approx(0.555, rel=1e-5)


async def test_holes_read_as_nan_and_deproject_to_nan() -> None:
    class HoleyWorld(FlatWorld):
        def render_depth(self) -> np.ndarray:
            depth = super().render_depth()
            depth[:10, :10] = 0
            return depth

    with RealSenseTwin(HoleyWorld()) as twin:
        async with sim_camera(twin) as cam:
            f = await cam.next_frame()
    metres = f.depth_m()
    assert np.isnan(metres[:10, :10]).all()
    assert not np.isnan(metres[10:, :]).any()
    assert all(math.isnan(c) for c in f.deproject(5.0, 5.0))


def test_framesets_as_rs_pipeline_delivers_them_convert_alike() -> None:
    with RealSenseTwin(fps=30) as twin:
        sensor = twin.device.first_depth_sensor()
        syncer = rs.syncer()
        sensor.open(twin.profile)
        sensor.start(syncer)
        try:
            frameset = syncer.wait_for_frames(1000)
            plain = frameset.get_depth_frame()
            assert frameset.is_frameset()
            cam = RealSenseCamera(CameraConfig(), source=twin)
            via_set = cam._convert(frameset, 1.0)
            direct = cam._convert(plain, 1.0)
        finally:
            sensor.stop()
            sensor.close()
    assert isinstance(via_set, DepthFrame) and isinstance(direct, DepthFrame)
    assert via_set.frame_number == direct.frame_number
    assert np.array_equal(via_set.depth, direct.depth)
    assert via_set.intrinsics == direct.intrinsics


# --- twin only: faults ------------------------------------------------------------------


async def test_pause_is_silent_within_default_timeout_then_recovers(twin: RealSenseTwin) -> None:
    async with RealSenseCamera(CameraConfig(), source=twin) as cam:
        before = await cam.next_frame()
        async with Ticker() as ticker:
            twin.pause()
            t0 = time.monotonic()
            with pytest.raises(CameraSilent) as info:
                while True:
                    await cam.next_frame()
            elapsed = time.monotonic() - t0
        assert 1.8 <= elapsed <= 2.2
        assert isinstance(info.value, DeviceFault) and info.value.device == "camera"
        assert ticker.ticks > 100 and ticker.max_gap_s < 0.25
        assert cam.stats.max_gap_s < 0.5  # the silence is not over yet
        twin.resume()
        after = await cam.next_frame()
    assert after.frame_number > before.frame_number
    assert cam.stats.max_gap_s >= 1.8  # the pause, once a frame came after it


async def test_silent_from_the_start(twin: RealSenseTwin) -> None:
    twin.pause()
    async with sim_camera(twin) as cam:
        t0 = time.monotonic()
        with pytest.raises(CameraSilent):
            await cam.next_frame()
        assert FAST - 0.05 <= time.monotonic() - t0 <= FAST + 0.2
        assert cam.latest() is None
        assert cam.stats.frames_received == 0


async def test_repeated_silence_waits_a_full_timeout_again(twin: RealSenseTwin) -> None:
    async with sim_camera(twin) as cam:
        await cam.next_frame()
        twin.pause()
        with pytest.raises(CameraSilent):
            while True:
                await cam.next_frame()
        t0 = time.monotonic()
        with pytest.raises(CameraSilent):
            await cam.next_frame()
        assert time.monotonic() - t0 >= FAST - 0.05


async def test_zero_frames_are_bad_and_counted(twin: RealSenseTwin) -> None:
    async with sim_camera(twin) as cam:
        good = await cam.next_frame()
        twin.send_zero_frames(True)
        with pytest.raises(CameraBadFrame, match="zero"):
            for _ in range(5):
                await cam.next_frame()
        with pytest.raises(CameraBadFrame):
            await cam.next_frame()
        assert cam.stats.bad_frames >= 2
        latest = cam.latest()
        assert latest is not None and latest.frame_number >= good.frame_number
        assert latest.depth.any()
        twin.send_zero_frames(False)
        for _ in range(5):
            try:
                recovered = await cam.next_frame()
                break
            except CameraBadFrame:
                continue
        else:
            pytest.fail("no good frame after zero frames stopped")
    assert recovered.frame_number > good.frame_number
    assert recovered.depth.any()


async def test_invalid_frames_are_bad(twin: RealSenseTwin) -> None:
    assert twin.invalid_counts == 0xFFFF
    async with sim_camera(twin) as cam:
        await cam.next_frame()
        twin.send_invalid_frames(True)
        with pytest.raises(CameraBadFrame, match="no pixel within"):
            for _ in range(5):
                await cam.next_frame()
        assert cam.stats.bad_frames >= 1


async def test_stream_of_another_size_is_refused_at_open() -> None:
    # the twin streams 320x240, the config asks for 640x480: refused at open, naming both
    small = DepthCameraModel(width=320, height=240, ppx=160.0, ppy=120.0)
    with RealSenseTwin(camera=small) as twin:
        with pytest.raises(CameraStreamMismatch, match=r"640x480@15.*320x240@15"):
            async with sim_camera(twin):
                pass
        async with sim_camera(twin, width=320, height=240) as cam:
            f = await cam.next_frame()
    assert f.depth.shape == (240, 320)


async def test_stream_of_another_rate_is_refused_at_open() -> None:
    with (
        RealSenseTwin(fps=30) as twin,
        pytest.raises(CameraStreamMismatch, match=r"640x480@15.*640x480@30"),
    ):
        async with sim_camera(twin):
            pass


async def test_unplug_is_transport_lost_and_latched(twin: RealSenseTwin) -> None:
    async with sim_camera(twin, frame_timeout_s=2.0) as cam:
        await cam.next_frame()
        twin.unplug()
        t0 = time.monotonic()
        with pytest.raises(CameraTransportLost):
            while True:
                await cam.next_frame()
        assert time.monotonic() - t0 < 1.0
        assert isinstance(cam.fault, CameraTransportLost)
        with pytest.raises(CameraTransportLost):
            await cam.next_frame()
    assert not [t for t in threading.enumerate() if t.name == "camera-reader"]


async def test_source_with_another_serial_is_refused(twin: RealSenseTwin) -> None:
    with pytest.raises(CameraTransportLost, match="serial"):
        async with sim_camera(twin, serial="SOMETHING-ELSE"):
            pass
    async with sim_camera(twin, serial="SIM-D435") as cam:
        await cam.next_frame()
        assert cam.serial == "SIM-D435"


async def test_twin_closed_under_the_driver_is_transport_lost() -> None:
    twin = RealSenseTwin()
    twin.start()
    try:
        async with sim_camera(twin) as cam:
            await cam.next_frame()
            twin.close()
            with pytest.raises(CameraTransportLost):
                while True:
                    await cam.next_frame()
    finally:
        twin.close()


async def test_frames_nobody_waits_for_are_kept_without_waking_the_loop(
    twin: RealSenseTwin, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with sim_camera(twin) as cam:
        await cam.next_frame()
        loop = asyncio.get_running_loop()
        posted: list[Any] = []
        real = loop.call_soon_threadsafe

        def counted(callback: Any, *args: Any) -> Any:
            posted.append(callback)
            return real(callback, *args)

        monkeypatch.setattr(loop, "call_soon_threadsafe", counted)
        n0 = cam.stats.frames_received
        deadline = time.monotonic() + 5.0
        while cam.stats.frames_received < n0 + 3:
            assert time.monotonic() < deadline, "no frames"
            await asyncio.sleep(0.01)
        assert posted == []  # counted and kept, the loop left alone
        latest = cam.latest()
        assert latest is not None and latest.frame_number >= n0 + 3
        kept = await cam.next_frame()  # the newest, returned without a wait
        assert kept.frame_number >= latest.frame_number and posted == []
        newer = await cam.next_frame()  # waits: the next frame wakes it
        assert newer.frame_number > kept.frame_number
        assert posted


# --- frame-number gaps -------------------------------------------------------------------


async def test_frames_the_camera_dropped_are_counted(twin: RealSenseTwin) -> None:
    async with sim_camera(twin) as cam:
        first = await cam.next_frame()
        twin.drop_frames(3)
        got = await frames(cam, 6)
        stats = cam.stats
    # numbers were skipped: the driver saw the gap, though no frame told it so
    assert any(b.frame_number - a.frame_number > 3 for a, b in itertools.pairwise([first, *got]))
    assert stats.dropped_frames >= 3
    assert stats.frame_gaps >= 1
    assert stats.frames_received >= 7


async def test_no_gap_counted_in_an_unbroken_stream() -> None:
    cam = RealSenseCamera(CameraConfig())
    cam._opened_at = time.monotonic()
    for number in (5, 6, 7, 10, 11, 2, 3):  # 8 and 9 missing; 2 after 11: a loop restarted
        cam._on_item(_bad(number))
    assert (cam.stats.dropped_frames, cam.stats.frame_gaps) == (2, 1)


def _bad(number: int) -> Any:
    from drivers.realsense import _BadFrame

    return _BadFrame("test", number, time.monotonic())


# --- recordings: rs.recorder on the twin, played back through rs.pipeline ------------------


def record_twin(path: Path, seconds: float, world: FlatWorld | None = None) -> int:
    """``seconds`` of the twin recorded by the driver; returns the frames it received."""

    async def run() -> int:
        with RealSenseTwin(world) as twin:
            async with RealSenseCamera(CameraConfig(), source=twin, record_to=path) as cam:
                deadline = time.monotonic() + seconds
                while time.monotonic() < deadline:
                    await cam.next_frame()
                return cam.stats.frames_received

    return asyncio.run(run())


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "flat.db3"
    assert record_twin(path, 1.5, FlatWorld(distance_mm=600.0)) >= 10
    return path


def playback(path: Path, **overrides: Any) -> RealSenseCamera:
    cfg = replace(CameraConfig(playback=str(path), frame_timeout_s=2.0), **overrides)
    return RealSenseCamera(cfg)


async def test_recording_of_the_twin_plays_back_its_frames(recording: Path) -> None:
    world = FlatWorld(distance_mm=600.0)
    async with playback(recording) as cam:
        got = await frames(cam, 5)
    assert cam.serial == "SIM-D435"
    assert cam.depth_scale_m == pytest.approx(0.001)
    for f in got:
        assert np.array_equal(f.depth, world.render_depth())
        assert (f.intrinsics.fx, f.intrinsics.ppx) == (world.camera.fx, world.camera.ppx)
    assert all(b.frame_number > a.frame_number for a, b in itertools.pairwise(got))


async def test_end_of_a_recording_is_reported_once_not_as_silence(recording: Path) -> None:
    async with playback(recording) as cam:
        n = 0
        with pytest.raises(CameraPlaybackEnded, match="recording ended"):
            while True:
                await cam.next_frame()
                n += 1
        assert n >= 5
        assert cam.playback_ended
        assert cam.fault is None  # an event, not a latched fault
        # after the end: the same event at once, not a CameraSilent every timeout
        t0 = time.monotonic()
        for _ in range(3):
            with pytest.raises(CameraPlaybackEnded):
                await cam.next_frame()
        assert time.monotonic() - t0 < cam.config.frame_timeout_s


async def test_looped_recording_goes_on_past_its_end(recording: Path) -> None:
    async with playback(recording, playback_loop=True) as cam:
        got = await frames(cam, 40)  # 15 fps: 1.5 s recorded, 2.7 s played
        stats = cam.stats
    numbers = [f.frame_number for f in got]
    assert any(b < a for a, b in itertools.pairwise(numbers)), numbers  # it started over
    assert not cam.playback_ended
    assert stats.dropped_frames < 10  # the restart is no gap


async def test_recording_of_another_size_is_refused_at_open(recording: Path) -> None:
    # the pipeline path: the same error as the source path's
    with pytest.raises(CameraStreamMismatch, match=r"320x240@15.*640x480@15"):
        async with playback(recording, width=320, height=240):
            pass


async def test_recording_must_be_db3(twin: RealSenseTwin, tmp_path: Path) -> None:
    # librealsense 2.59's recorder writes rosbag2 (.db3) only
    with pytest.raises(CameraFault, match=r"\.db3"):
        async with RealSenseCamera(source=twin, record_to=tmp_path / "x.bag"):
            pass
    assert not (tmp_path / "x.bag").exists()


# --- config -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("width", 0),
        ("height", -1),
        ("fps", 0),
        ("frame_timeout_s", 0.0),
        ("device", ""),
        ("queue_size", 0),
        ("min_depth_m", 0.0),
        ("max_depth_m", 0.05),
        ("playback", "/no/such/recording.db3"),
        ("playback", __file__),
    ],
)
def test_config_rejects_out_of_range(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        CameraConfig(**{field: value})  # type: ignore[arg-type]


def test_config_defaults_match_the_d435_stream() -> None:
    cfg = CameraConfig()
    assert (cfg.width, cfg.height, cfg.fps, cfg.frame_timeout_s) == (640, 480, 15, 2.0)
    assert cfg.serial == "" and cfg.device == "camera"


def test_config_playback_names_an_existing_recording(tmp_path: Path) -> None:
    for suffix in (".bag", ".db3"):
        path = tmp_path / f"rec{suffix}"
        path.write_bytes(b"")
        assert CameraConfig(playback=str(path), playback_loop=True).playback == str(path)
    with pytest.raises(ValueError, match=r"playback.*\.bag or \.db3"):
        CameraConfig(playback=str(tmp_path / "rec.mp4"))
