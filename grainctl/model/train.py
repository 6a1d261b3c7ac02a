"""Training: L1 on the next centre in cm, AdamW, validation every epoch, best and last
checkpoints, resume, seeded; CUDA when present, bf16 autocast where it is native
(:func:`grainctl.model.precision.inference_path`), and DDP when started by ``torchrun``
(``WORLD_SIZE`` > 1) without code changes."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import random
import statistics
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler

from grainctl.data import load_dataset
from grainctl.data.samples import DynamicsDataset, split_by_trial
from grainctl.model import (
    CNNConfig,
    EnsembleConfig,
    EnsembleDynamics,
    ViTConfig,
    build_model,
    count_parameters,
    preset,
    with_formulation,
)
from grainctl.model.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    load_weights,
    save_checkpoint,
)
from grainctl.model.common import pinball_loss
from grainctl.model.evaluate import evaluate, set_level_scale
from grainctl.model.precision import inference_path
from grainctl.model.train_config import TrainConfig, TrainError
from grainctl.progress import ProgressBar, bar
from grainctl.representations import Preprocessing

logger = logging.getLogger(__name__)


def last_path(out: Path) -> Path:
    """The resumable checkpoint beside the best one: ``x.pt`` -> ``x.last.pt``."""
    return out.with_name(out.stem + ".last" + out.suffix)


def member_path(out: Path, index: int) -> Path:
    """Where an ensemble's member ``index`` is trained: ``x.pt`` -> ``x.members/m<index>.pt``."""
    return out.with_name(out.stem + ".members") / f"m{index}{out.suffix}"


def view_label_map(pre: Preprocessing) -> tuple[float, float, float, float]:
    """``label_to_view`` of positions labelled in the depth view itself (grainctl's
    exports): a unit is the depth pixel's offset in the crop / the crop's size, so
    ``px = cm * image_size / cm_per_unit`` plus the shift between pixel centres of the
    crop and of the model image."""
    x0, y0, x1, y1 = pre.crop
    scale = pre.image_size / pre.cm_per_unit  # model px per cm
    ox = 0.5 * pre.image_size / (x1 - x0) - 0.5  # model px
    oy = 0.5 * pre.image_size / (y1 - y0) - 0.5
    return (scale, ox, scale, oy)


def with_labels(pre: Preprocessing, labels: str) -> Preprocessing:
    """The preprocessing whose ``label_to_view`` fits positions labelled in ``labels``."""
    if labels == "view":
        return dataclasses.replace(pre, label_to_view=view_label_map(pre))
    return pre


class _Dist:
    """Rank and world of this process; initialises the process group under torchrun."""

    def __init__(self, want: str) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        cuda = torch.cuda.is_available() and want in ("auto", "cuda")
        if want == "cuda" and not torch.cuda.is_available():
            raise TrainError("device cuda requested but CUDA is not available")
        if cuda:
            self.device = torch.device("cuda", self.local_rank if self.world > 1 else 0)
            torch.cuda.set_device(self.device)
        else:
            self.device = torch.device("cpu")
        self.started = False
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if cuda else "gloo")
            self.started = True

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def close(self) -> None:
        if self.started and dist.is_initialized():
            dist.destroy_process_group()


class Progress:
    """Training's :class:`grainctl.progress.ProgressBar`: the epoch's batches with the
    running loss on a terminal, a line per epoch (on a terminal or not)."""

    def __init__(self, enabled: bool, stream: TextIO = sys.stderr) -> None:
        self.bar = ProgressBar(stream=stream, every_s=None) if enabled else None

    def batch(self, epoch: int, epochs: int, done: int, total: int, loss: float) -> None:
        if self.bar is not None:
            where = f"{bar(done, total, 24)} {done}/{total}"
            self.bar.show(f"epoch {epoch}/{epochs} {where} loss {loss:.3f} cm")

    def epoch(self, text: str) -> None:
        if self.bar is not None:
            self.bar.print(text)


def shift_across(
    images: torch.Tensor,
    pos: torch.Tensor,
    axy: torch.Tensor,
    target: torch.Tensor,
    shifts_px: torch.Tensor,
    px_per_cm: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Samples moved across the slope by ``shifts_px (B,)`` whole model pixels (+ is
    +x): ``images (B, C, H, W)`` with their edge columns repeated into the gap, the
    positions ``pos``, ``target (B, 2)`` cm by ``shift / px_per_cm`` and the action centres
    ``axy (B, 2)`` px by ``shift``."""
    b, c, h, w = images.shape
    cols = (torch.arange(w)[None] - shifts_px[:, None]).clamp(0, w - 1)  # (B, W) source
    images = images.gather(3, cols[:, None, None, :].expand(b, c, h, w))
    dx = torch.zeros_like(pos)
    dx[:, 0] = shifts_px.to(pos.dtype) / px_per_cm
    ax = torch.zeros_like(axy)
    ax[:, 0] = shifts_px.to(axy.dtype)
    return images, pos + dx, axy + ax, target + dx


def _lr_factor(schedule: str, step: int, total: int, warmup_frac: float) -> float:
    if schedule == "constant":
        return 1.0
    warm = max(1, round(warmup_frac * total))
    if step < warm:
        return (step + 1) / warm
    t = (step - warm) / max(1, total - warm)
    return 0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, t)))


def _median_displacement(ds: DynamicsDataset) -> tuple[float, float]:
    if len(ds) == 0:
        return (0.0, 0.0)
    med = np.median(ds.displacement_cm(), axis=0)
    return (float(med[0]), float(med[1]))


def _init_output_bias(model: nn.Module, ds: DynamicsDataset) -> None:
    """Start from the training set's median (and quantiles, for a quantile model): next
    position (absolute) or displacement."""
    cfg = getattr(model, "cfg")  # noqa: B009
    if len(ds) == 0:
        return
    y = ds.displacement_cm() if cfg.target == "displacement" else ds.target_cm.numpy()
    levels = getattr(cfg, "quantiles", ()) or (0.5,)
    q = np.quantile(y, levels, axis=0).T / cfg.out_scale_cm  # (2, L)
    # the head's raw outputs: the lowest level, then the softplus inverse of each step
    steps = np.maximum(np.diff(q, axis=1), 1e-3)
    raw = np.concatenate([q[:, :1], np.log(np.expm1(steps))], axis=1)  # (2, L)
    with torch.no_grad():
        model.head.fc2.bias.copy_(torch.from_numpy(raw.reshape(-1)).float())  # type: ignore[union-attr,operator]


def _split(ds: DynamicsDataset, cfg: TrainConfig) -> tuple[list[str], list[str], list[str]]:
    if cfg.all_trials:
        return ds.trial_names(), [], []
    return split_by_trial(ds.trial_names(), cfg.split_seed)


def train(
    cfg: TrainConfig,
    dataset: DynamicsDataset | None = None,
    provenance: dict[str, Any] | None = None,
    preprocessing: Preprocessing | None = None,
) -> dict[str, Any]:
    """Run one training; returns the best checkpoint's metrics (rank 0; others get {})."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    ctx = _Dist(cfg.device)
    try:
        if dataset is None:
            if not cfg.data:
                raise TrainError("no data: give at least one dataset folder")
            loaded = load_dataset(cfg.data, cm_per_unit=cfg.cm_per_unit)
            dataset, provenance = loaded.dataset, loaded.provenance
            preprocessing = loaded.preprocessing
        preprocessing = with_labels(
            preprocessing or Preprocessing(cm_per_unit=cfg.cm_per_unit), cfg.labels
        )
        provenance = dict(provenance or {"source": "<in memory>", "n_samples": len(dataset)})
        provenance["labels"] = cfg.labels
        if len(dataset) == 0:
            raise TrainError("the dataset has no samples")
        member, size = _model_config(cfg, preprocessing)
        if size == 1:
            return _train(cfg, ctx, dataset, provenance, preprocessing, member)
        return _train_ensemble(cfg, ctx, dataset, provenance, preprocessing, member, size)
    finally:
        ctx.close()


def _model_config(cfg: TrainConfig, pre: Preprocessing) -> tuple[CNNConfig | ViTConfig, int]:
    """The (member) model config in the run's formulation and label frame, and how many."""
    base = preset(cfg.preset)
    single = base.member if isinstance(base, EnsembleConfig) else base
    size = cfg.ensemble or (base.size if isinstance(base, EnsembleConfig) else 1)
    mcfg = with_formulation(single, cfg.target or None, cfg.action_input or None)
    assert isinstance(mcfg, CNNConfig | ViTConfig)
    if isinstance(mcfg, CNNConfig):
        sx, ox, sy, oy = pre.label_to_view
        mcfg = dataclasses.replace(mcfg, px_per_cm=(sx, sy), px_offset=(ox, oy))
    return mcfg, size


def _final_metrics(
    model: nn.Module,
    cfg: TrainConfig,
    device: torch.device,
    parts: dict[str, DynamicsDataset],
    median_disp: tuple[float, float],
) -> dict[str, Any]:
    """Metrics of the kept model on each non-empty part (train, val, test)."""
    out: dict[str, Any] = {}
    for name in ("val", "test", "train"):
        ds = parts[name]
        if len(ds):
            spread = cfg.action_spread and name != "train"
            m = evaluate(model, ds, median_disp, device=device, spread=spread)
            out[name] = {k: v for k, v in m.items() if k != "per_action"}
            if name == "test":
                out[name]["per_action"] = m["per_action"]
    return out


def _train(
    cfg: TrainConfig,
    ctx: _Dist,
    dataset: DynamicsDataset,
    provenance: dict[str, Any],
    preprocessing: Preprocessing,
    mcfg: CNNConfig | ViTConfig,
    member_index: int = 0,
) -> dict[str, Any]:
    t_start = time.monotonic()
    out = Path(cfg.out)
    train_trials, val_trials, test_trials = _split(dataset, cfg)
    train_ds = dataset.subset(train_trials)
    val_ds = dataset.subset(val_trials)
    test_ds = dataset.subset(test_trials)
    median_disp = _median_displacement(train_ds)

    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    torch.manual_seed(cfg.seed)
    model = build_model(mcfg)
    if cfg.init_from:
        try:
            init = load_checkpoint(cfg.init_from)
        except CheckpointError as err:
            raise TrainError(f"cannot initialise from it: {err}") from None
        state = init.state_dict
        if isinstance(init.config, EnsembleConfig):
            # Member j starts from the initial ensemble's member j (cyclically).
            prefix = f"members.{member_index % init.config.size}."
            state = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
        # a calibrated start is trained as it is: its own scale is fitted again at the end
        state = {k: v for k, v in state.items() if not k.endswith("level_scale")}
        try:
            load_weights(model, state)
        except RuntimeError:
            raise TrainError(
                f"{cfg.init_from}: its weights do not fit preset {cfg.preset!r}"
            ) from None
        provenance["init_from"] = {"path": cfg.init_from, "provenance": init.provenance}
    else:
        _init_output_bias(model, train_ds)
    model.to(ctx.device)
    levels = getattr(model.cfg, "quantiles", ())
    taus = torch.tensor(levels, device=ctx.device) if levels else None
    path = inference_path(cfg.precision, ctx.device)
    bf16 = path.name == "bf16"
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    if ctx.world > 1:
        sampler: Any = DistributedSampler(
            train_ds, num_replicas=ctx.world, rank=ctx.rank, shuffle=True, seed=cfg.seed
        )
    else:
        sampler = RandomSampler(train_ds, generator=torch.Generator().manual_seed(cfg.seed))
    loader = DataLoader(train_ds, batch_size=cfg.batch_size, sampler=sampler, drop_last=False)
    shift_gen = torch.Generator().manual_seed(cfg.seed + 1)
    px_per_cm = preprocessing.label_to_view[0]  # model px per cm across the slope
    steps_per_epoch = len(loader)
    total_steps = steps_per_epoch * cfg.epochs

    history: list[dict[str, float]] = []
    start_epoch = 0
    best: dict[str, Any] = {"val_mae_cm": math.inf, "epoch": -1}
    best_state: dict[str, torch.Tensor] | None = None
    if cfg.resume:
        start_epoch, history, best, best_state = _resume(cfg, out, model, optimizer, provenance)

    net: nn.Module = model
    if ctx.world > 1:
        net = DistributedDataParallel(
            model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None
        )
    progress = Progress(cfg.progress and ctx.main)
    if ctx.main:
        logger.info(
            "training %s (%s, %s, %d parameters) on %s, %s, %d train / %d val / %d test samples",
            cfg.preset,
            mcfg.target,
            mcfg.action_input,
            count_parameters(model),
            ctx.device,
            "bf16 autocast" if bf16 else "fp32",
            len(train_ds),
            len(val_ds),
            len(test_ds),
        )
    train_cfg = dataclasses.asdict(cfg)
    split = {"train": train_trials, "val": val_trials, "test": test_trials}
    seen = 0
    t_train = 0.0
    epoch = start_epoch
    for epoch in range(start_epoch, cfg.epochs):
        if isinstance(sampler, DistributedSampler):
            sampler.set_epoch(epoch)
        net.train()
        t0 = time.monotonic()
        run_loss, n_loss = 0.0, 0
        for i, (images, pos, axy, target) in enumerate(loader):
            step = epoch * steps_per_epoch + i
            for group in optimizer.param_groups:
                group["lr"] = cfg.lr * _lr_factor(cfg.schedule, step, total_steps, cfg.warmup_frac)
            if cfg.shift_px:
                shifts = torch.randint(
                    -cfg.shift_px, cfg.shift_px + 1, (len(target),), generator=shift_gen
                )
                images, pos, axy, target = shift_across(images, pos, axy, target, shifts, px_per_cm)
            images = images.to(ctx.device, non_blocking=True).float().div_(255.0)  # (B, 7, H, W)
            pos, axy = pos.to(ctx.device), axy.to(ctx.device)  # (B, 2) each
            target = target.to(ctx.device)  # (B, 2)
            with torch.autocast(ctx.device.type, dtype=torch.bfloat16, enabled=bf16):
                # (B, 2) cm; a quantile model's (B, L, 2) levels
                pred = net(images, pos, axy, **({} if taus is None else {"levels": True}))
            if taus is None:
                loss = (pred.float() - target).abs().mean()
            else:  # twice the pinball loss: the L1 loss for the median alone
                loss = 2.0 * pinball_loss(pred.float(), target, taus)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            run_loss += loss.item() * len(target)
            n_loss += len(target)
            seen += len(target) * ctx.world
            progress.batch(epoch + 1, cfg.epochs, i + 1, steps_per_epoch, run_loss / n_loss)
        t_train += time.monotonic() - t0
        record: dict[str, float] = {"epoch": epoch, "train_loss_cm": run_loss / max(n_loss, 1)}
        if ctx.main:
            if len(val_ds):
                vm = evaluate(model, val_ds, median_disp, device=ctx.device, bf16=bf16)
                record["val_mae_cm"] = vm["mae_cm"]
                record["val_no_motion_mae_cm"] = vm["no_motion_mae_cm"]
                improved = vm["mae_cm"] < best["val_mae_cm"] or cfg.keep == "last"
            else:
                improved = True
            history.append(record)
            if improved:
                best = {"val_mae_cm": record.get("val_mae_cm", math.nan), "epoch": epoch}
                best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
            progress.epoch(
                f"epoch {epoch + 1}/{cfg.epochs} train {record['train_loss_cm']:.3f} cm"
                + (
                    f" val {record['val_mae_cm']:.3f} cm (no motion "
                    f"{record['val_no_motion_mae_cm']:.3f})"
                    if "val_mae_cm" in record
                    else ""
                )
                + (" *" if improved else "")
            )
            resume_state = {
                "epoch": epoch + 1,
                "optimizer": optimizer.state_dict(),
                "history": history,
                "best": best,
                "best_state": best_state,
                "fingerprint": provenance.get("fingerprint", ""),
            }
            save_checkpoint(
                last_path(out),
                Checkpoint(
                    config=mcfg,
                    state_dict=model.state_dict(),
                    preprocessing=preprocessing,
                    preset=cfg.preset,
                    provenance=provenance,
                    train=train_cfg,
                    metrics={"history": history, "split": split},
                    resume=resume_state,
                ),
            )
        stop = cfg.time_limit_min > 0 and time.monotonic() - t_start > 60 * cfg.time_limit_min
        flag = torch.tensor([1 if stop else 0])
        if ctx.world > 1:
            dist.broadcast(flag, 0)
        if flag.item():
            if ctx.main:
                logger.info(
                    "time limit of %.1f min reached after epoch %d", cfg.time_limit_min, epoch + 1
                )
            break
    ctx.barrier()
    if not ctx.main:
        return {}
    assert best_state is not None
    load_weights(model, best_state)
    calibration = set_level_scale(model, cfg.level_scale, val_ds, ctx.device, bf16)
    result: dict[str, Any] = {
        "preset": cfg.preset,
        "parameters": count_parameters(model),
        "best_epoch": best["epoch"],
        "epochs_run": len(history),
        "train_median_displacement_cm": list(median_disp),
        "train_samples_per_s": seen / t_train if t_train > 0 else 0.0,
        "wall_s": time.monotonic() - t_start,
        "device": str(ctx.device),
        "bf16": bf16,
        "world_size": ctx.world,
        "split": split,
        "history": history,
        **calibration,
    }
    parts = {"train": train_ds, "val": val_ds, "test": test_ds}
    result.update(_final_metrics(model, cfg, ctx.device, parts, median_disp))
    save_checkpoint(
        out,
        Checkpoint(
            config=mcfg,
            state_dict=model.state_dict(),
            preprocessing=preprocessing,
            preset=cfg.preset,
            provenance=provenance,
            train=train_cfg,
            metrics=result,
        ),
    )
    logger.info("best checkpoint (epoch %d) written to %s", best["epoch"] + 1, out)
    return result


def _train_ensemble(
    cfg: TrainConfig,
    ctx: _Dist,
    dataset: DynamicsDataset,
    provenance: dict[str, Any],
    preprocessing: Preprocessing,
    member: CNNConfig | ViTConfig,
    size: int,
) -> dict[str, Any]:
    """Train ``size`` members (seeds ``seed + j``, each with its own best epoch on the
    validation trials, under ``<out>.members/``), then write their average to ``out``."""
    t_start = time.monotonic()
    out = Path(cfg.out)
    runs = []
    for j in range(size):
        if ctx.main:
            logger.info("ensemble member %d/%d", j + 1, size)
        mc = dataclasses.replace(cfg, ensemble=1, seed=cfg.seed + j, out=str(member_path(out, j)))
        runs.append(_train(mc, ctx, dataset, provenance, preprocessing, member, j))
    if not ctx.main:
        return {}
    ecfg = EnsembleConfig(member=member, size=size)
    model = EnsembleDynamics(ecfg)
    for j, m in enumerate(model.members):
        m.load_state_dict(load_checkpoint(member_path(out, j)).state_dict)
    train_trials, val_trials, test_trials = _split(dataset, cfg)
    parts = {
        "train": dataset.subset(train_trials),
        "val": dataset.subset(val_trials),
        "test": dataset.subset(test_trials),
    }
    median_disp = _median_displacement(parts["train"])
    calibration = set_level_scale(model, cfg.level_scale, parts["val"], ctx.device, runs[0]["bf16"])
    keep = ("seed", "best_epoch", "epochs_run", "wall_s")
    members = [
        {
            "seed": cfg.seed + j,
            **{k: r[k] for k in keep if k in r},
            **{
                p: {k: v for k, v in r[p].items() if k != "per_action"}
                for p in ("val", "test")
                if p in r
            },
        }
        for j, r in enumerate(runs)
    ]
    result: dict[str, Any] = {
        "preset": cfg.preset,
        "ensemble": size,
        "parameters": count_parameters(model),
        "best_epochs": [r["best_epoch"] for r in runs],
        "epochs_run": max(r["epochs_run"] for r in runs),
        "train_median_displacement_cm": list(median_disp),
        "train_samples_per_s": statistics.fmean(r["train_samples_per_s"] for r in runs),
        "wall_s": time.monotonic() - t_start,
        "device": str(ctx.device),
        "bf16": runs[0]["bf16"],
        "world_size": ctx.world,
        "split": {"train": train_trials, "val": val_trials, "test": test_trials},
        "members": members,
        **calibration,
    }
    result.update(_final_metrics(model, cfg, ctx.device, parts, median_disp))
    save_checkpoint(
        out,
        Checkpoint(
            config=ecfg,
            state_dict=model.state_dict(),
            preprocessing=preprocessing,
            preset=cfg.preset,
            provenance=provenance,
            train=dataclasses.asdict(cfg),
            metrics=result,
        ),
    )
    logger.info("ensemble of %d written to %s", size, out)
    return result


def _resume(
    cfg: TrainConfig,
    out: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    provenance: dict[str, Any],
) -> tuple[int, list[dict[str, float]], dict[str, Any], dict[str, torch.Tensor] | None]:
    path = last_path(out)
    try:
        ckpt = load_checkpoint(path)
    except CheckpointError as err:
        raise TrainError(f"cannot resume: {err}") from None
    state = ckpt.resume
    if not state:
        raise TrainError(f"cannot resume: {path} has no resume state")
    if state.get("fingerprint", "") != provenance.get("fingerprint", ""):
        raise TrainError(f"cannot resume: {path} was trained on other data")
    if ckpt.preset != cfg.preset:
        raise TrainError(f"cannot resume: {path} is preset {ckpt.preset!r}, not {cfg.preset!r}")
    try:
        load_weights(model, ckpt.state_dict)
        optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, ValueError, KeyError) as err:
        raise TrainError(f"cannot resume from {path}: {err}") from None
    logger.info("resuming from %s at epoch %d", path, state["epoch"] + 1)
    return int(state["epoch"]), list(state["history"]), dict(state["best"]), state.get("best_state")
