"""The paper's Vision Transformer dynamics model and its vector-action ablation.

``paper``: 7x128x128 input, 16x16 patches by a stride-16 Conv2d (64 patches) plus a CLS
token, a learned 65x768 position embedding, 6 pre-norm blocks (6 heads, width 768,
MLP 3072 with GELU, dropout 0.1), and a regression head on the CLS token
768 -> 3072 -> 2; about 46.3M parameters. ``paper-vector`` drops the action image
(6 channels) and joins the action's ``(x, y)`` at the head instead.

The last block computes only the CLS token's output, the one the head reads (its keys
and values still come from every token): the same numbers as the full block, about a
seventh of the trunk's work less.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from grainctl.model.common import (
    RegressionHead,
    check_common,
    head_extras,
    n_extra_inputs,
    per_candidate,
    to_position,
)
from grainctl.model.precision import fused_bf16_linears

_POINTWISE = getattr(torch.ops.mkldnn, "_linear_pointwise", None)


def _fusable(x: torch.Tensor, module: nn.Module) -> bool:
    """CPU bf16 inference where bf16 is native: oneDNN linear with fused GELU /
    residual-add epilogues (in fp32 they were no faster than PyTorch's own linear)."""
    return (
        _POINTWISE is not None
        and not module.training
        and not torch.is_grad_enabled()
        and fused_bf16_linears(x)
    )


def _linear(x: torch.Tensor, layer: nn.Linear, gelu: bool = False) -> torch.Tensor:
    """``(N, in)`` -> ``(N, out)``: oneDNN linear, optionally with exact GELU fused."""
    if gelu:
        assert _POINTWISE is not None
        return _POINTWISE(x, layer.weight, layer.bias, "gelu", [], "none")
    return _gemm(x, layer.weight, layer.bias, fused=True)


def _linear_add(x: torch.Tensor, residual: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """``(N, in)``, ``(N, out)`` -> ``residual + layer(x)`` with the add fused."""
    assert _POINTWISE is not None
    return _POINTWISE.binary(x, residual, layer.weight, layer.bias, "add")


def _gemm(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, fused: bool
) -> torch.Tensor:
    """``(N, in)`` @ ``weight (out, in)``ᵀ + ``bias`` -> ``(N, out)``, through oneDNN if fused."""
    if fused:
        assert _POINTWISE is not None
        # oneDNN falls back to a reference kernel, ~100x slower, for a strided weight
        return _POINTWISE(x.contiguous(), weight.contiguous(), bias, "none", [], "")
    return F.linear(x, weight, bias)


@dataclass(frozen=True)
class ViTConfig:
    image_size: int = 128
    patch_size: int = 16
    in_channels: int = 7
    width: int = 768
    depth: int = 6
    heads: int = 6
    mlp_dim: int = 3072
    head_hidden: int = 3072
    dropout: float = 0.1
    attn_dropout: float = 0.1
    head_dropout: float = 0.0
    # "image": the action is channel 7; "vector": (x, y) in pixels joined at the head.
    action_input: str = "image"
    # "absolute": predict the next centre (paper); "displacement": predict the change.
    target: str = "absolute"
    pos_scale_cm: float = 40.0
    # The head's output unit in cm (absolute: 40 makes it the release's normalized unit).
    out_scale_cm: float = 40.0

    def __post_init__(self) -> None:
        check_common(self, self.in_channels)
        if self.patch_size <= 0 or self.image_size % self.patch_size:
            raise ValueError("patch_size must be > 0 and divide image_size")
        if self.width <= 0 or self.heads <= 0 or self.width % self.heads:
            raise ValueError("width must be a positive multiple of heads")
        if self.depth <= 0:
            raise ValueError("depth must be > 0")
        if self.mlp_dim <= 0:
            raise ValueError("mlp_dim must be > 0")
        if self.head_hidden <= 0:
            raise ValueError("head_hidden must be > 0")
        for name in ("dropout", "attn_dropout", "head_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1)")

    @property
    def arch(self) -> str:
        return "vit"

    @property
    def n_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


class Attention(nn.Module):
    """Multi-head self-attention through fused scaled-dot-product attention."""

    def __init__(self, width: int, heads: int, attn_dropout: float, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.attn_dropout = attn_dropout
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.drop = nn.Dropout(dropout)

    def mix(self, x: torch.Tensor, fused: bool = False) -> torch.Tensor:
        """``(B, T, C)`` -> attention output before the projection, ``(B * T, C)``."""
        b, t, c = x.shape  # (B, T, C), T = 1 + n_patches
        # (B * T, 3C) fused, else (B, T, 3C)
        qkv = _linear(x.reshape(b * t, c), self.qkv) if fused else self.qkv(x)
        qkv = qkv.view(b, t, 3, self.heads, c // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, heads, T, C/heads)
        y = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.attn_dropout if self.training else 0.0
        )  # (B, heads, T, C/heads)
        return y.transpose(1, 2).reshape(b * t, c)  # (B * T, C)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape  # (B, T, C)
        return self.drop(self.proj(self.mix(x))).view(b, t, c)  # (B, T, C)

    def mix_cls(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, T, C)`` -> token 0's attention output before the projection, ``(B, C)``:
        its query against every token's key and value."""
        b, t, c = x.shape  # (B, T, C)
        fused = _fusable(x, self)
        w, bias = self.qkv.weight, self.qkv.bias  # (3C, C), (3C,): rows q, k, v
        q = _gemm(x[:, 0], w[:c], bias[:c], fused)  # (B, C)
        kv = _gemm(x.reshape(b * t, c), w[c:], bias[c:], fused)  # (B * T, 2C)
        kv = kv.view(b, t, 2, self.heads, c // self.heads)
        k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, heads, T, C/heads)
        y = F.scaled_dot_product_attention(
            q.view(b, self.heads, 1, -1),
            k,
            v,
            dropout_p=self.attn_dropout if self.training else 0.0,
        )  # (B, heads, 1, C/heads)
        return y.reshape(b, c)


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(ln(x)), then x + mlp(ln(x))."""

    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.width)
        self.attn = Attention(cfg.width, cfg.heads, cfg.attn_dropout, cfg.dropout)
        self.ln2 = nn.LayerNorm(cfg.width)
        self.fc1 = nn.Linear(cfg.width, cfg.mlp_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(cfg.mlp_dim, cfg.width)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _fusable(x, self):
            return self._forward_fused(x)
        x = x + self.attn(self.ln1(x))  # (B, T, C)
        return x + self.drop(self.fc2(self.act(self.fc1(self.ln2(x)))))  # (B, T, C)

    def _forward_fused(self, x: torch.Tensor) -> torch.Tensor:
        """The same block for bf16 CPU inference, bias/GELU/residual fused into the GEMMs."""
        b, t, c = x.shape  # (B, T, C)
        y = self.attn.mix(self.ln1(x), fused=True)  # (B * T, C)
        x2 = _linear_add(y, x.reshape(b * t, c), self.attn.proj)  # (B * T, C)
        u = _linear(self.ln2(x2), self.fc1, gelu=True)  # (B * T, mlp)
        return _linear_add(u, x2, self.fc2).view(b, t, c)  # (B, T, C)

    def forward_cls(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, T, C)`` -> the block's output at token 0 only, ``(B, C)``."""
        y = self.attn.mix_cls(self.ln1(x))  # (B, C)
        if _fusable(x, self):
            x0 = _linear_add(y, x[:, 0].contiguous(), self.attn.proj)  # (B, C)
            return _linear_add(_linear(self.ln2(x0), self.fc1, gelu=True), x0, self.fc2)
        x0 = x[:, 0] + self.attn.drop(self.attn.proj(y))  # (B, C)
        return x0 + self.drop(self.fc2(self.act(self.fc1(self.ln2(x0)))))  # (B, C)


class ViTDynamics(nn.Module):
    """``(images (B, 7, H, W), pos_cm (B, 2), action_xy (B, 2))`` -> next centre ``(B, 2)`` cm."""

    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch = nn.Conv2d(
            cfg.in_channels, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size
        )
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.width))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.n_patches, cfg.width))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.ln = nn.LayerNorm(cfg.width)
        self.head = RegressionHead(
            cfg.width + n_extra_inputs(cfg), cfg.head_hidden, cfg.head_dropout
        )
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls, std=0.02)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        nn.init.zeros_(self.head.fc2.weight)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, C_in, H, W)`` -> CLS features ``(B, width)``."""
        x = images[:, : self.cfg.in_channels].to(self.patch.weight.dtype)  # (B, 7 or 6, H, W)
        if _fusable(x, self):
            x = self._embed(x, self.patch.weight, self.patch.bias, fused=True)  # (B, N, C)
        else:
            x = self.patch(x)  # (B, C, H/P, W/P)
            x = x.flatten(2).transpose(1, 2)  # (B, N, C)
        return self._trunk(x)

    def _trunk(self, patches: torch.Tensor) -> torch.Tensor:
        """Patch embeddings ``(B, N, C)`` -> CLS features ``(B, C)``."""
        cls = self.cls.expand(patches.shape[0], -1, -1)  # (B, 1, C)
        x = self.drop(torch.cat([cls, patches], dim=1) + self.pos_embed)  # (B, 1 + N, C)
        *first, last = self.blocks
        for block in first:
            x = block(x)  # (B, 1 + N, C)
        assert isinstance(last, Block)
        return self.ln(last.forward_cls(x))  # (B, C)

    def _embed(
        self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, fused: bool
    ) -> torch.Tensor:
        """A stride-P patch convolution as one GEMM: ``(B, c, H, W)``, ``weight (C, c, P, P)``
        -> ``(B, N, C)``."""
        b, c, h, w = x.shape
        p = self.cfg.patch_size
        patches = x.view(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)
        patches = patches.reshape(b * (h // p) * (w // p), c * p * p)  # (B * N, c * P * P)
        out = _gemm(patches, weight.reshape(self.cfg.width, c * p * p), bias, fused)  # (B * N, C)
        return out.view(b, (h // p) * (w // p), self.cfg.width)

    def _head_out(
        self, h: torch.Tensor, pos_cm: torch.Tensor, action_xy: torch.Tensor
    ) -> torch.Tensor:
        """CLS features ``(B, C)`` -> next centre ``(B, 2)`` cm."""
        h = h.to(self.head.fc1.weight.dtype)  # the head may run in float32 under bf16
        extras = head_extras(self.cfg, pos_cm, action_xy, h.dtype)  # each (B, 2)
        out = self.head(torch.cat([h, *extras], dim=1) if extras else h)  # (B, 2)
        return to_position(self.cfg, out, pos_cm)  # (B, 2) cm

    def forward(
        self, images: torch.Tensor, pos_cm: torch.Tensor, action_xy: torch.Tensor
    ) -> torch.Tensor:
        return self._head_out(self.features(images), pos_cm, action_xy)  # (B, 2) cm

    def decide(
        self,
        obs: torch.Tensor,
        pos_cm: torch.Tensor,
        action_imgs: torch.Tensor,
        action_xy: torch.Tensor,
    ) -> torch.Tensor:
        """Every action for every obstacle: ``obs (K, 6, H, W)`` (Δx, x; others masked),
        ``pos_cm (K, 2)``, ``action_imgs (A, H, W)``, ``action_xy (A, 2)`` -> ``(K, A, 2)`` cm.

        The same numbers as one forward per candidate, without repeating what does not
        depend on the action: the patch embedding is linear, so it is split into its
        observation part (K times) and its action part (A times) and summed; with the
        action as a vector the trunk runs K times and only the head per candidate.
        """
        k, a = obs.shape[0], action_imgs.shape[0]
        pos, axy = per_candidate(pos_cm, action_xy)  # (K * A, 2) each
        if self.cfg.action_input == "vector":
            h = self.features(obs).repeat_interleave(a, dim=0)  # (K * A, C)
            return self._head_out(h, pos, axy).view(k, a, 2)
        w = self.patch.weight  # (C, 7, P, P)
        obs, acts = obs.to(w.dtype), action_imgs[:, None].to(w.dtype)  # (K, 6 | A, 1, H, W)
        fused = _fusable(obs, self)
        e_obs = self._embed(obs, w[:, :6], self.patch.bias, fused)  # (K, N, C)
        e_act = self._embed(acts, w[:, 6:], None, fused)  # (A, N, C)
        patches = (e_obs[:, None] + e_act[None]).flatten(0, 1)  # (K * A, N, C)
        return self._head_out(self._trunk(patches), pos, axy).view(k, a, 2)
