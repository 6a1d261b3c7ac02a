"""The empty slope's frame and the calibration made from it, and the technician's prompts.

Shared by the manipulation runner (:mod:`grainctl.trials.runner`), the collection
(:mod:`grainctl.trials.collect`) and the daemon: a trial on an uncalibrated rig starts from
here.
"""

from __future__ import annotations

import asyncio
import math
import os
import sys
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING

import numpy as np

from grainctl.errors import CollectError
from grainctl.perception import calibrate, calibrate_command
from grainctl.stepping import AT_MM, HOME_MM, fixed_leg_pixel_mask
from grainctl.trials.profiles import leg_positions

if TYPE_CHECKING:
    from drivers.realsense import DepthFrame
    from grainctl.config import Settings
    from grainctl.perception import Calibration
    from grainctl.rig import Rig
    from grainctl.trials.plan import PlanEntry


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


async def stdin_confirm_reset(index: int, entry: PlanEntry) -> bool:
    """The CLI's technician dialogue for one reset: describe it, wait for Enter."""
    where = ", ".join(f"{k} at u = {u:.1f} cm, v = {v:.1f} cm" for k, u, v in entry.obstacles)
    line = await prompt_line(
        f"\nTrial {index + 1} ({entry.group}): smooth the slope (18 deg), place {where} "
        f"(v downhill from the top edge, u from the left edge).\n"
        "Press Enter when done, or type q and Enter to stop: "
    )
    return line.lower() not in ("q", "quit", "stop")


async def calibration_frame(rig: Rig, *, ask: bool = True) -> DepthFrame:
    """A frame of the empty slope, the gantry (if any) home: on the simulator the world
    is reset without obstacles; on hardware the technician is asked to clear the slope
    (``ask=False``: the slope is taken to be clear already)."""
    assert rig.camera is not None
    if rig.gantry is not None and math.dist(rig.gantry.position_mm, HOME_MM) > AT_MM:
        await rig.gantry.move_to(*HOME_MM)
        await rig.gantry.wait_idle()
    if rig.simulator is not None:
        numbered = await rig.simulator.reset_empty()
        while True:
            frame = await rig.camera.next_frame()
            if frame.frame_number > numbered:
                return frame
    if ask:
        line = await prompt_line(
            "\nCalibration: smooth the slope, take every obstacle out of the tank, and "
            "press Enter (q to stop): "
        )
        if line.lower() in ("q", "quit", "stop"):
            raise CollectError("calibration cancelled by the technician")
    ready = time.monotonic() + 0.1
    while True:
        frame = await rig.camera.next_frame()
        if frame.received_monotonic >= ready:
            return frame


def legs_pixel_mask(settings: Settings, calib: Calibration) -> np.ndarray:
    """The quadruped: ``(H, W)`` bool, the depth pixels that may show its fixed legs."""
    return fixed_leg_pixel_mask(calib, list(leg_positions(settings).values()))


async def calibrate_on_rig(rig: Rig, *, ask: bool = True) -> Calibration:
    """Calibrate from a frame of the empty slope (:func:`calibration_frame`)."""
    frame = await calibration_frame(rig, ask=ask)
    return await asyncio.to_thread(calibrate, frame, rig.settings.perception)


async def calibrate_rig(settings: Settings, out: Path) -> Calibration:
    """``grainctl calibrate``: one frame of the empty slope -> calibration.json + .png."""

    async with Rig(settings) as rig:
        frame = await calibration_frame(rig)
    return await asyncio.to_thread(calibrate_command, frame, settings.perception, out)
