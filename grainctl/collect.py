"""``grainctl collect``: the paper's data-collection protocol on the rig, resumable.

The plan (:mod:`grainctl.collect_plan`) says, for every trial, where the obstacle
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
   rig and stops the collection; Ctrl-C (or SIGTERM) ends it ``aborted`` and exits.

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

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from drivers.faults import DeviceFault
from drivers.odrive import OdriveConfig
from grainctl.collect_plan import PlanConfig, build_plan
from grainctl.config import config_base, load_settings
from grainctl.errors import CollectError, GrainctlError, TrialError
from grainctl.perception import Calibration, assign, calibrate, calibrate_command
from grainctl.provenance import trial_provenance
from grainctl.rig import DIRECT_SPEEDUP, DirectRig, Rig
from grainctl.stepping import AT_MM as _AT_MM
from grainctl.stepping import HOME_MM as HOME_MM
from grainctl.stepping import FaultLatch as FaultLatch
from grainctl.stepping import RigSteps, end_trial
from grainctl.stepping import View as _View
from grainctl.stepping import aside_mm as aside_mm
from grainctl.stepping import durably as _durably
from grainctl.stepping import footprint_clear as footprint_clear
from grainctl.stepping import seen as _seen_in
from grainctl.store import ExportConfig, TrialStatus, TrialStore, export_release
from grainctl.store.export import LABEL_CSV
from grainctl.trials.calibrate import calibration_frame, legs_pixel_mask, prompt_line
from grainctl.trials.profiles import QUADRUPED_LEG_LOCATIONS, leg_positions, quadruped_settings
from rigspec.obstacles import shape_of

if TYPE_CHECKING:
    from grainctl.collect_plan import Plan, PlanConfig, PlanEntry
    from grainctl.config import Settings
    from grainctl.perception import Calibration
    from grainctl.rig import Rig
    from grainctl.store import StepRecord, TrialRecord, TrialStore

logger = logging.getLogger(__name__)

COLLECT_SIM_SPEEDUP = 50.0  # the collection's default on the simulated rig
COLLECT_SIM_ENCODER_TIMEOUT_S = 0.5  # see sim_settings
PAPER_INTERVAL_S = 12.0  # between consecutive excavations on the paper's rig
_LEG_AT_LOCATION_CM = 0.5  # a quadruped leg this close to a grid location digs there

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


def _hms(seconds: float) -> str:
    s = max(0, round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class Progress:
    """A one-line progress bar on ``stream`` (stderr): refreshed in place on a terminal,
    a plain line every ``every_s`` otherwise."""

    def __init__(
        self,
        trials: int,
        steps: int,
        *,
        stream: IO[str] | None = None,
        tty: bool | None = None,
        every_s: float = 10.0,
        width: int = 24,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.total = trials * steps
        self.trials = trials
        self.steps = steps
        self.every_s = every_s
        self.width = width
        self.done = 0  # excavations recorded, skipped trials included
        self.done_here = 0  # recorded by this run
        self.trial = 0  # 1-based number of the trial running
        self.step = 0
        self._t0: float | None = None
        self._last = -math.inf
        self._shown = False

    def skip(self, trials: int) -> None:
        """``trials`` of the plan were already completed."""
        self.done += trials * self.steps

    def trial_started(self, number: int) -> None:
        self.trial, self.step = number, 0
        if self._t0 is None:
            self._t0 = time.monotonic()
        self._show()

    def step_done(self) -> None:
        self.done += 1
        self.done_here += 1
        self.step += 1
        self._show()

    def rate(self) -> float | None:
        """Excavations per second since this run's first trial began."""
        if self._t0 is None or self.done_here == 0:
            return None
        return self.done_here / max(time.monotonic() - self._t0, 1e-9)

    def line(self) -> str:
        frac = self.done / self.total if self.total else 1.0
        fill = round(frac * self.width)
        bar = "#" * fill + "." * (self.width - fill)
        rate = self.rate()
        speed = f"{rate:.2f} steps/s" if rate else "-- steps/s"
        eta = f"ETA {_hms((self.total - self.done) / rate)}" if rate else "ETA --"
        return (
            f"collect [{bar}] {self.done}/{self.total} steps | trial {self.trial}/{self.trials}"
            f" step {self.step}/{self.steps} | {speed} | {eta}"
        )

    def _show(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            if not force and now - self._last < 0.2:
                return
            self.stream.write("\r" + self.line() + "\x1b[K")
            self._shown = True
        else:
            if not force and now - self._last < self.every_s:
                return
            self.stream.write(self.line() + "\n")
        self._last = now
        self.stream.flush()

    def close(self) -> None:
        self._show(force=True)
        if self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()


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
        self.sim = rig.simulator is not None
        if rig.simulator is not None and not rig.simulator.granular:
            raise CollectError("collect on the simulated rig needs sim.world = 'granular'")
        ask = self.options.confirm_resets
        self.ask = (not self.sim) if ask is None else ask
        if self.ask and confirm_reset is None:
            raise CollectError("collect needs a way to confirm each reset (confirm_reset)")
        self.confirm_reset = confirm_reset
        self.scale = 1.0 / rig.simulator.speedup if rig.simulator is not None else 1.0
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
        except _Declined:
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
        trial = await _durably(
            self.store.create_trial,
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
            trial = await _durably(self.store.set_status, trial.id, TrialStatus.RUNNING)
            await (self._leg_steps(trial, entry) if self.leg_at else self._steps(trial, entry))
            if self.ask and self.rig.gantry is not None:
                await self._move(self.options.reset_position_mm)
            await _durably(self.store.set_status, trial.id, TrialStatus.COMPLETED, success=True)
            self.result.completed.append(trial.id)
        except DeviceFault as err:
            await self.rig.emergency_stop()
            fault = self.faults.cause(err)
            await self._end(trial.id, TrialStatus.FAULT, f"{type(fault).__name__}: {fault}")
            raise CollectError(
                f"collection stopped: trial {trial.id} (plan entry {entry.index}) ended in a "
                f"fault: {fault}; everything was stopped. Fix the cause and run the same "
                "command again to resume."
            ) from fault
        except (asyncio.CancelledError, KeyboardInterrupt):
            await self.rig.stop()
            await self._end(trial.id, TrialStatus.ABORTED, "stopped by the operator")
            raise
        except _Declined:
            await self._end(trial.id, TrialStatus.ABORTED, "the technician stopped the collection")
            raise
        except BaseException as exc:
            await self.rig.stop()
            await self._end(trial.id, TrialStatus.ABORTED, f"{type(exc).__name__}: {exc}")
            raise

    async def _end(self, trial_id: int, status: str, reason: str) -> None:
        await end_trial(self.store, trial_id, status, reason)

    async def _reset(self, trial: TrialRecord, entry: PlanEntry) -> None:

        t = time.monotonic()
        if self.ask:
            await self.rig.release_legs()  # a technician's hands are in the tank
            await _durably(self.store.set_status, trial.id, TrialStatus.AWAITING_RESET)
            assert self.confirm_reset is not None
            go = await self.confirm_reset(entry.index, entry)
            if go is False:
                raise _Declined()
            self._check()
            self._phase("reset", t)
        if self.sim:
            await self.ops.reset_world(entry.world_seed, entry.obstacles)

    async def _steps(self, trial: TrialRecord, entry: PlanEntry) -> None:
        assert self.rig.gantry is not None
        leg = self.rig.leg()
        park = self.options.park_mm
        k = len(entry.obstacles)
        self.ops.expected = k
        self.ops.last_dig = None
        view: _View | None = None
        for action in entry.actions:
            started = time.time()
            dig_at = self.plan.location_mm(action)
            look_at = park if park is not None else dig_at
            if view is None or (
                math.dist(_at(view), look_at) > _AT_MM and not self._keep_aside(view, look_at)
            ):
                await self._move(look_at)
                view = await self._look(view, look_at, expected=k)
            before = view
            await self._move(dig_at)
            await self.ops.pace(self.options.interval_s)
            await self.ops.excavate(leg, self.plan.config.direction)
            # a frame taken aside before the dig is taken from there again after it
            after_at = look_at if park is not None else _at(before)
            await self._move(after_at)
            await self.ops.settle(self.options.settle_s)
            view = await self._look(before, after_at)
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
        view = await self._look(None, None, expected=k)
        for action in entry.actions:
            started = time.time()
            before = view
            await self.ops.pace(self.options.interval_s)
            await self.ops.excavate(self.rig.leg(self.leg_at[action]), self.plan.config.direction)
            await self.ops.settle(self.options.settle_s)
            view = await self._look(before, None)
            await self._record(
                trial, before, action=action, dig_at=None, after=view, started=started
            )
            if self.progress is not None:
                self.progress.step_done()
        await self._record(trial, view, action=None, dig_at=None, after=None, started=time.time())

    def _look(
        self, prev: _View | None, at_mm: tuple[float, float] | None, expected: int | None = None
    ) -> Awaitable[_View]:
        """A frame of the scene as it is now, observed with the gantry at ``at_mm``; when
        the gantry hides (or is about to hide) an obstacle there, it first moves aside."""
        return self.ops.look(prev, at_mm, expected)

    def _keep_aside(self, view: _View, look_at: tuple[float, float]) -> bool:
        return self.ops.keep_aside(view, look_at)

    def _check(self) -> None:
        self.ops.check()

    def _move(self, target: tuple[float, float]) -> Awaitable[None]:
        return self.ops.move(target)

    async def _record(
        self,
        trial: TrialRecord,
        before: _View,
        *,
        action: int | None,
        dig_at: tuple[float, float] | None,
        after: _View | None,
        started: float,
    ) -> None:
        t = time.monotonic()
        seen_before = self._seen(before)
        seen_after = self._seen(after) if after is not None else []
        truth: dict[str, Any] | None = None
        if before.truth is not None:
            truth = {"before": before.truth}
            if after is not None:
                truth["after"] = after.truth
        for v in (before, after) if after is not None else (before,):
            self._score(v)
        step = await _durably(
            self.store.add_step,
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
        self._phase("record", t)
        if action is not None:
            self.result.steps += 1
        if self.on_step is not None:
            self.on_step(trial, step)

    def _seen(self, view: _View) -> list[tuple[int, float, float]]:
        """Obstacles detected in this frame (tracks held from earlier frames left out)."""
        return _seen_in(view)

    def _score(self, view: _View) -> None:
        seen = self._seen(view)
        if len(seen) < self.ops.expected:
            self.result.undetected += 1
        if view.truth is None or not seen or not view.truth:
            return
        import numpy as np

        truth = [(float(p.u_cm), float(p.v_cm)) for p in view.truth]
        d = np.hypot(
            np.array([a for a, _ in truth])[:, None] - np.array([s[1] for s in seen])[None, :],
            np.array([b for _, b in truth])[:, None] - np.array([s[2] for s in seen])[None, :],
        )
        self.result.error_cm.extend(float(d[i, j]) for i, j in assign(d))

    def _phase(self, name: str, since: float) -> None:
        self.ops.phase(name, since)


def _at(view: _View) -> tuple[float, float]:
    assert view.at_mm is not None  # the collection's frames are taken on the gantry rig
    return view.at_mm


class _Declined(Exception):
    """The technician declined a reset: the collection stops."""


# --- the whole command -----------------------------------------------------------------


async def stdin_confirm_reset(index: int, entry: PlanEntry, plan: Plan | None = None) -> bool:
    """The CLI's technician dialogue for one reset: describe it, wait for Enter."""
    where = ", ".join(f"{k} at u = {u:.1f} cm, v = {v:.1f} cm" for k, u, v in entry.obstacles)
    line = await prompt_line(
        f"\nTrial {index + 1} ({entry.group}): smooth the slope (18 deg), place {where} "
        f"(v downhill from the top edge, u from the left edge).\n"
        "Press Enter when done, or type q and Enter to stop: "
    )
    return line.lower() not in ("q", "quit", "stop")


def sim_settings(settings: Settings, speedup: float | None = None) -> Settings:
    """The collection's settings for the simulated rig (others are returned as given):
    time runs ``speedup`` (default :data:`COLLECT_SIM_SPEEDUP`) times faster, and a legs'
    encoder deadline left at the driver's default is relaxed to
    :data:`COLLECT_SIM_ENCODER_TIMEOUT_S`: the emulated ODrive computes each dig of the
    simulated slope in its own thread, which on a busy machine can pause its encoder
    stream past 0.1 s and fail a trial that no real ODrive would."""
    if not settings.rig.on_simulator:
        return settings
    x = COLLECT_SIM_SPEEDUP if speedup is None else float(speedup)
    update: dict[str, Any] = {"sim": dataclasses.replace(settings.sim, speedup=x)}

    if settings.legs.encoder_timeout_s == OdriveConfig().encoder_timeout_s:
        update["legs"] = dataclasses.replace(
            settings.legs, encoder_timeout_s=COLLECT_SIM_ENCODER_TIMEOUT_S
        )
    return settings.model_copy(update=update)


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

    ``settings`` are used as given (see :func:`sim_settings` for the collection's
    simulator defaults). ``fast``: the simulated world excavated directly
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
                if ask is None and (rig.simulator is None if asks is None else asks):

                    async def ask(index: int, entry: PlanEntry) -> bool:
                        return await stdin_confirm_reset(index, entry, plan)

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


async def calibrate_rig(settings: Settings, out: Path) -> Calibration:
    """``grainctl calibrate``: one frame of the empty slope -> calibration.json + .png."""

    async with Rig(settings) as rig:
        frame = await calibration_frame(rig)
    return await asyncio.to_thread(calibrate_command, frame, settings.perception, out)


# --- CLI -------------------------------------------------------------------------------


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in mm, got {text!r}") from None
    return (x, y)


def _load(args: argparse.Namespace) -> tuple[Settings, Path]:

    settings = load_settings(args.config)
    base = config_base(args.config)
    return settings, base


def _run_main(coro: Awaitable[Any]) -> Any:
    """``asyncio.run`` where SIGTERM cancels like Ctrl-C does."""

    async def main() -> Any:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(signal.SIGTERM, task.cancel)
        try:
            return await coro
        finally:
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(signal.SIGTERM)

    return asyncio.run(main())


def _cmd_collect(args: argparse.Namespace) -> int:

    settings, base = _load(args)
    if args.quadruped:
        settings = quadruped_settings(settings)
    if args.fast and args.speedup is not None:
        raise CollectError("--fast excavates the world directly: --speedup does not apply")
    settings = sim_settings(settings, DIRECT_SPEEDUP if args.fast else args.speedup)
    if args.speedup is not None and not settings.rig.on_simulator:
        raise CollectError("--speedup applies to the simulated rig only")
    try:
        plan_config = PlanConfig(
            trials=args.trials,
            steps=args.steps,
            seed=args.seed,
            obstacle=args.obstacle,
            obstacles=args.obstacles,
            locations=QUADRUPED_LEG_LOCATIONS if settings.rig.mode == "quadruped" else (),
        )
        options = CollectOptions(interval_s=args.interval, settle_s=args.settle, park_mm=args.park)
    except ValueError as err:
        raise CollectError(f"collect: {err}") from None
    out = args.out if args.out is not None else settings.data_dir(base)
    progress = None if args.no_progress else Progress(plan_config.trials, plan_config.steps)
    if not getattr(args, "verbose", False):
        # a line per trial transition and per excavation would bury the progress bar
        for name in ("grainctl.store", "drivers.odrive"):
            logging.getLogger(name).setLevel(logging.WARNING)
    try:
        result = _run_main(
            collect(
                settings,
                plan_config,
                Path(out),
                options=options,
                export=args.export,
                calibration=args.calibration,
                progress=progress,
                fast=args.fast,
            )
        )
    except (KeyboardInterrupt, asyncio.CancelledError):
        print(
            "grainctl: collection stopped; the trial under way was recorded aborted. "
            "Run the same command again to resume.",
            file=sys.stderr,
        )
        return 130
    print(json.dumps(result.summary(), indent=2, sort_keys=True))
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    settings, base = _load(args)
    out = args.out if args.out is not None else settings.data_dir(base)
    calib = _run_main(calibrate_rig(sim_settings(settings, None), Path(out)))
    print(
        json.dumps(
            {
                "out_dir": str(out),
                "distance_mm": round(calib.distance_mm, 2),
                "tilt_deg": round(calib.tilt_deg, 3),
                "fit_rms_mm": round(calib.fit_rms_mm, 3),
                "inlier_fraction": round(calib.inlier_fraction, 4),
            },
            indent=2,
        )
    )
    return 0


def register(subparsers: Any) -> None:
    """Add ``collect`` and ``calibrate`` to the ``grainctl`` parser."""
    p = subparsers.add_parser(
        "collect",
        help="run the paper's data-collection protocol (resumable)",
        description="Run the paper's data-collection protocol (100 trials x 10 excavations "
        "by default) on the configured rig into the trial store; run it again with the same "
        "options to resume.",
    )
    p.add_argument(
        "--config", type=Path, default=None, help="TOML config (default: the built-in defaults)"
    )
    p.add_argument("--trials", type=int, default=100, help="trials in the plan (default 100)")
    p.add_argument("--steps", type=int, default=10, help="excavations per trial (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the plan (default 0)")
    p.add_argument("--out", type=Path, default=None, help="trial store (default: the data dir)")
    p.add_argument(
        "--speedup",
        type=float,
        default=None,
        help=f"simulated rig only: time speedup (default {COLLECT_SIM_SPEEDUP:g})",
    )
    p.add_argument("--export", type=Path, default=None, help="write the release format here")
    p.add_argument(
        "--calibration", type=Path, default=None, help="calibration.json from grainctl calibrate"
    )
    p.add_argument(
        "--park",
        type=_xy,
        default=None,
        metavar="X,Y",
        help="take frames with the gantry parked here (mm; e.g. 0,0) instead of over the dig",
    )
    p.add_argument(
        "--interval",
        type=float,
        default=PAPER_INTERVAL_S,
        help=f"s between excavations (default {PAPER_INTERVAL_S:g}, the paper's)",
    )
    p.add_argument("--settle", type=float, default=2.0, help="s to settle before a frame")
    p.add_argument("--obstacle", default="hemisphere", help="obstacle kind (default hemisphere)")
    p.add_argument("--obstacles", type=int, default=1, help="obstacles per trial (default 1)")
    p.add_argument(
        "--quadruped",
        action="store_true",
        help="the config's rig as the quadruped (its two front legs dig where they stand; "
        "a config with rig.mode = 'quadruped' needs no flag)",
    )
    p.add_argument(
        "--fast",
        action="store_true",
        help="simulated rig: excavate the world directly (no device emulators), the same "
        "steps and records, reproducible per seed and much faster",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_collect)

    p = subparsers.add_parser("calibrate", help="calibrate the camera on the empty slope")
    p.add_argument(
        "--config", type=Path, default=None, help="TOML config (default: the built-in defaults)"
    )
    p.add_argument("--out", type=Path, default=None, help="folder (default: the data dir)")
    p.set_defaults(func=_cmd_calibrate)


# --- benchmark -------------------------------------------------------------------------


def measure_collect_steps_per_s(quick: bool = False) -> dict[str, Any]:
    """The collection on the simulated rig, full stack (emulators, drivers, perception,
    store with fsyncs), into a temporary store. ``collect_steps_per_s`` counts
    excavations over the whole wall time (rig start and calibration included)."""

    settings = sim_settings(load_settings(), None)
    trials, steps = (2, 5) if quick else (6, 10)
    with tempfile.TemporaryDirectory(prefix="grainctl-collect-") as tmp:
        t0 = time.monotonic()
        result = asyncio.run(
            collect(settings, PlanConfig(trials=trials, steps=steps, seed=1), Path(tmp) / "store")
        )
        wall = time.monotonic() - t0
    s = result.summary()
    return {
        "collect_steps_per_s": result.steps / wall,
        "collect_steps_per_s_in_trials": s["steps_per_s"],
        "collect_steps": result.steps,
        "collect_wall_s": wall,
        "collect_speedup": settings.sim.speedup,
        "collect_phase_ms_per_step": {
            k: 1000.0 * v / max(result.steps, 1) for k, v in sorted(result.phase_s.items())
        },
        "collect_obstacle_error_cm_median": s["obstacle_error_cm_median"],
        "collect_obstacle_error_cm_max": s["obstacle_error_cm_max"],
    }


def _main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="grainctl")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    try:
        return int(args.func(args))
    except GrainctlError as err:
        print(f"grainctl: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(_main())
