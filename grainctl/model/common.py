"""What every dynamics model shares: the formulations and the regression head.

Every model maps ``(images, pos_cm, action_xy)`` to the obstacle's next centre in cm:

- ``images``: ``(B, 7, H, W)`` float in ``[0, 1]``: ``Δx_t`` RGB, ``x_t`` RGB, action image
  (vector-action models use only the first 6 channels);
- ``pos_cm``: ``(B, 2)`` obstacle centre at ``t`` (used when ``target = "displacement"``);
- ``action_xy``: ``(B, 2)`` action centre in model pixels (used when
  ``action_input = "vector"``).

``target = "absolute"`` is the paper's formulation (the network outputs the position);
``"displacement"`` adds the network's output to ``pos_cm``, which is then also an input.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

TARGETS = ("absolute", "displacement")
ACTION_INPUTS = ("image", "vector")


class DynamicsConfig(Protocol):
    @property
    def image_size(self) -> int: ...
    @property
    def action_input(self) -> str: ...
    @property
    def target(self) -> str: ...
    @property
    def pos_scale_cm(self) -> float: ...
    @property
    def out_scale_cm(self) -> float: ...
    @property
    def arch(self) -> str: ...


def check_common(cfg: DynamicsConfig, in_channels: int) -> None:
    """Validate the fields every config has (raises ValueError naming the field)."""
    if cfg.target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}")
    if cfg.action_input not in ACTION_INPUTS:
        raise ValueError(f"action_input must be one of {ACTION_INPUTS}")
    want = 7 if cfg.action_input == "image" else 6
    if in_channels != want:
        raise ValueError(f"in_channels must be {want} when action_input is {cfg.action_input!r}")
    if cfg.image_size <= 0:
        raise ValueError("image_size must be > 0")
    if cfg.pos_scale_cm <= 0:
        raise ValueError("pos_scale_cm must be > 0")
    if cfg.out_scale_cm <= 0:
        raise ValueError("out_scale_cm must be > 0")


def n_extra_inputs(cfg: DynamicsConfig) -> int:
    """Scalars joined to the image features at the head."""
    return (2 if cfg.target == "displacement" else 0) + (2 if cfg.action_input == "vector" else 0)


def head_extras(
    cfg: DynamicsConfig, pos_cm: torch.Tensor, action_xy: torch.Tensor, dtype: torch.dtype
) -> list[torch.Tensor]:
    """The ``(B, 2)`` scalars joined at the head, normalized to about ``[0, 1]``."""
    extras = []
    if cfg.target == "displacement":
        extras.append((pos_cm / cfg.pos_scale_cm).to(dtype))
    if cfg.action_input == "vector":
        extras.append((action_xy / cfg.image_size).to(dtype))
    return extras


def per_candidate(
    pos_cm: torch.Tensor, action_xy: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """A decision's ``pos_cm (K, 2)`` and ``action_xy (A, 2)`` -> both per candidate
    ``(K * A, 2)``, obstacle-major (candidate ``k * A + a``)."""
    k, a = pos_cm.shape[0], action_xy.shape[0]
    return pos_cm.repeat_interleave(a, dim=0), action_xy.repeat(k, 1)


def to_position(cfg: DynamicsConfig, out: torch.Tensor, pos_cm: torch.Tensor) -> torch.Tensor:
    """Head output ``(B, ..., 2)`` -> next centre in cm ``(B, ..., 2)`` (float32); ``pos_cm``
    broadcasts against it."""
    pred = out.float() * cfg.out_scale_cm
    if cfg.target == "displacement":
        pred = pred + pos_cm.float()
    return pred


def check_levels(levels: tuple[float, ...]) -> None:
    """Quantile levels: empty (a point model), or increasing in (0, 1) with 0.5 among them."""
    if not levels:
        return
    if any(not 0.0 < t < 1.0 for t in levels) or list(levels) != sorted(set(levels)):
        raise ValueError("quantiles must be increasing levels within (0, 1)")
    if 0.5 not in levels:
        raise ValueError("quantiles must include the median, 0.5")


def level_weights(levels: Sequence[float]) -> np.ndarray:
    """``(L,)`` the share of the probability axis each quantile level stands for: its cell
    between the midpoints to its neighbours (0 and 1 at the ends). Equally spaced
    midpoint levels (0.1, 0.3, ..., 0.9) get equal weights; a tail level such as 0.995
    stands for the last 1.75 %."""
    t = np.asarray(levels, dtype=np.float64)
    edges = np.concatenate([[0.0], (t[1:] + t[:-1]) / 2.0, [1.0]])
    return np.diff(edges)


def monotone_levels(raw: torch.Tensor) -> torch.Tensor:
    """``(B, 2, L)`` head outputs -> ``(B, L, 2)`` quantiles increasing in the level: the
    lowest, then softplus steps (quantiles never cross)."""
    steps = F.softplus(raw[:, :, 1:])  # (B, 2, L - 1)
    q = torch.cat([raw[:, :, :1], raw[:, :, :1] + steps.cumsum(-1)], dim=-1)  # (B, 2, L)
    return q.transpose(1, 2)


def pinball_loss(levels_cm: torch.Tensor, target: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
    """Mean quantile (pinball) loss, cm: ``levels_cm (B, L, 2)``, ``target (B, 2)``,
    ``taus (L,)``. For one level at 0.5 it is half the L1 loss; averaged over many levels
    it approximates half the CRPS."""
    err = target[:, None, :] - levels_cm  # (B, L, 2)
    t = taus.view(1, -1, 1)
    return torch.maximum(t * err, (t - 1.0) * err).mean()


class RegressionHead(nn.Module):
    """``(B, d_in)`` -> ``(B, n_out)``: Linear -> GELU -> dropout -> Linear."""

    def __init__(self, d_in: int, hidden: int, dropout: float, n_out: int = 2) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_in, hidden)
        self.act = nn.GELU()
        self.drop = nn.Dropout(dropout)
        self.fc2 = nn.Linear(hidden, n_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.drop(self.act(self.fc1(x))))
