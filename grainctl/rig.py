"""The rig as the application sees it: every device opened in order from settings,
stopped together, and closed by one shutdown path.

On the simulated backend ("sim") the simulator is a child process (``grainctl sim``)
reached over a pty, an slcan pty and a shared-memory frame ring, as a hardware config
with ``rig.sim_socket`` reaches one started by hand: the drivers run exactly the
hardware's code path. "sim-in-process" starts a :class:`drivers.sim.rig.SimRig` in this
interpreter instead and points the same drivers at its emulators; it exists for what
needs the emulator objects themselves (tests that inject faults into an emulator and
read its wire log, ``bench devices``) or the world and its clock in this interpreter
(the oracle and the simulated clock of the full-stack ``evaluate``). The world's own
operations are :attr:`Rig.simulator` in every form. With ``camera.playback`` the camera
plays a recording instead: the scene is the recorded one, so the rig is seen as a real
one (``sim`` and ``simulator`` are None; on "sim-in-process" the gantry's and legs'
emulators still run, in ``emulators``).

The application sees the backend only through :attr:`Rig.scene`
(:mod:`grainctl.scene`), chosen here once the devices are open.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

from drivers.faults import DeviceFault
from drivers.grbl import GrblGantry
from drivers.odrive import OdriveBus, OdriveLeg
from drivers.realsense import RealSenseCamera
from drivers.sim.rig import SimRig
from drivers.sim.world import DepthCameraModel, FlatWorld, World
from grainctl.config import Settings
from grainctl.scene import Scene, SimScene, TechnicianScene
from grainctl.sim_link import (
    SIM_DEVICE,
    LocalSimControl,
    RemoteSimControl,
    SimChild,
    SimControl,
    SimLinkLost,
    hardware_settings,
)

if TYPE_CHECKING:
    from drivers.sim.granular import GranularConfig
    from drivers.sim.shm_frames import ShmDepthTwin

logger = logging.getLogger(__name__)


def build_world(settings: Settings, *, streamed: bool = False) -> World:
    """The simulated scene named by ``sim.world``, seen by a camera matching ``camera``.
    ``streamed``: for the camera twin's stream, which sends a still scene's frame again
    instead of rendering the same frame anew 15 times a second (an idle rig's CPU)."""
    cam = settings.camera
    model = DepthCameraModel(width=cam.width, height=cam.height, fps=cam.fps)
    if settings.sim.world == "flat":
        return FlatWorld(model)
    from drivers.sim.granular import GranularWorld

    return GranularWorld(
        world_config(settings), camera=model, seed=settings.sim.seed, reuse_still_frames=streamed
    )


def world_config(settings: Settings) -> GranularConfig:
    """``world`` with the quadruped's legs (``rig.mode = "quadruped"``) fixed where
    ``rig.leg_positions_cm`` says; the gantry's world as configured."""
    if settings.rig.mode != "quadruped":
        return settings.world
    where = settings.rig.leg_positions_cm
    return dataclasses.replace(
        settings.world,
        gantry_leg_nodes=(),
        fixed_leg_nodes=tuple(settings.legs.node_ids),
        fixed_leg_u_cm=tuple(u for u, _ in where),
        fixed_leg_v_cm=tuple(v for _, v in where),
    )


class Rig:
    """``async with Rig(settings) as rig``: gantry (absent on the quadruped), legs, camera.

    ``on_fault`` is called in the event loop when a device latches a fault on its own
    (a leg heartbeat lost while no command is running, say).
    """

    def __init__(
        self,
        settings: Settings,
        *,
        world: World | None = None,
        on_fault: Callable[[DeviceFault], None] | None = None,
        data_dir: Path | None = None,
    ) -> None:
        self.settings = settings
        self._world = world
        self._on_fault = on_fault
        self.sim: SimRig | None = None
        self.emulators: SimRig | None = None  # the simulated rig's devices, even in playback
        # the simulated world's operations, whether the simulator is in this process
        # (``sim``) or in another one (``rig.backend = "sim"``, ``rig.sim_socket``)
        self.simulator: SimControl | None = None
        self.sim_child: SimChild | None = None  # the simulator process this rig started
        self.scene: Scene = TechnicianScene()  # until a simulator is attached (_attach)
        self._twin: ShmDepthTwin | None = None
        self._data_dir = data_dir
        self.gantry: GrblGantry | None = None
        self.legs: OdriveBus | None = None
        self.camera: RealSenseCamera | None = None
        self._closed = False
        self._close_lock = asyncio.Lock()

    async def __aenter__(self) -> Rig:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    @property
    def has_gantry(self) -> bool:
        return self.settings.rig.mode == "gantry"

    def leg(self, node_id: int | None = None) -> OdriveLeg:
        """The leg ``node_id`` (default: the first configured node)."""
        assert self.legs is not None, "rig is not open"
        return self.legs.leg(self.settings.legs.node_ids[0] if node_id is None else node_id)

    async def open(self) -> None:
        """Start the simulator (if configured), open the camera and legs, home the gantry.
        Raises the first :class:`DeviceFault`; whatever was opened is closed again."""
        s = self.settings
        if self._world is not None and s.rig.backend != "sim-in-process":
            # a world object lives in this interpreter: only these emulators can move it
            raise ValueError(
                f"a world is given to the rig's emulators on rig.backend = 'sim-in-process' "
                f"only (this rig's backend is {s.rig.backend!r})"
            )
        gantry_cfg = s.gantry if self.has_gantry else None
        legs_cfg = s.legs
        source = None
        try:
            if s.rig.backend == "sim-in-process":
                world = self._world if self._world is not None else build_world(s, streamed=True)
                self.emulators = SimRig(
                    s.sim, gantry=gantry_cfg, legs=legs_cfg, camera=s.camera, world=world
                )
                await asyncio.to_thread(self.emulators.start)
                gantry_cfg = self.emulators.gantry_config
                legs_cfg = self.emulators.legs_config
                if not s.camera.playback:
                    self.sim = self.emulators
                    self._attach(LocalSimControl(self.emulators))
                    source = self.emulators.camera_source
            elif s.rig.backend == "sim":
                # the simulator as a child process, reached as `grainctl sim` + `serve
                # --config <its config>` reach it: nothing but transports in between
                data_dir = self._data_dir if self._data_dir is not None else s.data_dir()
                data_dir.mkdir(parents=True, exist_ok=True)
                self.sim_child = await SimChild.start(s, data_dir)
                hw = hardware_settings(s, self.sim_child.hello, self.sim_child.control)
                gantry_cfg = hw.gantry if self.has_gantry else None
                legs_cfg = hw.legs
                source = await self._link(self.sim_child.control)
            elif s.rig.sim_socket:
                source = await self._link(Path(s.rig.sim_socket))
            self.camera = RealSenseCamera(s.camera, source=source)
            await self.camera.open()
            self.legs = OdriveBus(legs_cfg, on_fault=self._on_fault)
            await self.legs.open()  # each leg checked and armed once, then let go
            await self.release_legs()
            if gantry_cfg is not None:
                self.gantry = GrblGantry(gantry_cfg)
                await self.gantry.open()
        except BaseException:
            await self.close()
            raise

    def _attach(self, control: SimControl) -> None:
        """The simulated world's operations, and with them the scene the application
        sees (the one place the backend decides it): set as soon as the simulator is
        reached, so that a rig whose devices then fail to open still knows its scene."""
        self.simulator = control
        self.scene = SimScene(
            control,
            clock=getattr(self.sim, "clock", None),
            world=getattr(self.sim, "world", None),
        )

    async def _link(self, control: Path) -> ShmDepthTwin | None:
        """Connect to a simulator process's control socket; the camera twin fed by its
        depth ring (None in playback: the scene is the recording's)."""
        from drivers.sim.shm_frames import RingError, ShmDepthTwin

        link = await RemoteSimControl.connect(control)
        if self.settings.camera.playback:
            await link.close()
            return None
        self._attach(link)
        cam = self.settings.camera
        model = DepthCameraModel(width=cam.width, height=cam.height, fps=cam.fps)
        try:
            self._twin = ShmDepthTwin(link.depth_ring, model)
        except RingError as err:
            raise SimLinkLost(SIM_DEVICE, str(err)) from None
        self._twin.start()
        return self._twin

    async def emergency_stop(self) -> None:
        """E-stop every actuator at once; never raises, never waits on a queue."""
        stops = []
        if self.gantry is not None:
            stops.append(self.gantry.emergency_stop())
        if self.legs is not None:
            stops.append(self.legs.emergency_stop())
        for result in await asyncio.gather(*stops, return_exceptions=True):
            if isinstance(result, BaseException):
                logger.error("emergency stop: %s", result)

    async def stop(self) -> None:
        """Stop motion (feed hold and flush; legs to IDLE) without e-stopping."""
        stops = []
        if self.gantry is not None:
            stops.append(self.gantry.stop())
        if self.legs is not None:
            stops.extend(leg.stop() for leg in self.legs.legs)
        for result in await asyncio.gather(*stops, return_exceptions=True):
            if isinstance(result, BaseException):
                logger.error("stop: %s", result)

    async def release_legs(self) -> None:
        """Legs to IDLE (no torque) while nothing needs them: from the rig's opening (the
        gantry homes with the legs idle), between trials and while a technician works in
        the tank. The next excavation arms a leg again. An idle leg is not held by the
        control path's watchdog feed, so a stall of the host while the rig waits latches
        nothing. A leg that cannot be reached is left to its fault."""
        if self.legs is None or self.legs.fault is not None:
            return
        for result in await asyncio.gather(
            *(leg.stop() for leg in self.legs.legs), return_exceptions=True
        ):
            if isinstance(result, BaseException):
                logger.warning("releasing the legs: %s", result)

    async def close(self) -> None:
        """The one shutdown path: actuators stopped, devices closed, simulator down.
        Runs once; later calls return at once."""
        async with self._close_lock:
            if self._closed:
                return
            self._closed = True
            for device in (self.gantry, self.legs, self.camera):
                if device is not None:
                    try:
                        await device.close()
                    except Exception:
                        logger.exception("closing %s failed", type(device).__name__)
            sim = self.emulators if self.emulators is not None else self.sim
            if sim is not None:
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(sim.close)
            if self._twin is not None:
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(self._twin.close)
            if self.simulator is not None:
                with contextlib.suppress(Exception):
                    await self.simulator.close()
            if self.sim_child is not None:
                with contextlib.suppress(Exception):
                    await self.sim_child.close()


# On a direct rig the waits of trials and collection (settling, pacing), in the rig's
# seconds, are divided by this: nothing moves meanwhile, so they only cost wall time.
DIRECT_SPEEDUP = 1000.0


class DirectRig(Rig):
    """The simulated rig with devices that act on the world at once
    (:mod:`drivers.sim.direct`): no wire protocols, no threads, nothing in the
    background, so a trial depends only on its seed and its commands. For fast,
    reproducible evaluations; the daemon runs the wire-level :class:`Rig`."""

    async def open(self) -> None:
        from drivers.sim.direct import (
            DirectCamera,
            DirectGantry,
            DirectLegs,
            DirectSim,
        )

        s = self.settings
        if not s.rig.on_simulator:
            raise ValueError("a direct rig is simulated: rig.backend must be 'sim'")
        sim = DirectSim(self._world if self._world is not None else build_world(s), s.sim)
        self.sim = sim  # type: ignore[assignment]
        self._attach(LocalSimControl(sim))  # type: ignore[arg-type]
        self.camera = DirectCamera(sim.world, s.camera, sim.camera)  # type: ignore[assignment]
        self.legs = DirectLegs(sim.world, s.legs)  # type: ignore[assignment]
        if self.has_gantry:
            self.gantry = DirectGantry(sim.world, s.gantry)  # type: ignore[assignment]
