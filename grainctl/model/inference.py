"""Fast batched inference: a whole decision (every action for every obstacle) at once.

The trunk runs in the format :func:`grainctl.model.precision.inference_path` chose:
bfloat16 where the processor multiplies it natively (AMX/AVX512-BF16; weights converted
once, since autocast over float32 weights would convert every weight on every call),
float32 elsewhere; the small regression head always in float32, under
``torch.inference_mode``. Attention uses fused SDPA; in bf16 the ViT's linear layers fuse
bias, GELU and the residual add into oneDNN's GEMMs (weights in their plain layout:
prepacking them was no faster here). Each model's ``decide``
computes what does not depend on the action once per obstacle (the first convolution's
or the patch embedding's observation part; with the action as a vector, everything but
the head), and the ViT's last block only for the CLS token. An ensemble runs each member
this way and averages.
:func:`prepare_for_inference` also keeps the activations' freed memory mapped
(:func:`keep_freed_memory`).
"""

from __future__ import annotations

import ctypes
import logging
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from grainctl.model.cnn import CNNDynamics
from grainctl.model.ensemble import EnsembleDynamics
from grainctl.model.precision import inference_path
from grainctl.model.vit import ViTDynamics
from grainctl.representations import mask_obstacles, stack_uint8

logger = logging.getLogger(__name__)

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_B = 32 << 20  # the most glibc allows on 64-bit
_TRIM_THRESHOLD_B = 1 << 30
_kept = False


def keep_freed_memory() -> bool:
    """Have glibc's malloc serve blocks up to 32 MB from its heaps and keep what is
    freed there, for this process. By default a block over its (adaptive) threshold is
    mapped fresh and unmapped when freed, so every decision faulted in and zeroed its
    activations again: about 12,300 minor page faults (50 MB) per 60-candidate paper
    decision on the development machine, none after this. Freed memory stays with the
    process, so its resident size holds at the peak of one decision. Returns whether
    it applied (not on other C libraries)."""
    global _kept
    if not _kept:
        try:
            mallopt = ctypes.CDLL("libc.so.6").mallopt
        except (OSError, AttributeError):
            return False
        _kept = (
            mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_B) == 1
            and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_B) == 1
        )
    return _kept


def prepare_for_inference(model: nn.Module, dtype: torch.dtype | None = None) -> nn.Module:
    """Eval mode, trunk in ``dtype`` (None: the one :func:`inference_path` chooses for the
    CPU), regression head in float32, a CNN's batch norms folded into its convolutions
    (in place; returns it: for inference only); the process's allocator keeps freed
    memory (:func:`keep_freed_memory`)."""
    if dtype is None:
        dtype = inference_path().dtype
    keep_freed_memory()
    if isinstance(model, EnsembleDynamics):
        for member in model.members:
            prepare_for_inference(member, dtype)
        return model.eval()
    model.eval()
    if isinstance(model, CNNDynamics):
        model.fold_batch_norms()  # in the weights' own format, before any rounding
    model.to(dtype)
    model.head.float()  # type: ignore[union-attr]
    if isinstance(model, CNNDynamics) and dtype != torch.float32:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    return model


def _dtype(model: nn.Module) -> torch.dtype:
    return next(model.parameters()).dtype


def _as_input(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """uint8 0-255 or float 0-1 -> ``dtype`` in [0, 1]."""
    return x.to(dtype) / 255.0 if x.dtype == torch.uint8 else x.to(dtype)


@torch.inference_mode()
def predict_batch(
    model: nn.Module, images: torch.Tensor, pos_cm: torch.Tensor, action_xy: torch.Tensor
) -> torch.Tensor:
    """``images (B, 7, H, W)`` uint8 or float in [0, 1], ``pos_cm (B, 2)``, ``action_xy (B, 2)``
    -> next centres ``(B, 2)`` float32 cm."""
    x = _as_input(images, _dtype(model))  # (B, 7, H, W)
    return model(x, pos_cm.float(), action_xy.float()).float()


@torch.inference_mode()
def decide(
    model: nn.Module,
    obs: torch.Tensor,
    pos_cm: torch.Tensor,
    action_imgs: torch.Tensor,
    action_xy: torch.Tensor,
) -> torch.Tensor:
    """One decision: ``obs (K, 6, H, W)`` (Δx, x with the other obstacles masked),
    ``pos_cm (K, 2)``, ``action_imgs (A, H, W)``, ``action_xy (A, 2)`` (uint8 images or
    floats in [0, 1]) -> predicted next centres ``(K, A, 2)`` float32 cm; an ensemble's
    is the mean of its members'."""
    return decide_members(model, obs, pos_cm, action_imgs, action_xy).mean(0)


@torch.inference_mode()
def decide_members(
    model: nn.Module,
    obs: torch.Tensor,
    pos_cm: torch.Tensor,
    action_imgs: torch.Tensor,
    action_xy: torch.Tensor,
) -> torch.Tensor:
    """:func:`decide` per ensemble member: ``(S, K, A, 2)`` cm, S the members (1 for a
    single model)."""
    out = decide_levels(model, obs, pos_cm, action_imgs, action_xy)  # (S, K, A, L, 2)
    return out[:, :, :, median_level(model)]


def levels_of(model: nn.Module) -> tuple[float, ...]:
    """The quantile levels a model predicts (``(0.5,)``: the median only)."""
    if isinstance(model, EnsembleDynamics):
        return levels_of(model.members[0])
    return tuple(getattr(model, "levels", (0.5,)))


def median_level(model: nn.Module) -> int:
    return levels_of(model).index(0.5)


@torch.inference_mode()
def decide_levels(
    model: nn.Module,
    obs: torch.Tensor,
    pos_cm: torch.Tensor,
    action_imgs: torch.Tensor,
    action_xy: torch.Tensor,
) -> torch.Tensor:
    """:func:`decide_members` at every quantile level :func:`levels_of` the model:
    ``(S, K, A, L, 2)`` cm."""
    if isinstance(model, EnsembleDynamics):
        dtype = _dtype(model)  # the members' inputs converted once
        o, a = _as_input(obs, dtype), _as_input(action_imgs, dtype)
        return torch.cat([decide_levels(m, o, pos_cm, a, action_xy) for m in model.members])
    dtype = _dtype(model)
    o = _as_input(obs, dtype)  # (K, 6, H, W)
    a = _as_input(action_imgs, dtype)  # (A, H, W)
    if isinstance(model, CNNDynamics):
        return model.decide_levels(o, pos_cm.float(), a, action_xy.float()).float()[None]
    assert isinstance(model, ViTDynamics)
    return model.decide(o, pos_cm.float(), a, action_xy.float()).float()[None, :, :, None]


def decision_inputs(
    x_rgb: np.ndarray,
    dx_rgb: np.ndarray,
    obstacles_px: Sequence[tuple[float, float]],
    radius_px: float,
) -> np.ndarray:
    """Observations of one decision, one per obstacle with the others masked (Alg. 2).

    ``x_rgb``, ``dx_rgb``: ``(H, W, 3)`` uint8 at the model size; ``obstacles_px``: K centres
    in model pixels -> ``(K, 6, H, W)`` uint8 (Δx RGB, x RGB).
    """
    out = np.empty((len(obstacles_px), 6, *x_rgb.shape[:2]), dtype=np.uint8)
    for k in range(len(obstacles_px)):
        others = [c for j, c in enumerate(obstacles_px) if j != k]
        xm, dxm = mask_obstacles(x_rgb, dx_rgb, others, radius_px) if others else (x_rgb, dx_rgb)
        out[k] = stack_uint8(dxm, xm, None)
    return out
