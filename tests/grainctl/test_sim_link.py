"""The simulator's control channel and the configs that reach a simulator process."""

from __future__ import annotations

import tempfile
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.sim.process import SLCAN_SEND_TIMEOUT_S, SimHost
from drivers.sim.rig import SimConfig
from grainctl.config import parse_settings
from grainctl.errors import ConfigError, GrainctlError
from grainctl.sim_link import (
    RemoteSimControl,
    SimLinkLost,
    hardware_settings,
    settings_toml,
    sim_host_hello,
)


@pytest.fixture
def host() -> Iterator[SimHost]:
    """A simulator process's host, here in the test's process (a flat world)."""
    s = parse_settings({})
    folder = Path(tempfile.mkdtemp(prefix="gsim-"))
    h = SimHost(
        SimConfig(speedup=10.0),
        gantry=s.gantry,
        legs=s.legs,
        camera=s.camera,
        world=None,
        control=folder / "sim.sock",
    )
    h.start()
    try:
        yield h
    finally:
        h.close()
        folder.rmdir()


def test_the_backends_and_sim_socket_in_the_config() -> None:
    assert parse_settings({}).rig.backend == "sim"  # the simulator as a child process
    assert parse_settings({"rig": {"backend": "sim-in-process"}}).rig.simulated
    with pytest.raises(ConfigError, match=r"rig\.backend"):
        parse_settings({"rig": {"backend": "sim-process"}})  # one name per backend
    assert parse_settings({"rig": {"sim_socket": "/run/sim.sock"}}).rig.simulated
    hw = {"rig": {"backend": "hardware"}, "legs": {"interface": "socketcan"}}
    assert not parse_settings(hw).rig.simulated
    with pytest.raises(ConfigError, match=r"rig\.backend"):
        parse_settings({"rig": {"backend": "simulator"}})


def test_hardware_config_reaches_the_host_and_reads_back(host: SimHost) -> None:
    settings = parse_settings({"sim": {"speedup": 10.0}})
    hello = sim_host_hello(host)
    hw = hardware_settings(settings, hello, host.control_path)
    assert hw.rig.backend == "hardware" and hw.rig.sim_socket == str(host.control_path)
    assert hw.legs.interface == "slcan" and hw.legs.channel == host.slcan.path  # type: ignore[union-attr]
    assert hw.legs.send_timeout_s >= SLCAN_SEND_TIMEOUT_S
    assert hw.gantry.port == host.gantry_config.port  # type: ignore[union-attr]
    # the board's own queue limit, at any speed-up (a frozen host lets it run no further)
    assert hw.gantry.max_queued_motion_s == settings.gantry.max_queued_motion_s  # type: ignore[union-attr]
    text = settings_toml(hw, exclude=("sim", "world"))
    doc = tomllib.loads(text)
    assert "sim" not in doc and "world" not in doc
    assert parse_settings(doc) == hw.model_copy(
        update={"sim": parse_settings({}).sim, "world": parse_settings({}).world}
    )


async def test_control_channel_answers_and_a_closed_simulator_is_lost(host: SimHost) -> None:
    link = await RemoteSimControl.connect(host.control_path)
    try:
        assert link.speedup == 10.0
        assert link.granular is False  # a flat world: nothing to place
        assert link.depth_ring == host.ring.name  # type: ignore[union-attr]
        assert await link.reset_empty() >= 0
        with pytest.raises(GrainctlError, match="truth"):
            await link.truth()  # a flat world has no obstacles to report
        host.close()
        with pytest.raises(SimLinkLost):
            await link.reset_empty()
        with pytest.raises(SimLinkLost):  # and stays lost
            await link.truth()
    finally:
        await link.close()


async def test_no_simulator_at_the_socket_is_lost(tmp_path: Path) -> None:
    with pytest.raises(SimLinkLost, match="no simulator"):
        await RemoteSimControl.connect(tmp_path / "nobody.sock")
