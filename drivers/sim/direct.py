"""Devices that act on the simulated world at once, without a wire protocol.

For evaluations that must be fast and reproducible (``grainctl evaluate --fast``): a
gantry that stands where it was sent as soon as it is sent, a leg whose revolution digs
at once, a camera that renders a frame when asked for one. Nothing runs in the
background, so what happens depends only on the world's seed and the commands sent,
in order. They offer the parts of the drivers' interfaces that trials use
(:class:`drivers.grbl.GrblGantry`, :class:`drivers.odrive.OdriveBus` and its legs,
:class:`drivers.realsense.RealSenseCamera`); the wire-level simulated rig, which the
daemon and the full evaluation use, is :class:`drivers.sim.rig.SimRig`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from drivers.faults import GantryRejected, LegRejected
from drivers.grbl import GrblConfig
from drivers.odrive import Excavation, OdriveConfig
from drivers.realsense import CameraConfig, DepthFrame, DepthIntrinsics
from drivers.sim.rig import SimConfig
from drivers.sim.world import LockedWorld, World
from firmware_protocol import cansimple as cs


class DirectGantry:
    """The gantry: ``move_to`` checks the soft limits as the driver does, then the
    carriage is there."""

    def __init__(self, world: LockedWorld, config: GrblConfig) -> None:
        self.world = world
        self.config = config
        self.position_mm = (0.0, 0.0)
        self.homed = True
        self.fault = None
        world.set_gantry(*self.position_mm)

    async def move_to(self, x_mm: float, y_mm: float, feed_mm_min: float | None = None) -> None:
        (x0, x1), (y0, y1) = self.config.soft_limit_x_mm, self.config.soft_limit_y_mm
        if not (math.isfinite(x_mm) and math.isfinite(y_mm)):
            raise GantryRejected(self.config.device, "target must be finite")
        if not (x0 <= x_mm <= x1 and y0 <= y_mm <= y1):
            raise GantryRejected(
                self.config.device,
                f"target ({x_mm:g}, {y_mm:g}) mm outside soft limits x {x0:g}..{x1:g}, "
                f"y {y0:g}..{y1:g}",
            )
        self.position_mm = (float(x_mm), float(y_mm))
        self.world.set_gantry(*self.position_mm)

    async def wait_idle(self) -> None:
        return None

    async def stop(self) -> None:
        return None

    async def emergency_stop(self) -> None:
        return None

    async def reset(self) -> None:
        return None

    async def close(self) -> None:
        return None


class DirectLeg:
    """One leg: an excavation is one revolution reported to the world at once."""

    def __init__(self, world: LockedWorld, node_id: int, prefix: str) -> None:
        self.world = world
        self.node_id = node_id
        self.name = f"{prefix}{node_id}"
        self.position_rev = 0.0
        self.state: cs.AxisState | None = cs.AxisState.IDLE

    async def excavate(self, direction: int = 1) -> Excavation:
        if direction not in (1, -1):
            raise LegRejected(self.name, f"direction must be +1 or -1 (got {direction!r})")
        start = self.position_rev
        self.position_rev += direction
        self.world.turn_leg(self.node_id, float(direction))
        return Excavation(
            self.node_id, direction, start, self.position_rev, self.position_rev, 0.0, 0.0, 0.0
        )

    async def stop(self) -> None:
        self.state = cs.AxisState.IDLE


class DirectLegs:
    """The legs of ``config.node_ids``."""

    def __init__(self, world: LockedWorld, config: OdriveConfig) -> None:
        self.config = config
        self.legs = [DirectLeg(world, n, config.device_prefix) for n in config.node_ids]
        self.fault = None

    def leg(self, node_id: int) -> DirectLeg:
        for leg in self.legs:
            if leg.node_id == node_id:
                return leg
        raise LegRejected(f"{self.config.device_prefix}{node_id}", "no such leg")

    async def emergency_stop(self) -> None:
        return None

    async def reset(self) -> None:
        return None

    async def close(self) -> None:
        return None


@dataclass
class FrameCount:
    """What the wire-level rig's camera twin reports of itself: frames numbered so far."""

    frames_numbered: int = 0


class DirectCamera:
    """The depth camera: each ``next_frame`` renders the world as it is now (after any
    avalanche has run: the world finishes it first)."""

    def __init__(self, world: LockedWorld, config: CameraConfig, counter: FrameCount) -> None:
        self.world = world
        self.config = config
        self.fault = None
        self.latest: DepthFrame | None = None
        self._counter = counter
        cam = world.camera
        self._intrinsics = DepthIntrinsics(
            cam.width, cam.height, cam.fx, cam.fy, cam.ppx, cam.ppy, "brown_conrady", (0.0,) * 5
        )

    async def next_frame(self) -> DepthFrame:
        with self.world.lock:
            inner = self.world.inner
            finish = getattr(inner, "advance_avalanche", None)
            while finish is not None and not finish(1.0):
                pass
            depth = inner.render_depth()
        self._counter.frames_numbered += 1
        n = self._counter.frames_numbered
        self.latest = DepthFrame(
            depth=depth,
            depth_scale_m=self.world.camera.depth_unit_m,
            intrinsics=self._intrinsics,
            timestamp_ms=n * 1000.0 / self.world.camera.fps,
            timestamp_domain="global_time",
            frame_number=n,
            received_monotonic=time.monotonic(),
        )
        return self.latest

    async def close(self) -> None:
        return None


class DirectSim:
    """What trials read of the simulated rig (:class:`drivers.sim.rig.SimRig`'s
    ``world``, ``camera`` and ``config``), for the direct devices."""

    def __init__(self, world: World, config: SimConfig) -> None:
        self.world = LockedWorld(world)
        self.camera = FrameCount()
        self.config = config

    def close(self) -> None:
        return None
