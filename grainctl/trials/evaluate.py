"""``grainctl evaluate``: the paper's manipulation table, reproduced on the simulated rig.

For each task the simulated rig is opened once (speedup :data:`SIM_SPEEDUP` by
default) and calibrated on the empty slope; then ``trials`` trials per method run in
an order drawn from the seed (a list holding every method ``trials`` times, shuffled,
as the paper draws the method per trial), each with its own placement drawn from its
trial seed (:mod:`grainctl.trials.tasks`). Every trial goes to the trial store in
``out/store``; the report goes to ``out/report.md`` and ``out/report.json`` and one
trajectory plot per trial to ``out/plots/``. Each trial starts with the gantry home
(``RunnerOptions.start_home``), so that it does not depend on where the one before it
ended.

Measures per task and method (paper Table 1):

- success rate: completed trials whose every obstacle ended within 2.5 cm of its
  (last) target, over the trials run;
- MAE pred: distance between the predicted and the perceived centre after the chosen
  excavation, mean +/- std over every prediction of the cell (N/A for the baseline,
  which predicts nothing);
- MAE final: the final distance to the target averaged over a trial's obstacles, mean
  +/- std over the cell's trials.

The speedup (50 by default, as the collection's): the wall time of a step is bound by
what runs at wall-clock rates, not by the simulated motion: every gantry move waits for
the driver's 5 Hz status poll (and a long one is released in segments of half a second
of motion, one or two per poll), and a frame rendered after the slope settled comes
two 15 Hz frames after the world is asked. On the 2-core development machine
``bench trial`` measured 7-9 simulated seconds per wall second at speedups 25-100 and
about 12 at 200, with the step's CPU work growing; trials that end in a device fault
(an emulated leg's heartbeat or watchdog feed missed for 0.2-0.8 s while the machine
is busy, at any speedup) are run again on a reopened rig (``max_faults``).
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from drivers.faults import DeviceFault
from grainctl.errors import EvaluateError
from grainctl.policy import METHOD_MODEL, make_policy
from grainctl.policy.methods import METHOD_LABELS as _LABELS
from grainctl.policy.methods import METHODS
from grainctl.policy.plan import PlanConfig
from grainctl.progress import ProgressBar, bar
from grainctl.provenance import trial_provenance
from grainctl.resources import SHIPPED_MODELS
from grainctl.rig import DIRECT_SPEEDUP, DirectRig, Rig
from grainctl.stepping import FaultLatch
from grainctl.store import TrialStore
from grainctl.store.records import jsonable
from grainctl.trials.feasible import Feasibility
from grainctl.trials.oracle import oracle_for
from grainctl.trials.profiles import SIM_SPEEDUP, quadruped_settings, sim_settings
from grainctl.trials.runner import (
    RunnerOptions,
    TrialRequest,
    TrialRunner,
    calibrate_on_rig,
)
from grainctl.trials.tasks import SPECS, TASKS
from rigspec.tank import TANK_CM

if TYPE_CHECKING:
    from grainctl.config import Settings
    from grainctl.perception import Calibration
    from grainctl.policy.base import Policy
    from grainctl.rig import Rig
    from grainctl.store import StepRecord, TrialStore
    from grainctl.trials.runner import TrialOutcome, TrialRunner

logger = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = SHIPPED_MODELS["grain-sim-small"]
DEFAULT_PLAN_CHECKPOINT = SHIPPED_MODELS["grain-sim-quantile"]
DEFAULT_VECTOR_CHECKPOINT = SHIPPED_MODELS["grain-sim-vector"]
METHOD_LABELS = {**_LABELS, "oracle": "Oracle (perfect model)"}
# methods only the evaluation offers: they read the simulator
EVAL_ONLY_METHODS = ("oracle",)


class EvalRequest(TrialRequest):
    """A trial request of the evaluation, which may name its own methods too."""

    @classmethod
    def methods(cls) -> tuple[str, ...]:
        return METHODS + EVAL_ONLY_METHODS


PLAN_SAMPLES = ("all", "median")


@dataclass(frozen=True)
class EvaluateConfig:
    tasks: tuple[str, ...] = ("single",)
    methods: tuple[str, ...] = ("grain", "vector", "baseline", "grain-plus")
    trials: int = 20  # per method and task
    seed: int = 0
    max_steps: int = 20
    checkpoint: Path = DEFAULT_CHECKPOINT
    vector_checkpoint: Path = DEFAULT_VECTOR_CHECKPOINT
    plan_checkpoint: Path = DEFAULT_PLAN_CHECKPOINT  # grain-plan's
    # grain-plan's ablations: digs looked ahead (1 or 2), and its model's outcomes ("all":
    # every member's every level, as likely as their cells; "median": one, the members'
    # mean median, which is the planner's objective with a point model)
    plan_depth: int = 2
    plan_samples: str = "all"
    speedup: float = SIM_SPEEDUP
    plots: bool = True
    # the world excavated directly (grainctl.rig.DirectRig: no device emulators, nothing in
    # the background), bit-reproducible per seed; else the wire-level simulated rig
    fast: bool = False
    # tasks whose drawn placements are first tried by the oracle and drawn again when it
    # cannot complete them (grainctl.trials.feasible)
    feasible: tuple[str, ...] = ("quadruped",)
    # a trial ending in a device fault (on the simulator: an emulator thread starved
    # under load) is kept in the store; the rig is opened again and the trial runs again,
    # up to this many times per evaluation
    max_faults: int = 20

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        for t in self.tasks:
            if t not in TASKS:
                raise ValueError(f"tasks: {t!r} is not one of {', '.join(TASKS)}")
        if not self.methods:
            raise ValueError("methods must name at least one method")
        for m in self.methods:
            if m not in METHODS + EVAL_ONLY_METHODS:
                raise ValueError(
                    f"methods: {m!r} is not one of {', '.join(METHODS + EVAL_ONLY_METHODS)}"
                )
        if len(set(self.methods)) != len(self.methods):
            raise ValueError("methods must not repeat")
        if not 1 <= self.trials <= 10_000:
            raise ValueError("trials must be within 1-10000")
        if self.seed < 0:
            raise ValueError("seed must be >= 0")
        if not 1 <= self.max_steps <= 500:
            raise ValueError("max_steps must be within 1-500")
        if not (math.isfinite(self.speedup) and 0 < self.speedup <= 1000):
            raise ValueError("speedup must be within (0, 1000]")
        if not 0 <= self.max_faults <= 1000:
            raise ValueError("max_faults must be within 0-1000")
        for t in self.feasible:
            if t not in TASKS:
                raise ValueError(f"feasible: {t!r} is not one of {', '.join(TASKS)}")
        if self.plan_depth not in (1, 2):
            raise ValueError("plan_depth must be 1 or 2")
        if self.plan_samples not in PLAN_SAMPLES:
            raise ValueError(f"plan_samples must be one of {', '.join(PLAN_SAMPLES)}")


def schedule(config: EvaluateConfig, task: str) -> list[tuple[str, int]]:
    """``(method, trial seed)`` in the order run: every method ``trials`` times, shuffled."""
    order = [m for m in config.methods for _ in range(config.trials)]
    rng = np.random.default_rng([config.seed, TASKS.index(task), 0xE7A1])
    rng.shuffle(order)
    base = (config.seed * len(TASKS) + TASKS.index(task)) * 100_000
    return [(m, base + i) for i, m in enumerate(order)]


# --- progress ---------------------------------------------------------------------------


class EvalProgress:
    """The evaluation's counts on a :class:`grainctl.progress.ProgressBar`: trials done,
    running success counts per method, seconds per trial."""

    def __init__(
        self,
        total: int,
        methods: Sequence[str],
        *,
        stream: IO[str] | None = None,
        tty: bool | None = None,
        width: int = 20,
    ) -> None:
        self.bar = ProgressBar(stream=stream, tty=tty, every_s=0.0)
        self.total = total
        self.width = width
        self.done = 0
        self.task = ""
        self.ok = dict.fromkeys(methods, 0)
        self.ran = dict.fromkeys(methods, 0)
        self._t0 = time.monotonic()

    def start_task(self, task: str) -> None:
        self.task = task
        self.ok = dict.fromkeys(self.ok, 0)
        self.ran = dict.fromkeys(self.ran, 0)
        self.bar.show(self.line())

    def trial_done(self, method: str, success: bool) -> None:
        self.done += 1
        self.ran[method] += 1
        self.ok[method] += int(success)
        self.bar.show(self.line())

    def line(self) -> str:
        counts = " ".join(f"{m} {self.ok[m]}/{self.ran[m]}" for m in self.ok)
        el = time.monotonic() - self._t0
        rate = f"{el / self.done:.1f} s/trial" if self.done else "-- s/trial"
        progress = f"{bar(self.done, self.total, self.width)} {self.done}/{self.total}"
        return f"evaluate {self.task} {progress} | {counts} | {rate}"

    def close(self) -> None:
        self.bar.close()


# --- measures ---------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % for ``z`` 1.96)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    mean = float(statistics.fmean(values))
    std = float(statistics.pstdev(values)) if len(values) > 1 else 0.0
    return mean, std


def summarize(outcomes: Sequence[TrialOutcome]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{task: {method: {success_rate, ci95, n, mae_pred_cm, mae_pred_std_cm,
    mae_final_cm, mae_final_std_cm, trials, successes}}}``; ``ci95`` is the Wilson
    interval of the success rate, ``n`` the trials (as ``trials``)."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    cells: dict[tuple[str, str], list[TrialOutcome]] = {}
    for o in outcomes:
        cells.setdefault((o.task, o.method), []).append(o)
    for (task, method), runs in cells.items():
        preds = [e for o in runs for e in o.pred_errors_cm]
        finals = [o.mae_final_cm for o in runs if o.mae_final_cm is not None]
        ok = sum(1 for o in runs if o.success)
        mp, sp = _mean_std(preds)
        mf, sf = _mean_std(finals)
        out.setdefault(task, {})[method] = {
            "success_rate": ok / len(runs),
            "ci95": list(wilson_interval(ok, len(runs))),
            "n": len(runs),
            "mae_pred_cm": mp,
            "mae_pred_std_cm": sp,
            "mae_final_cm": mf,
            "mae_final_std_cm": sf,
            "trials": len(runs),
            "successes": ok,
        }
    return out


def _cm(mean: float | None, std: float | None) -> str:
    return "N/A" if mean is None else f"{mean:.2f} (± {std or 0.0:.2f})"


def markdown_table(summary: dict[str, dict[str, dict[str, Any]]], methods: Sequence[str]) -> str:
    lines = [
        "| Task | Method | MAE pred† (cm) | MAE final§ (cm) | Success rate | 95 % interval‡ |",
        "|---|---|---|---|---|---|",
    ]
    for task in TASKS:
        if task not in summary:
            continue
        for m in methods:
            c = summary[task].get(m)
            if c is None:
                continue
            lines.append(
                f"| {SPECS[task].description} | {METHOD_LABELS.get(m, m)} | "
                f"{_cm(c['mae_pred_cm'], c['mae_pred_std_cm'])} | "
                f"{_cm(c['mae_final_cm'], c['mae_final_std_cm'])} | "
                f"{100 * c['success_rate']:.0f}% ({c['successes']}/{c['trials']}) | "
                f"{100 * c['ci95'][0]:.0f}-{100 * c['ci95'][1]:.0f}% |"
            )
    lines += [
        "",
        "† predicted vs perceived centre after the chosen excavation (every prediction); "
        "§ final centre vs (last) target, per trial; mean (± std); "
        "‡ Wilson score interval of the success rate.",
    ]
    return "\n".join(lines)


# --- the trajectory plot ----------------------------------------------------------------

_PX_PER_CM = 12
_MIN_WIDTH_PX = 440
_COLOURS = [(200, 80, 20), (30, 130, 230), (150, 40, 160), (20, 160, 160)]  # BGR


def trajectory_png(
    steps: Sequence[StepRecord],
    outcome: TrialOutcome,
    candidates: Sequence[tuple[int, float, float]],
    regions: Sequence[tuple[float, float, float, float]],
    success_cm: float = 2.5,
) -> bytes:
    """A plain slope diagram of one trial (PNG): the action space (grey boxes), the
    candidates (grey crosses), the targets (shaded squares, ``success_cm`` half-side),
    each obstacle's start (circle), path (line through its perceived centres) and end
    (filled dot), and the predictions for each chosen action (small green dots)."""
    import cv2

    paths: list[list[tuple[float, float]]] = [[] for _ in outcome.targets]
    preds: list[tuple[float, float]] = []
    ids: list[int] = []
    for s in steps:
        rec = s.decision
        if rec is None:
            continue
        ids = list(rec.obstacle_ids or ids)
        pos = rec.positions or {}
        for i, ident in enumerate(ids):
            p = pos.get(ident)
            if p is not None and i < len(paths):
                paths[i].append(p)
        preds.extend(rec.chosen_predictions().values())
    pts = [p for path in paths for p in path] + [t for ts in outcome.targets for t in ts]
    pts += [(u, v) for _, u, v in candidates] + preds
    us = [p[0] for p in pts] or [TANK_CM / 2]
    vs = [p[1] for p in pts] or [TANK_CM / 2]
    u0, u1 = max(min(us) - 6, 0.0), min(max(us) + 6, TANK_CM)
    v0, v1 = max(min(vs) - 6, 0.0), min(max(vs) + 6, TANK_CM)
    k = _PX_PER_CM
    if (u1 - u0) * k < _MIN_WIDTH_PX:  # room for the captions
        pad = (_MIN_WIDTH_PX / k - (u1 - u0)) / 2.0
        u0, u1 = u0 - pad, u1 + pad
    w, h = round((u1 - u0) * k), round((v1 - v0) * k) + 40
    img = np.full((h, w, 3), 245, np.uint8)

    def px(p: tuple[float, float]) -> tuple[int, int]:
        return round((p[0] - u0) * k), round((p[1] - v0) * k) + 40

    for bu0, bv0, bu1, bv1 in regions:
        cv2.rectangle(img, px((bu0, bv0)), px((bu1, bv1)), (200, 200, 200), 1)
    shade = img.copy()
    for ts in outcome.targets:
        for j, t in enumerate(ts):
            a, b = (t[0] - success_cm, t[1] - success_cm), (t[0] + success_cm, t[1] + success_cm)
            cv2.rectangle(
                shade, px(a), px(b), (90, 90, 235) if j == len(ts) - 1 else (160, 160, 240), -1
            )
    cv2.addWeighted(shade, 0.45, img, 0.55, 0, img)
    for i, ts in enumerate(outcome.targets):
        col = _COLOURS[i % len(_COLOURS)]
        for j, t in enumerate(ts):
            a, b = (t[0] - success_cm, t[1] - success_cm), (t[0] + success_cm, t[1] + success_cm)
            cv2.rectangle(img, px(a), px(b), col, 1)
            label = f"{'pq'[j]}{i}" if len(ts) > 1 else f"T{i}"
            org = px((t[0] - success_cm + 0.2, t[1] - success_cm + 1.2))
            cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA)
    for _, u, v in candidates:
        c = px((u, v))
        cv2.drawMarker(img, c, (150, 150, 150), cv2.MARKER_CROSS, 8, 1)
    for p in preds:
        cv2.circle(img, px(p), 2, (40, 170, 40), -1, cv2.LINE_AA)
    for i, path in enumerate(paths):
        if not path:
            continue
        col = _COLOURS[i % len(_COLOURS)]
        cv2.circle(img, px(path[0]), round(2.5 * k), col, 1, cv2.LINE_AA)
        if len(path) > 1:
            cv2.polylines(
                img, [np.array([px(p) for p in path], np.int32)], False, col, 1, cv2.LINE_AA
            )
        cv2.circle(img, px(path[-1]), 4, col, -1, cv2.LINE_AA)
    verdict = {True: "success", False: "failure", None: outcome.status}[outcome.success]
    dists = ", ".join("--" if d is None else f"{d:.1f}" for d in outcome.final_distances_cm)
    text = f"{outcome.task} / {outcome.method} / trial {outcome.trial_id}: {verdict}"
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    sub = f"{outcome.steps} excavations, stop {outcome.stop}, final {dists} cm"
    cv2.putText(img, sub, (6, 33), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise EvaluateError("cannot encode a trajectory plot")
    return buf.tobytes()


# --- the whole evaluation ---------------------------------------------------------------


@dataclass
class EvaluateResult:
    config: EvaluateConfig
    outcomes: list[TrialOutcome] = field(default_factory=list)
    faulted: list[TrialOutcome] = field(default_factory=list)  # run again after a reopen
    idle_faults: list[str] = field(default_factory=list)  # latched between trials
    wall_s: float = 0.0
    sim_s: float = 0.0
    # per task of config.feasible: {"checked": draws tried by the oracle, "rejected": ...}
    feasibility: dict[str, dict[str, int]] = field(default_factory=dict)

    def summary(self) -> dict[str, dict[str, dict[str, Any]]]:
        return summarize(self.outcomes)


def _predictor(path: Path, calib: Calibration, what: str, precision: str) -> Any:
    from grainctl.model.checkpoint import CheckpointError
    from grainctl.policy.predictor import ModelPredictor

    if not Path(path).is_file():
        raise _missing(path, what)
    try:
        return ModelPredictor(path, calib, name=what, precision=precision)
    except CheckpointError as err:
        raise EvaluateError(f"{what} checkpoint {path}: {err}") from None


def _missing(path: Path, what: str) -> EvaluateError:
    flag = {"vector": "--vector-checkpoint", "plan": "--plan-checkpoint"}.get(what, "--checkpoint")
    return EvaluateError(
        f"{what} checkpoint {path} does not exist; train one on simulated collection data "
        f"(grainctl collect, then grainctl train) or pass its path with {flag}"
    )


def _checkpoint(config: EvaluateConfig, method: str) -> tuple[str, Path]:
    """The model a learned method takes (:data:`grainctl.policy.METHOD_MODEL`) and its path."""

    what = METHOD_MODEL[method]
    paths = {"image": config.checkpoint, "vector": config.vector_checkpoint}
    return what, paths.get(what, config.plan_checkpoint)


def _provenance(
    settings: Settings, config: EvaluateConfig, kind: str, method: str
) -> dict[str, str | None]:
    """What runs a trial of ``method``: its model's checkpoint, the settings, the code."""

    checkpoint = _checkpoint(config, method)[1] if method in METHOD_MODEL else None
    return trial_provenance(settings, checkpoint=checkpoint)


def check_checkpoints(config: EvaluateConfig) -> None:
    """:class:`EvaluateError` naming a checkpoint the methods need that is missing."""
    for m in config.methods:
        if m in ("baseline", *EVAL_ONLY_METHODS):
            continue
        what, path = _checkpoint(config, m)
        if not Path(path).is_file():
            raise _missing(path, what)


def build_policies(
    config: EvaluateConfig, calib: Calibration, precision: str = "auto", rig: Rig | None = None
) -> dict[str, Policy]:
    """One policy per method; the learned ones share a predictor per checkpoint, its
    model in ``precision`` (:func:`grainctl.model.precision.inference_path`); the oracle
    digs in copies of ``rig``'s simulated world."""

    preds: dict[Path, Any] = {}  # by checkpoint
    out: dict[str, Policy] = {}
    for m in config.methods:
        if m == "baseline":
            out[m] = make_policy(m)
            continue
        if m == "oracle":
            out[m] = oracle_for(rig, calib)
            continue
        what, path = _checkpoint(config, m)
        if path not in preds:
            preds[path] = _predictor(path, calib, what, precision)
        try:
            out[m] = make_policy(
                m,
                preds[path],
                plan=PlanConfig(depth=config.plan_depth),
                plan_median=config.plan_samples == "median",
            )
        except ValueError as err:
            raise EvaluateError(f"{m}: {err}") from None
    return out


async def evaluate(
    settings: Settings,
    config: EvaluateConfig,
    out: Path,
    *,
    progress: EvalProgress | None = None,
    on_trial: Callable[[TrialOutcome], None] | None = None,
) -> EvaluateResult:
    """Run the evaluation on the simulated rig: trials into the store ``out/store``, a
    trajectory plot per trial into ``out/plots`` (``config.plots``); the oracle's checks
    of drawn placements (``config.feasible``) into ``out/feasibility``."""

    if not settings.rig.on_simulator:
        raise EvaluateError("evaluate runs on the simulated rig (rig.backend = 'sim')")
    check_checkpoints(config)  # before anything opens: a missing model is named at once
    if any(m not in ("baseline", *EVAL_ONLY_METHODS) for m in config.methods):
        # torch's import holds the GIL for seconds: done in a worker thread while the legs
        # are armed, it would starve the loop that feeds their watchdog
        import grainctl.policy.predictor  # noqa: F401
    result = EvaluateResult(config)
    store_dir = out / "store"
    t0 = time.monotonic()
    with TrialStore(store_dir) as store:
        store.provenance_of = functools.partial(_provenance, settings, config)
        async with Feasibility(settings, out / "feasibility") as feasible:
            for task in config.tasks:
                if task in config.feasible:
                    await feasible.open(task)
                await _evaluate_task(
                    settings, config, task, store, feasible, result, out, progress, on_trial
                )
            result.feasibility = {
                t: {"checked": feasible.checked[t], "rejected": feasible.rejected[t]}
                for t in feasible.checked
            }
    result.wall_s = time.monotonic() - t0
    return result


async def _evaluate_task(
    settings: Settings,
    config: EvaluateConfig,
    task: str,
    store: TrialStore,
    feasible: Feasibility,
    result: EvaluateResult,
    out: Path,
    progress: EvalProgress | None,
    on_trial: Callable[[TrialOutcome], None] | None,
) -> None:

    store_dir = out / "store"
    s = sim_settings(settings, DIRECT_SPEEDUP if config.fast else config.speedup)
    if not config.fast:
        # The full-stack evaluation keeps the emulators in this interpreter: the oracle
        # reads the world itself and the runner waits on the simulator's clock (which
        # stands still while an avalanche is computed), neither of which crosses to a
        # simulator process yet. Its devices are still reached over their wire protocols.
        s = s.model_copy(update={"rig": s.rig.model_copy(update={"backend": "sim-in-process"})})
    if SPECS[task].quadruped:
        s = quadruped_settings(s)
    if progress is not None:
        progress.start_task(task)
    todo = schedule(config, task)
    i = 0
    while i < len(todo):
        faults = FaultLatch()
        async with (DirectRig if config.fast else Rig)(s, on_fault=faults) as rig:
            calib = await calibrate_on_rig(rig)
            policies = await asyncio.to_thread(
                build_policies, config, calib, settings.rig.model_dtype, rig
            )
            # Every trial starts with the gantry home: where the one before ended does
            # not enter the next trial (its first frame, the tracks' order), so a trial
            # depends only on its seed and its own commands.
            options = RunnerOptions(start_home=True)
            runner = TrialRunner(
                rig, store, calib, policies[config.methods[0]], options=options, faults=faults
            )
            while i < len(todo):
                method, trial_seed = todo[i]
                runner.policy = policies[method]
                req = EvalRequest(
                    task=task, method=method, seed=trial_seed, max_steps=config.max_steps
                )
                if task in config.feasible:
                    req = await feasible.request(req)
                try:
                    res = await runner.run(req)
                except DeviceFault as fault:  # latched between trials: none recorded
                    result.idle_faults.append(f"{type(fault).__name__}: {fault}")
                    if len(result.idle_faults) + len(result.faulted) > config.max_faults:
                        raise EvaluateError(
                            f"the simulated rig latched a fault between trials: {fault}"
                        ) from fault
                    logger.warning("fault between trials (%s); opening the rig again", fault)
                    break
                if res.status == "fault":
                    result.faulted.append(res)
                    if len(result.faulted) + len(result.idle_faults) > config.max_faults:
                        raise EvaluateError(
                            f"trial {res.trial_id} ({task}, {method}) ended in a fault: "
                            f"{res.reason}; {len(result.faulted)} faults in this "
                            f"evaluation, more than {config.max_faults}. The trials so "
                            f"far are in {store_dir}."
                        )
                    logger.warning(
                        "trial %d (%s, %s) ended in a fault (%s); the simulated rig is "
                        "opened again and the trial runs again",
                        res.trial_id,
                        task,
                        method,
                        res.reason,
                    )
                    break
                if res.status != "completed":
                    raise EvaluateError(
                        f"trial {res.trial_id} ({task}, {method}) ended {res.status}: "
                        f"{res.reason}. The trials so far are in {store_dir}."
                    )
                result.outcomes.append(res)
                result.sim_s += res.sim_s or 0.0
                if config.plots:
                    await asyncio.to_thread(plot_trial, store, res, runner, out / "plots")
                if on_trial is not None:
                    on_trial(res)
                if progress is not None:
                    progress.trial_done(method, bool(res.success))
                i += 1


def write_report(result: EvaluateResult, out: Path) -> dict[str, Any]:
    """``report.md`` and ``report.json`` in ``out``; returns the JSON document."""
    summary = result.summary()
    doc = {
        "summary": summary,
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(result.config).items()},
        "wall_s": result.wall_s,
        "sim_s": result.sim_s,
        "sim_speedup": result.sim_s / result.wall_s if result.wall_s > 0 else None,
        "faults_between_trials": result.idle_faults,
        # per task whose draws the oracle checks: draws tried and rejected
        "feasibility": result.feasibility,
        "faulted_trials": [
            {"trial_id": o.trial_id, "task": o.task, "method": o.method, "reason": o.reason}
            for o in result.faulted
        ],
        "trials": [
            {
                "trial_id": o.trial_id,
                "task": o.task,
                "method": o.method,
                "status": o.status,
                "success": o.success,
                "steps": o.steps,
                "stop": o.stop,
                "targets": o.targets,
                "final_cm": o.final_cm,
                "final_distances_cm": o.final_distances_cm,
                "true_final_distances_cm": o.true_final_distances_cm,
                "mae_pred_cm": o.mae_pred_cm,
                "mae_final_cm": o.mae_final_cm,
                "wall_s": o.wall_s,
                "sim_s": o.sim_s,
            }
            for o in result.outcomes
        ],
    }
    out.mkdir(parents=True, exist_ok=True)

    (out / "report.json").write_text(json.dumps(jsonable(doc), indent=2) + "\n")
    cfg = result.config
    rig = "the world excavated directly (--fast)" if cfg.fast else f"speedup {cfg.speedup:g}"
    md = [
        "# Manipulation on the simulated rig",
        "",
        f"{cfg.trials} trials per method and task, seed {cfg.seed}, {rig}, at most "
        f"{cfg.max_steps} excavations.",
        "",
        markdown_table(summary, cfg.methods),
        "",
    ]
    for task, f in result.feasibility.items():
        md.append(
            f"{task}: the oracle completed {f['checked'] - f['rejected']} of {f['checked']} "
            f"drawn placements; the {f['rejected']} others were drawn again."
        )
    md += trials_table(result.outcomes, plots=cfg.plots)
    (out / "report.md").write_text("\n".join(md))
    return doc


def trials_table(outcomes: list[TrialOutcome], *, plots: bool) -> list[str]:
    """``report.md``'s lines on each trial: its outcome and its trajectory plot."""
    if not outcomes:
        return []
    lines = [
        "",
        "## Trials",
        "",
        "| trial | task | method | outcome | excavations | final distance cm | plot |",
        "|---|---|---|---|---|---|---|",
    ]
    for o in outcomes:
        verdict = {True: "success", False: "failure", None: o.status}[o.success]
        dists = ", ".join("--" if d is None else f"{d:.1f}" for d in o.final_distances_cm)
        plot = f"[plot](plots/{plot_name(o)})" if plots else ""
        lines.append(
            f"| {o.trial_id} | {o.task} | {o.method} | {verdict} | {o.steps} | {dists} | {plot} |"
        )
    return [*lines, ""]


def plot_name(outcome: TrialOutcome) -> str:
    """The file name of a trial's trajectory plot in ``plots/``."""
    return f"{outcome.task}-{outcome.trial_id:05d}-{outcome.method}.png"


def plot_trial(store: TrialStore, outcome: TrialOutcome, runner: TrialRunner, out: Path) -> Path:
    steps = store.steps(outcome.trial_id)
    cands = [(c.index, c.at_cm[0], c.at_cm[1]) for c in runner.candidates]
    png = trajectory_png(steps, outcome, cands, runner.workspace.regions, runner.options.success_cm)
    out.mkdir(parents=True, exist_ok=True)
    path = out / plot_name(outcome)
    path.write_bytes(png)
    return path
