from __future__ import annotations

import asyncio
import json
import logging
import math
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from firmware_protocol import cansimple as cs
from grainctl.daemon import CALIBRATION_FILE, Daemon
from grainctl.errors import Conflict, NotFound
from grainctl.events import Subscription
from grainctl.presenters import decision_reason, predicted_points
from grainctl.requests import CollectRequest, InvalidRequest
from grainctl.rigstate import RigState
from grainctl.store import TrialStatus, TrialStore
from grainctl.views import DepthView, render_depth_view
from tests.grainctl.api.support import sim_settings


@pytest.fixture
async def daemon(tmp_path: Path) -> AsyncIterator[Daemon]:
    d = Daemon(sim_settings(), data_dir=tmp_path, preload_model=False)
    await d.start()
    try:
        yield d
    finally:
        await d.shutdown()


async def _next(sub: Subscription, kind: str, pred: Any = None, within: float = 20.0) -> Any:
    """The next event of ``kind`` (for which ``pred`` holds)."""
    async with asyncio.timeout(within):
        while True:
            ev = await sub.get()
            if ev is not None and ev.kind == kind and (pred is None or pred(ev.data)):
                return ev.data


async def _ended(d: Daemon, trial_id: int) -> dict[str, Any]:
    live = d.trial
    if live is not None and live.task is not None:
        await asyncio.wait_for(asyncio.shield(live.task), 20.0)
    assert d.trial is None
    return await d.dashboard.get_trial(trial_id)


async def test_start_recovers_the_store_and_reads_the_calibration_file(tmp_path: Path) -> None:
    first = Daemon(sim_settings(), data_dir=tmp_path, preload_model=False)
    await first.start()
    try:
        assert first.state is RigState.IDLE and first.calibration_source == "computed"
        assert first.calibration is not None and first.store is not None
        first.calibration.write(tmp_path / CALIBRATION_FILE)
        # a trial a dead process left running
        left = first.store.create_trial("collect", "same_location", status=TrialStatus.RUNNING)
    finally:
        await first.shutdown()
    second = Daemon(sim_settings(), data_dir=tmp_path, preload_model=False)
    await second.start()
    try:
        assert second.calibration_source == "file"
        assert second.calibration is not None
        assert second.calibration.distance_mm == pytest.approx(first.calibration.distance_mm)
        assert second.store is not None and second.store.recovered == (left.id,)
        trial = await second.dashboard.get_trial(left.id)
        assert trial["status"] == "interrupted" and "interrupted" in trial["reason"]
    finally:
        await second.shutdown()
    with TrialStore(tmp_path, readonly=True) as store:  # the daemon let go of the store
        assert store.get_trial(left.id).status is TrialStatus.INTERRUPTED


@pytest.fixture
async def daemon_in_process(tmp_path: Path) -> AsyncIterator[Daemon]:
    """A daemon whose emulators are in this interpreter, for a test that injects faults."""
    settings = sim_settings(shared=False, rig={"backend": "sim-in-process"})
    d = Daemon(settings, data_dir=tmp_path, preload_model=False)
    await d.start()
    try:
        yield d
    finally:
        await d.shutdown()


async def test_device_fault_ends_the_trial_fault_and_latches(daemon_in_process: Daemon) -> None:
    daemon = daemon_in_process
    rig = daemon.rig
    assert rig is not None and rig.sim is not None and rig.sim.odrive is not None
    async with daemon.events.subscribe() as sub:
        trial_id = await daemon.start_trial(CollectRequest(max_steps=6, seed=2))
        await _next(sub, "step")
        rig.sim.odrive.set_axis_error(0, cs.AxisError.MOTOR_FAILED)
        fault = await _next(sub, "fault")
        assert fault["device"] == "leg0" and "MOTOR_FAILED" in fault["reason"]
        trial = await _ended(daemon, trial_id)
    assert trial["status"] == "fault" and "MOTOR_FAILED" in trial["reason"]
    assert 1 <= trial["n_steps"] < 7
    assert daemon.state is RigState.FAULT and "leg0" in daemon.last_fault
    with pytest.raises(Conflict, match="fault"):
        await daemon.start_trial(CollectRequest(max_steps=1))
    assert daemon.status()["last_trial"]["status"] == "fault"


async def test_abort_while_awaiting_reset(daemon: Daemon) -> None:
    async with daemon.events.subscribe() as sub:
        trial_id = await daemon.start_trial(CollectRequest(max_steps=1, confirm_reset=True))
        await _next(sub, "state", lambda d: d["state"] == "awaiting_reset")
    with pytest.raises(Conflict, match="is awaiting_reset"):
        await daemon.start_trial(CollectRequest(max_steps=1))
    with pytest.raises(NotFound):
        await daemon.abort(trial_id + 100)
    trial = await daemon.abort(trial_id)
    assert trial["status"] == "aborted" and trial["n_steps"] == 0
    assert daemon.state is RigState.IDLE and daemon.trial is None


async def test_a_collection_request_runs_again_whatever_the_store_holds(daemon: Daemon) -> None:
    """The same request twice is two trials: a request is never the resumption of the
    plan it makes (the CLI's collection skips the entries it finds completed)."""
    first = await _ended(daemon, await daemon.start_trial(CollectRequest(max_steps=1)))
    second = await _ended(daemon, await daemon.start_trial(CollectRequest(max_steps=1)))
    assert first["id"] != second["id"]
    assert (first["status"], second["status"]) == ("completed", "completed")
    assert first["config"]["collect"]["plan"] == second["config"]["collect"]["plan"]


async def test_shutdown_during_a_trial_records_it_aborted(tmp_path: Path) -> None:
    d = Daemon(sim_settings(), data_dir=tmp_path, preload_model=False)
    await d.start()
    try:
        trial_id = await d.start_trial(CollectRequest(max_steps=50))
    finally:
        await d.shutdown()
    await d.shutdown()  # once only
    with TrialStore(tmp_path, readonly=True) as store:
        trial = store.get_trial(trial_id)
    assert trial.status is TrialStatus.ABORTED and trial.reason == "the daemon shut down"


def test_collect_requests_are_validated_naming_the_field() -> None:
    five = tuple((30.0, 8.0 + 6 * i) for i in range(5))
    cases = [
        ({"max_steps": 0}, "max_steps"),
        ({"method": "nowhere"}, "method"),
        ({"obstacles": five, "n_obstacles": 5}, "obstacles"),
        ({"obstacles": ((30.0, 20.0), (31.0, 21.0)), "n_obstacles": 2}, "obstacles"),
        ({"n_obstacles": 5}, "n_obstacles"),
        ({"seed": -1}, "seed"),
    ]
    for kwargs, field in cases:
        with pytest.raises(InvalidRequest) as info:
            CollectRequest(**kwargs)
        assert info.value.field == field and field in str(info.value), kwargs
    assert CollectRequest(method="vary_both", max_steps=3).plan_config().steps == 3


async def test_depth_view_draws_obstacles_targets_and_predictions(daemon: Daemon) -> None:
    rig, calib = daemon.rig, daemon.calibration
    assert rig is not None and rig.camera is not None and calib is not None
    frame = rig.camera.latest()
    assert frame is not None
    ob, tg, pr = (30.0, 20.0), (27.0, 33.0), (33.0, 26.0)
    plain = cv2.imdecode(
        np.frombuffer(render_depth_view(DepthView(frame, calib, (), (), ())), np.uint8),
        cv2.IMREAD_COLOR,
    )
    drawn_png = render_depth_view(
        DepthView(
            frame,
            calib,
            ({"id": 0, "x_cm": ob[0], "y_cm": ob[1]},),
            ({"id": 0, "x_cm": tg[0], "y_cm": tg[1]},),
            ({"id": 0, "x_cm": pr[0], "y_cm": pr[1]},),
        )
    )
    drawn = cv2.imdecode(np.frombuffer(drawn_png, np.uint8), cv2.IMREAD_COLOR)
    assert drawn.shape == plain.shape == (480, 640, 3)

    def at(uv: tuple[float, float], h: float = 0.0) -> tuple[int, int]:
        x, y = calib.slope_to_pixel(uv[0], uv[1], h)
        return round(float(x)), round(float(y))

    # the prediction: a magenta dot at its centre
    x, y = at(pr, calib.config.label_height_cm)
    assert tuple(drawn[y, x]) == (255, 0, 255)
    # the obstacle: a black circle of its radius around its centre
    x, y = at(ob, calib.config.label_height_cm)
    r = math.dist(at((ob[0] - 2.5, ob[1])), at((ob[0] + 2.5, ob[1]))) / 2.0
    ring = [
        drawn[round(y + r * math.sin(a)), round(x + r * math.cos(a))]
        for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)
    ]
    assert sum(int(p.max()) < 60 for p in ring) >= 12
    # the target: a white square's edge; elsewhere the picture is the plain depth view
    x, y = at(tg)
    half = round(math.dist(at((tg[0] - 2.5, tg[1])), at((tg[0] + 2.5, tg[1]))) / 2.0)
    edge = drawn[y, x + half - 2 : x + half + 3]
    assert any(tuple(p) == (255, 255, 255) for p in edge), edge
    assert np.array_equal(drawn[:40], plain[:40])


def test_predicted_points_of_the_runners_record() -> None:
    doc = {
        "decision": {"action": 7, "predictions": {"3": [[1.0, 2.0], [30.5, 21.0], [5, 6]]}},
        "chosen": 1,
        "candidates": [[6, 1, 1], [7, 2, 2], [8, 3, 3]],
    }
    assert predicted_points(doc) == [{"id": 3, "x_cm": 30.5, "y_cm": 21.0}]
    assert predicted_points({"predicted": {"2": [1.5, 2.5]}}) == [
        {"id": 2, "x_cm": 1.5, "y_cm": 2.5}
    ]
    assert predicted_points(None) == [] and predicted_points({"stop": "reached"}) == []
    with pytest.raises(ValueError, match="predictions"):  # a malformed record is named
        predicted_points({"decision": {"predictions": {"3": "nope"}}, "chosen": 0})


def test_the_policy_s_reason_of_a_recorded_step() -> None:
    doc = {"decision": {"action": 7, "reason": "excavate at 7: dig on for obstacle 3"}}
    assert decision_reason(doc) == "excavate at 7: dig on for obstacle 3"
    assert decision_reason({"decision": {"reason": ""}}) is None
    assert decision_reason({"predicted": {"2": [1.5, 2.5]}}) is None
    assert decision_reason(None) is None


async def test_concurrent_trial_list_requests_share_one_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    d = Daemon(sim_settings(), data_dir=tmp_path, preload_model=False)
    d.store = TrialStore(tmp_path)
    try:
        for seed in range(3):
            d.store.create_trial("collect", "random", seed=seed)
        reads: list[int] = []
        list_trials = d.store.list_trials

        def counted(*args: Any, **kw: Any) -> Any:
            reads.append(1)
            return list_trials(*args, **kw)

        monkeypatch.setattr(d.store, "list_trials", counted)
        pages = await asyncio.gather(*(d.dashboard.trials_page(limit=2) for _ in range(6)))
        assert len(set(pages)) == 1 and len(reads) == 1
        assert [t["seed"] for t in json.loads(pages[0])["trials"]] == [2, 1]

        def failing(*args: Any, **kw: Any) -> Any:
            raise OSError("disk gone")

        d.store.create_trial("collect", "random", seed=3)
        monkeypatch.setattr(d.store, "list_trials", failing)
        with pytest.raises(OSError):
            await d.dashboard.trials_page(limit=2)
        monkeypatch.setattr(d.store, "list_trials", counted)
        page = json.loads(await d.dashboard.trials_page(limit=2))  # a failed read is not kept
        assert page["total"] == 4 and [t["seed"] for t in page["trials"]] == [3, 2]
    finally:
        d.store.close()


def test_each_learned_method_takes_its_shipped_model_or_the_one_given(tmp_path: Path) -> None:
    from grainctl.predictors import DEFAULT_CHECKPOINTS

    d = Daemon(sim_settings(), data_dir=tmp_path, preload_model=False)
    shipped = DEFAULT_CHECKPOINTS["sim"]
    models = d.predictors
    assert (models.checkpoint, models.vector_checkpoint, models.plan_checkpoint) == (
        shipped["image"],
        shipped["vector"],
        shipped["plan"],
    )
    assert shipped["plan"].is_file() and shipped["plan"] != shipped["image"]
    given = Daemon(sim_settings(), data_dir=tmp_path / "b", preload_model=False, checkpoint="m.pt")
    assert given.predictors.plan_checkpoint == given.predictors.checkpoint == "m.pt"


async def test_a_trial_ended_by_the_shutdown_is_logged_as_it_is_recorded(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    d = Daemon(sim_settings(), data_dir=tmp_path, preload_model=False)
    await d.start()
    try:
        trial_id = await d.start_trial(CollectRequest(max_steps=50))
    finally:
        with caplog.at_level(logging.WARNING):
            await d.shutdown()  # what uvicorn runs on SIGINT (Ctrl-C) and SIGTERM
    with TrialStore(tmp_path, readonly=True) as store:
        trial = store.get_trial(trial_id)
    ends = [
        r.getMessage() for r in caplog.records if r.getMessage().startswith(f"trial {trial_id} ")
    ]
    assert ends == [f"trial {trial_id} {trial.status}: {trial.reason}"], ends
    assert trial.reason == "the daemon shut down"


async def test_a_trial_task_lets_the_process_end(daemon: Daemon) -> None:
    """SystemExit and KeyboardInterrupt raised by a trial's code are not taken for the
    trial's failure: they leave the trial task (its end still recorded by the daemon)."""
    from grainctl.live_trial import LiveTrial
    from grainctl.stepping import FaultLatch

    loop = asyncio.get_running_loop()
    for stop in (SystemExit(3), KeyboardInterrupt()):
        live = LiveTrial(
            kind="manipulate",
            method="baseline",
            task_name="single",
            request={},
            faults=FaultLatch(),
            created=loop.create_future(),
        )
        daemon.trial = live

        async def run(stop: BaseException = stop) -> None:
            raise stop

        with pytest.raises(type(stop)):
            await daemon._run_trial(live, run)
        assert daemon.trial is None and live.error is None
