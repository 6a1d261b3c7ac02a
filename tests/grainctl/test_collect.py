from __future__ import annotations

import asyncio
import io
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.faults import GantryAlarm, LegAxisError
from firmware_protocol import cansimple as cs
from grainctl.config import Settings, parse_settings
from grainctl.data.release import read_release
from grainctl.errors import CollectError
from grainctl.perception import Calibration, calibrate
from grainctl.perception.config import PerceptionConfig
from grainctl.provenance import code_version, settings_sha256
from grainctl.rig import Rig
from grainctl.stepping import FaultLatch, aside_mm, footprint_clear
from grainctl.store import TrialStatus, TrialStore
from grainctl.trials.calibrate import calibration_frame
from grainctl.trials.cli import CollectProgress
from grainctl.trials.collect import (
    CollectOptions,
    Collector,
    CollectResult,
    collect,
    completed_entries,
)
from grainctl.trials.plan import GROUPS, PlanConfig, apportion, build_plan
from grainctl.trials.profiles import SIM_ENCODER_TIMEOUT_S, SIM_SPEEDUP, sim_settings

ROOT = Path(__file__).resolve().parents[2]
# Fast simulated rig: time runs 100x, the gantry's feed is its maximum rate. The legs'
# encoder deadline is relaxed from 0.1 s: the emulators share this 2-core machine with
# whatever else runs, and a stalled thread would fail the trial with LegSilent.
SIM: dict[str, Any] = {
    "sim": {"speedup": 100.0},
    "gantry": {"feed_mm_min": 6000.0},
    "legs": {"encoder_timeout_s": 0.3},
}


def _settings() -> Settings:
    return parse_settings(SIM)


# --- the plan ----------------------------------------------------------------------------


def test_plan_keeps_the_papers_groups_and_is_deterministic() -> None:
    plan = build_plan(PlanConfig())
    assert plan.counts() == {"same_location": 36, "same_start": 30, "vary_both": 34}
    assert len(plan.entries) == 100 and all(len(e.actions) == 10 for e in plan.entries)
    assert build_plan(PlanConfig()).digest == plan.digest
    assert build_plan(PlanConfig()).entries == plan.entries
    other = build_plan(PlanConfig(seed=1))
    assert other.digest != plan.digest and other.entries != plan.entries
    assert build_plan(PlanConfig(steps=9)).digest != plan.digest
    # groups are shuffled into one order, not run one after the other
    first = [e.group for e in plan.entries[:20]]
    assert len(set(first)) == 3

    grid = np.array(PerceptionConfig().grid_locations_mm()) / 10.0  # gantry origin (0, 0)
    top_v = grid[:, 1].min()
    fixed = {e.obstacles for e in plan.entries if e.group == "same_start"}
    assert len(fixed) == 1  # one start for all same_start trials
    for e in plan.entries:
        assert len(e.obstacles) == 1 and e.obstacles[0][0] == "hemisphere"
        _, u, v = e.obstacles[0]
        assert grid[:, 0].min() - 2.01 <= u <= grid[:, 0].max() + 2.01
        assert top_v - 22.01 <= v <= top_v - 7.99  # upslope of the grid
        assert all(0 <= a < 15 for a in e.actions)
        if e.group == "same_location":
            assert set(e.actions) == {2}
        elif e.group == "same_start":
            assert len(set(e.actions)) == 1
    same_loc_starts = {e.obstacles for e in plan.entries if e.group == "same_location"}
    assert len(same_loc_starts) == 36  # every start differs
    # the 30 same_start trials dig at every location, each location twice
    locs = [e.actions[0] for e in plan.entries if e.group == "same_start"]
    assert sorted(locs) == sorted(list(range(15)) * 2)
    assert len({e.world_seed for e in plan.entries}) == 100


@pytest.mark.parametrize("n", [1, 2, 3, 7, 10, 33, 100, 250])
def test_apportion_is_proportional_and_sums(n: int) -> None:
    parts = apportion(n, (36, 30, 34))
    assert sum(parts) == n
    for p, w in zip(parts, (36, 30, 34), strict=True):
        assert abs(p - n * w / 100) < 1.0


def test_plan_places_several_obstacles_apart() -> None:
    plan = build_plan(PlanConfig(trials=12, obstacles=3, seed=5))
    for e in plan.entries:
        assert len(e.obstacles) == 3
        pts = [(u, v) for _, u, v in e.obstacles]
        assert min(math.dist(a, b) for i, a in enumerate(pts) for b in pts[i + 1 :]) >= 5.0


def test_a_plan_over_some_locations_digs_only_there_from_their_lanes() -> None:
    whole = build_plan(PlanConfig(trials=30, seed=2))
    assert "locations" not in whole.to_json()["config"]  # whole-grid plans keep their digests
    plan = build_plan(PlanConfig(trials=30, seed=2, locations=(5, 9)))
    assert plan.to_json()["config"]["locations"] == [5, 9] and plan.digest != whole.digest
    pc = PerceptionConfig()
    ou, ov = pc.gantry_origin_cm
    at = {a: (ou + x / 10.0, ov + y / 10.0) for a, (x, y) in enumerate(pc.grid_locations_mm())}
    dug = [a for e in plan.entries for a in e.actions]
    assert set(dug) == {5, 9}
    for e in plan.entries:
        for _, u, v in e.obstacles:
            # in a lane: within 3 cm across of a location's column, 8-22 cm above its row
            assert any(abs(u - at[a][0]) <= 3.0 and 8.0 <= at[a][1] - v <= 22.0 for a in (5, 9))
    with pytest.raises(ValueError, match="locations"):
        build_plan(PlanConfig(locations=(5, 15)))
    with pytest.raises(ValueError, match="locations"):
        PlanConfig(locations=(5, 5))


def test_plan_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="trials"):
        PlanConfig(trials=0)
    with pytest.raises(ValueError, match="obstacle"):
        PlanConfig(obstacle="sphere")
    with pytest.raises(ValueError, match="fixed_location"):
        build_plan(PlanConfig(fixed_location=15))
    with pytest.raises(ValueError, match="interval_s"):
        CollectOptions(interval_s=-1.0)


def test_aside_moves_the_gantry_off_an_obstacle_it_would_hide() -> None:
    cfg = PerceptionConfig()
    at = (297.0, 327.2)  # location 2: leg axis at (29.7, 32.72) cm
    reach = 2.5 + 2.0
    assert footprint_clear(cfg, at, [(29.7, 20.0)], reach)  # well upslope of the leg
    assert not footprint_clear(cfg, at, [(26.2, 31.3)], reach)  # beside the motor and hub
    assert not footprint_clear(cfg, at, [(22.0, 45.0)], reach)  # under the downhill arm
    to = aside_mm(cfg, at, [(26.2, 31.3)], reach, (0.0, 600.0))
    assert to is not None and to[1] == at[1] and to != at
    assert footprint_clear(cfg, to, [(26.2, 31.3)], reach)
    # the nearest such position: one step closer is not clear
    closer = (to[0] - 10.0 if to[0] > at[0] else to[0] + 10.0, at[1])
    assert not footprint_clear(cfg, closer, [(26.2, 31.3)], reach)
    assert aside_mm(cfg, at, [(26.2, 31.3)], reach, (290.0, 300.0)) is None


def test_sim_settings_of_the_collection() -> None:
    s = sim_settings(parse_settings({}))
    assert s.sim.speedup == SIM_SPEEDUP
    assert s.legs.encoder_timeout_s == SIM_ENCODER_TIMEOUT_S
    s = sim_settings(parse_settings({"legs": {"encoder_timeout_s": 0.2}}), 20.0)
    assert s.sim.speedup == 20.0 and s.legs.encoder_timeout_s == 0.2  # set in the config
    hw = parse_settings({"rig": {"backend": "hardware"}, "legs": {"interface": "socketcan"}})
    assert sim_settings(hw) == hw


# --- progress ------------------------------------------------------------------------


def test_progress_line_counts_and_eta() -> None:
    out = io.StringIO()
    p = CollectProgress(4, 10, stream=out, tty=False, every_s=0.0)
    p.skip(1)
    p.trial_started(2)
    for _ in range(5):
        p.step_done()
    line = p.line()
    assert "15/40 steps" in line and "trial 2/4 step 5/10" in line
    assert "steps/s" in line and "ETA" in line and "ETA --" not in line
    p.close()
    lines = out.getvalue().splitlines()
    assert len(lines) >= 6 and "\r" not in out.getvalue()
    tty = io.StringIO()
    q = CollectProgress(1, 2, stream=tty, tty=True)
    q.trial_started(1)
    q.close()
    assert tty.getvalue().startswith("\r") and tty.getvalue().endswith("\n")


# --- a small collection on the simulated rig -----------------------------------------


@dataclass
class Small:
    root: Path
    export: Path
    result: CollectResult
    plan_config: PlanConfig


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Small:
    root = tmp_path_factory.mktemp("collect")
    cfg = PlanConfig(trials=2, steps=3, seed=3)
    result = asyncio.run(
        collect(_settings(), cfg, root / "store", export=root / "export"),
    )
    return Small(root / "store", root / "export", result, cfg)


def test_small_collection_records_every_step(small: Small) -> None:
    assert small.result.steps == 6 and len(small.result.completed) == 2
    assert small.result.undetected == 0 and small.result.error_cm
    with TrialStore(small.root, readonly=True) as store:
        trials = sorted(store.list_trials(), key=lambda t: t.id)
        assert [t.status for t in trials] == [TrialStatus.COMPLETED] * 2
        plan = build_plan(small.plan_config)
        for trial, entry in zip(trials, plan.entries, strict=True):
            assert trial.kind == "collect" and trial.method == entry.group
            # what ran it: no model; the settings and the code
            assert trial.checkpoint is None and trial.code_version == code_version()
            assert trial.settings_sha256 == settings_sha256(_settings())
            assert trial.config["collect"]["plan"]["digest"] == plan.digest
            assert trial.config["collect"]["entry"]["index"] == entry.index
            steps = store.steps(trial.id)
            # three excavations, then the final frame without action
            assert [s.action_index for s in steps] == [*entry.actions, None]
            for s in steps:
                depth = store.load_frame(s)
                assert depth.shape == (480, 640) and depth.dtype == np.uint16
                assert (depth > 0).mean() > 0.5
                truth = s.ground_truth["before"]
                assert len(truth) == len(s.obstacles_before) == 1
                seen = s.obstacles_before[0]
                assert math.hypot(seen.x_cm - truth[0]["u_cm"], seen.y_cm - truth[0]["v_cm"]) < 0.5
                if s.action_index is not None:
                    loc = plan.location_mm(s.action_index)
                    assert s.action_pos_mm == pytest.approx(loc)
                    after = s.ground_truth["after"][0]
                    got = s.obstacles_after[0]
                    assert math.hypot(got.x_cm - after["u_cm"], got.y_cm - after["v_cm"]) < 0.5
            # the trial starts where the plan put the obstacle
            _, u0, v0 = entry.obstacles[0]
            first = steps[0].ground_truth["before"][0]
            assert math.hypot(first["u_cm"] - u0, first["v_cm"] - v0) < 0.3
        assert store.check_integrity().ok


def test_small_collection_exports_for_the_release_reader(small: Small) -> None:
    assert small.result.export is not None and small.result.export["rows"] == 6
    data = read_release(small.export)
    # per trial: 3 frames with an action, so 2 consecutive pairs
    assert data.report.n_trials == 2 and data.report.n_rows == 6
    assert data.report.n_samples == 4 and not data.report.rejected
    for s in data.samples:
        assert s.x_rgb.shape == (128, 128, 3) and 0 <= s.action < 15
        assert 0 < s.pos_cm[0] < 40 and 0 < s.pos_cm[1] < 40


async def test_the_quadruped_collects_with_its_legs_where_they_stand(tmp_path: Path) -> None:
    from grainctl.trials.profiles import QUADRUPED_LEG_LOCATIONS, quadruped_settings

    settings = quadruped_settings(_settings())
    cfg = PlanConfig(trials=2, steps=2, seed=6, locations=QUADRUPED_LEG_LOCATIONS)
    result = await collect(settings, cfg, tmp_path / "store", export=tmp_path / "export")
    assert result.steps == 4 and len(result.completed) == 2 and result.undetected == 0
    plan = build_plan(cfg)
    with TrialStore(tmp_path / "store", readonly=True) as store:
        trials = sorted(store.list_trials(), key=lambda t: t.id)
        for trial, entry in zip(trials, plan.entries, strict=True):
            steps = store.steps(trial.id)
            assert [s.action_index for s in steps] == [*entry.actions, None]
            assert all(s.action_pos_mm is None for s in steps)  # no gantry
            for s in steps:  # one obstacle seen, where the world has it: no leg taken for one
                (seen,) = s.obstacles_before
                (truth,) = s.ground_truth["before"]
                assert math.hypot(seen.x_cm - truth["u_cm"], seen.y_cm - truth["v_cm"]) < 0.5
    data = read_release(tmp_path / "export")
    assert data.report.n_rows == 4 and {s.action for s in data.samples} <= {5, 9}
    # a plan over the whole grid cannot run on the legs
    with pytest.raises(CollectError, match="only where its legs stand"):
        await collect(settings, PlanConfig(trials=1, steps=1), tmp_path / "other")


async def test_resumption_skips_completed_trials(tmp_path: Path) -> None:
    cfg = PlanConfig(trials=3, steps=1, seed=4)
    out = tmp_path / "store"
    first = await collect(_settings(), cfg, out, limit=1)
    assert len(first.completed) == 1 and first.skipped == []
    second = await collect(_settings(), cfg, out)
    assert second.skipped == [0] and len(second.trial_ids) == 2 and second.steps == 2
    with TrialStore(out) as store:
        done = completed_entries(store, build_plan(cfg))
        assert sorted(done) == [0, 1, 2] and store.count_trials() == 3
    third = await collect(_settings(), cfg, out)  # nothing left: the rig is not opened
    assert third.skipped == [0, 1, 2] and third.trial_ids == []
    # another plan (another seed) is a different collection in the same store
    with TrialStore(out) as store:
        assert completed_entries(store, build_plan(PlanConfig(trials=3, steps=1, seed=5))) == {}


# --- faults, the operator, the technician --------------------------------------------


async def _calibrated(rig: Rig) -> Any:
    frame = await calibration_frame(rig)
    return await asyncio.to_thread(calibrate, frame, rig.settings.perception)


@pytest.mark.parametrize("device", ["leg", "gantry"])
async def test_device_fault_ends_the_trial_fault_and_stops(tmp_path: Path, device: str) -> None:
    # vary_both trials: the gantry moves at every step
    plan = build_plan(PlanConfig(trials=1, steps=4, seed=2, group_weights=(0, 0, 1)))
    latch = FaultLatch()
    # the emulators in this interpreter, to inject the fault
    inproc = _settings().model_copy(
        update={"rig": _settings().rig.model_copy(update={"backend": "sim-in-process"})}
    )
    async with Rig(inproc, on_fault=latch) as rig:
        assert rig.sim is not None and rig.sim.odrive is not None and rig.sim.grbl is not None
        calib = await _calibrated(rig)
        sim = rig.sim

        def inject(trial: Any, step: Any) -> None:
            if step.index == 0:
                if device == "leg":
                    sim.odrive.set_axis_error(0, cs.AxisError.MOTOR_FAILED)  # type: ignore[union-attr]
                else:
                    sim.grbl.raise_alarm(1)  # type: ignore[union-attr]

        with TrialStore(tmp_path / "store") as store:
            collector = Collector(rig, store, plan, calib, faults=latch, on_step=inject)
            with pytest.raises(CollectError, match="fault") as info:
                await collector.run()
            cause = LegAxisError if device == "leg" else GantryAlarm
            assert isinstance(info.value.__cause__, cause)
            (trial,) = store.list_trials()
            assert trial.status == TrialStatus.FAULT
            assert trial.reason is not None
            assert ("MOTOR_FAILED" if device == "leg" else "ALARM:1") in trial.reason
            assert 1 <= trial.n_steps < 4  # the step before the fault is kept
        assert rig.legs is not None and rig.legs.estopped  # everything was stopped


async def test_cancel_ends_the_trial_aborted(tmp_path: Path) -> None:
    plan = build_plan(PlanConfig(trials=2, steps=5, seed=6))
    async with Rig(_settings()) as rig:
        calib = await _calibrated(rig)
        task: asyncio.Task[Any] | None = None

        def stop(trial: Any, step: Any) -> None:
            if step.index == 1:
                assert task is not None
                task.cancel()

        with TrialStore(tmp_path / "store") as store:
            collector = Collector(rig, store, plan, calib, on_step=stop)
            task = asyncio.ensure_future(collector.run())
            with pytest.raises(asyncio.CancelledError):
                await task
            (trial,) = store.list_trials()
            assert trial.status == TrialStatus.ABORTED and trial.reason
            assert trial.n_steps == 2
            assert store.check_integrity().ok
        assert rig.legs is not None and not rig.legs.estopped


async def test_technician_confirms_each_reset(tmp_path: Path) -> None:
    plan = build_plan(PlanConfig(trials=2, steps=1, seed=7))
    seen: list[tuple[int, str, int]] = []
    async with Rig(_settings()) as rig:
        calib = await _calibrated(rig)
        with TrialStore(tmp_path / "store") as store:

            async def confirm(index: int, entry: Any) -> bool:
                (live,) = [t for t in store.list_trials() if not t.status.terminal]
                seen.append((index, str(live.status), live.n_steps))
                assert rig.gantry is not None  # the gantry waits at its reset position
                assert math.dist(rig.gantry.position_mm, (0.0, 0.0)) < 0.1
                await asyncio.sleep(0)
                return index == 0  # the technician stops before the second trial

            collector = Collector(
                rig,
                store,
                plan,
                calib,
                CollectOptions(confirm_resets=True),
                confirm_reset=confirm,
            )
            with pytest.raises(CollectError, match="technician"):
                await collector.run()
            trials = sorted(store.list_trials(), key=lambda t: t.id)
            assert [t.status for t in trials] == [TrialStatus.COMPLETED, TrialStatus.ABORTED]
    assert seen == [(0, "awaiting_reset", 0), (1, "awaiting_reset", 0)]


# --- SIGKILL mid-collection ------------------------------------------------------------


def _wait_for_steps(store_dir: Path, n: int, proc: subprocess.Popen[bytes], timeout: float) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the collection ended before it could be killed"
        if (store_dir / "trials.sqlite").exists():
            try:
                with TrialStore(store_dir, readonly=True) as store:
                    live = store.list_trials(status=TrialStatus.RUNNING)
                    if live and live[0].n_steps >= n:
                        return live[0].id
            except Exception:  # the store may be mid-creation
                pass
        time.sleep(0.05)
    raise AssertionError("no running trial reached the step count in time")


@pytest.fixture
def collect_process(tmp_path: Path) -> Iterator[tuple[Path, list[str]]]:
    config = tmp_path / "config.toml"
    config.write_text(
        "[sim]\nspeedup = 100.0\n[gantry]\nfeed_mm_min = 6000.0\n[legs]\nencoder_timeout_s = 0.3\n"
    )
    yield config, ["--trials", "2", "--steps", "4", "--seed", "8", "--no-progress"]


def test_sigkill_loses_no_completed_step(
    tmp_path: Path, collect_process: tuple[Path, list[str]]
) -> None:
    config, opts = collect_process
    out = tmp_path / "store"
    env = dict(os.environ, GRAINCTL_DATA_DIR=str(out))
    proc = subprocess.Popen(
        [sys.executable, "-m", "grainctl.cli", "collect", "--config", str(config), *opts],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        killed = _wait_for_steps(out, 2, proc, 60.0)
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
    with TrialStore(out) as store:
        assert killed in store.recovered
        trial = store.get_trial(killed)
        killed_entry = trial.config["collect"]["entry"]["index"]
        assert trial.status == TrialStatus.INTERRUPTED
        steps = store.steps(killed)
        assert len(steps) >= 2 and [s.index for s in steps] == list(range(len(steps)))
        for s in steps:
            assert store.load_frame(s).shape == (480, 640)
            assert s.obstacles_before
        assert store.check_integrity().ok
    # the same command again resumes: the interrupted entry runs as a new trial
    from grainctl.config import load_settings

    plan_config = PlanConfig(trials=2, steps=4, seed=8)
    result = asyncio.run(collect(load_settings(config), plan_config, out))
    with TrialStore(out) as store:
        done = completed_entries(store, build_plan(plan_config))
        assert sorted(done) == [0, 1] and killed not in done.values()
        assert store.get_trial(killed).status == TrialStatus.INTERRUPTED
        assert len(store.steps(killed)) == len(steps)  # its steps stay
        assert store.check_integrity().ok
    assert killed_entry not in result.skipped
    assert done[killed_entry] in result.trial_ids
    assert set(result.counts) == set(GROUPS)


async def test_a_fast_collection_records_the_same_steps_as_another_of_its_seed(
    tmp_path: Path, small: Small
) -> None:
    """--fast: the world excavated directly; the plan's steps, reproducible per seed,
    and exported like a wire-level collection."""
    runs = []
    for name in ("a", "b"):
        result = await collect(
            sim_settings(_settings(), 1000.0),
            small.plan_config,
            tmp_path / name,
            export=tmp_path / f"{name}-export",
            fast=True,
        )
        assert result.steps == 6 and len(result.completed) == 2 and result.undetected == 0
        with TrialStore(tmp_path / name, readonly=True) as store:
            trials = sorted(store.list_trials(), key=lambda t: t.id)
            runs.append(
                [
                    [(s.action_index, s.frame_sha256, s.obstacles_after) for s in store.steps(t.id)]
                    for t in trials
                ]
            )
    assert runs[0] == runs[1]
    plan = build_plan(small.plan_config)
    assert [[a for a, _, _ in t] for t in runs[0]] == [[*e.actions, None] for e in plan.entries]
    data = read_release(tmp_path / "a-export")
    assert data.report.n_rows == 6 and data.report.n_samples == 4


async def test_several_obstacles_export_a_row_each_with_the_others_masked(tmp_path: Path) -> None:
    import cv2

    cfg = PlanConfig(trials=1, steps=2, seed=4, obstacles=2)
    result = await collect(
        sim_settings(_settings(), 1000.0), cfg, tmp_path / "s", export=tmp_path / "e", fast=True
    )
    assert result.export is not None and result.export["rows"] == 4  # 2 obstacles x 2 steps
    data = read_release(tmp_path / "e")
    assert data.report.n_trials == 2 and data.report.n_samples == 2  # one pair each
    with TrialStore(tmp_path / "s", readonly=True) as store:
        trial = store.list_trials()[0]
        first = store.steps(trial.id)[0]
        calib = Calibration.from_dict(trial.config["calibration"])
    obs = {o.id: calib.to_release(o.x_cm, o.y_cm) for o in first.obstacles_before}
    assert len(obs) == 2
    for ident, other in ((0, 1), (1, 0)):
        x = cv2.imread(str(tmp_path / "e" / "train_images(RawD)" / f"grainctl_1-o{ident}_0.png"))
        dx = cv2.imread(str(tmp_path / "e" / "train_images(D)" / f"grainctl_1-o{ident}_1.png"))
        ox, oy = (round(c * 400) for c in obs[other])
        sx, sy = (round(c * 400) for c in obs[ident])
        hidden, shown = x[oy - 6 : oy + 7, ox - 6 : ox + 7], x[sy - 6 : sy + 7, sx - 6 : sx + 7]
        spread = [a.reshape(-1, 3).std(0).max() for a in (hidden, shown)]
        assert spread[0] < 1.0 < spread[1]  # the other one: one flat colour
        assert dx[oy - 6 : oy + 7, ox - 6 : ox + 7].max() == 0  # no change where it is hidden
