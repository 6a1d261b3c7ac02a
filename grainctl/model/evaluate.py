"""Error of a dynamics model against truth and against the no-motion predictor."""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from grainctl.data.samples import DynamicsDataset
from grainctl.model.common import level_weights
from grainctl.representations import Preprocessing, action_images

logger = logging.getLogger(__name__)


@contextlib.contextmanager
def _autocast(device: torch.device, enabled: bool) -> Iterator[None]:
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled):
        yield


@torch.inference_mode()
def predict(
    model: nn.Module,
    dataset: DynamicsDataset,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
    bf16: bool = False,
    levels: bool = False,
) -> np.ndarray:
    """``(N, 2)`` predicted next centres in cm, in dataset order (model in eval mode);
    with ``levels``, a quantile model's ``(N, L, 2)``."""
    device = torch.device(device)
    was_training = model.training
    model.eval()
    out = []
    for i in range(0, len(dataset), batch_size):
        images = dataset.images[i : i + batch_size].to(device).float().div_(255.0)  # (B, 7, H, W)
        pos = dataset.pos_cm[i : i + batch_size].to(device)  # (B, 2)
        axy = dataset.action_xy[i : i + batch_size].to(device)  # (B, 2)
        with _autocast(device, bf16):
            kw = {"levels": True} if levels else {}
            out.append(model(images, pos, axy, **kw).float().cpu())
    model.train(was_training)
    return torch.cat(out).numpy() if out else np.zeros((0, 2), np.float32)


def level_metrics(
    levels_cm: np.ndarray, taus: tuple[float, ...], truth: np.ndarray
) -> dict[str, float]:
    """Of a quantile model's predictions ``(N, L, 2)`` at ``taus`` against ``truth (N, 2)``:
    ``coverage_80`` (the share of coordinates within the 0.1-0.9 interval, target 0.8)
    and ``crps_cm`` (per coordinate, twice the quantile loss summed over the levels, each
    weighted by its cell of the probability axis (:func:`level_weights`): the midpoint
    rule of the CRPS integral; a point prediction's CRPS is its absolute error,
    ``mae_cm``)."""
    t = np.asarray(taus)[None, :, None]
    w = level_weights(taus)[None, :, None]
    err = truth[:, None, :] - levels_cm  # (N, L, 2)
    loss = np.maximum(t * err, (t - 1.0) * err)  # (N, L, 2)
    out = {"crps_cm": float(2.0 * (w * loss).sum(1).mean())}
    if 0.1 in taus and 0.9 in taus:
        lo, hi = levels_cm[:, taus.index(0.1)], levels_cm[:, taus.index(0.9)]
        out["coverage_80"] = float(((truth >= lo) & (truth <= hi)).mean())
    return out


def _errors(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    err = pred - truth  # (N, 2) cm
    dist = np.linalg.norm(err, axis=1)
    return {
        "mae_cm": float(np.abs(err).mean()) if len(err) else float("nan"),
        "mae_x_cm": float(np.abs(err[:, 0]).mean()) if len(err) else float("nan"),
        "mae_y_cm": float(np.abs(err[:, 1]).mean()) if len(err) else float("nan"),
        "euclid_cm": float(dist.mean()) if len(err) else float("nan"),
        "euclid_median_cm": float(np.median(dist)) if len(err) else float("nan"),
    }


def largest_moves(pred: np.ndarray, pos: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """How much of the error the pairs that moved most carry: over the 5 % of pairs
    with the largest displacement (per-axis L1), their share of the no-motion
    error (= of the displacement) and of the model's error, and the model's ratio to
    no motion on the other pairs."""
    moved = np.abs(truth - pos).sum(1)  # (N,) cm
    err = np.abs(pred - truth).sum(1)  # (N,) cm
    k = round(0.05 * len(moved))
    if k == 0 or moved.sum() <= 0:
        return {}
    top = np.argsort(-moved, kind="stable")[:k]
    rest = np.ones(len(moved), bool)
    rest[top] = False
    return {
        "top5_moves_share_of_no_motion": float(moved[top].sum() / moved.sum()),
        "top5_moves_share_of_error": float(err[top].sum() / err.sum()) if err.sum() else 0.0,
        "ratio_without_top5_moves": float(err[rest].sum() / moved[rest].sum())
        if moved[rest].sum()
        else float("nan"),
    }


def metrics(
    pred: np.ndarray,
    dataset: DynamicsDataset,
    median_displacement_cm: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Model error, the no-motion predictor's, optionally "stays put plus the training
    set's median displacement", and a per-action breakdown."""
    truth = dataset.target_cm.numpy()
    pos = dataset.pos_cm.numpy()
    model = _errors(pred, truth)
    still = _errors(pos, truth)
    out: dict[str, Any] = {"n_pairs": len(truth), "n_trials": len(set(dataset.trials)), **model}
    out.update({f"no_motion_{k}": v for k, v in still.items()})
    out["ratio_to_no_motion"] = (
        model["mae_cm"] / still["mae_cm"] if still["mae_cm"] > 0 else float("nan")
    )
    out.update(largest_moves(pred, pos, truth))
    if median_displacement_cm is not None:
        shifted = _errors(pos + np.asarray(median_displacement_cm, np.float32), truth)
        out["median_motion_mae_cm"] = shifted["mae_cm"]
        out["median_motion_euclid_cm"] = shifted["euclid_cm"]
    per_action: dict[str, dict[str, float | int]] = {}
    actions = dataset.actions.numpy()
    for a in sorted(set(actions.tolist())):
        sel = actions == a
        m, s = _errors(pred[sel], truth[sel]), _errors(pos[sel], truth[sel])
        per_action[str(a)] = {
            "n": int(sel.sum()),
            "mae_cm": m["mae_cm"],
            "euclid_cm": m["euclid_cm"],
            "no_motion_mae_cm": s["mae_cm"],
            "no_motion_euclid_cm": s["euclid_cm"],
        }
    out["per_action"] = per_action
    return out


@torch.inference_mode()
def action_spread_cm(
    model: nn.Module,
    dataset: DynamicsDataset,
    device: str | torch.device = "cpu",
    batch_size: int = 8,
    bf16: bool = False,
) -> float:
    """How much the predictions depend on the action: per observation, the range (max -
    min) over every grid action of the predicted centre, per axis; mean over both axes and
    all observations, in cm. Near 0 means a model that ignores the action."""
    from grainctl.model.inference import decide

    device = torch.device(device)
    grid = dataset.grid
    acts = torch.from_numpy(action_images(grid)).to(device)  # (A, H, W)
    axy = torch.from_numpy(grid.centers()).to(device)  # (A, 2)
    was_training = model.training
    model.eval()
    ranges = []
    for i in range(0, len(dataset), batch_size):
        obs = dataset.images[i : i + batch_size, :6].to(device)  # (B, 6, H, W) uint8
        pos = dataset.pos_cm[i : i + batch_size].to(device)  # (B, 2)
        with _autocast(device, bf16):
            out = decide(model, obs, pos, acts, axy)  # (B, A, 2)
        ranges.append((out.amax(1) - out.amin(1)).float().cpu())  # (B, 2)
    model.train(was_training)
    return float(torch.cat(ranges).mean()) if ranges else float("nan")


def evaluate(
    model: nn.Module,
    dataset: DynamicsDataset,
    median_displacement_cm: tuple[float, float] | None = None,
    device: str | torch.device = "cpu",
    batch_size: int = 64,
    bf16: bool = False,
    spread: bool = False,
) -> dict[str, Any]:
    """:func:`metrics` of the model's predictions; with ``spread``, also
    :func:`action_spread_cm` (one prediction per grid action for every observation)."""
    pred = predict(model, dataset, batch_size=batch_size, device=device, bf16=bf16)
    out = metrics(pred, dataset, median_displacement_cm)
    taus = _quantile_levels(model)
    if taus and len(dataset):
        q = predict(model, dataset, batch_size, device, bf16, levels=True)  # (N, L, 2)
        out.update(level_metrics(q, taus, dataset.target_cm.numpy()))
    else:
        out["crps_cm"] = out["mae_cm"]  # a point prediction's CRPS: its absolute error
    if spread:
        out["action_spread_cm"] = action_spread_cm(model, dataset, device=device, bf16=bf16)
    return out


@torch.inference_mode()
def calibrate_levels(
    model: nn.Module,
    dataset: DynamicsDataset,
    device: str | torch.device = "cpu",
    bf16: bool = False,
    coverage: float = 0.8,
) -> tuple[float, float] | None:
    """Fit a quantile model's ``level_scale`` on ``dataset`` (trials it was not trained
    on) so that its 0.1-0.9 interval covers ``coverage`` of each axis's coordinates
    there, and set it (on every member of an ensemble alike: the members' quantiles are
    averaged, so one factor on each scales their mean the same). Per coordinate, the
    factor on the interval's half-width on the truth's side that would just take it in
    is a conformity score; the fitted factor is their conformal quantile, the
    ``ceil((n + 1) coverage)``-th smallest of ``n`` (split conformal prediction).
    Returns the factors (x, y), None for a point model or an empty dataset."""
    taus = _quantile_levels(model)
    if not (0.1 in taus and 0.9 in taus) or len(dataset) == 0:
        return None
    if not 0.0 < coverage < 1.0:
        raise ValueError("coverage must be within (0, 1)")
    _scale_levels(model, (1.0, 1.0))
    q = predict(model, dataset, device=device, bf16=bf16, levels=True)  # (N, L, 2) cm
    truth = dataset.target_cm.numpy()  # (N, 2) cm
    med, lo, hi = (q[:, taus.index(t)] for t in (0.5, 0.1, 0.9))  # each (N, 2)
    tiny = 1e-6  # cm: a half-width of 0 takes in only the median itself
    need = np.where(
        truth >= med,
        (truth - med) / np.maximum(hi - med, tiny),
        (med - truth) / np.maximum(med - lo, tiny),
    )  # (N, 2)
    n = len(need)
    k = min(n, math.ceil((n + 1) * coverage))
    scale = np.sort(need, axis=0)[k - 1]  # (2,)
    _scale_levels(model, (float(scale[0]), float(scale[1])))
    return float(scale[0]), float(scale[1])


def set_level_scale(
    model: nn.Module,
    given: tuple[float, float] | None,
    dataset: DynamicsDataset,
    device: str | torch.device = "cpu",
    bf16: bool = False,
) -> dict[str, Any]:
    """A quantile model's ``level_scale`` after training: ``given``, or fitted on
    ``dataset`` (the validation trials) by :func:`calibrate_levels`, 1 when it is empty;
    what was set, for the metrics ({} for a point model)."""
    if len(_quantile_levels(model)) < 2:
        return {}
    if given is not None:
        _scale_levels(model, given)
        return {"level_scale": list(given), "level_scale_from": "given"}
    scale = calibrate_levels(model, dataset, device=device, bf16=bf16)
    if scale is None:
        return {"level_scale": [1.0, 1.0], "level_scale_from": "none"}
    logger.info("quantile levels scaled by %.3f (x), %.3f (y) for 80 %% coverage", *scale)
    return {"level_scale": list(scale), "level_scale_from": "validation"}


def _scale_levels(model: nn.Module, scale: tuple[float, float]) -> None:
    """Set ``level_scale`` (x, y) on every CNN of ``model`` (each member of an ensemble)."""
    from grainctl.model.cnn import CNNDynamics

    for m in model.modules():
        if isinstance(m, CNNDynamics):
            m.level_scale.copy_(torch.tensor(scale, dtype=torch.float32))


def _quantile_levels(model: nn.Module) -> tuple[float, ...]:
    """The levels of a quantile model (empty for a point model)."""
    cfg = getattr(model, "cfg", None)
    member = getattr(cfg, "member", cfg)
    return tuple(getattr(member, "quantiles", ()))


# BGR colours of the 5 grid columns (one per action in a row), as in the paper's figure.
_COLOURS = ((255, 80, 0), (0, 200, 0), (0, 0, 255), (255, 0, 255), (0, 255, 255))


@torch.inference_mode()
def plot_predictions(
    model: nn.Module,
    dataset: DynamicsDataset,
    preprocessing: Preprocessing,
    path: Path | str,
    device: str | torch.device = "cpu",
    scale: int = 3,
) -> Path:
    """Predictions against truth over the depth view, one panel per row of the grid.

    Each panel shows one evaluated frame (the one with the largest true displacement
    among those whose action lies in that row): the 5 action squares in their colours,
    the model's prediction for each action on that frame (filled circles), the truth for
    the action actually taken (empty circle, same colour) and the start (white cross).
    """
    grid = preprocessing.grid
    n_cols = len(grid.xs)
    model.eval()
    panels = []
    disp = np.linalg.norm(dataset.displacement_cm(), axis=1)
    actions = dataset.actions.numpy()
    radius = max(2, round(2.5 * preprocessing.label_to_view[0] * scale))  # 5 cm obstacle
    for row in range(len(grid.ys)):
        in_row = np.nonzero(actions // n_cols == row)[0]
        if len(in_row) == 0:
            continue
        i = int(in_row[np.argmax(disp[in_row])])
        rgb = dataset.images[i, 3:6].permute(1, 2, 0).numpy()  # (H, W, 3) x_t RGB
        size = rgb.shape[0] * scale
        bgr = np.ascontiguousarray(rgb[:, :, ::-1])
        img = cv2.resize(bgr, (size, size), interpolation=cv2.INTER_NEAREST)
        idx = [row * n_cols + c for c in range(n_cols)]
        images = dataset.images[i : i + 1].float().div(255.0).repeat(n_cols, 1, 1, 1)
        act_imgs = torch.from_numpy(action_images(grid)[idx]).float().div(255.0)  # (5, H, W)
        images[:, 6] = act_imgs
        axy = torch.from_numpy(grid.centers()[idx])  # (5, 2)
        pos = dataset.pos_cm[i : i + 1].repeat(n_cols, 1)  # (5, 2)
        pred = model(images.to(device), pos.to(device), axy.to(device)).float().cpu().numpy()
        half = grid.side / 2 * scale
        sx, sy = preprocessing.cm_to_model_px(dataset.pos_cm[i].numpy()) * scale
        start = (round(sx), round(sy))
        cv2.drawMarker(img, start, (255, 255, 255), cv2.MARKER_CROSS, 10, 2)
        for c, a in enumerate(idx):
            cx, cy = grid.center(a)
            p0 = (round(cx * scale - half), round(cy * scale - half))
            p1 = (round(cx * scale + half), round(cy * scale + half))
            cv2.rectangle(img, p0, p1, _COLOURS[c], 1)
            px, py = preprocessing.cm_to_model_px(pred[c]) * scale
            end = (round(px), round(py))
            cv2.line(img, start, end, _COLOURS[c], 1)
            cv2.circle(img, end, 5, (0, 0, 0), -1)
            cv2.circle(img, end, 4, _COLOURS[c], -1)
        tx, ty = preprocessing.cm_to_model_px(dataset.target_cm[i].numpy()) * scale
        cv2.circle(img, (round(tx), round(ty)), radius, _COLOURS[int(actions[i]) % n_cols], 2)
        label = f"{dataset.trials[i]} step {dataset.steps[i]} action {int(actions[i])}"
        cv2.putText(img, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        panels.append(img)
    if not panels:
        raise ValueError("nothing to plot: the dataset is empty")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.hstack(panels)):
        raise OSError(f"{path}: cannot write image")
    return path
