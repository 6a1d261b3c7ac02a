"""Experiment: ``bench heldout`` on a variant of a preset's CNN (not shipped code).

``--set FIELD=VALUE`` (repeatable) changes fields of the preset's CNN config (values
parsed as Python literals), registered as preset ``<preset>+variant`` with the preset's
training defaults; every other option is ``bench heldout``'s.

    PYTHONPATH=. python scripts/heldout_variant.py --set pos_channel=False -- \
        --preset small --seeds 0,1,2 --threads 1
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import sys

from bench import heldout
from grainctl import model as gm


def _train_uncleaned() -> None:
    """Load without the uphill-jump rejection; score val and test only on kept pairs."""
    import functools

    import torch

    import grainctl.data as gd
    from grainctl.model import train as gt

    def keys(ds: gd.DynamicsDataset) -> set[tuple[str, int]]:
        return set(zip(ds.trials, ds.steps, strict=True))

    clean = keys(gd.load_dataset(heldout.RELEASE).dataset)
    gd.ReleaseConfig = functools.partial(gd.ReleaseConfig, max_uphill_cm=0.0)  # type: ignore[misc]
    final = gt._final_metrics

    def kept(ds: gd.DynamicsDataset) -> gd.DynamicsDataset:
        idx = [i for i, k in enumerate(zip(ds.trials, ds.steps, strict=True)) if k in clean]
        out = gd.DynamicsDataset.__new__(gd.DynamicsDataset)
        out.grid, index = ds.grid, torch.tensor(idx, dtype=torch.long)
        out.trials = [ds.trials[i] for i in idx]
        out.steps = [ds.steps[i] for i in idx]
        for name in ("images", "actions", "action_xy", "pos_cm", "target_cm"):
            setattr(out, name, getattr(ds, name)[index])
        return out

    def scored(model, cfg, device, parts, median):  # type: ignore[no-untyped-def]
        parts = {k: (kept(v) if k in ("val", "test") else v) for k, v in parts.items()}
        return final(model, cfg, device, parts, median)

    gt._final_metrics = scored  # type: ignore[assignment]


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--set", action="append", default=[])
    p.add_argument(
        "--train-uncleaned",
        action="store_true",
        help="train on every pair, the release's uphill jumps included (max_uphill_cm 0), "
        "but score on the pairs the reader keeps",
    )
    p.add_argument(
        "--zero-channels", default="", help="input channels set to 0, e.g. 0,1,2 (the change image)"
    )
    args, rest = p.parse_known_args()
    rest = [a for a in rest if a != "--"]
    opts = heldout.parse_options(rest)
    base = opts["preset"]
    changes = {}
    for item in args.set:
        k, v = item.split("=", 1)
        changes[k] = ast.literal_eval(v)
    name = f"{base}+variant"
    gm.PRESETS[name] = dataclasses.replace(gm.PRESETS[base], **changes)
    gm.TRAIN_OVERRIDES[name] = dict(gm.TRAIN_OVERRIDES.get(base, {}))
    opts["preset"] = name
    if args.zero_channels:
        chans = [int(c) for c in args.zero_channels.split(",")]
        load = heldout.load_dataset

        def zeroed(*a: object, **k: object) -> object:
            data = load(*a, **k)  # type: ignore[arg-type]
            data.dataset.images[:, chans] = 0
            return data

        heldout.load_dataset = zeroed  # type: ignore[assignment]
    if args.train_uncleaned:
        _train_uncleaned()
    out = heldout.run(**opts)
    out["variant"] = changes
    out["zero_channels"] = args.zero_channels
    out["train_uncleaned"] = args.train_uncleaned
    print(json.dumps(out, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
