"""How good a distribution ``grain-plan`` plans with: the CRPS of a model's samples on the
test trials of the split runs ``grainctl bench heldout --out-dir DIR`` kept.

``grain-plan`` takes every ensemble member's quantile levels as its samples (a point
model: each member's prediction, one sample each), weighted by the levels' cells of the
probability axis (:func:`grainctl.model.common.level_weights`) over the members
(:meth:`grainctl.policy.predictor.ModelPredictor.predict_samples`). Per axis the score of
a weighted sample set ``x_i`` (weights ``w_i``) against the truth ``y`` is the CRPS of
that discrete distribution, ``sum_i w_i |x_i - y| - 1/2 sum_ij w_i w_j |x_i - x_j|``
(cm); the mean over both axes and the test pairs, per split seed, is printed as JSON::

    PYTHONPATH=. .venv/bin/python scripts/plan_samples_crps.py DIR [DIR ...] \\
        [--data ../shared/data/grain-release]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np

from grainctl.data import load_dataset
from grainctl.data.samples import DynamicsDataset
from grainctl.model.checkpoint import load_model
from grainctl.model.common import level_weights
from grainctl.model.evaluate import predict


def crps(samples: np.ndarray, weights: np.ndarray, truth: np.ndarray) -> float:
    """Mean CRPS (cm) of ``samples (N, S)`` weighted by ``weights (S,)`` against ``truth (N,)``."""
    near = (np.abs(samples - truth[:, None]) * weights).sum(1)  # (N,)
    pair = np.abs(samples[:, :, None] - samples[:, None, :])  # (N, S, S)
    spread = (pair * weights[None, :, None] * weights[None, None, :]).sum((1, 2))  # (N,)
    return float((near - 0.5 * spread).mean())


def score(checkpoint: Path, dataset: DynamicsDataset) -> dict[str, float | int | str]:
    model, ckpt = load_model(checkpoint)
    test = dataset.subset(ckpt.metrics["split"]["test"])
    truth = test.target_cm.numpy()  # (N, 2)
    members = list(getattr(model, "members", [model]))
    samples, weights = [], []
    for m in members:
        levels = tuple(getattr(m, "levels", (0.5,)))
        samples.append(predict(m, test, levels=True))  # (N, L, 2)
        weights.append(level_weights(levels) if len(levels) > 1 else np.ones(1))
    s = np.concatenate(samples, axis=1)  # (N, S, 2)
    w = np.concatenate(weights) / len(members)  # (S,)
    value = statistics.fmean(crps(s[:, :, k], w, truth[:, k]) for k in (0, 1))
    return {"checkpoint": checkpoint.name, "n_test_pairs": len(test), "samples_crps_cm": value}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", type=Path, nargs="+", help="bench heldout --out-dir folders")
    parser.add_argument("--data", default="../shared/data/grain-release")
    args = parser.parse_args()
    dataset = load_dataset([args.data]).dataset  # read once: every split's trials are in it
    out = {}
    for folder in args.dirs:
        rows = [score(p, dataset) for p in sorted(folder.glob("*-split*.pt"))]
        if not rows:
            raise SystemExit(f"{folder}: no *-split*.pt checkpoints")
        mean = statistics.fmean(float(r["samples_crps_cm"]) for r in rows)
        out[str(folder)] = {"per_seed": rows, "mean_samples_crps_cm": mean}
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
