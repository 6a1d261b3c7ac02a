"""The scene on the slope as trials and collection handle it: who resets it, when a
frame shows it settled, and (on the simulator) where its obstacles truly are.

:class:`grainctl.rig.Rig` chooses the scene with its backend, in one place: a
:class:`SimScene` over the simulated world's operations
(:class:`grainctl.sim_link.SimControl`), or a :class:`TechnicianScene` (hardware, and
a recording played: its scene is the recorded one). The application calls the scene
and never asks which one it has:

- ``reset(seed, obstacles)``: the simulated world smooths the slope and places the
  obstacles itself; on hardware the technician has done it (nothing to do);
- ``settle(latency_s)``: the obstacles' true poses (simulator; None on hardware) and
  which frames show the scene as it is now: on the simulator those rendered after the
  world settled (numbered past the last one sent), on hardware those received
  ``latency_s`` after the call (a frame in flight shows the past);
- ``clear(ask)``: the empty slope for the calibration: the world resets without
  obstacles, or the technician is asked to clear the tank and press Enter.

``resets_itself`` says that the scene is set up by the code (the simulator: placements
are drawn, obstacles may be placed by request, resets need no confirmation, the daemon
calibrates by itself); ``speedup`` is the rig's seconds per wall second (None on
hardware, where they are the same); ``clock`` and ``world`` are the simulated rig's
clock and world when they live in this interpreter (the wire-level in-process rig, the
direct rig), else None.
"""

from __future__ import annotations

import asyncio
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING, Any, Protocol

from grainctl.errors import CollectError

if TYPE_CHECKING:
    from drivers.realsense import DepthFrame
    from drivers.sim.clock import SimClock
    from grainctl.sim_link import SimControl

Placed = Sequence[tuple[str, float, float]]  # (kind, u cm, v cm) per obstacle


@dataclass(frozen=True)
class Settled:
    """The scene as it is now: its true obstacle poses (simulator) and which frames show it."""

    truth: list[Any] | None
    fresh: Callable[[DepthFrame], bool]


class Scene(Protocol):
    """See the module docstring."""

    @property
    def resets_itself(self) -> bool: ...

    @property
    def granular(self) -> bool:
        """A slope with obstacles (a flat simulated world has none)."""

    @property
    def speedup(self) -> float | None: ...

    @property
    def clock(self) -> SimClock | None: ...

    @property
    def world(self) -> Any | None: ...

    async def reset(self, seed: int, obstacles: Placed) -> None: ...

    async def settle(self, latency_s: float) -> Settled: ...

    async def clear(self, ask: bool) -> Settled: ...


def _numbered_past(number: int) -> Callable[[DepthFrame], bool]:
    return lambda frame: frame.frame_number > number


def _received_after(latency_s: float) -> Callable[[DepthFrame], bool]:
    ready = time.monotonic() + latency_s
    return lambda frame: frame.received_monotonic >= ready


class SimScene:
    """The simulated world: it resets itself and knows its truth."""

    resets_itself = True

    def __init__(self, control: SimControl, *, clock: SimClock | None, world: Any | None) -> None:
        self.control = control
        self.clock = clock
        self.world = world

    @property
    def granular(self) -> bool:
        return self.control.granular

    @property
    def speedup(self) -> float | None:
        return self.control.speedup

    async def reset(self, seed: int, obstacles: Placed) -> None:
        await self.control.reset_world(seed, obstacles)

    async def settle(self, latency_s: float) -> Settled:
        # the world settles any avalanche still running when asked for its poses; a
        # frame numbered past the last one rendered was rendered after that
        truth, sent = await self.control.truth()
        return Settled(list(truth), _numbered_past(sent))

    async def clear(self, ask: bool) -> Settled:
        return Settled(None, _numbered_past(await self.control.reset_empty()))


class TechnicianScene:
    """The real tank (or a recording of one): a technician sets it up by hand."""

    resets_itself = False
    granular = True
    speedup = None
    clock = None
    world = None

    async def reset(self, seed: int, obstacles: Placed) -> None:
        """Nothing: the technician placed the obstacles (and confirmed it, where asked)."""

    async def settle(self, latency_s: float) -> Settled:
        return Settled(None, _received_after(latency_s))

    async def clear(self, ask: bool) -> Settled:
        if ask:
            line = await prompt_line(
                "\nCalibration: smooth the slope, take every obstacle out of the tank, and "
                "press Enter (q to stop): "
            )
            if line.lower() in ("q", "quit", "stop"):
                raise CollectError("calibration cancelled by the technician")
        return Settled(None, _received_after(0.1))


async def prompt_line(message: str, stream: IO[str] | None = None) -> str:
    """Print ``message`` and read one line from stdin without blocking the event loop
    (and so that Ctrl-C can interrupt it). EOF reads as ``""``."""
    out = stream if stream is not None else sys.stderr
    out.write(message)
    out.flush()
    loop = asyncio.get_running_loop()
    try:
        fd = sys.stdin.fileno()
    except (AttributeError, OSError, ValueError):
        return ""
    buf = bytearray()
    done: asyncio.Future[str] = loop.create_future()

    def readable() -> None:
        try:
            chunk = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        buf.extend(chunk)
        if (not chunk or b"\n" in buf) and not done.done():
            done.set_result(buf.split(b"\n", 1)[0].decode("utf-8", "replace").strip())

    try:
        loop.add_reader(fd, readable)
    except (PermissionError, OSError, ValueError):
        return (await asyncio.to_thread(sys.stdin.readline)).strip()
    try:
        return await done
    finally:
        loop.remove_reader(fd)
