"""Requests are held to the configured tank (``perception.tank_cm``), not to the
default one: placed obstacles are checked against the rig's tank where the rig is
known (the runner, the daemon, the queue)."""

from __future__ import annotations

from pathlib import Path

import pytest

from grainctl.daemon import Daemon
from grainctl.errors import Conflict
from grainctl.requests import CollectRequest, InvalidRequest, TrialRequest
from tests.grainctl.api.support import sim_settings

BIG = {"tank_cm": [80.0, 80.0], "roi_cm": [0.0, 0.0, 80.0, 80.0]}  # perception's


def test_a_manipulation_request_is_held_to_the_tank_it_is_checked_against() -> None:
    req = TrialRequest(method="baseline", task="single", obstacles=(("hemisphere", 70.0, 30.0),))
    req.check_tank((80.0, 80.0))
    with pytest.raises(ValueError, match=r"obstacles\[0\] must lie inside the tank"):
        req.check_tank((60.0, 60.0))
    with pytest.raises(ValueError, match=r"obstacles\[0\]"):
        TrialRequest(method="baseline", task="single", obstacles=(("hemisphere", -1.0, 30.0),))


def test_a_collection_request_is_held_to_the_tank_it_is_checked_against() -> None:
    req = CollectRequest(obstacles=((70.0, 30.0),))
    req.check_tank((80.0, 80.0))
    with pytest.raises(InvalidRequest, match="outside the tank") as err:
        req.check_tank((60.0, 60.0))
    assert err.value.field == "obstacles"


async def test_the_daemon_checks_placements_against_its_configured_tank(tmp_path: Path) -> None:
    settings = sim_settings(sim={"world": "flat"}, world={"tank_cm": 80.0}, perception=BIG)
    d = Daemon(settings, data_dir=tmp_path, preload_model=False)
    await d.start()
    try:
        # inside this rig's 80 cm tank: past the placement check (the flat world then
        # refuses a collection, which needs the granular one)
        with pytest.raises(Conflict, match="granular"):
            await d.start_trial(CollectRequest(obstacles=((70.0, 30.0),)))
        with pytest.raises(InvalidRequest, match="outside the tank") as err:
            await d.start_trial(CollectRequest(obstacles=((79.0, 30.0),)))
        assert err.value.field == "obstacles"
    finally:
        await d.shutdown()
