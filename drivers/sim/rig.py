"""The whole simulated rig, started by one call.

:class:`SimRig` builds the world and starts one emulator per device, each speaking
the real wire protocol on a real transport: GRBL on a pseudo-terminal, ODrive
CANSimple on a python-can ``virtual`` bus, RealSense through
``pyrealsense2.software_device``. It then hands out the driver configs that point at
them, so the application opens the simulated rig with exactly the driver code it
uses on hardware.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import os
from dataclasses import dataclass
from types import TracebackType

from drivers.grbl import GrblConfig
from drivers.odrive import OdriveConfig
from drivers.realsense import CameraConfig
from drivers.sim.clock import SimClock
from drivers.sim.grbl_emulator import GrblBuild, GrblEmulator
from drivers.sim.odrive_emulator import OdriveEmulator
from drivers.sim.realsense_twin import RealSenseTwin
from drivers.sim.world import DepthCameraModel, FlatWorld, LockedWorld, World

logger = logging.getLogger(__name__)

_channels = itertools.count()


@dataclass(frozen=True)
class SimConfig:
    """The simulated rig. ``speedup`` makes simulated motion run faster than wall time
    (periodic traffic such as heartbeats and status keeps wall-clock rates): the rig's
    :class:`drivers.sim.clock.SimClock` runs at wall time x ``speedup`` and stands still
    while the world computes an avalanche."""

    speedup: float = 1.0
    seed: int = 0
    world: str = "granular"  # "granular": the avalanche model; "flat": an inert plane
    homing_time_s: float = 2.0  # simulated seconds a $H cycle takes
    # The emulated GRBL board: stock 1.1h (negative machine space, the 500 ms alarm
    # pause, 115200 baud, a DTR reset when the port opens and its boot banner) except
    # for the X|Y homing cycle a 2-axis gantry needs (stock homes Z first: ALARM:9).
    grbl_force_origin: bool = False  # config.h HOMING_FORCE_SET_ORIGIN
    grbl_homing_cycles: tuple[str, ...] = ("XY",)  # config.h HOMING_CYCLE_0, _1, ...
    grbl_reset_on_open: bool = True  # DTR auto-reset (Arduino-type boards)
    grbl_boot_s: float = 0.5  # bootloader time before the banner (0.5-2 s)
    grbl_baudrate: int = 115200  # byte time: 10 bits a byte
    # The emulated ODrive boards: 0.5.6 set up by deploy/odrive_setup.py (watchdog, ramp
    # and heartbeat as [legs] says, the boards of [legs] boards). Where each leg stands at
    # power-up, rev: the estimates read 0.0 until the first closed loop, then this.
    odrive_power_up_pos_rev: float = 0.25

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speedup) and 0 < self.speedup <= 1000):
            raise ValueError("speedup must be in (0, 1000]")
        if self.world not in ("granular", "flat"):
            raise ValueError("world must be 'granular' or 'flat'")
        if not self.homing_time_s >= 0:
            raise ValueError("homing_time_s must be >= 0")
        if not (math.isfinite(self.grbl_boot_s) and 0 <= self.grbl_boot_s <= 2.0):
            raise ValueError("grbl_boot_s must be in [0, 2]")
        if not 1200 <= self.grbl_baudrate <= 2_000_000:
            raise ValueError("grbl_baudrate must be in [1200, 2000000]")
        if not (
            math.isfinite(self.odrive_power_up_pos_rev) and abs(self.odrive_power_up_pos_rev) <= 1e6
        ):
            raise ValueError("odrive_power_up_pos_rev must be finite")
        self.grbl_build()  # validates grbl_homing_cycles

    def grbl_build(self) -> GrblBuild:
        return GrblBuild(
            homing_force_set_origin=self.grbl_force_origin,
            homing_cycles=tuple(self.grbl_homing_cycles),
            reset_on_open=self.grbl_reset_on_open,
            boot_delay_s=self.grbl_boot_s,
            baudrate=self.grbl_baudrate,
        )


class SimRig:
    """World and emulators: ``with SimRig(sim, gantry=..., legs=..., camera=...) as rig:``.

    ``gantry`` is None for the quadruped (legs only). ``world`` defaults to a
    :class:`FlatWorld` seen by a camera matching ``camera``.
    """

    def __init__(
        self,
        sim: SimConfig,
        *,
        gantry: GrblConfig | None,
        legs: OdriveConfig,
        camera: CameraConfig,
        world: World | None = None,
    ) -> None:
        self.config = sim
        self._gantry_cfg = gantry
        self._legs_cfg = legs
        self._camera_cfg = camera
        model = DepthCameraModel(width=camera.width, height=camera.height, fps=camera.fps)
        # the rig's time: the world holds it while it computes, every emulator reads it
        self.clock = SimClock(sim.speedup)
        self.world = LockedWorld(
            world if world is not None else FlatWorld(model), deferred=True, clock=self.clock
        )
        self.grbl: GrblEmulator | None = None
        self.odrive: OdriveEmulator | None = None
        self.camera: RealSenseTwin | None = None
        self._tty = ""
        self._channel = f"grainctl-sim-{os.getpid()}-{next(_channels)}"
        self._closed = False

    def __enter__(self) -> SimRig:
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
        """Start every emulator; on failure, whatever started is closed again."""
        try:
            self.world.start()
            speedup = self.config.speedup
            if self._gantry_cfg is not None:
                g = self._gantry_cfg
                self.grbl = GrblEmulator(
                    self.world,
                    speedup=speedup,
                    homing=g.homing,
                    soft_limits=(g.soft_limit_x_mm, g.soft_limit_y_mm),
                    homing_time_s=self.config.homing_time_s,
                    build=self.config.grbl_build(),
                    home_mm=g.home_mm,
                    start_position_mm=g.home_mm,
                    clock=self.clock,
                )
                self._tty = self.grbl.start()
            legs = self._legs_cfg
            self.odrive = OdriveEmulator(
                channel=self._channel,
                node_ids=legs.node_ids,
                world=self.world,
                speedup=speedup,
                watchdog_timeout_s=legs.watchdog_timeout_s,
                vel_ramp_rev_s2=legs.vel_ramp_rev_s2,
                heartbeat_period_s=legs.heartbeat_period_s,
                encoder_period_s=legs.encoder_period_s,
                boards=legs.boards,
                power_up_pos_rev=self.config.odrive_power_up_pos_rev,
                clock=self.clock,
            ).start()
            self.camera = RealSenseTwin(self.world, camera=self.world.camera, clock=self.clock)
            self.camera.start()
        except BaseException:
            self.close()
            raise
        logger.info(
            "simulated rig up (speedup %.3g, gantry %s, CAN %s)",
            self.config.speedup,
            self._tty or "none",
            self._channel,
        )

    def close(self) -> None:
        """Stop every emulator, in reverse order; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for emulator in (self.camera, self.odrive, self.grbl):
            if emulator is not None:
                try:
                    emulator.close()
                except Exception:  # one emulator failing to stop must not keep the others up
                    logger.exception("closing %s failed", type(emulator).__name__)
        self.world.close()

    # --- driver configs pointing at the emulators ----------------------------------

    @property
    def gantry_config(self) -> GrblConfig | None:
        if self._gantry_cfg is None:
            return None
        # The driver as on a real board: it polls at the board's rate of wall time and
        # queues at most max_queued_motion_s of the board's motion (a frozen host lets
        # the gantry run no further). At a speed-up the board runs out a queue faster
        # than the next poll comes, so a long move goes in bursts of that much motion.
        return dataclasses.replace(self._gantry_cfg, port=self._tty)

    @property
    def legs_config(self) -> OdriveConfig:
        return dataclasses.replace(self._legs_cfg, interface="virtual", channel=self._channel)

    @property
    def can_channel(self) -> str:
        """The ``virtual`` CAN channel the ODrive emulator is on."""
        return self._channel

    @property
    def camera_source(self) -> RealSenseTwin:
        assert self.camera is not None, "SimRig is not started"
        return self.camera
