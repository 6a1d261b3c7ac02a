"""The paper's data-collection protocol on the rig, resumable (``grainctl collect``).

The plan (:mod:`grainctl.trials.plan`) says, for every trial, where the obstacle
starts and where each excavation digs. For each trial of the plan not yet completed in
the store:

1. The tank is reset. On the simulated rig the world does it itself (a freshly smoothed
   slope, the obstacle placed at the planned start, seeded by the plan); on hardware the
   trial is recorded ``awaiting_reset`` while a technician smooths the slope and places
   the obstacle, and ``confirm_reset`` (stdin for the CLI, the HTTP API for the daemon)
   says when it is done. The gantry waits at ``reset_position_mm`` meanwhile.
2. The trial is recorded ``running`` before any motion; then for each excavation ``t``:
   a frame is observed (obstacle centres tracked in cm), the gantry moves to the planned
   location, the leg turns one revolution, the gantry goes to the viewing position,
   the collector waits for the slope to settle and for ``interval_s`` since the previous
   excavation began (the paper's 12 s), and the next frame is observed. Step ``t`` is
   committed (its frame, the action, obstacles before and after and, on the simulator,
   the world's ground truth) before anything else moves. The last frame is recorded
   as a final step without action.
3. The trial is completed; a device fault ends it ``fault`` with the reason, e-stops the
   rig and stops the collection; Ctrl-C (or SIGTERM) ends it ``aborted`` and exits (the
   ends of :mod:`grainctl.trials.lifecycle`).

Where the frames are taken: by default with the leg over the location it is about to
dig (``park_mm`` None), as in the release, whose depth images show the gantry's arm
and leg there; perception masks the gantry out. When the gantry's footprint comes
within ``aside_clearance_cm`` of a tracked obstacle there (or an obstacle is not
seen), the frame is taken again with the gantry moved across the slope to the nearest
position that hides nothing, and that frame is recorded. ``park_mm`` (e.g. ``(0, 0)``,
home, arm and leg outside the tank) takes every frame with the gantry parked there
instead: nothing is hidden, but every step travels to the park and back, which on the
simulated rig is about nine times slower (the gantry driver streams a long move in
segments paced by its 5 Hz status poll, whatever the speedup).

The quadruped (no gantry, ``rig.mode = "quadruped"``): the plan digs only at the grid
locations its front legs stand at (``PlanConfig.locations``); each excavation is made by
the leg standing at its location, every frame is taken from where the camera stands,
and the legs' pixels are blanked before perception, as in the trials.

Resuming: every trial stores the plan's identity (seed, counts, version and digest)
and its entry; a restart with the same options skips entries whose trial completed
and runs the others as new trials (steps of an interrupted trial stay in the store).

Times: ``interval_s`` and ``settle_s`` are the rig's seconds; on the simulator they are
simulated seconds, i.e. divided by the speedup in wall time.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import statistics
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from grainctl.errors import CollectError, TrialError
from grainctl.perception import Calibration, assign, calibrate
from grainctl.provenance import trial_provenance
from grainctl.rig import DirectRig, Rig
from grainctl.stepping import AT_MM, HOME_MM, FaultLatch, RigSteps, View, seen
from grainctl.store import ExportConfig, TrialStatus, TrialStore, export_release
from grainctl.store.export import LABEL_CSV
from grainctl.trials.calibrate import calibration_frame, legs_pixel_mask, stdin_confirm_reset
from grainctl.trials.lifecycle import TrialLife, Withdrawn
from grainctl.trials.plan import build_plan
from grainctl.trials.profiles import leg_positions
from rigspec.obstacles import shape_of

if TYPE_CHECKING:
    from grainctl.config import Settings
    from grainctl.store import StepRecord, TrialRecord
    from grainctl.trials.plan import Plan, PlanConfig, PlanEntry

logger = logging.getLogger(__name__)

PAPER_INTERVAL_S = 12.0  # between consecutive excavations on the paper's rig
_LEG_AT_LOCATION_CM = 0.5  # a quadruped leg this close to a grid location digs there
DECLINED = "the technician stopped the collection"

ConfirmReset = Callable[[int, "PlanEntry"], Awaitable[bool | None]]
StepHook = Callable[["TrialRecord", "StepRecord"], None]


@dataclass(frozen=True)
class CollectOptions:
    """How the collector runs the plan (times in the rig's seconds, positions in mm)."""

    interval_s: float = PAPER_INTERVAL_S  # between the starts of consecutive excavations
    settle_s: float = 2.0  # after an excavation (and the move to the view), before the frame
    park_mm: tuple[float, float] | None = None  # None: frames with the leg over its next dig
    reset_position_mm: tuple[float, float] = HOME_MM  # hardware: where the gantry waits
    frame_latency_s: float = 0.1  # hardware: frames received this soon after still are old
    # frames over the dig: when the gantry's footprint comes within this of an obstacle,
    # or an obstacle is not seen, the frame is taken again with the gantry moved aside
    aside: bool = True
    aside_clearance_cm: float = 2.0
    # wait for confirm_reset before each trial (None: on hardware only; on the simulator
    # the world then resets itself once the reset is confirmed)
    confirm_resets: bool | None = None

    def __post_init__(self) -> None:
        for name in ("interval_s", "settle_s", "frame_latency_s", "aside_clearance_cm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 3600):
                raise ValueError(f"{name} must be within 0-3600")
        for name in ("park_mm", "reset_position_mm"):
            p = getattr(self, name)
            if p is not None and (len(p) != 2 or not all(math.isfinite(c) for c in p)):
                raise ValueError(f"{name} must be (x, y) mm")


# --- progress ------------------------------------------------------------------------


class Progress(Protocol):
    """What the collector reports as it goes (the CLI's bar,
    :class:`grainctl.trials.cli.CollectProgress`)."""

    def skip(self, trials: int) -> None: ...  # trials of the plan completed before
    def trial_started(self, number: int) -> None: ...  # 1-based
    def step_done(self) -> None: ...
    def close(self) -> None: ...


# --- result ----------------------------------------------------------------------------


@dataclass
class CollectResult:
    plan: dict[str, Any]
    counts: dict[str, int]  # trials of the plan per group
    skipped: list[int] = field(default_factory=list)  # entries completed before this run
    trial_ids: list[int] = field(default_factory=list)  # trials recorded by this run
    completed: list[int] = field(default_factory=list)  # of those, completed
    steps: int = 0  # excavations recorded by this run
    wall_s: float = 0.0  # in trials (resets included)
    phase_s: dict[str, float] = field(default_factory=dict)  # wall time by phase
    undetected: int = 0  # recorded observations missing an expected obstacle
    asides: int = 0  # frames taken again with the gantry moved aside
    error_cm: list[float] = field(default_factory=list)  # simulator: perceived vs true
    export: dict[str, Any] | None = None

    @property
    def steps_per_s(self) -> float | None:
        return self.steps / self.wall_s if self.wall_s > 0 and self.steps else None

    def summary(self) -> dict[str, Any]:
        err = sorted(self.error_cm)
        return {
            "plan": self.plan,
            "groups": self.counts,
            "skipped_entries": len(self.skipped),
            "trials_run": len(self.trial_ids),
            "trials_completed": len(self.completed),
            "steps": self.steps,
            "wall_s": round(self.wall_s, 3),
            "steps_per_s": None if self.steps_per_s is None else round(self.steps_per_s, 3),
            "phase_s": {k: round(v, 3) for k, v in sorted(self.phase_s.items())},
            "undetected": self.undetected,
            "asides": self.asides,
            "obstacle_error_cm_median": round(statistics.median(err), 4) if err else None,
            "obstacle_error_cm_max": round(err[-1], 4) if err else None,
            "export": self.export,
        }


# --- the collector ---------------------------------------------------------------------


def plan_of(trial: TrialRecord) -> dict[str, Any] | None:
    """The collect plan identity a trial stores, if it is a collect trial."""
    col = trial.config.get("collect") if isinstance(trial.config, dict) else None
    if not isinstance(col, dict) or not isinstance(col.get("plan"), dict):
        return None
    return col["plan"]


def completed_entries(store: TrialStore, plan: Plan) -> dict[int, int]:
    """Plan entry -> id of a completed trial of it, over the whole store."""

    digest = plan.digest
    out: dict[int, int] = {}
    offset = 0
    while batch := store.list_trials(offset=offset, limit=500, status=TrialStatus.COMPLETED):
        offset += len(batch)
        for t in batch:
            ident = plan_of(t)
            if t.kind != "collect" or ident is None or ident.get("digest") != digest:
                continue
            entry = t.config["collect"].get("entry", {}).get("index")
            if isinstance(entry, int):
                out.setdefault(entry, t.id)
    return out


class Collector:
    """Runs a plan on an open rig into a store: ``await Collector(...).run()``."""

    def __init__(
        self,
        rig: Rig,
        store: TrialStore,
        plan: Plan,
        calib: Calibration,
        options: CollectOptions | None = None,
        *,
        confirm_reset: ConfirmReset | None = None,
        progress: Progress | None = None,
        on_step: StepHook | None = None,
        faults: FaultLatch | None = None,
        resume: bool = True,
    ) -> None:
        self.rig = rig
        self.store = store
        self.plan = plan
        # False: every entry runs, whatever the store holds (a daemon's collection
        # request is one request, never the resumption of a plan)
        self.resume = resume
        self.calib = calib
        self.options = options or CollectOptions()
        self.progress = progress
        self.on_step = on_step
        self.faults = faults or FaultLatch()
        self.life = TrialLife(rig, store, self.faults)
        if not rig.scene.granular:
            raise CollectError("collect on the simulated rig needs sim.world = 'granular'")
        ask = self.options.confirm_resets
        self.ask = (not rig.scene.resets_itself) if ask is None else ask
        if self.ask and confirm_reset is None:
            raise CollectError("collect needs a way to confirm each reset (confirm_reset)")
        self.confirm_reset = confirm_reset
        self.scale = 1.0 / (rig.scene.speedup or 1.0)
        grid = [(float(x), float(y)) for x, y in calib.grid_gantry_mm()]
        if len(grid) != len(plan.grid_mm) or any(
            math.dist(a, b) > 0.01 for a, b in zip(grid, plan.grid_mm, strict=True)
        ):
            raise CollectError("the calibration's action grid differs from the plan's")
        self.result = CollectResult(plan=plan.identity(), counts=plan.counts())
        self._settings_doc = rig.settings.model_dump(mode="json", exclude={"api"})
        self._calib_doc = calib.to_dict()

        o = self.options
        self.ops = RigSteps(
            rig,
            calib,
            self.faults,
            frame_latency_s=o.frame_latency_s,
            aside=o.aside and o.park_mm is None,
            aside_clearance_cm=o.aside_clearance_cm,
            radius_cm=shape_of(plan.config.obstacle).radius_cm,
            phase_s=self.result.phase_s,
        )
        # the quadruped: the leg node standing at each of the plan's locations
        self.leg_at: dict[int, int] = {}
        if rig.gantry is None:
            self.leg_at = self._legs_at_locations()
            self.ops.pixel_mask = legs_pixel_mask(rig.settings, calib)

    def _legs_at_locations(self) -> dict[int, int]:
        locations = self.plan.config.locations
        if not locations:
            raise CollectError(
                "collect on the quadruped needs a plan that digs only where its legs stand "
                "(grainctl collect --quadruped)"
            )
        try:
            legs = leg_positions(self.rig.settings)
        except TrialError as err:
            raise CollectError(str(err)) from None
        grid = self.calib.grid_slope_cm()
        out = {}
        for loc in locations:
            node = min(legs, key=lambda n: math.dist(legs[n], grid[loc]))
            if math.dist(legs[node], grid[loc]) > _LEG_AT_LOCATION_CM:
                raise CollectError(
                    f"no front leg stands at grid location {loc} "
                    f"({grid[loc][0]:.1f}, {grid[loc][1]:.1f}) cm: the legs stand at "
                    + ", ".join(f"node {n} ({u:.1f}, {v:.1f})" for n, (u, v) in legs.items())
                )
            out[loc] = node
        return out

    # --- running -------------------------------------------------------------------

    async def run(self, limit: int | None = None) -> CollectResult:
        """Run every entry not completed yet (at most ``limit`` trials); returns the result.
        Raises :class:`CollectError` when a trial ends in a fault."""
        done = completed_entries(self.store, self.plan) if self.resume else {}
        todo = [e for e in self.plan.entries if e.index not in done]
        self.result.skipped = sorted(done)
        if self.progress is not None:
            self.progress.skip(len(self.plan.entries) - len(todo))
        if done:
            logger.info(
                "plan %s: %d of %d trials already completed; %d to run",
                self.plan.digest[:12],
                len(done),
                len(self.plan.entries),
                len(todo),
            )
        if limit is not None:
            todo = todo[:limit]
        t0 = time.monotonic()
        try:
            for entry in todo:
                if self.progress is not None:
                    self.progress.trial_started(entry.index + 1)
                await self._trial(entry)
        except Withdrawn:
            raise CollectError(
                "collection stopped by the technician; run the same command again to resume"
            ) from None
        finally:
            self.result.wall_s += time.monotonic() - t0
            self.result.asides = self.ops.asides
        return self.result

    async def _trial(self, entry: PlanEntry) -> None:

        config = {
            "collect": {
                "plan": self.plan.identity(),
                "entry": entry.to_json(),
                "options": dataclasses.asdict(self.options),
                "speedup": 1.0 / self.scale,
            },
            "settings": self._settings_doc,
            "calibration": self._calib_doc,
        }
        trial = await self.life.create(
            "collect",
            entry.group,
            task=f"plan {self.plan.digest[:12]} entry {entry.index}",
            config=config,
            targets=[],
            seed=entry.world_seed,
            status=TrialStatus.PENDING,
        )
        self.result.trial_ids.append(trial.id)
        try:
            await self._reset(trial, entry)
            trial = await self.life.status(trial.id, TrialStatus.RUNNING)
            await (self._leg_steps(trial, entry) if self.leg_at else self._steps(trial, entry))
            if self.ask and self.rig.gantry is not None:
                await self.ops.move(self.options.reset_position_mm)
            await self.life.complete(trial.id, success=True)
            self.result.completed.append(trial.id)
        except BaseException as exc:
            end = await self.life.end(trial.id, exc)
            if end.by_device:
                raise CollectError(
                    f"collection stopped: trial {trial.id} (plan entry {entry.index}) ended "
                    f"{end.status}: {end.reason}; everything was stopped. Fix the cause and "
                    "run the same command again to resume."
                ) from end.fault or exc
            raise

    async def _reset(self, trial: TrialRecord, entry: PlanEntry) -> None:

        t = time.monotonic()
        if self.ask:
            await self.rig.release_legs()  # a technician's hands are in the tank
            await self.life.status(trial.id, TrialStatus.AWAITING_RESET)
            assert self.confirm_reset is not None
            go = await self.confirm_reset(entry.index, entry)
            if go is False:
                raise Withdrawn(DECLINED)
            self.ops.check()
            self.ops.phase("reset", t)
        # the simulated world places the obstacles now; the technician already did
        await self.ops.reset_world(entry.world_seed, entry.obstacles)

    async def _steps(self, trial: TrialRecord, entry: PlanEntry) -> None:
        assert self.rig.gantry is not None
        leg = self.rig.leg()
        park = self.options.park_mm
        k = len(entry.obstacles)
        self.ops.expected = k
        self.ops.last_dig = None
        view: View | None = None
        for action in entry.actions:
            started = time.time()
            dig_at = self.plan.location_mm(action)
            look_at = park if park is not None else dig_at
            if view is None or (
                math.dist(_at(view), look_at) > AT_MM and not self.ops.keep_aside(view, look_at)
            ):
                await self.ops.move(look_at)
                view = await self.ops.look(view, look_at, expected=k)
            before = view
            await self.ops.move(dig_at)
            await self.ops.pace(self.options.interval_s)
            await self.ops.excavate(leg, self.plan.config.direction)
            # a frame taken aside before the dig is taken from there again after it
            after_at = look_at if park is not None else _at(before)
            await self.ops.move(after_at)
            await self.ops.settle(self.options.settle_s)
            view = await self.ops.look(before, after_at)
            await self._record(
                trial,
                before,
                action=action,
                dig_at=dig_at,
                after=view,
                started=started,
            )
            if self.progress is not None:
                self.progress.step_done()
        assert view is not None
        await self._record(trial, view, action=None, dig_at=None, after=None, started=time.time())

    async def _leg_steps(self, trial: TrialRecord, entry: PlanEntry) -> None:
        """The quadruped's excavations: each by the leg standing at its location, every
        frame taken from where the camera stands (no gantry to move)."""
        k = len(entry.obstacles)
        self.ops.expected = k
        self.ops.last_dig = None
        view = await self.ops.look(None, None, expected=k)
        for action in entry.actions:
            started = time.time()
            before = view
            await self.ops.pace(self.options.interval_s)
            await self.ops.excavate(self.rig.leg(self.leg_at[action]), self.plan.config.direction)
            await self.ops.settle(self.options.settle_s)
            view = await self.ops.look(before, None)
            await self._record(
                trial, before, action=action, dig_at=None, after=view, started=started
            )
            if self.progress is not None:
                self.progress.step_done()
        await self._record(trial, view, action=None, dig_at=None, after=None, started=time.time())

    async def _record(
        self,
        trial: TrialRecord,
        before: View,
        *,
        action: int | None,
        dig_at: tuple[float, float] | None,
        after: View | None,
        started: float,
    ) -> None:
        t = time.monotonic()
        seen_before = seen(before)
        seen_after = seen(after) if after is not None else []
        truth: dict[str, Any] | None = None
        if before.truth is not None:
            truth = {"before": before.truth}
            if after is not None:
                truth["after"] = after.truth
        for v in (before, after) if after is not None else (before,):
            self._score(v)
        step = await self.life.record(
            trial.id,
            before.frame,
            action_index=action,
            action_pos_mm=dig_at,
            obstacles_before=seen_before,
            obstacles_after=seen_after,
            ground_truth=truth,
            started_at=started,
            ended_at=time.time(),
        )
        self.ops.phase("record", t)
        if action is not None:
            self.result.steps += 1
        if self.on_step is not None:
            self.on_step(trial, step)

    def _score(self, view: View) -> None:
        found = seen(view)
        if len(found) < self.ops.expected:
            self.result.undetected += 1
        if view.truth is None or not found or not view.truth:
            return
        truth = [(float(p.u_cm), float(p.v_cm)) for p in view.truth]
        d = np.hypot(
            np.array([a for a, _ in truth])[:, None] - np.array([s[1] for s in found])[None, :],
            np.array([b for _, b in truth])[:, None] - np.array([s[2] for s in found])[None, :],
        )
        self.result.error_cm.extend(float(d[i, j]) for i, j in assign(d))


def _at(view: View) -> tuple[float, float]:
    assert view.at_mm is not None  # the collection's frames are taken on the gantry rig
    return view.at_mm


# --- the whole command -----------------------------------------------------------------


async def collect(
    settings: Settings,
    plan_config: PlanConfig,
    out: Path,
    *,
    options: CollectOptions | None = None,
    export: Path | None = None,
    calibration: Path | None = None,
    confirm_reset: ConfirmReset | None = None,
    progress: Progress | None = None,
    on_step: StepHook | None = None,
    limit: int | None = None,
    fast: bool = False,
) -> CollectResult:
    """Open the store and the rig, calibrate, run the plan, export: the whole command.

    ``settings`` are used as given (see :func:`grainctl.trials.profiles.sim_settings`
    for the simulated rig's profile). ``fast``: the simulated world excavated directly
    (:class:`grainctl.rig.DirectRig`), the same steps and records, reproducible per seed.
    Returns the result; raises :class:`CollectError` on a fault.
    """

    plan = build_plan(plan_config, settings.perception)
    if export is not None and (export / LABEL_CSV).exists():
        raise CollectError(f"{export / LABEL_CSV} exists; export to a new folder")
    calib: Calibration | None = Calibration.read(calibration) if calibration else None
    with TrialStore(out) as store:
        store.provenance_of = lambda kind, method: trial_provenance(settings)  # no model
        done = completed_entries(store, plan)
        result: CollectResult
        if len(done) == len(plan.entries) and (export is None or calib is not None):
            logger.info("plan %s: every trial already completed", plan.digest[:12])
            result = CollectResult(plan=plan.identity(), counts=plan.counts(), skipped=sorted(done))
            if progress is not None:
                progress.skip(len(done))
        else:
            faults = FaultLatch()
            if fast and not settings.rig.on_simulator:
                raise CollectError("--fast collects on the simulated rig (rig.backend = 'sim')")
            async with (DirectRig if fast else Rig)(settings, on_fault=faults) as rig:
                if calib is None:
                    frame = await calibration_frame(rig)
                    calib = await asyncio.to_thread(calibrate, frame, settings.perception)
                ask = confirm_reset
                asks = (options or CollectOptions()).confirm_resets
                if ask is None and (not rig.scene.resets_itself if asks is None else asks):
                    ask = stdin_confirm_reset
                collector = Collector(
                    rig,
                    store,
                    plan,
                    calib,
                    options,
                    confirm_reset=ask,
                    progress=progress,
                    on_step=on_step,
                    faults=faults,
                )
                try:
                    result = await collector.run(limit=limit)
                finally:
                    if progress is not None:
                        progress.close()
        if export is not None:
            assert calib is not None
            blank = legs_pixel_mask(settings, calib) if settings.rig.mode == "quadruped" else None
            ids = sorted(completed_entries(store, plan).values())
            rep = export_release(
                store,
                export,
                ids,
                config=ExportConfig(
                    near_mm=calib.config.near_mm,
                    far_mm=calib.config.far_mm,
                    crop=calib.config.crop,
                    # several obstacles: a row per obstacle, the others masked (Alg. 2)
                    every_obstacle=plan_config.obstacles > 1,
                ),
                to_release=calib.to_release,
                blank=blank,
            )
            result.export = {
                "out_dir": rep.out_dir,
                "trials": len(rep.trials),
                "rows": rep.n_rows,
                "skipped": len(rep.skipped),
                "warnings": len(rep.warnings),
            }
        n_live = store.count_trials(TrialStatus.RUNNING)
        if n_live:
            logger.warning("%d trials still running in the store", n_live)
    return result
