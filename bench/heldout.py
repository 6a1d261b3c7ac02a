"""Held-out error of a model preset on trials it never saw, split by trial.

``grainctl bench heldout --json [--data DIR] [--preset NAME] [--seeds 0,1,2] [--epochs N]``
(or ``python -m bench.heldout``) prints one object. For each split seed the trials are
split 70/15/15 (:func:`grainctl.data.samples.split_by_trial`); the model trains on the
train trials, the epoch with the lowest error on the validation trials is kept, and it
is evaluated on the test trials:

- ``per_seed``: for each split seed ``mae_cm`` (per-axis mean absolute error),
  ``no_motion_mae_cm`` (the obstacle stays put), ``ratio`` (``mae_cm /
  no_motion_mae_cm``), ``median_motion_ratio`` (stays put plus the training trials'
  median displacement), Euclidean errors, the same ratio on the validation trials
  (``val_ratio``, what choices between variants are made on) and the best epochs
  (1-based); ``top5_moves_share_of_no_motion`` and ``top5_moves_share_of_error``: the
  share of the no-motion and the model's error on the 5 % of test pairs that moved
  most, and ``ratio_without_top5_moves`` the ratio on the others;
- ``mean``: the mean over split seeds of each of those;
- for ensembles (``--ensemble N``, or an ensemble preset: N models per split,
  initialisation seeds 0..N-1, predictions averaged), ``member_ratio`` and
  ``member_val_ratio``: the single models' mean, for comparison.

Progress goes to stderr, one line per trained model. Checkpoints go to a temporary
folder unless ``--out-dir`` keeps them.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from grainctl.data import load_dataset
from grainctl.model.train import train
from grainctl.model.train_config import LABEL_FRAMES, TrainConfig

ROOT = Path(__file__).resolve().parents[1]
RELEASE = ROOT.parent / "shared" / "data" / "grain-release"
# Reported per seed and averaged.
KEYS = (
    "mae_cm",
    "no_motion_mae_cm",
    "ratio",
    "median_motion_mae_cm",
    "median_motion_ratio",
    "euclid_cm",
    "no_motion_euclid_cm",
    "val_mae_cm",
    "val_no_motion_mae_cm",
    "val_ratio",
)
# From the test metrics: how much the 5 % of pairs that moved most weigh.
TAIL = ("top5_moves_share_of_no_motion", "top5_moves_share_of_error", "ratio_without_top5_moves")
# Of quantile models: the test trials' 80 % interval coverage and CRPS, the validation's
# coverage (after the levels were scaled to cover 80 % of it: level_scale, x and y).
LEVELS = ("coverage_80", "crps_cm", "val_coverage_80")


def _log(text: str) -> None:
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _row(split_seed: int, result: dict[str, Any]) -> dict[str, Any]:
    """One split's line of the report from :func:`train`'s result."""
    test, val = result["test"], result["val"]
    still = test["no_motion_mae_cm"]
    row: dict[str, Any] = {
        "split_seed": split_seed,
        "n_trials": {k: len(v) for k, v in result["split"].items()},
        "n_test_pairs": test["n_pairs"],
        "mae_cm": test["mae_cm"],
        "no_motion_mae_cm": still,
        "ratio": test["mae_cm"] / still,
        "median_motion_mae_cm": test["median_motion_mae_cm"],
        "median_motion_ratio": test["median_motion_mae_cm"] / still,
        "euclid_cm": test["euclid_cm"],
        "no_motion_euclid_cm": test["no_motion_euclid_cm"],
        **{k: test.get(k, math.nan) for k in TAIL},
        "val_mae_cm": val["mae_cm"],
        "val_no_motion_mae_cm": val["no_motion_mae_cm"],
        "val_ratio": val["mae_cm"] / val["no_motion_mae_cm"],
        # 1-based
        "best_epochs": [e + 1 for e in result.get("best_epochs", [result.get("best_epoch", -1)])],
        "epochs_run": result["epochs_run"],
        "wall_s": result["wall_s"],
    }
    if "coverage_80" in test:
        row["coverage_80"] = test["coverage_80"]
        row["crps_cm"] = test["crps_cm"]
        row["val_coverage_80"] = val.get("coverage_80", math.nan)
        row["level_scale"] = result.get("level_scale")
    members = result.get("members")
    if members:
        row["ensemble"] = len(members)
        row["member_ratio"] = _mean([m["test"] for m in members], "ratio_to_no_motion")
        row["member_val_ratio"] = _mean([m["val"] for m in members], "ratio_to_no_motion")
        row["members"] = [
            {
                "seed": m["seed"],
                "best_epoch": m["best_epoch"] + 1,
                "ratio": m["test"]["ratio_to_no_motion"],
                "val_ratio": m["val"]["ratio_to_no_motion"],
            }
            for m in members
        ]
    return row


def _mean(rows: Sequence[dict[str, Any]], key: str) -> float:
    return float(statistics.fmean(r[key] for r in rows))


def run(
    quick: bool = False,
    data: Sequence[str] = (),
    preset: str = "small",
    target: str = "",
    action_input: str = "",
    seeds: Sequence[int] = (0, 1, 2),
    epochs: int | None = None,
    ensemble: int = 0,
    labels: str = "release",
    cm_per_unit: float = 40.0,
    threads: int = 0,
    time_limit_min: float = 0.0,
    lr: float | None = None,
    weight_decay: float | None = None,
    batch_size: int | None = None,
    shift_px: int | None = None,
    keep: str | None = None,
    init_from: str = "",
    out_dir: str = "",
) -> dict[str, Any]:
    """Train and evaluate per split seed (``quick``: 2 epochs, the first seed only)."""
    t_start = time.monotonic()
    data = tuple(data) or (str(RELEASE),)
    if quick:
        epochs, seeds = 2, tuple(seeds)[:1]
    if ensemble < 0:
        raise ValueError("ensemble must be >= 0")
    loaded = load_dataset(data, cm_per_unit=cm_per_unit)
    ds = loaded.dataset
    tmp = tempfile.TemporaryDirectory(prefix="heldout-") if not out_dir else None
    folder = Path(out_dir) if out_dir else Path(tmp.name)  # type: ignore[union-attr]
    folder.mkdir(parents=True, exist_ok=True)
    per_seed: list[dict[str, Any]] = []
    try:
        for s in seeds:
            cfg = TrainConfig.for_preset(
                preset,
                target=target,
                action_input=action_input,
                data=data,
                out=str(folder / f"{preset}-split{s}.pt"),
                epochs=epochs,
                lr=lr,
                weight_decay=weight_decay,
                batch_size=batch_size,
                shift_px=shift_px,
                keep=keep,
                split_seed=s,
                threads=threads,
                time_limit_min=time_limit_min,
                init_from=init_from,
                progress=False,
                cm_per_unit=cm_per_unit,
                labels=labels,
                ensemble=ensemble or None,
                action_spread=False,
            )
            result = train(cfg, ds, loaded.provenance, loaded.preprocessing)
            row = _row(s, result)
            per_seed.append(row)
            _log(
                f"split {s}: mae {row['mae_cm']:.3f} cm, no motion {row['no_motion_mae_cm']:.3f} "
                f"cm, ratio {row['ratio']:.3f} (median motion {row['median_motion_ratio']:.3f}, "
                f"val {row['val_ratio']:.3f}; best epochs {row['best_epochs']}, "
                f"{row['wall_s']:.0f} s, {time.monotonic() - t_start:.0f} s in all)"
            )
    finally:
        if tmp is not None:
            tmp.cleanup()
    n_models = per_seed[0].get("ensemble", 1)
    keys = KEYS + TAIL + (("member_ratio", "member_val_ratio") if n_models > 1 else ())
    keys += tuple(k for k in LEVELS if k in per_seed[0])
    mean = {k: _mean(per_seed, k) for k in keys}
    return {
        "data": list(data),
        "preset": preset,
        "target": target or "preset",
        "action_input": action_input or "preset",
        "labels": labels,
        "seeds": list(seeds),
        "epochs": epochs,
        "ensemble": n_models,
        "n_samples": len(ds),
        "n_trials": len(ds.trial_names()),
        "per_seed": per_seed,
        "mean": mean,
        "checkpoints": str(folder) if out_dir else None,
        "wall_s": time.monotonic() - t_start,
    }


def _seeds(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError("seeds must be integers separated by commas") from None
    if not out:
        raise argparse.ArgumentTypeError("give at least one seed")
    return out


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="grainctl bench heldout", description=__doc__.split("\n", 1)[0]
    )
    p.add_argument("--data", nargs="+", default=[], help="dataset folder(s) (default: release)")
    p.add_argument("--preset", default="small")
    p.add_argument("--target", choices=("absolute", "displacement"), default="")
    p.add_argument("--action-input", choices=("image", "vector"), default="")
    p.add_argument("--seeds", type=_seeds, default=(0, 1, 2), help="split seeds, e.g. 0,1,2")
    p.add_argument("--epochs", type=int, default=None, help="default: the preset's")
    p.add_argument(
        "--ensemble", type=int, default=0, help="models averaged per split (0: the preset's)"
    )
    p.add_argument("--labels", choices=LABEL_FRAMES, default="release")
    p.add_argument("--cm-per-unit", type=float, default=40.0)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--time-limit-min", type=float, default=0.0, help="per model")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--weight-decay", type=float, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--shift-px", type=int, default=None, help="augmentation (see train)")
    p.add_argument("--keep", choices=("best", "last"), default=None, help="epoch kept (see train)")
    p.add_argument("--init-from", default="", help="start every model from this checkpoint")
    p.add_argument("--out-dir", default="", help="keep the checkpoints here")
    p.add_argument("--quick", action="store_true", help="2 epochs, first seed only")
    p.add_argument("--json", action="store_true", help="compact single-line JSON")
    return p


def parse_options(argv: Sequence[str]) -> dict[str, Any]:
    """``grainctl bench heldout`` options -> keyword arguments of :func:`run`."""
    args = vars(parser().parse_args(list(argv)))
    args.pop("quick")
    args.pop("json")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    result = run(quick=args.quick, **parse_options(argv))
    print(json.dumps(result, indent=None if args.json else 2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
