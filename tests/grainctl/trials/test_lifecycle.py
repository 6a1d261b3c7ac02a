"""The one ladder that ends a trial, for manipulation and collection alike: what is
stopped and what the store records for each way a trial can end."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from drivers.faults import CameraPlaybackEnded, GantryAlarm, LegSilent
from grainctl.stepping import FaultLatch
from grainctl.store import TrialStatus, TrialStore
from grainctl.trials.lifecycle import OPERATOR_STOP, TrialLife, Withdrawn


class FakeRig:
    def __init__(self) -> None:
        self.calls: list[str] = []

    async def stop(self) -> None:
        self.calls.append("stop")

    async def emergency_stop(self) -> None:
        self.calls.append("estop")


async def _ended(
    tmp_path: Path, exc: BaseException, latch: FaultLatch | None = None
) -> tuple[list[str], TrialStatus, str | None, bool]:
    rig = FakeRig()
    with TrialStore(tmp_path / "store") as store:
        life = TrialLife(rig, store, latch or FaultLatch())  # type: ignore[arg-type]
        trial = await life.create(
            "collect", "vary_both", task="t", config={}, targets=[], seed=1,
            status=TrialStatus.RUNNING,
        )  # fmt: skip
        end = await life.end(trial.id, exc)
        rec = store.get_trial(trial.id)
    assert rec.status == end.status and rec.reason == end.reason
    return rig.calls, rec.status, rec.reason, end.by_device


@pytest.mark.parametrize(
    ("exc", "calls", "status", "reason", "by_device"),
    [
        (GantryAlarm("gantry", 1, "hard limit"), ["estop"], "fault", "GantryAlarm: gantry", True),
        (
            CameraPlaybackEnded("camera", "the end"),
            ["stop"],
            "aborted",
            "CameraPlaybackEnded",
            True,
        ),
        (Withdrawn("the technician stopped"), [], "aborted", "the technician stopped", False),
        (asyncio.CancelledError(), ["stop"], "aborted", OPERATOR_STOP, False),
        (KeyboardInterrupt(), ["stop"], "aborted", OPERATOR_STOP, False),
        (RuntimeError("boom"), ["stop"], "aborted", "RuntimeError: boom", False),
    ],
)
async def test_each_end_stops_and_records_as_it_should(
    tmp_path: Path,
    exc: BaseException,
    calls: list[str],
    status: str,
    reason: str,
    by_device: bool,
) -> None:
    got = await _ended(tmp_path, exc)
    assert got[0] == calls and got[1] == status and got[3] is by_device
    assert got[2] is not None and got[2].startswith(reason)


async def test_a_fault_ends_with_the_first_fault_latched(tmp_path: Path) -> None:
    latch = FaultLatch()
    latch(LegSilent("leg0", "no heartbeat"))
    # the e-stop made the gantry fail its move: the trial still ends with the cause
    _, status, reason, _ = await _ended(tmp_path, GantryAlarm("gantry", 3, "reset"), latch)
    assert status == "fault" and reason == "LegSilent: leg0: no heartbeat"
