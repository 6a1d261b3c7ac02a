"""The scene a rig gives the application: chosen by the backend, the simulated one
resetting itself and knowing its truth, the technician's set up by hand."""

from __future__ import annotations

import time
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

from grainctl.config import parse_settings
from grainctl.rig import DirectRig, Rig
from grainctl.scene import SimScene, TechnicianScene


class FakeControl:
    speedup = 40.0
    granular = True

    def __init__(self) -> None:
        self.resets: list[tuple[int, list[tuple[str, float, float]]]] = []

    async def reset_world(self, seed: int, obstacles: Sequence[tuple[str, float, float]]) -> None:
        self.resets.append((seed, list(obstacles)))

    async def truth(self) -> tuple[list[Any], int]:
        return (["pose"], 12)

    async def reset_empty(self) -> int:
        return 30

    async def close(self) -> None:
        pass


def _frame(number: int, received: float) -> Any:
    return SimpleNamespace(frame_number=number, received_monotonic=received)


async def test_the_simulated_scene_resets_itself_and_knows_its_truth() -> None:
    control = FakeControl()
    scene = SimScene(control, clock=None, world=None)  # type: ignore[arg-type]
    assert scene.resets_itself and scene.granular and scene.speedup == 40.0
    await scene.reset(3, [("hemisphere", 20.0, 30.0)])
    assert control.resets == [(3, [("hemisphere", 20.0, 30.0)])]
    now = await scene.settle(0.1)
    assert now.truth == ["pose"]
    assert not now.fresh(_frame(12, 0.0)) and now.fresh(_frame(13, 0.0))
    empty = await scene.clear(ask=True)  # nobody is asked on the simulator
    assert empty.truth is None and not empty.fresh(_frame(30, 0.0)) and empty.fresh(_frame(31, 0.0))


async def test_the_technicians_scene_waits_for_frames_taken_after_it_settled() -> None:
    scene = TechnicianScene()
    assert not scene.resets_itself and scene.speedup is None and scene.world is None
    await scene.reset(3, [("hemisphere", 20.0, 30.0)])  # the technician placed them
    t = time.monotonic()
    now = await scene.settle(5.0)
    assert now.truth is None
    assert not now.fresh(_frame(99, t + 1.0)) and now.fresh(_frame(1, t + 5.1))
    empty = await scene.clear(ask=False)
    assert not empty.fresh(_frame(1, t - 1.0)) and empty.fresh(_frame(1, time.monotonic() + 1))


async def test_the_backend_chooses_the_scene() -> None:
    settings = parse_settings({})
    assert isinstance(Rig(settings).scene, TechnicianScene)  # nothing opened yet
    async with DirectRig(settings) as rig:
        assert isinstance(rig.scene, SimScene)
        assert rig.scene.world is not None and rig.scene.speedup == settings.sim.speedup
