"""The daemon: one state machine that owns the rig.

Every command (HTTP or CLI) goes through :class:`Daemon`, so requests never race the
control loop. States:

- ``idle``: devices open, nothing moving;
- ``running``: a trial owns the rig;
- ``awaiting_reset``: between collection trials, waiting for the technician;
- ``fault``: a device fault latched; everything was stopped;
- ``estopped``: an e-stop latched; everything was e-stopped.

Faults and e-stops latch: leaving them takes :meth:`Daemon.reset`, which succeeds
only when no fault is active and never starts motion.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import time
from typing import Any

from drivers.faults import DeviceFault
from grainctl.config import Settings
from grainctl.events import EventBus
from grainctl.rig import Rig

logger = logging.getLogger(__name__)


class RigState(enum.StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    AWAITING_RESET = "awaiting_reset"
    FAULT = "fault"
    ESTOPPED = "estopped"


class Conflict(Exception):
    """A command that the current state does not allow (HTTP 409)."""


class Daemon:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.state = RigState.IDLE
        self.reason = ""  # why the state is fault/estopped
        self.last_fault: dict[str, str] = {}  # device name -> last fault message
        self.started_at = time.time()
        self.rig: Rig | None = None
        self.events = EventBus()
        self._background: set[asyncio.Task[None]] = set()
        self._shutdown_done = False

    async def start(self) -> None:
        """Open the rig. A device that fails to open leaves the daemon up, in ``fault``."""
        self.rig = Rig(self.settings, on_fault=self._on_device_fault)
        try:
            await self.rig.open()
        except DeviceFault as fault:
            self._latch_fault(fault)
        except OSError as err:
            self._latch(RigState.FAULT, f"rig failed to open: {err}")

    # --- commands -------------------------------------------------------------------

    async def estop(self) -> None:
        """E-stop every actuator; idempotent, never refused."""
        if self.rig is not None:
            await self.rig.emergency_stop()
        if self.state is not RigState.ESTOPPED:
            self._latch(RigState.ESTOPPED, "emergency stop requested")

    async def reset(self) -> None:
        """Clear a latched fault or e-stop if nothing is still failing; no motion."""
        if self.state not in (RigState.FAULT, RigState.ESTOPPED):
            return
        rig = self.rig
        if rig is None or rig.camera is None or rig.legs is None:
            raise Conflict(f"cannot reset: {self.reason}")
        try:
            if rig.gantry is not None:
                await rig.gantry.reset()
            await rig.legs.reset()
            if rig.camera.fault is not None:
                raise rig.camera.fault
        except DeviceFault as fault:
            self._latch_fault(fault)
            raise Conflict(f"fault still active: {fault}") from None
        logger.info("reset: %s cleared", self.state)
        self._set_state(RigState.IDLE, "")

    async def shutdown(self) -> None:
        """The one shutdown path: stop and close every device, once."""
        if self._shutdown_done:
            return
        self._shutdown_done = True
        for task in list(self._background):
            task.cancel()
        await asyncio.gather(*self._background, return_exceptions=True)
        if self.rig is not None:
            await self.rig.close()

    # --- views ------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        rig = self.rig
        devices: dict[str, Any] = {}
        gantry_position = None
        if rig is not None:
            if rig.gantry is not None:
                g = rig.gantry
                st = g.status()
                devices[g.config.device] = {
                    "state": st.state_text if st else ("fault" if g.fault else "opening"),
                    "homed": g.homed,
                    "fault": str(g.fault) if g.fault else None,
                }
                gantry_position = list(g.position_mm) if st else None
            if rig.legs is not None:
                for leg in rig.legs.legs:
                    devices[leg.name] = {
                        "state": leg.state.name.lower() if leg.state is not None else "unknown",
                        "position_rev": leg.position_rev,
                        "fault": str(rig.legs.fault) if rig.legs.fault else None,
                    }
            if rig.camera is not None:
                cam = rig.camera
                devices[rig.settings.camera.device] = {
                    "state": "fault" if cam.fault else "streaming",
                    "frames": cam.stats.frames_received,
                    "fault": str(cam.fault) if cam.fault else None,
                }
        return {
            "state": str(self.state),
            "reason": self.reason,
            "backend": self.settings.rig.backend,
            "mode": self.settings.rig.mode,
            "devices": devices,
            "last_fault": dict(self.last_fault),
            "gantry_position_mm": gantry_position,
            "uptime_s": round(time.time() - self.started_at, 3),
        }

    # --- private ----------------------------------------------------------------------

    def _set_state(self, state: RigState, reason: str) -> None:
        changed = (state, reason) != (self.state, self.reason)
        self.state, self.reason = state, reason
        if changed:
            self.events.publish("state", {"state": str(state), "reason": reason})

    def _latch(self, state: RigState, reason: str) -> None:
        logger.warning("%s: %s", state, reason)
        self._set_state(state, reason)

    def _latch_fault(self, fault: DeviceFault) -> None:
        self.last_fault[fault.device] = fault.reason
        self.events.publish("fault", {"device": fault.device, "reason": fault.reason})
        if self.state is not RigState.ESTOPPED:
            self._latch(RigState.FAULT, str(fault))

    def _on_device_fault(self, fault: DeviceFault) -> None:
        """A device latched a fault on its own: everything else stops too."""
        self._latch_fault(fault)
        if self.rig is not None:
            task = asyncio.get_running_loop().create_task(self.rig.stop(), name="stop-on-fault")
            self._background.add(task)
            task.add_done_callback(self._background.discard)
