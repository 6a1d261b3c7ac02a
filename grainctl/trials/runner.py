"""One manipulation trial on an open rig: perceive -> predict -> excavate, recorded.

``outcome = await TrialRunner(rig, store, calib, policy).run(TrialRequest(...))``

1. The trial is recorded ``running`` (kind ``manipulate``, the method, the task, the
   targets, the seed and the whole configuration) before anything moves.
2. On the simulated rig the gantry moves across the slope out of the way (when it
   would stand on or hide a placed obstacle) and the world is reset with the placement
   (drawn from the seed unless given, :mod:`grainctl.trials.tasks`). On hardware the
   scene is as the technician left it; targets not given are drawn for the obstacles
   seen in a first frame taken where the gantry stands, before the trial is recorded.
3. Each step: the frame is perceived (off the event loop); the policy gets the obstacle
   centres (slope cm, by track id), every obstacle's current target (placed obstacles
   included, so that a policy can keep them placed), the candidates (the 15 grid
   locations, or the quadruped's two front legs by CAN node id) and the history, and
   decides (in a worker thread: the model call must not stall the loop that feeds
   the legs' watchdog). ``None`` ends the trial (the paper's rule i). Otherwise the
   gantry moves to the location and the leg digs (quadruped: the chosen leg digs where
   it stands), the slope settles, and a new frame is observed with the gantry where it
   dug (moved across the slope first when it would hide an obstacle). The step (the
   frame before, the action, the obstacles before and after, the decision's scores and
   predictions, and on the simulator the world's ground truth) is committed before
   anything moves again.
4. Ends: every obstacle within ``success_cm`` of its target (``reached``); rule (ii)
   every obstacle moved at most ``still_cm`` in total over the last ``still_steps``
   excavations (``still``); ``max_steps`` excavations (``step_cap``); the policy stops
   (``no_action``). A sequential obstacle that comes within ``success_cm`` of ``p``
   pursues ``q`` from then on. The last frame is recorded as a step without action and
   the trial completes, ``success`` when every obstacle ends within ``success_cm`` of its
   last target (having reached the earlier ones). A device fault e-stops everything
   and ends the trial ``fault`` (the outcome says so; nothing is raised); the end of a
   recording played (``camera.playback``) stops the rig and ends it ``aborted`` with
   that reason; a cancellation stops the rig, ends it ``aborted`` and propagates.

Positions are perceived ones throughout (as on hardware); the simulator's truth is
recorded beside them. ``mae_pred_cm`` compares the prediction for the chosen action
with the perceived centre after it, per obstacle and step; ``mae_final_cm`` the final
centres with their last targets. Both can be recomputed from the store
(:func:`outcome_from_store`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import inspect
import logging
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from grainctl.errors import TrialError
from grainctl.perception import assign
from grainctl.policy.base import (
    Candidate,
    Decision,
    DecisionInput,
    Policy,
    StepSummary,
)
from grainctl.requests import MAX_STEPS as MAX_STEPS  # grainctl.api.queue imports it here
from grainctl.requests import TrialRequest
from grainctl.stepping import (
    HOME_MM,
    FaultLatch,
    RigSteps,
    View,
    fixed_leg_pixel_mask,
    seen,
)
from grainctl.store import TrialStatus
from grainctl.store.decision import DecisionRecord
from grainctl.trials.lifecycle import TrialLife
from grainctl.trials.outcome import TrialOutcome, mae_pred_of_steps, mean, pred_errors
from grainctl.trials.profiles import leg_positions as leg_positions  # and grainctl.queue
from grainctl.trials.rules import RunState
from grainctl.trials.tasks import (
    LEG_LANE_HALF_CM,
    REST_UPHILL_CM,
    XY,
    Placement,
    TaskSampling,
    gantry_workspace,
    quadruped_workspace,
    request_placement,
    request_targets,
    spec_of,
)
from rigspec.obstacles import shape_of

if TYPE_CHECKING:
    from grainctl.perception import Calibration, Observation
    from grainctl.rig import Rig
    from grainctl.store import StepRecord, TrialRecord, TrialStore

logger = logging.getLogger(__name__)

SUCCESS_CM = 2.5  # the paper's threshold: the obstacle's radius
_PULL_CM = 16.0  # obstacles this far above a dig in its column may slide down to the leg

StepHook = Callable[
    ["TrialRecord", "StepRecord", "Decision | None", "Observation"], "Awaitable[None] | None"
]


@dataclass(frozen=True)
class RunnerOptions:
    """How trials run (times in the rig's seconds, lengths in cm)."""

    settle_s: float = 2.0  # after an excavation, before the frame
    interval_s: float = 0.0  # at least this between the starts of two excavations
    frame_latency_s: float = 0.1  # hardware: frames received this soon after still are old
    aside: bool = True  # frames: move the gantry across when it would hide an obstacle
    aside_clearance_cm: float = 2.0
    success_cm: float = SUCCESS_CM
    still_cm: float = 0.5  # rule (ii)
    still_steps: int = 3
    direction: int = 1  # leg rotation: +1 throws the grains downhill
    # simulator: the gantry goes home before the world is reset (False: only off the
    # placement, across the slope, when it would stand on or hide an obstacle)
    start_home: bool = False

    def __post_init__(self) -> None:
        for name in ("settle_s", "interval_s", "frame_latency_s", "aside_clearance_cm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 3600):
                raise ValueError(f"{name} must be within 0-3600")
        for name in ("success_cm", "still_cm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 60):
                raise ValueError(f"{name} must be within 0-60 (exclusive of 0)")
        if not 1 <= self.still_steps <= 100:
            raise ValueError("still_steps must be within 1-100")
        if self.direction not in (1, -1):
            raise ValueError("direction must be +1 or -1")


# --- the runner -------------------------------------------------------------------------


class TrialRunner:
    """Runs manipulation trials on an open rig into a store (see the module docstring).

    ``policy``: a :class:`grainctl.policy.base.Policy` (swap ``runner.policy`` between
    trials). ``on_step(trial, step, decision, observation)`` is called (awaited if it
    returns an awaitable) after every recorded step, ``decision`` None for the final
    frame. ``faults``: the :class:`FaultLatch` given to the rig as ``on_fault``.
    """

    def __init__(
        self,
        rig: Rig,
        store: TrialStore,
        calib: Calibration,
        policy: Policy,
        *,
        options: RunnerOptions | None = None,
        on_step: StepHook | None = None,
        faults: FaultLatch | None = None,
        sampling: TaskSampling | None = None,
    ) -> None:
        self.rig = rig
        self.store = store
        self.calib = calib
        self.policy = policy
        self.options = options or RunnerOptions()
        self.on_step = on_step
        self.faults = faults or FaultLatch()
        self.life = TrialLife(rig, store, self.faults)
        self.sampling = sampling or TaskSampling()
        self.quadruped = rig.gantry is None
        o = self.options
        self.ops = RigSteps(
            rig,
            calib,
            self.faults,
            frame_latency_s=o.frame_latency_s,
            aside=o.aside,
            aside_clearance_cm=o.aside_clearance_cm,
        )
        tank = calib.config.tank_cm
        self.tank_cm = tank  # (across, downhill) cm
        if self.quadruped:
            self.legs_cm = leg_positions(rig.settings)
            self.candidates = tuple(Candidate(n, uv) for n, uv in self.legs_cm.items())
            self.workspace = quadruped_workspace(list(self.legs_cm.values()), tank)
            self.ops.pixel_mask = fixed_leg_pixel_mask(calib, list(self.legs_cm.values()))
            self.grid_mm: list[tuple[float, float]] = []
        else:
            self.legs_cm = {}
            grid = calib.grid_slope_cm()
            self.candidates = tuple(
                Candidate(i, (float(u), float(v))) for i, (u, v) in enumerate(grid)
            )
            self.workspace = gantry_workspace([c.at_cm for c in self.candidates], tank)
            self.grid_mm = [(float(x), float(y)) for x, y in calib.grid_gantry_mm()]
        if not rig.scene.granular:
            raise TrialError("trials on the simulated rig need sim.world = 'granular'")
        self._settings_doc = rig.settings.model_dump(mode="json", exclude={"api"})
        self._calib_doc = calib.to_dict()

    @property
    def mode(self) -> str:
        return "quadruped" if self.quadruped else "gantry"

    # --- the trial --------------------------------------------------------------------

    async def run(self, request: TrialRequest) -> TrialOutcome:
        """Run one trial. Raises ValueError for targets outside the workspace and
        :class:`TrialError` for a request this rig cannot run (nothing recorded then);
        a device fault ends the trial ``fault`` (returned); cancellation propagates."""

        spec = spec_of(request.task)
        if spec.quadruped != self.quadruped:
            need = "quadruped" if spec.quadruped else "gantry"
            raise TrialError(
                f"task {request.task!r} needs rig.mode = {need!r}; this rig is {self.mode!r}"
            )
        request.check_tank(self.tank_cm)
        request.check_workspace(self.workspace)
        self.faults.check()
        first: View | None = None
        # a draw may take a while: never on the loop that feeds the legs' watchdog
        placement = await asyncio.to_thread(self._placement, request)
        targets = placement.targets if placement is not None else request.targets
        if targets is None:
            # hardware: targets for the obstacles as placed, seen where the gantry stands
            first = await self._first_view(request)
            targets = await asyncio.to_thread(self._targets_for, request, first)
        assert targets is not None
        t0 = time.monotonic()
        self.ops.phase_s = {}
        self.ops.motion_s = {}
        self.ops.counts = {}
        trial = await self.life.create(
            "manipulate",
            request.method,
            task=request.task,
            config=self._config(request, placement, targets),
            targets=[[list(t) for t in ts] for ts in targets],
            seed=request.seed,
            status=TrialStatus.RUNNING,
        )
        run = RunState(request, trial, tuple(tuple(t) for t in targets), t0=t0)
        try:
            self.policy.reset(request.seed)
            await self._steps(run, placement, first)
            success = run.success(self.options.success_cm)
            await self.life.complete(trial.id, success=success, reason=run.stop)
            return self._outcome(run, str(TrialStatus.COMPLETED), success, run.stop)
        except BaseException as exc:
            end = await self.life.end(trial.id, exc)
            if not end.by_device:
                raise
            # a fault, or the end of the recording played: the trial's outcome
            return self._outcome(run, str(end.status), None, end.reason)

    def _placement(self, request: TrialRequest) -> Placement | None:
        """The simulator's placement (given or drawn); None on hardware."""
        if not self.rig.scene.resets_itself:
            return None
        return request_placement(request, self.workspace, self.sampling)

    def _targets_for(self, request: TrialRequest, view: View) -> tuple[tuple[XY, ...], ...]:
        """Hardware: targets reachable from the obstacles seen, ordered across the slope
        (the order :meth:`_identify` gives them)."""
        assert request.k is not None
        seen = sorted((o for o in view.obs.obstacles if o.missed == 0), key=lambda o: o.u_cm)
        starts = [(o.u_cm, o.v_cm) for o in seen[: request.k]]
        return request_targets(request, starts, self.workspace, self.sampling)

    async def _first_view(self, request: TrialRequest) -> View:
        assert request.k is not None
        self.ops.expected = request.k
        view = await self.ops.observe(None, self._at(), request.k)
        seen = [o for o in view.obs.obstacles if o.missed == 0]
        if len(seen) < request.k:
            raise TrialError(
                f"the first frame shows {len(seen)} of {request.k} obstacles; park the "
                "gantry out of view, check the placement, or give the targets"
            )
        return view

    def _config(
        self,
        request: TrialRequest,
        placement: Placement | None,
        targets: Sequence[Sequence[XY]],
    ) -> dict[str, Any]:
        speedup = self.rig.scene.speedup
        return {
            "manipulate": {
                "request": request.to_json(),
                "mode": self.mode,
                "placement": None if placement is None else [list(o) for o in placement.obstacles],
                "targets": [[list(t) for t in ts] for ts in targets],
                "workspace": self.workspace.to_json(),
                "candidates": [[c.index, *c.at_cm] for c in self.candidates],
                "options": dataclasses.asdict(self.options),
                "sampling": dataclasses.asdict(self.sampling),
                "policy": getattr(self.policy, "name", type(self.policy).__name__),
                "speedup": speedup,
            },
            "settings": self._settings_doc,
            "calibration": self._calib_doc,
        }

    def _at(self) -> tuple[float, float] | None:
        g = self.rig.gantry
        return None if g is None else (float(g.position_mm[0]), float(g.position_mm[1]))

    async def _steps(self, run: RunState, placement: Placement | None, first: View | None) -> None:
        req = run.request
        assert req.k is not None
        k = req.k
        o = self.options
        self.ops.expected = k
        self.ops.radius_cm = max(
            (_radius(p[0]) for p in placement.obstacles) if placement else (2.5,)
        )
        if placement is not None:
            at = self._at()
            if at is not None:
                # the leg must not stand where an obstacle is about to be placed (nor hide it)
                starts = [(u, v) for _, u, v in placement.obstacles]
                if o.start_home:
                    await self.ops.move(HOME_MM)
                elif not self.ops.clear(at, starts):
                    await self.ops.move(self.ops.aside_of(at, starts) or HOME_MM)
            await self.ops.reset_world(req.seed, placement.obstacles)
        view = first if first is not None else await self.ops.look(None, self._at(), k)
        run.ids = self._identify(view, placement, k)
        run.stage = [0] * k
        run.truth = view.truth
        stop: Decision | None = None  # why the trial ends: the policy's stop, or a rule's
        while True:
            positions = run.positions(view)
            targets = run.pursued(positions, o.success_cm)
            ended = run.rule_stop(o, req.max_steps)
            if ended is not None:
                run.stop, why = ended
                stop = Decision(None, (), None, f"stop: {why}")
                break
            mark = dict(self.ops.phase_s)
            t = time.monotonic()
            inp = DecisionInput(
                positions=positions,
                targets=targets,
                candidates=self.candidates,
                history=tuple(run.history),
                obs=view.obs,
                all_targets={run.ids[i]: ts for i, ts in enumerate(run.targets)},
            )
            decision = await asyncio.to_thread(self.policy.decide, inp)
            self.ops.phase("decide", t)
            if decision.action is None:
                run.stop = "no_action"
                stop = decision
                break
            started = time.time()
            cand = decision.action
            dig_mm = await self._excavate(cand)
            await self._clear_view(cand, positions, decision)
            after = await self.ops.look(view, self._at())
            run.truth = after.truth
            after_pos = run.positions(after)
            step = await self._record(
                run, view, after, decision, cand, dig_mm, positions, targets, started
            )
            run.history.append(StepSummary(cand.index, positions, after_pos))
            run.timing.append(_since(mark, self.ops.phase_s))
            await self._hook(run.trial, step, decision, after.obs)
            view = after
        final = await self._record(
            run, view, None, stop, None, None, positions, targets, time.time()
        )
        await self._hook(run.trial, final, None, view.obs)

    async def _excavate(self, cand: Candidate) -> tuple[float, float] | None:
        o = self.options
        if self.quadruped:
            leg = self.rig.leg(cand.index)
            dig_mm = None
        else:
            dig_mm = self.grid_mm[cand.index]
            await self.ops.move(dig_mm)
            leg = self.rig.leg()
        await self.ops.pace(o.interval_s)
        await self.ops.excavate(leg, o.direction)
        await self.ops.settle(o.settle_s)
        return dig_mm

    async def _clear_view(
        self, cand: Candidate, positions: dict[int, XY], decision: Decision
    ) -> None:
        """Before the frame after a dig: move the gantry aside at once when it would hide
        where the obstacles are likely to be (where they were, where the decision
        predicted them, and against the leg for those above it in its column), which
        saves a frame taken only to find it hides one."""
        at = self._at()
        if at is None or not self.options.aside:
            return
        likely = list(positions.values())
        col = self.candidates.index(cand)
        for rows in (decision.predictions or {}).values():
            r = np.asarray(rows)
            if r.ndim == 2 and col < len(r):
                likely.append((float(r[col][0]), float(r[col][1])))
        lu, lv = cand.at_cm
        for u, v in positions.values():
            if abs(u - lu) < LEG_LANE_HALF_CM and 0.0 < lv - v < _PULL_CM:
                likely.append((u, lv - REST_UPHILL_CM))
        if self.ops.clear(at, likely):
            return
        to = self.ops.aside_of(at, likely)
        if to is not None:
            self.ops.asides += 1
            await self.ops.move(to)

    def _identify(self, view: View, placement: Placement | None, k: int) -> list[int]:
        """Track id of each obstacle: matched to the placement (simulator), else the
        tracks across the slope, left to right."""

        tracks = [ob for ob in view.obs.obstacles if ob.missed == 0]
        if len(tracks) < k:
            raise TrialError(
                f"perception sees {len(tracks)} of {k} obstacles in the first frame; "
                "check the placement and the calibration"
            )
        if placement is None:
            return [ob.id for ob in sorted(tracks, key=lambda ob: ob.u_cm)[:k]]
        if view.truth is not None and len(view.truth) == k:
            ref = [(float(p.u_cm), float(p.v_cm)) for p in view.truth]
        else:
            ref = [(u, v) for _, u, v in placement.obstacles]
        cost = np.array([[math.dist(r, (ob.u_cm, ob.v_cm)) for ob in tracks] for r in ref])
        pairs = dict(assign(cost))
        if len(pairs) < k:
            raise TrialError("cannot match the perceived obstacles to the placement")
        return [tracks[pairs[i]].id for i in range(k)]

    async def _record(
        self,
        run: RunState,
        before: View,
        after: View | None,
        decision: Decision | None,
        cand: Candidate | None,
        dig_mm: tuple[float, float] | None,
        positions: dict[int, XY],
        targets: dict[int, XY],
        started: float,
    ) -> StepRecord:

        t = time.monotonic()
        truth: dict[str, Any] | None = None
        if before.truth is not None:
            truth = {"before": before.truth}
            if after is not None:
                truth["after"] = after.truth
        record = DecisionRecord.of_step(
            obstacle_ids=run.ids,
            positions=positions,
            targets=targets,
            stage=run.stage,
            # the decision that chose ``cand``, or why the trial ends
            decision=None if decision is None else decision.to_json(),
            candidates=None if decision is None else [(c.index, *c.at_cm) for c in self.candidates],
            chosen=None if cand is None else self.candidates.index(cand),
            stop=None if cand is not None else run.stop,
        )
        step = await self.life.record(
            run.trial.id,
            before.frame,
            action_index=None if cand is None else cand.index,
            action_pos_mm=dig_mm,
            obstacles_before=seen(before),
            obstacles_after=seen(after) if after is not None else [],
            predictions=record.to_json(),
            ground_truth=truth,
            started_at=started,
            ended_at=time.time(),
        )
        self.ops.phase("record", t)
        run.steps.append(step)
        return step

    async def _hook(
        self, trial: TrialRecord, step: StepRecord, decision: Decision | None, obs: Observation
    ) -> None:
        if self.on_step is None:
            return
        result = self.on_step(trial, step, decision, obs)
        if inspect.isawaitable(result):
            await result

    def _outcome(
        self, run: RunState, status: str, success: bool | None, reason: str | None
    ) -> TrialOutcome:
        final: list[XY | None] = []
        dists: list[float | None] = []
        for i, ident in enumerate(run.ids):
            p = run.last_pos.get(ident)
            final.append(p)
            dists.append(None if p is None else math.dist(p, run.targets[i][-1]))
        true_d: tuple[float, ...] | None = None
        if run.truth is not None and len(run.truth) == len(run.targets):
            true_d = tuple(
                math.dist((float(p.u_cm), float(p.v_cm)), run.targets[i][-1])
                for i, p in enumerate(run.truth)
            )
        wall = time.monotonic() - run.t0
        phases = dict(self.ops.phase_s)
        sim_s = self.ops.rig_seconds(wall) if self.rig.scene.speedup is not None else None
        known = [d for d in dists if d is not None]
        return TrialOutcome(
            trial_id=run.trial.id,
            task=run.request.task,
            method=run.request.method,
            status=status,
            success=success,
            steps=len(run.history),
            stop=run.stop if status == "completed" else None,
            reason=reason,
            targets=run.targets,
            final_cm=tuple(final),
            final_distances_cm=tuple(dists),
            mae_pred_cm=mae_pred_of_steps(run.steps),
            mae_final_cm=mean(known) if len(known) == len(dists) and known else None,
            true_final_distances_cm=true_d,
            wall_s=wall,
            sim_s=sim_s,
            phase_s=phases,
            phase_counts=dict(self.ops.counts),
            step_timing_ms=tuple(run.timing),
            pred_errors_cm=tuple(e for st in run.steps for e in pred_errors(st)),
        )


def _radius(kind: str) -> float:

    return shape_of(kind).radius_cm


def _since(mark: dict[str, float], now: dict[str, float]) -> dict[str, float]:
    return {k: 1000.0 * (v - mark.get(k, 0.0)) for k, v in now.items() if v - mark.get(k, 0.0) > 0}
