"""Self-describing checkpoints: weights plus everything needed to use them.

A checkpoint is a ``torch.save`` dict of plain types and tensors (read back with
``weights_only=True``): the model config, the preprocessing of its inputs, where the
data came from, metrics, and for resumable ones the optimizer state.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from grainctl.errors import GrainctlError
from grainctl.model import ModelConfig, build_model, config_from_dict, config_to_dict
from grainctl.representations import Preprocessing

logger = logging.getLogger(__name__)

FORMAT = "grainctl-dynamics"
VERSION = 1


class CheckpointError(GrainctlError):
    """A checkpoint is missing, unreadable, or not a usable dynamics checkpoint."""


@dataclass
class Checkpoint:
    config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    preprocessing: Preprocessing
    preset: str = ""
    provenance: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)
    # Resume state (only in the "last" checkpoint of a run).
    resume: dict[str, Any] = field(default_factory=dict)
    created: str = ""
    path: str = ""

    def build(self, device: str | torch.device = "cpu") -> nn.Module:
        """The model with these weights, in eval mode."""
        model = build_model(self.config)
        try:
            load_weights(model, self.state_dict)
        except RuntimeError as err:
            first = str(err).strip().splitlines()[0]
            raise CheckpointError(
                f"{self.path}: weights do not match the config: {first}"
            ) from None
        return model.to(device).eval()


def load_weights(model: nn.Module, state: dict[str, torch.Tensor]) -> None:
    """``model.load_state_dict(state)``, where a checkpoint written before the quantile
    models' ``level_scale`` existed keeps it as trained (1)."""
    own = model.state_dict()
    missing = {k: own[k] for k in own if k.endswith("level_scale") and k not in state}
    model.load_state_dict({**state, **missing})


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _plain(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def save_checkpoint(path: Path | str, ckpt: Checkpoint) -> Path:
    """Write atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "preset": ckpt.preset,
        "model_config": config_to_dict(ckpt.config),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in ckpt.state_dict.items()},
        "preprocessing": _plain(ckpt.preprocessing),
        "provenance": _plain(ckpt.provenance),
        "metrics": _plain(ckpt.metrics),
        "train": _plain(ckpt.train),
        "resume": ckpt.resume,
        "created": ckpt.created
        or datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: Path | str) -> Checkpoint:
    """Read a checkpoint; every failure is a :class:`CheckpointError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: not a readable checkpoint ({reason[:200]})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a grainctl dynamics checkpoint")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {payload.get('version')!r}, this grainctl reads {VERSION}"
        )
    try:
        config = config_from_dict(payload["model_config"])
        pre = dict(payload["preprocessing"])
        for k, v in pre.items():
            if isinstance(v, list):
                pre[k] = tuple(v)
        preprocessing = Preprocessing(**pre)
        state = payload["state_dict"]
        if not isinstance(state, dict):
            raise ValueError("state_dict is not a dict")
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: malformed checkpoint ({err})") from None
    return Checkpoint(
        config=config,
        state_dict=state,
        preprocessing=preprocessing,
        preset=str(payload.get("preset", "")),
        provenance=dict(payload.get("provenance") or {}),
        metrics=dict(payload.get("metrics") or {}),
        train=dict(payload.get("train") or {}),
        resume=dict(payload.get("resume") or {}),
        created=str(payload.get("created", "")),
        path=str(path),
    )


def load_model(
    path: Path | str, device: str | torch.device = "cpu"
) -> tuple[nn.Module, Checkpoint]:
    """Checkpoint -> (model in eval mode on ``device``, checkpoint)."""
    ckpt = load_checkpoint(path)
    return ckpt.build(device), ckpt
