"""The trials' commands: ``grainctl evaluate`` (the manipulation table on the simulated
rig, :mod:`grainctl.trials.evaluate`), ``grainctl collect`` (the paper's data
collection, :mod:`grainctl.trials.collect`) and ``grainctl calibrate``."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys
import time
from collections.abc import Awaitable
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from grainctl.errors import CollectError
from grainctl.policy.methods import METHODS
from grainctl.progress import ProgressBar, bar, hms
from grainctl.trials.collect import PAPER_INTERVAL_S
from grainctl.trials.evaluate import EVAL_ONLY_METHODS
from grainctl.trials.profiles import SIM_SPEEDUP
from grainctl.trials.tasks import TASKS

if TYPE_CHECKING:
    from grainctl.config import Settings

# what --method accepts: also the evaluation's own ceiling
EVAL_METHODS = METHODS + EVAL_ONLY_METHODS


def _names(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if names == ("all",):
        return allowed
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"{what} must be a comma-separated list of {', '.join(allowed)} (or all), got {text!r}"
        )
    return names


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from grainctl.config import config_base, load_settings
    from grainctl.trials.evaluate import (
        DEFAULT_CHECKPOINT,
        DEFAULT_PLAN_CHECKPOINT,
        DEFAULT_VECTOR_CHECKPOINT,
        EvalProgress,
        EvaluateConfig,
        EvaluateError,
        evaluate,
    )
    from grainctl.trials.report import markdown_table, write_report

    settings = load_settings(args.config)
    base = config_base(args.config)
    try:
        config = EvaluateConfig(
            tasks=_names(args.task, TASKS, "--task"),
            methods=_names(args.method, EVAL_METHODS, "--method"),
            trials=args.trials,
            seed=args.seed,
            max_steps=args.max_steps,
            checkpoint=args.checkpoint or DEFAULT_CHECKPOINT,
            vector_checkpoint=args.vector_checkpoint or DEFAULT_VECTOR_CHECKPOINT,
            plan_checkpoint=args.plan_checkpoint or DEFAULT_PLAN_CHECKPOINT,
            plan_depth=args.plan_depth,
            plan_samples=args.plan_samples,
            speedup=SIM_SPEEDUP if args.speedup is None else args.speedup,
            plots=not args.no_plots,
            max_faults=args.max_faults,
            fast=args.fast,
            feasible=() if args.feasible == "none" else _names(args.feasible, TASKS, "--feasible"),
        )
    except (ValueError, argparse.ArgumentTypeError) as err:
        raise EvaluateError(f"evaluate: {err}") from None
    out = Path(args.out) if args.out is not None else settings.data_dir(base) / "evaluate"
    total = len(config.tasks) * len(config.methods) * config.trials
    progress = None if args.no_progress else EvalProgress(total, config.methods)
    if not getattr(args, "verbose", False):
        for name in ("grainctl.store", "drivers.odrive", "grainctl.trials", "grainctl.policy"):
            logging.getLogger(name).setLevel(logging.WARNING)
    try:
        result = asyncio.run(evaluate(settings, config, out, progress=progress))
    except KeyboardInterrupt:
        print(
            "grainctl: evaluation stopped; the trial under way was recorded aborted.",
            file=sys.stderr,
        )
        return 130
    finally:
        if progress is not None:
            progress.close()
    doc = write_report(result, out)
    if args.json:
        print(json.dumps(doc["summary"], sort_keys=True))
    else:
        print(markdown_table(doc["summary"], config.methods))
        print(f"\nreport: {out / 'report.md'}, plots: {out / 'plots'}")
    return 0


def register(subparsers: Any) -> None:
    """Add ``evaluate``, ``collect`` and ``calibrate`` to the ``grainctl`` parser."""
    p = subparsers.add_parser(
        "evaluate",
        help="run manipulation trials on the simulated rig and print the paper's table",
        description="Run N trials per method of each task on the simulated rig (the method "
        "drawn at random per trial), print the success rate, MAE of predictions and MAE of "
        "final positions as a markdown table, and write report.md, report.json and a "
        "trajectory plot per trial in --out.",
    )
    p.add_argument(
        "--config", type=Path, default=None, help="TOML config (default: the built-in defaults)"
    )
    p.add_argument(
        "--task", default="single", help=f"comma-separated tasks: {', '.join(TASKS)}, or all"
    )
    p.add_argument(
        "--method",
        default=",".join(METHODS),
        help=f"comma-separated methods of {', '.join(EVAL_METHODS)} (default: "
        f"{', '.join(METHODS)}; oracle plans with copies of the simulated world)",
    )
    p.add_argument("--trials", type=int, default=20, help="trials per method and task (20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the order and placements (0)")
    p.add_argument("--max-steps", type=int, default=20, help="excavations per trial, at most")
    p.add_argument("--checkpoint", type=Path, default=None, help="image-action model checkpoint")
    p.add_argument(
        "--vector-checkpoint", type=Path, default=None, help="vector-action model checkpoint"
    )
    p.add_argument(
        "--plan-checkpoint",
        type=Path,
        default=None,
        help="grain-plan's model (default: grainctl/models/grain-sim-quantile.pt)",
    )
    p.add_argument(
        "--plan-depth", type=int, default=2, choices=(1, 2), help="grain-plan's lookahead (2)"
    )
    p.add_argument(
        "--plan-samples",
        default="all",
        choices=("all", "median"),
        help="grain-plan's outcomes: all the model's samples, or its median alone (all)",
    )
    p.add_argument("--out", type=Path, default=None, help="folder (default: <data dir>/evaluate)")
    p.add_argument("--speedup", type=float, default=None, help="simulated time speedup (50)")
    p.add_argument(
        "--fast",
        action="store_true",
        help="excavate the simulated world directly (no device emulators): the same tasks, "
        "perception, models and policies, bit-reproducible per seed and much faster",
    )
    p.add_argument(
        "--feasible",
        default="quadruped",
        help="comma-separated tasks (or all, none) whose drawn placements the oracle tries "
        "first, drawing again those it cannot complete (default: quadruped)",
    )
    p.add_argument("--json", action="store_true", help="print {task: {method: {...}}} as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="no trajectory plots")
    p.add_argument(
        "--max-faults",
        type=int,
        default=20,
        help="trials ending in a device fault that are run again on a reopened rig (20)",
    )
    p.set_defaults(func=_cmd_evaluate)
    _register_collect(subparsers)


# --- progress ------------------------------------------------------------------------


class CollectProgress:
    """The collection's :class:`grainctl.trials.collect.Progress` on a
    :class:`grainctl.progress.ProgressBar`: excavations done of the plan's, the trial
    and step under way, the rate and the time left."""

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
        self.bar = ProgressBar(stream=stream, tty=tty, every_s=every_s)
        self.total = trials * steps
        self.trials = trials
        self.steps = steps
        self.width = width
        self.done = 0  # excavations recorded, skipped trials included
        self.done_here = 0  # recorded by this run
        self.trial = 0  # 1-based number of the trial running
        self.step = 0
        self._t0: float | None = None

    def skip(self, trials: int) -> None:
        """``trials`` of the plan were already completed."""
        self.done += trials * self.steps

    def trial_started(self, number: int) -> None:
        self.trial, self.step = number, 0
        if self._t0 is None:
            self._t0 = time.monotonic()
        self.bar.show(self.line())

    def step_done(self) -> None:
        self.done += 1
        self.done_here += 1
        self.step += 1
        self.bar.show(self.line())

    def rate(self) -> float | None:
        """Excavations per second since this run's first trial began."""
        if self._t0 is None or self.done_here == 0:
            return None
        return self.done_here / max(time.monotonic() - self._t0, 1e-9)

    def line(self) -> str:
        rate = self.rate()
        speed = f"{rate:.2f} steps/s" if rate else "-- steps/s"
        eta = f"ETA {hms((self.total - self.done) / rate)}" if rate else "ETA --"
        return (
            f"collect {bar(self.done, self.total, self.width)} {self.done}/{self.total} steps"
            f" | trial {self.trial}/{self.trials} step {self.step}/{self.steps} | {speed} | {eta}"
        )

    def close(self) -> None:
        self.bar.show(self.line())
        self.bar.close()


# --- collect and calibrate -------------------------------------------------------------


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in mm, got {text!r}") from None
    return (x, y)


def _load(args: argparse.Namespace) -> tuple[Settings, Path]:
    from grainctl.config import config_base, load_settings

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
    from grainctl.rig import DIRECT_SPEEDUP
    from grainctl.trials.collect import CollectOptions, collect
    from grainctl.trials.plan import PlanConfig
    from grainctl.trials.profiles import QUADRUPED_LEG_LOCATIONS, quadruped_settings, sim_settings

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
    progress = None if args.no_progress else CollectProgress(plan_config.trials, plan_config.steps)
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
    from grainctl.trials.calibrate import calibrate_rig
    from grainctl.trials.profiles import sim_settings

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


def _register_collect(subparsers: Any) -> None:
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
        help=f"simulated rig only: time speedup (default {SIM_SPEEDUP:g})",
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
