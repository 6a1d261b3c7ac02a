"""What the application asks of the simulated world, beside the devices.

Trials and collection on the simulator reset the slope and place obstacles, and read
the world's ground truth with the number of the last frame rendered, so that the next
frame is known to show the world after it. These are the only calls the application
makes into the simulator; they go through :class:`WorldOps` (synchronous, in the
simulator's process, on a :class:`drivers.sim.rig.SimRig`), reached from the daemon
either directly (the simulator in its interpreter) or over the control channel of a
simulator process (:mod:`drivers.sim.process`). Both give the same answers.

The control channel: JSON lines over a unix stream socket, one request and its
answer at a time. Requests ``{"op": ..., ...}``; answers ``{"ok": true, ...}`` or
``{"ok": false, "error": "..."}``:

- ``hello``: ``speedup``, ``granular`` (the world has obstacles to place),
  ``gantry_port``, ``can_port``, ``depth_ring`` (the frame ring's shared-memory
  name), ``pid``;
- ``reset`` ``seed``, ``obstacles`` ([[kind, u_cm, v_cm], ...]): a fresh slope;
- ``truth``: ``poses`` (every obstacle, :class:`ObstaclePose` fields) and
  ``frames_numbered``, once any avalanche under way has settled;
- ``reset_empty``: the slope with no obstacles (the simulator's ``sim.seed``),
  settled, and ``frames_numbered``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from rigspec.obstacles import ObstaclePose

if TYPE_CHECKING:
    from drivers.sim.rig import SimRig

logger = logging.getLogger(__name__)

SETTLE_SLICE_S = 0.05  # avalanche work per hold of the simulated world's lock
CURRENT_WAIT_S = 2.0  # wall seconds, at most, for the emulators to catch up with the clock


class WorldOps:
    """The world's operations on a started :class:`SimRig` (any thread)."""

    def __init__(self, rig: SimRig) -> None:
        self.rig = rig

    @property
    def speedup(self) -> float:
        return self.rig.config.speedup

    @property
    def granular(self) -> bool:
        inner = self.rig.world.inner
        return hasattr(inner, "reset") and hasattr(inner, "obstacle_poses")

    def reset(self, seed: int, obstacles: Sequence[tuple[str, float, float]]) -> None:
        """A freshly smoothed slope with ``obstacles`` (kind, u, v cm)."""
        self.rig.world.reset(seed, obstacles)  # type: ignore[attr-defined]

    def truth_and_frame_count(self) -> tuple[list[ObstaclePose], int]:
        """The obstacles once the world has settled, and the number of the last frame
        rendered: every frame numbered above it was rendered after the poses."""
        world, camera = self.rig.world, self.rig.camera
        assert camera is not None
        # The emulators report their motion up to now first (a thread the OS has not run
        # may not have reported a leg's last steps yet): the truth and every frame after
        # it show the world as it is at this simulated time.
        if not world.wait_current(world.clock.now(), CURRENT_WAIT_S):
            logger.warning("the simulated rig's emulators are behind its clock")
        # An avalanche still running settles in slices with the lock let go between them,
        # so the camera goes on streaming (it can take seconds on a loaded machine, past
        # the camera's timeout); those frames are numbered below the count read below.
        settled = not hasattr(world.inner, "advance_avalanche")  # a flat world has none
        while not settled:
            with world.lock:
                settled = world.inner.advance_avalanche(SETTLE_SLICE_S)  # type: ignore[attr-defined]
            if not settled:
                time.sleep(0.001)  # a lock is not handed over: let a waiting camera take it
        with world.lock:
            poses = list(world.inner.obstacle_poses())  # type: ignore[attr-defined]
            return poses, camera.frames_numbered

    def reset_empty(self, seed: int) -> int:
        """The slope without obstacles (a flat world is empty already); the number of
        the last frame rendered before it."""
        world, camera = self.rig.world, self.rig.camera
        assert camera is not None
        granular = hasattr(world.inner, "reset")
        if granular:
            world.reset(seed, obstacles=[])  # type: ignore[attr-defined]
        with world.lock:
            if granular:
                world.inner.obstacle_poses()  # type: ignore[attr-defined]
            return camera.frames_numbered

    # --- the control channel's requests -------------------------------------------------

    def handle(self, request: dict[str, Any], hello: dict[str, Any]) -> dict[str, Any]:
        """One control request -> its answer (never raises)."""
        try:
            op = request.get("op")
            if op == "hello":
                return {"ok": True, **hello}
            if op == "reset":
                obstacles = [(str(k), float(u), float(v)) for k, u, v in request["obstacles"]]
                self.reset(int(request["seed"]), obstacles)
                return {"ok": True}
            if op == "truth":
                poses, n = self.truth_and_frame_count()
                return {"ok": True, "poses": poses_to_json(poses), "frames_numbered": n}
            if op == "reset_empty":
                n = self.reset_empty(self.rig.config.seed)
                return {"ok": True, "frames_numbered": n}
            return {"ok": False, "error": f"unknown op {op!r}"}
        except Exception as exc:
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}


def poses_to_json(poses: Sequence[ObstaclePose]) -> list[dict[str, Any]]:
    return [dataclasses.asdict(p) for p in poses]


def poses_from_json(doc: Sequence[dict[str, Any]]) -> list[ObstaclePose]:
    return [ObstaclePose(**p) for p in doc]
