"""An ensemble: identically configured dynamics models whose predictions are averaged.

Members differ only in their initialisation and shuffling seeds; averaging their
predictions removes part of the variance that a few hundred training samples leave in
one model (its L1 error is never above the members' mean).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from grainctl.model.cnn import CNNConfig, CNNDynamics
from grainctl.model.vit import ViTConfig, ViTDynamics


@dataclass(frozen=True)
class EnsembleConfig:
    member: CNNConfig | ViTConfig = field(default_factory=CNNConfig)
    size: int = 3

    def __post_init__(self) -> None:
        if not isinstance(self.member, CNNConfig | ViTConfig):
            raise ValueError("member must be a CNN or ViT config")
        if self.size < 1:
            raise ValueError("size must be >= 1")

    @property
    def arch(self) -> str:
        return "ensemble"

    @property
    def image_size(self) -> int:
        return self.member.image_size

    @property
    def in_channels(self) -> int:
        return self.member.in_channels

    @property
    def action_input(self) -> str:
        return self.member.action_input

    @property
    def target(self) -> str:
        return self.member.target

    @property
    def pos_scale_cm(self) -> float:
        return self.member.pos_scale_cm

    @property
    def out_scale_cm(self) -> float:
        return self.member.out_scale_cm


class EnsembleDynamics(nn.Module):
    """``(images (B, 7, H, W), pos_cm (B, 2), action_xy (B, 2))`` -> mean of the members'
    next centres ``(B, 2)`` cm."""

    def __init__(self, cfg: EnsembleConfig) -> None:
        super().__init__()
        self.cfg = cfg
        make = CNNDynamics if isinstance(cfg.member, CNNConfig) else ViTDynamics
        self.members = nn.ModuleList(make(cfg.member) for _ in range(cfg.size))  # type: ignore[arg-type]

    def forward(
        self,
        images: torch.Tensor,
        pos_cm: torch.Tensor,
        action_xy: torch.Tensor,
        levels: bool = False,
    ) -> torch.Tensor:
        """The members' mean ``(B, 2)``; with ``levels`` (CNN members), the mean of their
        quantiles at each level ``(B, L, 2)`` (quantile averaging)."""
        if levels:
            outs = [m(images, pos_cm, action_xy, levels=True).float() for m in self.members]
        else:
            outs = [m(images, pos_cm, action_xy).float() for m in self.members]  # each (B, 2)
        return torch.stack(outs).mean(0)
