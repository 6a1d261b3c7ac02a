"""The model's subcommands: ``model-info``, ``train``, ``eval-model``.

``register(subparsers)`` adds them to the ``grainctl`` parser; ``python -m
grainctl.model.cli`` runs them on their own (e.g. under ``torchrun``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from grainctl.errors import GrainctlError
from grainctl.model.precision import PRECISIONS

logger = logging.getLogger(__name__)


def _cmd_model_info(args: argparse.Namespace) -> int:
    from grainctl.model import (
        build_model,
        config_to_dict,
        count_parameters,
        preset,
        train_defaults,
        with_formulation,
    )
    from grainctl.model.precision import inference_path

    cfg = with_formulation(preset(args.preset), args.target, args.action_input)
    model = build_model(cfg)
    n = int(train_defaults(args.preset).get("ensemble", 1))
    info: dict[str, Any] = {
        "preset": args.preset,
        "parameters": count_parameters(model),
        "config": config_to_dict(cfg),
        # How many of these `grainctl train` averages by default, and their parameters.
        "ensemble": n,
        "ensemble_parameters": n * count_parameters(model),
        # the number format decisions take on this machine, and why
        "inference": inference_path(args.precision).to_json(),
    }
    print(json.dumps(info, indent=None if args.json else 2, sort_keys=True))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from grainctl.model.train import train
    from grainctl.model.train_config import TrainConfig

    try:
        cfg = TrainConfig.for_preset(
            args.preset,
            target=args.target or "",
            action_input=args.action_input or "",
            data=tuple(str(p) for p in args.data),
            out=str(args.out),
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            weight_decay=args.weight_decay,
            schedule=args.schedule,
            seed=args.seed,
            split_seed=args.split_seed,
            all_trials=args.all_trials,
            precision=args.precision,
            device=args.device,
            threads=args.threads,
            time_limit_min=args.time_limit_min,
            resume=args.resume,
            init_from=str(args.init_from or ""),
            progress=not args.no_progress,
            cm_per_unit=args.cm_per_unit,
            labels=args.labels,
            ensemble=args.ensemble,
            shift_px=args.shift_px,
            keep=args.keep,
            level_scale=args.level_scale,
        )
    except ValueError as err:
        raise GrainctlError(f"train: {err}") from None
    result = train(cfg)
    if result:
        summary = {k: v for k, v in result.items() if k not in ("history", "split")}
        print(json.dumps(summary, indent=None if args.json else 2, sort_keys=True))
    return 0


def _cmd_eval_model(args: argparse.Namespace) -> int:
    from grainctl.data import load_dataset
    from grainctl.model.checkpoint import load_model
    from grainctl.model.evaluate import evaluate, plot_predictions
    from grainctl.model.precision import inference_path

    model, ckpt = load_model(args.checkpoint)
    pre = ckpt.preprocessing
    data = load_dataset(args.data, cm_per_unit=pre.cm_per_unit, image_size=pre.image_size)
    ds = data.dataset
    if args.split != "all":
        split = ckpt.metrics.get("split") or {}
        trials = split.get(args.split)
        if not trials:
            raise GrainctlError(f"{args.checkpoint}: records no {args.split!r} trials")
        ds = ds.subset(trials)
        if len(ds) == 0:
            raise GrainctlError(f"{args.data}: none of the checkpoint's {args.split} trials")
    median = ckpt.metrics.get("train_median_displacement_cm")
    path = inference_path(args.precision)
    result: dict[str, Any] = evaluate(
        model,
        ds,
        tuple(median) if median else None,
        batch_size=args.batch_size,
        bf16=path.name == "bf16",
        spread=not args.no_action_spread,
    )
    result["inference"] = path.to_json()
    result["checkpoint"] = str(args.checkpoint)
    cfg = ckpt.config
    result["model"] = {
        "preset": ckpt.preset,
        "arch": cfg.arch,
        "members": getattr(cfg, "size", 1),
        "target": cfg.target,
        "action_input": cfg.action_input,
        "cm_per_unit": pre.cm_per_unit,
        "label_to_view": list(pre.label_to_view),
        "labels": ckpt.provenance.get("labels", "release"),
        "trained_on": ckpt.provenance.get("source", ""),
        "fingerprint": ckpt.provenance.get("fingerprint", ""),
        "n_samples": ckpt.provenance.get("n_samples"),
    }
    if ckpt.provenance.get("fingerprint") and ckpt.provenance.get(
        "fingerprint"
    ) != data.provenance.get("fingerprint"):
        result["model"]["note"] = "trained on other data than --data"
    result["data"] = [str(p) for p in args.data]
    result["split"] = args.split
    if args.plot:
        result["plot"] = str(plot_predictions(model, ds, pre, args.plot))
    print(json.dumps(result, indent=None if args.json else 2, sort_keys=True))
    return 0


def _factors(text: str) -> tuple[float, float]:
    """``"SX,SY"`` -> two floats."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers SX,SY, not {text!r}") from None


def _add_formulation(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="small", help="model preset (default: small)")
    p.add_argument(
        "--target",
        choices=("absolute", "displacement"),
        default=None,
        help="override the preset's formulation",
    )
    p.add_argument(
        "--action-input",
        choices=("image", "vector"),
        default=None,
        help="override how the action enters the model",
    )


def register(subparsers: Any) -> None:
    """Add ``model-info``, ``train`` and ``eval-model`` to a ``grainctl`` subparsers object."""
    p = subparsers.add_parser("model-info", help="describe a model preset (parameters, config)")
    _add_formulation(p)
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="the number format to report the path of (as rig.model_dtype)",
    )
    p.add_argument("--json", action="store_true", help="compact single-line JSON")
    p.set_defaults(func=_cmd_model_info)

    p = subparsers.add_parser("train", help="train a dynamics model (DDP under torchrun)")
    _add_formulation(p)
    p.add_argument("--data", type=Path, nargs="+", required=True, help="dataset folder(s)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("models/model.pt"),
        help="best checkpoint path (the resumable one is <out>.last.pt)",
    )
    p.add_argument("--epochs", type=int, default=None, help="default: the preset's (30)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    p.add_argument("--lr", type=float, default=None, help="default: the preset's (paper: 5e-6)")
    p.add_argument(
        "--weight-decay", type=float, default=None, help="default: the preset's (paper: 1e-3)"
    )
    p.add_argument("--schedule", choices=("constant", "onecycle"), default=None)
    p.add_argument(
        "--shift-px",
        type=int,
        default=None,
        help="augment: shift training samples across the slope by up to this many model "
        "pixels (default: the preset's, 0)",
    )
    p.add_argument(
        "--keep",
        choices=("best", "last"),
        default=None,
        help="the epoch kept: best on the validation trials or the last (default: the "
        "preset's, best)",
    )
    p.add_argument("--seed", type=int, default=0, help="initialisation and shuffling seed")
    p.add_argument(
        "--ensemble",
        type=int,
        default=None,
        help="train this many models (seeds seed, seed + 1, ...) and average them "
        "(default: the preset's; small: 3)",
    )
    p.add_argument("--split-seed", type=int, default=0, help="seed of the 70/15/15 trial split")
    p.add_argument(
        "--all-trials", action="store_true", help="train on every trial (no validation/test split)"
    )
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="auto: bf16 autocast where the processor has it natively, else fp32",
    )
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument(
        "--time-limit-min",
        type=float,
        default=0.0,
        help="stop after the epoch that passes this many minutes",
    )
    p.add_argument("--resume", action="store_true", help="continue from <out>.last.pt")
    p.add_argument(
        "--init-from",
        type=Path,
        default=None,
        help="start from this checkpoint's weights (fine-tuning, e.g. sim -> real)",
    )
    p.add_argument(
        "--cm-per-unit", type=float, default=40.0, help="cm per normalized label unit (release: 40)"
    )
    p.add_argument(
        "--labels",
        choices=("release", "view"),
        default="release",
        help="frame of the positions: 'release' (the release's colour-camera labels) or "
        "'view' (positions in the depth view: data exported by grainctl collect)",
    )
    p.add_argument(
        "--level-scale",
        type=_factors,
        default=None,
        metavar="SX,SY",
        help="a quantile model's interval factors, set as given (default: fitted on the "
        "validation trials for 80 %% coverage; for --all-trials, those of split runs)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress output")
    p.add_argument("--json", action="store_true", help="compact single-line JSON")
    p.set_defaults(func=_cmd_train)

    p = subparsers.add_parser("eval-model", help="error of a checkpoint on a dataset")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", type=Path, nargs="+", required=True, help="dataset folder(s)")
    p.add_argument(
        "--split",
        choices=("all", "train", "val", "test"),
        default="all",
        help="only the checkpoint's trials of this split (default: every pair)",
    )
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="fp32",
        help="number format of the evaluation (default fp32, the reference; auto: bf16 "
        "where the processor has it natively, as decisions run)",
    )
    p.add_argument("--plot", type=Path, default=None, help="write predictions vs truth (PNG)")
    p.add_argument(
        "--no-action-spread",
        action="store_true",
        help="skip action_spread_cm (a prediction for every action of every observation)",
    )
    p.add_argument("--json", action="store_true", help="compact single-line JSON")
    p.set_defaults(func=_cmd_eval_model)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="grainctl-model", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args))
    except GrainctlError as err:
        print(f"grainctl: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
