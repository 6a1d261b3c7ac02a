from __future__ import annotations

import pytest

from drivers.faults import GantryRejected
from drivers.sim.world import FlatWorld
from grainctl.config import parse_settings
from grainctl.rig import Rig


def _settings(**rig: str) -> object:
    # the emulators in this interpreter: the tests read the world they move
    rig = {"backend": "sim-in-process", **rig}
    return parse_settings({"rig": rig, "sim": {"world": "flat", "speedup": 20.0}})


async def test_sim_rig_moves_digs_and_sees() -> None:
    world = FlatWorld()
    async with Rig(_settings(), world=world) as rig:  # type: ignore[arg-type]
        assert rig.gantry is not None and rig.gantry.homed
        await rig.gantry.move_to(120.0, 240.0)
        status = await rig.gantry.wait_idle()
        assert status.position_mm == pytest.approx((120.0, 240.0), abs=0.01)
        assert rig.sim is not None
        with rig.sim.world.lock:  # the emulators' reports, all applied
            assert world.gantry_mm == pytest.approx((120.0, 240.0), abs=0.01)
        dig = await rig.leg().excavate()
        assert abs(dig.end_error_deg) <= 5.0
        with rig.sim.world.lock:
            assert world.leg_rev[0] == pytest.approx(1.0, abs=5.0 / 360.0)
        assert rig.camera is not None
        frame = await rig.camera.next_frame()
        assert frame.depth.shape == (480, 640)
        assert int(frame.depth[240, 320]) == 600
        with pytest.raises(GantryRejected):
            await rig.gantry.move_to(700.0, 10.0)  # outside the soft limits
        await rig.close()
        await rig.close()


async def test_quadruped_has_two_legs_and_no_gantry() -> None:
    s = parse_settings(
        {
            "rig": {
                "mode": "quadruped",
                "backend": "sim-in-process",
                "leg_positions_cm": [[20.0, 35.0], [32.0, 35.0]],
            },
            "legs": {"node_ids": [1, 2]},
            "sim": {"world": "flat", "speedup": 20.0},
        }
    )
    world = FlatWorld()
    async with Rig(s, world=world) as rig:
        assert rig.gantry is None and rig.sim is not None and rig.sim.grbl is None
        await rig.leg(2).excavate()
        await rig.emergency_stop()
        assert rig.legs is not None and rig.legs.estopped
    assert set(world.leg_rev) == {2}


def test_the_streamed_world_sends_a_still_scene_again_instead_of_rendering_it() -> None:
    import numpy as np

    from drivers.sim.granular import GranularWorld
    from grainctl.rig import build_world

    settings = parse_settings({})
    world = build_world(settings, streamed=True)
    assert isinstance(world, GranularWorld)
    first = world.render_depth()
    again = [world.render_depth() for _ in range(5)]
    assert world.still_frames_sent == 5
    assert all(np.array_equal(a, first) for a in again)
    # the gantry moved: the scene is rendered anew, then its frame is sent again
    world.set_gantry(200.0, 100.0)
    moved = world.render_depth()
    assert world.still_frames_sent == 5
    assert not np.array_equal(moved, first)
    assert np.array_equal(world.render_depth(), moved) and world.still_frames_sent == 6
    # the trials' and evaluations' worlds render every frame: the same scene, the same
    # frame (its noise is drawn from the seed and the scene), as the streamed one sent
    plain = build_world(settings)
    assert isinstance(plain, GranularWorld)
    frames = [plain.render_depth() for _ in range(3)]
    assert plain.still_frames_sent == 0
    assert all(np.array_equal(f, first) for f in frames)


async def test_a_world_object_is_refused_where_the_simulator_is_another_process() -> None:
    rig = Rig(parse_settings({"sim": {"world": "flat"}}), world=FlatWorld())
    with pytest.raises(ValueError, match="sim-in-process"):
        await rig.open()
    await rig.close()
