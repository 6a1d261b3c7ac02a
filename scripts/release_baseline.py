"""Experiment: a plain 4-layer CNN on the release, scored as ``grainctl bench heldout``.

Not shipped code. It reuses the project's reader (:func:`grainctl.data.load_dataset`),
split (:func:`grainctl.data.samples.split_by_trial`, 70/15/15 by trial per split seed)
and metric (per-axis MAE in cm over the test pairs, divided by the "stays put" MAE), so
its ratios compare with ``bench heldout``'s. The network: conv 3x3 stride 2 -> batch
norm -> ReLU, four times, global average, MLP; input the depth view ``x_t`` (RawD,
JET RGB) and the action image (``--inputs`` picks other channels), output the
displacement in the release's label units (cm / 40), L1 loss, Adam, no simulated
pretraining. ``--select`` picks the evaluated epoch: ``last`` or ``val`` (the best
validation epoch, as ``bench heldout`` does).

    PYTHONPATH=. python scripts/release_baseline.py --seeds 0,1,2 --threads 2 --json
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from grainctl.data import load_dataset
from grainctl.data.samples import DynamicsDataset, split_by_trial
from grainctl.representations import Preprocessing

RELEASE = "/work/shared/data/grain-release"
# channel groups of the dataset's (7, H, W) images
GROUPS = {"d": [0, 1, 2], "rawd": [3, 4, 5], "action": [6]}
# decoded inputs: "depth" the JET colours of x_t back to a scalar in [0, 1] (nearest
# colour of OpenCV's map), "ddepth" that minus the previous step's (0 at step 0 or
# where the previous frame is not a sample)
DECODED = ("depth", "ddepth")


def _jet_lut() -> torch.Tensor:
    """``(32768,)`` scalar in [0, 1] for each 5-bit-per-channel RGB colour."""
    import cv2

    jet = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_JET)
    rgb = torch.from_numpy(jet[:, 0, ::-1].astype(np.float32).copy())  # (256, 3)
    q = torch.stack(torch.meshgrid(*[torch.arange(32)] * 3, indexing="ij"), -1).view(-1, 3)
    d = torch.cdist(q.float() * 8 + 4, rgb)  # (32768, 256)
    return d.argmin(1).float() / 255.0


def _decoded(ds: DynamicsDataset, which: str) -> torch.Tensor:
    lut = _jet_lut()
    c = ds.images[:, 3:6].long() >> 3  # (N, 3, H, W)
    depth = lut[(c[:, 0] * 32 + c[:, 1]) * 32 + c[:, 2]][:, None]  # (N, 1, H, W)
    if which == "depth":
        return depth
    index = {(t, s): i for i, (t, s) in enumerate(zip(ds.trials, ds.steps, strict=True))}
    out = torch.zeros_like(depth)
    for i, (t, s) in enumerate(zip(ds.trials, ds.steps, strict=True)):
        j = index.get((t, s - 1))
        if j is not None:
            out[i] = depth[i] - depth[j]
    return out


class PlainCNN(nn.Module):
    def __init__(self, c_in: int, width: int, pos_input: bool, pool: int) -> None:
        super().__init__()
        chans = [width, 2 * width, 4 * width, 8 * width]
        layers: list[nn.Module] = []
        c = c_in
        for k in chans:
            layers += [nn.Conv2d(c, k, 3, 2, 1, bias=False), nn.BatchNorm2d(k), nn.ReLU()]
            c = k
        self.pool = pool
        self.body = nn.Sequential(*layers)
        self.pos_input = pos_input
        self.head = nn.Sequential(
            nn.Linear(c + (2 if pos_input else 0), 128), nn.ReLU(), nn.Linear(128, 2)
        )

    def forward(self, x: torch.Tensor, pos_units: torch.Tensor) -> torch.Tensor:
        if self.pool > 1:
            x = F.avg_pool2d(x, self.pool)
        f = self.body(x).mean((2, 3))
        if self.pos_input:
            f = torch.cat([f, pos_units], 1)
        return self.head(f)


def _inputs(ds: DynamicsDataset, groups: list[str]) -> torch.Tensor:
    planes = [
        _decoded(ds, g) if g in DECODED else ds.images[:, GROUPS[g]].float().div_(255.0)
        for g in groups
    ]
    return torch.cat(planes, 1)


def _crop(x: torch.Tensor, pos_cm: torch.Tensor, side: int) -> torch.Tensor:
    """``(N, C, 128, 128)`` -> ``(N, C, side, side)`` centred on the obstacle (the release's
    label -> view map, zeros outside the image)."""
    sx, ox, sy, oy = Preprocessing().label_to_view
    size = x.shape[-1]
    px = torch.stack([pos_cm[:, 0] * sx + ox, pos_cm[:, 1] * sy + oy], 1)  # (N, 2)
    centre = (px + 0.5) / size * 2 - 1  # grid units
    ramp = (torch.arange(side, dtype=torch.float32) - (side - 1) / 2) * 2 / size
    gy, gx = torch.meshgrid(ramp, ramp, indexing="ij")
    grid = torch.stack([gx, gy], -1)[None] + centre[:, None, None, :]  # (N, side, side, 2)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def _ratio(pred_cm: np.ndarray, ds: DynamicsDataset) -> tuple[float, float, float]:
    truth, pos = ds.target_cm.numpy(), ds.pos_cm.numpy()
    mae = float(np.abs(pred_cm - truth).mean())
    still = float(np.abs(pos - truth).mean())
    return mae, still, mae / still


def run_split(ds: DynamicsDataset, split_seed: int, args: argparse.Namespace) -> dict[str, Any]:
    tr, va, te = split_by_trial(ds.trial_names(), split_seed)
    parts = {"train": ds.subset(tr), "val": ds.subset(va), "test": ds.subset(te)}
    groups = args.inputs.split(",")
    allx = _inputs(ds, groups)  # decoded over the whole set: ddepth needs step t-1
    x = {
        k: allx[[i for i, t in enumerate(ds.trials) if t in set(v)]]
        for k, v in (("train", tr), ("val", va), ("test", te))
    }
    unit = args.cm_per_unit
    if args.crop:
        x = {k: _crop(v, parts[k].pos_cm, args.crop) for k, v in x.items()}
    pos = {k: v.pos_cm / unit for k, v in parts.items()}  # label units
    disp = parts["train"].target_cm / unit - pos["train"]  # (N, 2) label units
    torch.manual_seed(args.seed)
    model = PlainCNN(x["train"].shape[1], args.width, args.pos_input, args.pool)
    if args.zero_head:
        nn.init.zeros_(model.head[2].weight)
        nn.init.zeros_(model.head[2].bias)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    n = len(disp)
    steps = args.epochs * math.ceil(n / args.batch)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps) if args.cosine else None
    gen = torch.Generator().manual_seed(args.seed)

    def predict(k: str) -> np.ndarray:
        model.eval()
        with torch.inference_mode():
            out = model(x[k], pos[k])
        model.train()
        return ((pos[k] + out) * unit).numpy()

    best = (math.inf, -1, None)
    hist = []
    for ep in range(args.epochs):
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, args.batch):
            idx = perm[i : i + args.batch]
            if len(idx) < 2:
                continue
            out = model(x["train"][idx], pos["train"][idx])
            loss = (out - disp[idx]).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if sched:
                sched.step()
        v = _ratio(predict("val"), parts["val"])[2]
        hist.append(v)
        if v < best[0]:
            best = (v, ep, {k: t.clone() for k, t in model.state_dict().items()})
    last = {k: _ratio(predict(k), parts[k]) for k in ("val", "test")}
    model.load_state_dict(best[2])
    bestm = {k: _ratio(predict(k), parts[k]) for k in ("val", "test")}
    pick = bestm if args.select == "val" else last
    return {
        "split_seed": split_seed,
        "ratio": pick["test"][2],
        "val_ratio": pick["val"][2],
        "mae_cm": pick["test"][0],
        "no_motion_mae_cm": pick["test"][1],
        "last_ratio": last["test"][2],
        "last_val_ratio": last["val"][2],
        "bestval_ratio": bestm["test"][2],
        "bestval_val_ratio": bestm["val"][2],
        "best_epoch": best[1] + 1,
        "n_train": n,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--seed", type=int, default=0, help="initialisation seed")
    p.add_argument("--inputs", default="rawd,action", help="of d, rawd, action, depth, ddepth")
    p.add_argument("--pos-input", action="store_true", help="current position at the head")
    p.add_argument("--width", type=int, default=32)
    p.add_argument("--pool", type=int, default=1, help="average-pool the 128 px input first")
    p.add_argument("--crop", type=int, default=0, help="input: this square around the obstacle")
    p.add_argument("--zero-head", action="store_true", help="start from 'stays put'")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument("--cosine", action="store_true")
    p.add_argument("--select", choices=("last", "val"), default="last")
    p.add_argument("--cm-per-unit", type=float, default=40.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.monotonic()
    ds = load_dataset([RELEASE], cm_per_unit=args.cm_per_unit).dataset
    rows = []
    for s in (int(v) for v in args.seeds.split(",")):
        r = run_split(ds, s, args)
        rows.append(r)
        sys.stderr.write(
            f"split {s}: ratio {r['ratio']:.3f} val {r['val_ratio']:.3f} "
            f"(last {r['last_ratio']:.3f}, best-val epoch {r['best_epoch']}: "
            f"{r['bestval_ratio']:.3f}) "
            f"{time.monotonic() - t0:.0f} s\n"
        )
    keys = [k for k in rows[0] if k not in ("split_seed", "best_epoch", "n_train")]
    mean = {k: statistics.fmean(r[k] for r in rows) for k in keys}
    out = {"args": vars(args), "per_seed": rows, "mean": mean, "wall_s": time.monotonic() - t0}
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
