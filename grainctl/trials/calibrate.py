"""The empty slope's frame and the calibration made from it, and the technician's prompts.

Shared by the manipulation runner (:mod:`grainctl.trials.runner`), the collection
(:mod:`grainctl.trials.collect`) and the daemon: a trial on an uncalibrated rig starts from
here.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from grainctl.perception import calibrate, calibrate_command
from grainctl.rig import Rig
from grainctl.scene import prompt_line
from grainctl.stepping import AT_MM, HOME_MM, fixed_leg_pixel_mask
from grainctl.trials.profiles import leg_positions

if TYPE_CHECKING:
    from drivers.realsense import DepthFrame
    from grainctl.config import Settings
    from grainctl.perception import Calibration
    from grainctl.trials.plan import PlanEntry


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
    empty = await rig.scene.clear(ask)
    while not empty.fresh(frame := await rig.camera.next_frame()):
        pass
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
