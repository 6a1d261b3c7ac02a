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


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--set", action="append", default=[])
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
    out = heldout.run(**opts)
    out["variant"] = changes
    out["zero_channels"] = args.zero_channels
    print(json.dumps(out, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
