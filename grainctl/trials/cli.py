"""``grainctl evaluate``: the manipulation table on the simulated rig (see
:mod:`grainctl.trials.evaluate`)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from pathlib import Path
from typing import Any

from grainctl.trials.evaluate import EVAL_ONLY_METHODS
from grainctl.trials.tasks import TASKS

ALL_METHODS = ("grain", "vector", "baseline", "grain-plus", "grain-plan")
# what --method accepts: also the evaluation's own ceiling
EVAL_METHODS = ALL_METHODS + EVAL_ONLY_METHODS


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
        EVAL_SIM_SPEEDUP,
        EvalProgress,
        EvaluateConfig,
        EvaluateError,
        evaluate,
        markdown_table,
        write_report,
    )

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
            speedup=EVAL_SIM_SPEEDUP if args.speedup is None else args.speedup,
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
    """Add ``evaluate`` to the ``grainctl`` parser."""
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
        default=",".join(ALL_METHODS),
        help=f"comma-separated methods of {', '.join(EVAL_METHODS)} (default: "
        f"{', '.join(ALL_METHODS)}; oracle plans with copies of the simulated world)",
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
