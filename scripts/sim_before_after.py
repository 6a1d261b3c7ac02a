"""Picture of one simulated trial through the real drivers: an obstacle above an
excavation site, three excavations, and the depth view before and after.

    .venv/bin/python scripts/sim_before_after.py docs/img/sim_before_after.png
"""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import cv2
import numpy as np

from grainctl.config import parse_settings
from grainctl.representations import depth_to_jet
from grainctl.rig import Rig, build_world

OBSTACLE_CM = (30.0, 22.0)  # (u across, v downhill) on the slope
DIG_MM = (300.0, 300.0)  # gantry target: slope (30, 30) cm, 8 cm downhill of the obstacle
PARK_MM = (300.0, 580.0)  # out of the way, downhill, for the "after" picture


async def _trial() -> tuple[np.ndarray, np.ndarray, list[str]]:
    settings = parse_settings({"sim": {"speedup": 10.0, "seed": 3}})
    world = build_world(settings)
    world.reset(3, [("hemisphere", *OBSTACLE_CM)])  # type: ignore[attr-defined]
    notes = []
    async with Rig(settings, world=world) as rig:
        assert rig.gantry is not None and rig.camera is not None
        await rig.gantry.move_to(*PARK_MM)
        await rig.gantry.wait_idle()
        before = (await rig.camera.next_frame()).depth
        p0 = world.obstacle_poses()[0]  # type: ignore[attr-defined]
        await rig.gantry.move_to(*DIG_MM)
        await rig.gantry.wait_idle()
        for _ in range(3):
            await rig.leg().excavate()
        await rig.gantry.move_to(*PARK_MM)
        await rig.gantry.wait_idle()
        await rig.camera.next_frame()
        after = (await rig.camera.next_frame()).depth
        p1 = world.obstacle_poses()[0]  # type: ignore[attr-defined]
        notes.append(
            f"obstacle ({p0.u_cm:.1f}, {p0.v_cm:.1f}) -> ({p1.u_cm:.1f}, {p1.v_cm:.1f}) cm"
        )
    return before, after, notes


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/img/sim_before_after.png")
    before, after, notes = asyncio.run(_trial())
    panels = []
    for title, depth in (("before", before), ("after 3 excavations", after)):
        # RGB -> BGR for OpenCV; depth in mm, clipped to the release's 550-650 mm
        img = np.ascontiguousarray(depth_to_jet(depth)[..., ::-1])
        cv2.putText(img, title, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (255, 255, 255), 2)
        panels.append(img)
    picture = np.hstack(panels)
    cv2.putText(
        picture,
        notes[0],
        (10, picture.shape[0] - 12),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.7,
        (255, 255, 255),
        2,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), picture)
    print(f"{out}: {notes[0]}")


if __name__ == "__main__":
    main()
