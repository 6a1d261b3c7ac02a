"""The format-neutral training sample, the in-memory dataset and the split by trial.

Every reader (the release folder format, the trial store) produces :class:`Sample`
objects; :class:`DynamicsDataset` turns them into tensors for training.
"""

from __future__ import annotations

import hashlib
import logging
import random
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import Dataset

from grainctl.errors import GrainctlError
from grainctl.representations import ActionGrid, action_images, stack_uint8

logger = logging.getLogger(__name__)


class DatasetError(GrainctlError):
    """A dataset is missing, malformed or unusable; the message names the file and row."""


@dataclass(frozen=True, eq=False)
class Sample:
    """One excavation step: the observation at ``t``, the action, and the obstacle at ``t+1``.

    ``x_rgb`` and ``dx_rgb`` are ``(H, W, 3)`` uint8 RGB at the model's input size.
    Positions are the obstacle centre in cm, ``(x across the slope, y downhill)``.
    """

    trial: str
    step: int
    x_rgb: np.ndarray
    dx_rgb: np.ndarray
    action: int
    pos_cm: tuple[float, float]
    next_pos_cm: tuple[float, float]


@dataclass(frozen=True)
class Provenance:
    """Where a dataset came from, stored in checkpoints."""

    source: str
    kind: str
    fingerprint: str
    n_samples: int
    trials: tuple[str, ...] = field(default_factory=tuple)
    notes: tuple[str, ...] = field(default_factory=tuple)


def fingerprint(parts: Sequence[bytes]) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(hashlib.sha256(p).digest())
    return h.hexdigest()[:16]


def split_by_trial(
    trials: Sequence[str], seed: int, fractions: tuple[float, float, float] = (0.7, 0.15, 0.15)
) -> tuple[list[str], list[str], list[str]]:
    """Split trial names (never frames) into train / validation / test, seeded.

    Each non-empty fraction gets at least one trial when there are enough trials.
    """
    if any(f < 0 for f in fractions) or abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError("fractions must be >= 0 and sum to 1")
    names = sorted(set(trials))
    random.Random(seed).shuffle(names)
    n = len(names)
    n_val = round(fractions[1] * n)
    n_test = round(fractions[2] * n)
    if n >= 3:
        n_val = max(n_val, 1 if fractions[1] > 0 else 0)
        n_test = max(n_test, 1 if fractions[2] > 0 else 0)
    n_train = n - n_val - n_test
    return (
        sorted(names[:n_train]),
        sorted(names[n_train : n_train + n_val]),
        sorted(names[n_train + n_val :]),
    )


class DynamicsDataset(Dataset[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]):
    """Samples as tensors; item ``i`` is ``(images, pos_cm, action_xy, target_cm)``:

    - ``images``: ``(7, H, W)`` uint8, ``Δx_t`` RGB, ``x_t`` RGB, action image;
    - ``pos_cm``: ``(2,)`` float32, obstacle centre at ``t``;
    - ``action_xy``: ``(2,)`` float32, action centre in model pixels;
    - ``target_cm``: ``(2,)`` float32, obstacle centre at ``t+1``.
    """

    def __init__(self, samples: Sequence[Sample], grid: ActionGrid | None = None) -> None:
        self.grid = grid or ActionGrid()
        self.trials = [s.trial for s in samples]
        self.steps = [s.step for s in samples]
        acts = action_images(self.grid)  # (n_actions, H, W) uint8
        n = len(samples)
        size = self.grid.image_size
        self.images = torch.empty((n, 7, size, size), dtype=torch.uint8)
        for i, s in enumerate(samples):
            if s.x_rgb.shape[:2] != (size, size):
                raise DatasetError(
                    f"sample {s.trial} step {s.step}: image {s.x_rgb.shape[:2]} "
                    f"is not the grid's {size}x{size}"
                )
            self.images[i] = torch.from_numpy(stack_uint8(s.dx_rgb, s.x_rgb, acts[s.action]))
        self.actions = torch.tensor([s.action for s in samples], dtype=torch.long)
        centers = torch.from_numpy(self.grid.centers())  # (n_actions, 2)
        self.action_xy = centers[self.actions] if n else torch.empty((0, 2))
        self.pos_cm = torch.tensor([s.pos_cm for s in samples], dtype=torch.float32).reshape(n, 2)
        self.target_cm = torch.tensor([s.next_pos_cm for s in samples], dtype=torch.float32)
        self.target_cm = self.target_cm.reshape(n, 2)

    def __len__(self) -> int:
        return self.images.shape[0]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.images[i], self.pos_cm[i], self.action_xy[i], self.target_cm[i]

    def subset(self, trials: Sequence[str]) -> DynamicsDataset:
        """The samples of the given trials (a view sharing storage)."""
        keep = set(trials)
        idx = [i for i, t in enumerate(self.trials) if t in keep]
        out = DynamicsDataset.__new__(DynamicsDataset)
        out.grid = self.grid
        out.trials = [self.trials[i] for i in idx]
        out.steps = [self.steps[i] for i in idx]
        index = torch.tensor(idx, dtype=torch.long)
        out.images = self.images[index]
        out.actions = self.actions[index]
        out.action_xy = self.action_xy[index]
        out.pos_cm = self.pos_cm[index]
        out.target_cm = self.target_cm[index]
        return out

    def trial_names(self) -> list[str]:
        return sorted(set(self.trials))

    def displacement_cm(self) -> np.ndarray:
        """``(N, 2)`` true displacement from ``t`` to ``t+1``."""
        return (self.target_cm - self.pos_cm).numpy()
