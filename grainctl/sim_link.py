"""The simulated world as the application reaches it, in its interpreter or in a
simulator process (``grainctl sim``).

:class:`SimControl` is the one interface trials, collection and the daemon use for the
world's own operations (the devices are reached by their drivers, as on a real rig):
:class:`LocalSimControl` on an embedded :class:`drivers.sim.rig.SimRig`,
:class:`RemoteSimControl` over a simulator process's control socket
(:mod:`drivers.sim.control` describes the protocol). Both end in the same
:class:`drivers.sim.control.WorldOps`.

``grainctl sim`` (:func:`run_sim`) runs the simulator process and prints (or writes) a
hardware-backend config that points at it: ``gantry.port`` its GRBL pty,
``legs.interface = "slcan"`` with ``legs.channel`` its CAN adapter's pty, and
``rig.sim_socket`` its control socket, through which the daemon finds the depth ring
its camera twin reads. ``rig.backend = "sim"`` (the default) makes the daemon start that
process itself (:class:`SimChild`) and connect to it the same way.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from drivers.faults import TransportLost
from drivers.sim.control import WorldOps, poses_from_json
from grainctl.config import Settings, parse_settings
from grainctl.config import settings_toml as settings_toml
from grainctl.errors import GrainctlError
from grainctl.runtime import InterpreterTuning
from rigspec.obstacles import ObstaclePose

if TYPE_CHECKING:
    from drivers.sim.rig import SimRig
    from drivers.sim.world import World

logger = logging.getLogger(__name__)

SIM_DEVICE = "sim"
READY_TIMEOUT_S = 60.0  # the child's start: imports, the world, the emulators
REQUEST_TIMEOUT_S = 120.0  # an avalanche settled on a loaded machine takes seconds
_SUN_PATH_MAX = 107  # bytes of a unix socket's path (sockaddr_un.sun_path, NUL ended)


class SimLinkLost(TransportLost):
    """The simulator process's control channel is gone (the process ended)."""


class SimControl(Protocol):
    """The simulated world's operations (see :mod:`drivers.sim.control`)."""

    @property
    def speedup(self) -> float: ...

    @property
    def granular(self) -> bool:
        """The world has a slope and obstacles (``sim.world = "granular"``)."""

    async def reset_world(self, seed: int, obstacles: Sequence[tuple[str, float, float]]) -> None:
        """A freshly smoothed slope with ``obstacles`` (kind, u cm, v cm)."""

    async def truth(self) -> tuple[list[ObstaclePose], int]:
        """The obstacles once settled, and the last frame number rendered before."""

    async def reset_empty(self) -> int:
        """The slope without obstacles (``sim.seed``); the last frame number before."""

    async def close(self) -> None: ...


class LocalSimControl:
    """The world of an embedded :class:`SimRig`, its calls run off the event loop."""

    def __init__(self, rig: SimRig) -> None:
        self.ops = WorldOps(rig)
        self.rig = rig

    @property
    def speedup(self) -> float:
        return self.ops.speedup

    @property
    def granular(self) -> bool:
        return self.ops.granular

    async def reset_world(self, seed: int, obstacles: Sequence[tuple[str, float, float]]) -> None:
        await asyncio.to_thread(self.ops.reset, seed, obstacles)

    async def truth(self) -> tuple[list[ObstaclePose], int]:
        return await asyncio.to_thread(self.ops.truth_and_frame_count)

    async def reset_empty(self) -> int:
        return await asyncio.to_thread(self.ops.reset_empty, self.rig.config.seed)

    async def close(self) -> None:
        pass


class RemoteSimControl:
    """A simulator process's world over its control socket: ``await connect(path)``."""

    def __init__(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, hello: dict[str, Any]
    ) -> None:
        self._reader = reader
        self._writer = writer
        self._lock = asyncio.Lock()
        self.hello = hello
        self._lost: str | None = None

    @classmethod
    async def connect(cls, path: str | Path) -> RemoteSimControl:
        try:
            reader, writer = await asyncio.open_unix_connection(str(path), limit=1 << 22)
        except OSError as exc:
            raise SimLinkLost(SIM_DEVICE, f"no simulator at {path}: {exc}") from exc
        link = cls(reader, writer, {})
        link.hello = await link._request({"op": "hello"})
        return link

    @property
    def speedup(self) -> float:
        return float(self.hello["speedup"])

    @property
    def granular(self) -> bool:
        return bool(self.hello["granular"])

    @property
    def depth_ring(self) -> str:
        return str(self.hello["depth_ring"])

    async def reset_world(self, seed: int, obstacles: Sequence[tuple[str, float, float]]) -> None:
        await self._request(
            {"op": "reset", "seed": int(seed), "obstacles": [list(o) for o in obstacles]}
        )

    async def truth(self) -> tuple[list[ObstaclePose], int]:
        answer = await self._request({"op": "truth"})
        return poses_from_json(answer["poses"]), int(answer["frames_numbered"])

    async def reset_empty(self) -> int:
        answer = await self._request({"op": "reset_empty"})
        return int(answer["frames_numbered"])

    async def close(self) -> None:
        self._lost = self._lost or "closed"
        self._writer.close()
        with contextlib.suppress(OSError, ConnectionError):
            await self._writer.wait_closed()

    async def _request(self, request: dict[str, Any]) -> dict[str, Any]:
        async with self._lock:
            if self._lost is not None:
                raise SimLinkLost(SIM_DEVICE, f"control channel {self._lost}")
            try:
                self._writer.write(json.dumps(request).encode() + b"\n")
                await self._writer.drain()
                async with asyncio.timeout(REQUEST_TIMEOUT_S):
                    line = await self._reader.readline()
            except (OSError, ConnectionError, TimeoutError) as exc:
                self._lost = f"lost: {type(exc).__name__}: {exc}"
                raise SimLinkLost(SIM_DEVICE, f"control channel {self._lost}") from exc
            if not line:
                self._lost = "lost: the simulator closed it"
                raise SimLinkLost(SIM_DEVICE, f"control channel {self._lost}")
        answer: dict[str, Any] = json.loads(line)
        if not answer.get("ok"):
            raise GrainctlError(f"simulator: {request['op']}: {answer.get('error')}")
        return answer


# --- configs ------------------------------------------------------------------------------


def hardware_settings(settings: Settings, hello: dict[str, Any], control: str | Path) -> Settings:
    """``settings`` turned into a hardware-backend config that reaches the simulator
    process of ``hello`` (its control answer): its driver configs (ports and the
    deadlines it runs at), ``rig.sim_socket`` = ``control``. ``[sim]`` and ``[world]``
    are the simulator's and left at their defaults."""
    doc = settings.model_dump(mode="json")
    doc["rig"] = {**doc["rig"], "backend": "hardware", "sim_socket": str(control)}
    doc.pop("sim", None)
    doc.pop("world", None)
    if hello.get("gantry") is not None:
        doc["gantry"] = hello["gantry"]
    doc["legs"] = hello["legs"]
    return parse_settings(doc, "the simulator's config")


def default_control_path(data_dir: Path) -> Path:
    """``<data dir>/sim.sock``, or a fresh temporary folder's when that path is too long
    for a unix socket."""
    path = data_dir / "sim.sock"
    if len(os.fsencode(path.resolve())) <= _SUN_PATH_MAX:
        return path
    return Path(tempfile.mkdtemp(prefix="grainctl-sim-")) / "sim.sock"


# --- the simulator process ------------------------------------------------------------------


def sim_host_hello(host: Any) -> dict[str, Any]:
    """A :class:`drivers.sim.process.SimHost`'s hello with its driver configs."""
    gantry = host.gantry_config
    return {
        **host.hello(),
        "gantry": dataclasses.asdict(gantry) if gantry is not None else None,
        "legs": dataclasses.asdict(host.legs_config),
    }


def run_sim(
    settings: Settings,
    *,
    world: World,
    control: Path,
    print_config: bool = False,
    config_out: Path | None = None,
    child: bool = False,
) -> int:
    """Run the simulator process until SIGINT/SIGTERM (``child``: until stdin closes,
    its parent gone). Prints the ready line (``child``: one JSON object on stdout) or
    the config that reaches it. ``world`` is the scene it simulates
    (:func:`grainctl.rig.build_world`, streamed)."""
    from drivers.sim.process import SimHost

    s = settings
    control.parent.mkdir(parents=True, exist_ok=True)
    gantry = s.gantry if s.rig.mode == "gantry" else None
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # This process's entry point: its emulator threads (the GRBL board, the ODrive boards,
    # the CAN adapter, the camera) get the interpreter within 1 ms of becoming ready.
    with (
        InterpreterTuning(),
        SimHost(
            s.sim, gantry=gantry, legs=s.legs, camera=s.camera, world=world, control=control
        ) as host,
    ):
        hello = sim_host_hello(host)
        # the ODrive emulator's channel name is of this process only
        hw = hardware_settings(s, hello, control)
        text = settings_toml(
            hw,
            header=f"grainctl sim (pid {os.getpid()}): a hardware-backend config that\n"
            "reaches this simulator process; valid while it runs",
            exclude=("sim", "world"),  # the simulator's own, not the daemon's
        )
        if config_out is not None:  # whole or not at all: a reader may be waiting for it
            partial = config_out.with_name(config_out.name + ".partial")
            partial.write_text(text, encoding="utf-8")
            partial.replace(config_out)
        if child:
            print(json.dumps({"ready": True, "control": str(control), **hello}), flush=True)

            def watch_parent() -> None:
                sys.stdin.read()  # EOF: the parent closed the pipe, or it died
                stop.set()

            threading.Thread(target=watch_parent, name="sim-parent", daemon=True).start()
        elif print_config:
            print(text, end="", flush=True)
        else:
            print(
                f"simulator up: control {control}"
                + (f", config {config_out}" if config_out else ""),
                file=sys.stderr,
                flush=True,
            )
        while not stop.wait(0.5):
            pass
    return 0


class SimChild:
    """``grainctl sim`` as this process's child (``rig.backend = "sim"``): the
    settings go on its stdin, whose end tells it to stop (also when this process dies);
    its ready line gives its ports, depth ring and control socket."""

    def __init__(self, proc: asyncio.subprocess.Process, hello: dict[str, Any]) -> None:
        self.proc = proc
        self.hello = hello
        self.control = Path(hello["control"])

    @property
    def pid(self) -> int:
        return int(self.proc.pid)

    @classmethod
    async def start(cls, settings: Settings, data_dir: Path) -> SimChild:
        control = default_control_path(data_dir)
        args = [sys.executable, "-m", "grainctl.cli", "sim", "--child", "--control", str(control)]
        proc = await asyncio.create_subprocess_exec(
            *args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=None,  # its log goes where the daemon's goes
            start_new_session=True,  # a ^C at the terminal reaches the daemon only
        )
        assert proc.stdin is not None and proc.stdout is not None
        try:
            proc.stdin.write(json.dumps(settings.model_dump(mode="json")).encode() + b"\n")
            await proc.stdin.drain()
            async with asyncio.timeout(READY_TIMEOUT_S):
                line = await proc.stdout.readline()
            if not line:
                rc = await proc.wait()
                raise SimLinkLost(SIM_DEVICE, f"the simulator process exited at start ({rc})")
            hello = json.loads(line)
        except (TimeoutError, ValueError, OSError) as exc:
            await cls._end(proc)
            raise SimLinkLost(SIM_DEVICE, f"the simulator process did not start: {exc}") from exc
        except BaseException:
            await cls._end(proc)
            raise
        logger.info("simulator process %d up (control %s)", proc.pid, control)
        return cls(proc, hello)

    async def close(self) -> None:
        await self._end(self.proc)

    @staticmethod
    async def _end(proc: asyncio.subprocess.Process) -> None:
        """Close its stdin (it stops), then SIGTERM, then SIGKILL, each after 5 s."""
        if proc.stdin is not None:
            proc.stdin.close()
        for then in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(5.0):
                    await proc.wait()
                    return
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(then)
        await proc.wait()
