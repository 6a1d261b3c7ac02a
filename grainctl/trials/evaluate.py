"""``grainctl evaluate``: the paper's manipulation table, reproduced on the simulated rig.

For each task the simulated rig is opened once (speedup :data:`SIM_SPEEDUP` by
default) and calibrated on the empty slope; then ``trials`` trials per method run in
an order drawn from the seed (a list holding every method ``trials`` times, shuffled,
as the paper draws the method per trial), each with its own placement drawn from its
trial seed (:mod:`grainctl.trials.tasks`). Every trial goes to the trial store in
``out/store``; the report (:mod:`grainctl.trials.report`) goes to ``out/report.md``
and ``out/report.json`` and one trajectory plot per trial to ``out/plots/``. Each
trial starts with the gantry home (``RunnerOptions.start_home``), so that it does not
depend on where the one before it ended.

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
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from drivers.faults import DeviceFault
from grainctl.errors import EvaluateError
from grainctl.policy import METHOD_MODEL, make_policy
from grainctl.policy.methods import METHODS, SHIPPED_FOR
from grainctl.policy.plan import PlanConfig
from grainctl.progress import ProgressBar, bar
from grainctl.provenance import trial_provenance
from grainctl.requests import TrialRequest
from grainctl.resources import SHIPPED_MODELS
from grainctl.rig import DIRECT_SPEEDUP, DirectRig, Rig
from grainctl.stepping import FaultLatch
from grainctl.store import TrialStore
from grainctl.trials.calibrate import calibrate_on_rig
from grainctl.trials.feasible import Feasibility
from grainctl.trials.oracle import oracle_for
from grainctl.trials.profiles import SIM_SPEEDUP, quadruped_settings, sim_settings
from grainctl.trials.report import plot_trial, summarize
from grainctl.trials.runner import RunnerOptions, TrialRunner
from grainctl.trials.tasks import SPECS, TASKS

if TYPE_CHECKING:
    from grainctl.config import Settings
    from grainctl.perception import Calibration
    from grainctl.policy.base import Policy
    from grainctl.rig import Rig
    from grainctl.store import TrialStore
    from grainctl.trials.outcome import TrialOutcome

logger = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = SHIPPED_MODELS[SHIPPED_FOR["sim"]["image"]]
DEFAULT_PLAN_CHECKPOINT = SHIPPED_MODELS[SHIPPED_FOR["sim"]["plan"]]
DEFAULT_VECTOR_CHECKPOINT = SHIPPED_MODELS[SHIPPED_FOR["sim"]["vector"]]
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
