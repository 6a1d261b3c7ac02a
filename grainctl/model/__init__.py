"""Dynamics models: the paper's ViT, its vector-action ablation and a small CNN.

``preset(name)`` gives a config, ``build_model(config)`` the module; every module maps
``(images (B, 7, H, W) in [0, 1], pos_cm (B, 2), action_xy (B, 2))`` to the obstacle's
next centre in cm ``(B, 2)``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from torch import nn

from grainctl.model.cnn import CNNConfig, CNNDynamics
from grainctl.model.ensemble import EnsembleConfig, EnsembleDynamics
from grainctl.model.vit import ViTConfig, ViTDynamics

ModelConfig = ViTConfig | CNNConfig | EnsembleConfig
# the midpoints of five equally likely bins: as samples, each stands for a fifth
QUANTILE_LEVELS = (0.1, 0.3, 0.5, 0.7, 0.9)
# the same with the upper tail resolved: the long run-outs (about 1 dig in 60 carries an
# obstacle more than 5 cm) that lose a placed obstacle; as samples each level stands for
# its cell of the probability axis (grainctl.model.common.level_weights)
TAIL_QUANTILE_LEVELS = (0.1, 0.3, 0.5, 0.7, 0.9, 0.97, 0.995)

PRESETS: dict[str, ModelConfig] = {
    # The paper's model: 7x128x128, absolute next position.
    "paper": ViTConfig(),
    # The same ViT predicting the displacement from the current position (an input).
    "paper-displacement": ViTConfig(target="displacement", out_scale_cm=4.0),
    # The paper's action ablation: 6 channels, the action (x, y) joined at the head.
    "paper-vector": ViTConfig(in_channels=6, action_input="vector"),
    "paper-vector-displacement": ViTConfig(
        in_channels=6, action_input="vector", target="displacement", out_scale_cm=4.0
    ),
    # The CPU model, chosen on held-out release trials: the action image at the input
    # (models fusing it later learned to ignore it), the input average-pooled to 64x64.
    # It trains as an ensemble of 3 (TRAIN_OVERRIDES), which a 60-candidate decision
    # runs well within 20 ms; see docs/MODEL.md for the comparison.
    "small": CNNConfig(pool=2, channels=(16, 32, 64)),
    # The same CNN predicting the outcome's distribution: per axis its quantiles at five
    # equally likely levels (the planner's samples; 0.1 and 0.9 bound the 80 % interval),
    # trained by the quantile loss.
    "small-quantile": CNNConfig(pool=2, channels=(16, 32, 64), quantiles=QUANTILE_LEVELS),
    "small-tail": CNNConfig(pool=2, channels=(16, 32, 64), quantiles=TAIL_QUANTILE_LEVELS),
    "small-absolute": CNNConfig(
        pool=2, channels=(16, 32, 64), target="absolute", pos_channel=False, out_scale_cm=40.0
    ),
    "small-vector": CNNConfig(pool=2, channels=(16, 32, 64), in_channels=6, action_input="vector"),
    # The wider single CNN that the ensemble replaced.
    "small-wide": CNNConfig(pool=2, channels=(32, 64, 96)),
    # The same CNN at full resolution (slower decisions).
    "small-full": CNNConfig(),
    # A small ViT for comparison with the small CNN.
    "small-vit": ViTConfig(
        width=192,
        depth=4,
        heads=3,
        mlp_dim=768,
        head_hidden=256,
        target="displacement",
        out_scale_cm=4.0,
    ),
}

# Training defaults per architecture family: the paper's settings for the paper presets.
TRAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    # The release code trains with batch 1; 8 keeps the CPU busy with the same lr.
    "paper": {
        "lr": 5e-6,
        "weight_decay": 1e-3,
        "schedule": "constant",
        "batch_size": 8,
        "epochs": 30,
    },
    # Chosen by 5-fold cross-validation by trial on the release.
    "small": {
        "lr": 1e-3,
        "weight_decay": 1e-2,
        "schedule": "onecycle",
        "batch_size": 32,
        "epochs": 30,
    },
}


# Per preset, over its family's defaults: the shipped small models train as an ensemble
# of 3 with stronger weight decay (chosen on the release's validation trials).
TRAIN_OVERRIDES: dict[str, dict[str, Any]] = {
    name: {"weight_decay": 5e-2, "ensemble": 3}
    for name in ("small", "small-absolute", "small-vector", "small-quantile", "small-tail")
}


def train_defaults(name: str) -> dict[str, Any]:
    base = dict(TRAIN_DEFAULTS["paper" if name.startswith("paper") else "small"])
    base.update(TRAIN_OVERRIDES.get(name, {}))
    return base


def preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, not {name!r}") from None


def with_formulation(
    cfg: ModelConfig, target: str | None = None, action_input: str | None = None
) -> ModelConfig:
    """The config with another target or action input, adjusting what depends on them."""
    if isinstance(cfg, EnsembleConfig):
        member = with_formulation(cfg.member, target, action_input)
        assert not isinstance(member, EnsembleConfig)
        return dataclasses.replace(cfg, member=member)
    changes: dict[str, Any] = {}
    if action_input is not None and action_input != cfg.action_input:
        changes["action_input"] = action_input
        changes["in_channels"] = 7 if action_input == "image" else 6
    if target is not None and target != cfg.target:
        changes["target"] = target
        changes["out_scale_cm"] = 40.0 if target == "absolute" else 4.0
        if isinstance(cfg, CNNConfig):
            changes["pos_channel"] = target == "displacement"
    return dataclasses.replace(cfg, **changes) if changes else cfg


def build_model(cfg: ModelConfig) -> nn.Module:
    if isinstance(cfg, ViTConfig):
        return ViTDynamics(cfg)
    if isinstance(cfg, CNNConfig):
        return CNNDynamics(cfg)
    if isinstance(cfg, EnsembleConfig):
        return EnsembleDynamics(cfg)
    raise TypeError(f"not a model config: {type(cfg).__name__}")


def config_to_dict(cfg: ModelConfig) -> dict[str, Any]:
    if isinstance(cfg, EnsembleConfig):
        return {"arch": cfg.arch, "size": cfg.size, "member": config_to_dict(cfg.member)}
    return {"arch": cfg.arch, **dataclasses.asdict(cfg)}


def config_from_dict(data: dict[str, Any]) -> ModelConfig:
    """Inverse of :func:`config_to_dict`; raises ValueError on an unknown arch or field."""
    data = dict(data)
    arch = data.pop("arch", None)
    if arch == "ensemble":
        unknown = sorted(set(data) - {"size", "member"})
        if unknown:
            raise ValueError(f"unknown ensemble config fields: {unknown}")
        member = config_from_dict(dict(data.get("member") or {}))
        if isinstance(member, EnsembleConfig):
            raise ValueError("an ensemble's member cannot be an ensemble")
        return EnsembleConfig(member=member, size=int(data.get("size", 0)))
    classes: dict[str, type[ViTConfig] | type[CNNConfig]] = {"vit": ViTConfig, "cnn": CNNConfig}
    if arch not in classes:
        raise ValueError(f"arch must be one of {sorted([*classes, 'ensemble'])}, not {arch!r}")
    cls = classes[arch]
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown {arch} config fields: {unknown}")
    for f in dataclasses.fields(cls):
        if f.name in data and isinstance(data[f.name], list):
            data[f.name] = tuple(data[f.name])
    return cls(**data)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = [
    "PRESETS",
    "CNNConfig",
    "CNNDynamics",
    "EnsembleConfig",
    "EnsembleDynamics",
    "ModelConfig",
    "ViTConfig",
    "ViTDynamics",
    "build_model",
    "config_from_dict",
    "config_to_dict",
    "count_parameters",
    "preset",
    "train_defaults",
    "with_formulation",
]
