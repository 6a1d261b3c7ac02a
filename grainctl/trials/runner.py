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
import statistics
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.faults import CameraPlaybackEnded, DeviceFault
from grainctl.errors import TrialError
from grainctl.perception import assign
from grainctl.policy.base import (
    Candidate,
    Decision,
    DecisionInput,
    Policy,
    StepSummary,
    movements,
    still,
)
from grainctl.stepping import (
    HOME_MM,
    FaultLatch,
    RigSteps,
    View,
    durably,
    end_trial,
    fixed_leg_pixel_mask,
    seen,
)
from grainctl.store import TrialStatus
from grainctl.trials.calibrate import calibrate_on_rig as calibrate_on_rig
from grainctl.trials.profiles import leg_positions
from grainctl.trials.tasks import (
    LEG_LANE_HALF_CM,
    MAX_OBSTACLES,
    REST_UPHILL_CM,
    XY,
    Placement,
    TaskSampling,
    Workspace,
    check_kind,
    gantry_workspace,
    quadruped_workspace,
    sample_placement,
    sample_starts,
    sample_targets_for,
    spec_of,
)
from rigspec.obstacles import shape_of

if TYPE_CHECKING:
    from grainctl.perception import Calibration, Observation
    from grainctl.rig import Rig
    from grainctl.store import StepRecord, TrialRecord, TrialStore

logger = logging.getLogger(__name__)

DEFAULT_MAX_STEPS = 20
MAX_STEPS = 500  # excavations of one trial, at most (the API's schema states the same)
SUCCESS_CM = 2.5  # the paper's threshold: the obstacle's radius
_PULL_CM = 16.0  # obstacles this far above a dig in its column may slide down to the leg
FALLBACK_METHODS = ("grain", "vector", "baseline", "grain-plus", "grain-plan")

StepHook = Callable[
    ["TrialRecord", "StepRecord", "Decision | None", "Observation"], "Awaitable[None] | None"
]


def known_methods() -> tuple[str, ...]:
    try:
        from grainctl.policy import METHODS
    except ImportError:
        return FALLBACK_METHODS
    return tuple(METHODS)


# --- the request ------------------------------------------------------------------------


def _xy(value: Any, name: str) -> XY:
    try:
        u, v = (float(c) for c in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (u_cm, v_cm)") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"{name} must be finite")
    return (u, v)


@dataclass(frozen=True)
class TrialRequest:
    """What to run. ``obstacles`` (simulator: placed as ``(kind, u_cm, v_cm)``) and
    ``targets`` (per obstacle, ``p`` or ``(p, q)``, slope cm) are drawn from ``seed`` when
    None; ``k`` defaults to the task's. Field errors raise ValueError naming the field."""

    task: str = "single"
    method: str = "grain"
    k: int | None = None
    obstacles: tuple[tuple[str, float, float], ...] | None = None
    targets: tuple[tuple[XY, ...], ...] | None = None
    max_steps: int = DEFAULT_MAX_STEPS
    seed: int = 0

    @classmethod
    def methods(cls) -> tuple[str, ...]:
        """The methods a request may name."""
        return known_methods()

    def __post_init__(self) -> None:
        spec = spec_of(self.task)
        methods = self.methods()
        if self.method not in methods:
            raise ValueError(f"method must be one of {', '.join(methods)}, not {self.method!r}")
        k = self.k
        if k is None:
            given = self.obstacles if self.obstacles is not None else self.targets
            k = len(given) if given is not None else spec.k
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_OBSTACLES:
            raise ValueError(f"k must be an integer within 1-{MAX_OBSTACLES}")
        object.__setattr__(self, "k", k)
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int):
            raise ValueError("max_steps must be an integer")
        if not 1 <= self.max_steps <= MAX_STEPS:
            raise ValueError(f"max_steps must be within 1-{MAX_STEPS}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError("seed must be an integer >= 0")
        if self.obstacles is not None:
            obs = []
            if len(self.obstacles) != k:
                raise ValueError(f"obstacles must hold k = {k} placements")
            for i, o in enumerate(self.obstacles):
                try:
                    kind, u, v = o
                except (TypeError, ValueError):
                    raise ValueError(f"obstacles[{i}] must be (kind, u_cm, v_cm)") from None
                try:
                    check_kind(str(kind))
                except ValueError as err:
                    raise ValueError(f"obstacles[{i}]: {err}") from None
                uu, vv = _xy((u, v), f"obstacles[{i}]")
                if uu < 0.0 or vv < 0.0:  # the far walls are the rig's (check_tank)
                    raise ValueError(f"obstacles[{i}] must lie inside the tank (u, v >= 0 cm)")
                obs.append((str(kind), uu, vv))
            object.__setattr__(self, "obstacles", tuple(obs))
        if self.targets is not None:
            if len(self.targets) != k:
                raise ValueError(f"targets must hold one entry per obstacle (k = {k})")
            tg = []
            for i, ts in enumerate(self.targets):
                if not isinstance(ts, (tuple, list)) or not 1 <= len(ts) <= 2:
                    raise ValueError(f"targets[{i}] must hold 1 or 2 targets (p, or p then q)")
                if len(ts) == 2 and all(isinstance(c, (int, float)) for c in ts):
                    raise ValueError(f"targets[{i}] must be a list of (u_cm, v_cm) targets")
                tg.append(tuple(_xy(t, f"targets[{i}][{j}]") for j, t in enumerate(ts)))
            object.__setattr__(self, "targets", tuple(tg))

    def check_tank(self, tank_cm: tuple[float, float]) -> None:
        """ValueError naming the first placed obstacle outside the tank ``tank_cm``
        (across, downhill cm: the rig's ``perception.tank_cm``)."""
        tu, tv = tank_cm
        for i, (_, u, v) in enumerate(self.obstacles or ()):
            if not (0.0 <= u <= tu and 0.0 <= v <= tv):
                raise ValueError(
                    f"obstacles[{i}] must lie inside the tank (u within 0-{tu:g}, "
                    f"v within 0-{tv:g} cm)"
                )

    def check_workspace(self, space: Workspace) -> None:
        """ValueError naming the first target outside ``space``."""
        for i, ts in enumerate(self.targets or ()):
            for j, (u, v) in enumerate(ts):
                if not space.contains((u, v)):
                    raise ValueError(
                        f"targets[{i}][{j}] = ({u:.2f}, {v:.2f}) cm lies outside the workspace "
                        f"({space.describe()})"
                    )

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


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


# --- the outcome ------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialOutcome:
    trial_id: int
    task: str
    method: str
    status: str  # a grainctl.store.TrialStatus value
    success: bool | None  # only when completed
    steps: int  # excavations
    stop: str | None  # reached, no_action, still, step_cap (completed trials)
    reason: str | None
    targets: tuple[tuple[XY, ...], ...]
    final_cm: tuple[XY | None, ...]  # perceived final centres, per obstacle
    final_distances_cm: tuple[float | None, ...]  # to each obstacle's last target
    mae_pred_cm: float | None  # mean over steps and obstacles (None: no predictions)
    mae_final_cm: float | None  # mean over obstacles
    true_final_distances_cm: tuple[float, ...] | None = None  # simulator
    wall_s: float = 0.0
    sim_s: float | None = None  # the trial's duration in the rig's seconds (simulator)
    phase_s: dict[str, float] = field(default_factory=dict)
    phase_counts: dict[str, int] = field(default_factory=dict)  # how often each phase ran
    step_timing_ms: tuple[dict[str, float], ...] = ()  # per excavation, wall ms by phase
    pred_errors_cm: tuple[float, ...] = ()  # every prediction of a chosen action vs after

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _mean(values: Sequence[float]) -> float | None:
    return float(statistics.fmean(values)) if values else None


def _pred_errors(step: StepRecord) -> list[float]:
    """Distances between the chosen action's predictions and the perceived centres after."""
    doc = step.predictions
    if step.action_index is None or not isinstance(doc, dict):
        return []
    dec = doc.get("decision") or {}
    preds = dec.get("predictions")
    col = doc.get("chosen")
    if not isinstance(preds, dict) or not isinstance(col, int):
        return []
    after = {o.id: (o.x_cm, o.y_cm) for o in step.obstacles_after}
    out = []
    for key, rows in preds.items():
        ident = int(key)
        if ident in after and isinstance(rows, list) and 0 <= col < len(rows):
            p = rows[col]
            out.append(math.dist((float(p[0]), float(p[1])), after[ident]))
    return out


def mae_pred_of_steps(steps: Sequence[StepRecord]) -> float | None:
    errs = [e for s in steps for e in _pred_errors(s)]
    return _mean(errs)


def outcome_from_store(store: TrialStore, trial_id: int) -> dict[str, Any]:
    """The measures of a recorded manipulate trial, recomputed from its steps:
    ``{steps, mae_pred_cm, final_distances_cm, mae_final_cm, success}``."""
    trial = store.get_trial(trial_id)
    steps = store.steps(trial_id)
    targets = trial.targets or []
    final = steps[-1] if steps else None
    ids = (final.predictions or {}).get("obstacle_ids") if final is not None else None
    dists: list[float | None] = []
    if final is not None and isinstance(ids, list):
        seen = {o.id: (o.x_cm, o.y_cm) for o in final.obstacles_before}
        for ident, ts in zip(ids, targets, strict=False):
            p = seen.get(ident)
            dists.append(None if p is None or not ts else math.dist(p, tuple(ts[-1])))
    known = [d for d in dists if d is not None]
    return {
        "steps": sum(1 for s in steps if s.action_index is not None),
        "mae_pred_cm": mae_pred_of_steps(steps),
        "final_distances_cm": dists,
        "mae_final_cm": _mean(known),
        "success": trial.success,
    }


# --- the runner -------------------------------------------------------------------------


@dataclass
class _Run:
    """What a trial gathered so far (kept for the outcome whatever ends it)."""

    request: TrialRequest
    trial: TrialRecord
    targets: tuple[tuple[XY, ...], ...]
    ids: list[int] = field(default_factory=list)  # track id per obstacle
    stage: list[int] = field(default_factory=list)  # index of the target pursued
    last_pos: dict[int, XY] = field(default_factory=dict)
    history: list[StepSummary] = field(default_factory=list)
    steps: list[StepRecord] = field(default_factory=list)
    timing: list[dict[str, float]] = field(default_factory=list)
    truth: list[Any] | None = None
    stop: str | None = None
    t0: float = 0.0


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
        if rig.simulator is not None and not rig.simulator.granular:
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
        trial = await durably(
            self.store.create_trial,
            "manipulate",
            request.method,
            task=request.task,
            config=self._config(request, placement, targets),
            targets=[[list(t) for t in ts] for ts in targets],
            seed=request.seed,
            status=TrialStatus.RUNNING,
        )
        run = _Run(request, trial, tuple(tuple(t) for t in targets), t0=t0)
        try:
            self.policy.reset(request.seed)
            await self._steps(run, placement, first)
            success = self._success(run)
            await durably(
                self.store.set_status,
                trial.id,
                TrialStatus.COMPLETED,
                success=success,
                reason=run.stop,
            )
            return self._outcome(run, str(TrialStatus.COMPLETED), success, run.stop)
        except CameraPlaybackEnded as err:
            # the recording played is over: no fault, the rig just stops
            await self.rig.stop()
            reason = f"{type(err).__name__}: {err}"
            await self._end(trial.id, TrialStatus.ABORTED, reason)
            return self._outcome(run, str(TrialStatus.ABORTED), None, reason)
        except DeviceFault as err:
            await self.rig.emergency_stop()
            fault = self.faults.cause(err)
            reason = f"{type(fault).__name__}: {fault}"
            await self._end(trial.id, TrialStatus.FAULT, reason)
            return self._outcome(run, str(TrialStatus.FAULT), None, reason)
        except (asyncio.CancelledError, KeyboardInterrupt):
            await self.rig.stop()
            await self._end(trial.id, TrialStatus.ABORTED, "stopped by the operator")
            raise
        except BaseException as exc:
            await self.rig.stop()
            await self._end(trial.id, TrialStatus.ABORTED, f"{type(exc).__name__}: {exc}")
            raise

    async def _end(self, trial_id: int, status: str, reason: str) -> None:
        await end_trial(self.store, trial_id, status, reason)

    def _placement(self, request: TrialRequest) -> Placement | None:
        """The simulator's placement (given or drawn); None on hardware."""
        if self.rig.simulator is None:
            return None
        spec = spec_of(request.task)
        assert request.k is not None
        if request.obstacles is None:
            if request.targets is None:
                return sample_placement(
                    spec, self.workspace, request.seed, k=request.k, config=self.sampling
                )
            rng = np.random.default_rng([request.seed, 0x57A7])
            kind = spec.kind
            starts = sample_starts(request.targets, self.workspace, rng, kind, self.sampling)
            return Placement(starts, request.targets)
        targets = request.targets
        if targets is None:
            rng = np.random.default_rng([request.seed, 0x7A26])
            targets = sample_targets_for(
                spec,
                [(u, v) for _, u, v in request.obstacles],
                self.workspace,
                rng,
                kind=request.obstacles[0][0],
                config=self.sampling,
            )
        return Placement(request.obstacles, targets)

    def _targets_for(self, request: TrialRequest, view: View) -> tuple[tuple[XY, ...], ...]:
        """Hardware: targets reachable from the obstacles seen, ordered across the slope
        (the order :meth:`_identify` gives them)."""
        spec = spec_of(request.task)
        assert request.k is not None
        seen = sorted((o for o in view.obs.obstacles if o.missed == 0), key=lambda o: o.u_cm)
        starts = [(o.u_cm, o.v_cm) for o in seen[: request.k]]
        rng = np.random.default_rng([request.seed, 0x7A26])
        return sample_targets_for(spec, starts, self.workspace, rng, config=self.sampling)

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
        speedup = self.rig.simulator.speedup if self.rig.simulator is not None else None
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

    async def _steps(self, run: _Run, placement: Placement | None, first: View | None) -> None:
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
            positions = self._positions(run, view)
            targets = self._targets(run, positions)
            ended = self._rule_stop(run, req.max_steps)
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
            after_pos = self._positions(run, after)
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

    def _positions(self, run: _Run, view: View) -> dict[int, XY]:
        """Perceived centres of the trial's obstacles (held tracks included; an obstacle
        perception lost stays where it was last seen)."""
        now = view.obs.centres_cm()
        for ident in run.ids:
            if ident in now:
                run.last_pos[ident] = (float(now[ident][0]), float(now[ident][1]))
        return {ident: run.last_pos[ident] for ident in run.ids if ident in run.last_pos}

    def _targets(self, run: _Run, positions: dict[int, XY]) -> dict[int, XY]:
        """The target every tracked obstacle has now, placed ones included: a sequential
        obstacle within ``success_cm`` of ``p`` goes on to ``q``."""
        tol = self.options.success_cm
        out: dict[int, XY] = {}
        for i, ident in enumerate(run.ids):
            ts = run.targets[i]
            p = positions.get(ident)
            if p is None:
                continue
            while run.stage[i] < len(ts) - 1 and math.dist(p, ts[run.stage[i]]) < tol:
                run.stage[i] += 1
                logger.info(
                    "trial %d: obstacle %d reached target %d", run.trial.id, i, run.stage[i]
                )
            out[ident] = ts[run.stage[i]]
        return out

    def _rule_stop(self, run: _Run, max_steps: int) -> tuple[str, str] | None:
        """``(stop, why)`` when one of the runner's own rules ends the trial now."""
        o = self.options
        if self._success(run):
            return "reached", f"every obstacle is within {o.success_cm:g} cm of its target"
        if len(run.history) >= max_steps:
            return "step_cap", (
                f"the trial's cap of {max_steps} excavation{'s' if max_steps != 1 else ''}"
            )
        if self._still(run):
            return "still", (
                f"the obstacles moved at most {o.still_cm:g} cm in total over the last "
                f"{o.still_steps} excavations"
            )
        return None

    def _still(self, run: _Run) -> bool:
        """Rule (ii): every obstacle moved at most ``still_cm`` in total over the last
        ``still_steps`` excavations."""
        o = self.options
        moves = [movements(s) for s in run.history[-o.still_steps :]]
        return still(moves, run.ids, o.still_cm, o.still_steps)

    def _success(self, run: _Run) -> bool:
        tol = self.options.success_cm
        for i, ident in enumerate(run.ids):
            p = run.last_pos.get(ident)
            ts = run.targets[i]
            if p is None or run.stage[i] < len(ts) - 1 or math.dist(p, ts[-1]) >= tol:
                return False
        return True

    async def _record(
        self,
        run: _Run,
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
        doc: dict[str, Any] = {
            "obstacle_ids": list(run.ids),
            "positions": {str(k): list(v) for k, v in positions.items()},
            "targets": {str(k): list(v) for k, v in targets.items()},
            "stage": list(run.stage),
        }
        if decision is not None:  # the one that chose ``cand``, or why the trial ends
            doc["decision"] = decision.to_json()
            doc["candidates"] = [[c.index, *c.at_cm] for c in self.candidates]
        if cand is not None:
            doc["chosen"] = self.candidates.index(cand)
        else:
            doc["stop"] = run.stop
        step = await durably(
            self.store.add_step,
            run.trial.id,
            before.frame,
            action_index=None if cand is None else cand.index,
            action_pos_mm=dig_mm,
            obstacles_before=seen(before),
            obstacles_after=seen(after) if after is not None else [],
            predictions=doc,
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
        self, run: _Run, status: str, success: bool | None, reason: str | None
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
        sim_s = self.ops.rig_seconds(wall) if self.rig.simulator is not None else None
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
            mae_final_cm=_mean(known) if len(known) == len(dists) and known else None,
            true_final_distances_cm=true_d,
            wall_s=wall,
            sim_s=sim_s,
            phase_s=phases,
            phase_counts=dict(self.ops.counts),
            step_timing_ms=tuple(run.timing),
            pred_errors_cm=tuple(e for st in run.steps for e in _pred_errors(st)),
        )


def _radius(kind: str) -> float:

    return shape_of(kind).radius_cm


def _since(mark: dict[str, float], now: dict[str, float]) -> dict[str, float]:
    return {k: 1000.0 * (v - mark.get(k, 0.0)) for k, v in now.items() if v - mark.get(k, 0.0) > 0}
