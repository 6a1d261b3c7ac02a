"""What a training run is asked for (:class:`TrainConfig`, checked on construction)
and how it fails (:class:`TrainError`); the run itself is :mod:`grainctl.model.train`.
Lengths in cm, the model's position unit is ``cm_per_unit`` cm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from grainctl.errors import GrainctlError
from grainctl.model import preset, train_defaults
from grainctl.model.precision import PRECISIONS

SCHEDULES = ("constant", "onecycle")
# "release": positions labelled like the release (its colour camera's frame, offset and
# scaled against the depth view: the measured Preprocessing.label_to_view); "view":
# positions are where the obstacle lies in the depth view (grainctl's own exports).
LABEL_FRAMES = ("release", "view")
DEVICES = ("auto", "cpu", "cuda")
KEEP = ("best", "last")


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "small"
    # "" keeps the preset's formulation.
    target: str = ""
    action_input: str = ""
    data: tuple[str, ...] = ()
    out: str = "models/model.pt"
    epochs: int = 60
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-2
    schedule: str = "onecycle"
    warmup_frac: float = 0.1
    seed: int = 0
    split_seed: int = 0
    # Train on every trial (no validation or test split); "best" is then the last epoch.
    all_trials: bool = False
    precision: str = "auto"
    device: str = "auto"
    threads: int = 0
    # Stop at the end of the epoch that passes this many minutes (0: no limit).
    time_limit_min: float = 0.0
    resume: bool = False
    # Start from this checkpoint's weights (e.g. pretrained on simulated data); "" = fresh.
    init_from: str = ""
    progress: bool = True
    cm_per_unit: float = 40.0
    labels: str = "release"
    # Models averaged (different seeds: seed, seed + 1, ...); 0: the preset's (1 unless
    # the preset is an ensemble).
    ensemble: int = 0
    # Also measure action_spread_cm on the validation and test trials at the end.
    action_spread: bool = True
    # Augmentation: shift each training sample across the slope by a whole number of
    # model pixels drawn from [-shift_px, shift_px], its images, action and positions
    # together, the displacement kept (as if the slope were the same across); 0: off.
    shift_px: int = 0
    # Which epoch the checkpoint keeps: "best" (lowest error on the validation trials) or
    # "last" (the epoch count fixed in advance, the validation trials only measured).
    keep: str = "best"
    # A quantile model's level_scale (grainctl.model.evaluate.calibrate_levels), per axis:
    # None fits it on the validation trials (1 without any); given, it is set as it is
    # (for --all-trials: the factors fitted by split runs of the same settings).
    level_scale: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        preset(self.preset)
        if self.target not in ("", "absolute", "displacement"):
            raise ValueError("target must be '', 'absolute' or 'displacement'")
        if self.action_input not in ("", "image", "vector"):
            raise ValueError("action_input must be '', 'image' or 'vector'")
        if self.epochs <= 0:
            raise ValueError("epochs must be > 0")
        if self.batch_size <= 0:
            raise ValueError("batch_size must be > 0")
        if self.lr <= 0:
            raise ValueError("lr must be > 0")
        if self.weight_decay < 0:
            raise ValueError("weight_decay must be >= 0")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}")
        if not 0.0 <= self.warmup_frac < 1.0:
            raise ValueError("warmup_frac must be in [0, 1)")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}")
        if self.device not in DEVICES:
            raise ValueError(f"device must be one of {DEVICES}")
        if self.threads < 0:
            raise ValueError("threads must be >= 0")
        if self.time_limit_min < 0:
            raise ValueError("time_limit_min must be >= 0")
        if self.cm_per_unit <= 0:
            raise ValueError("cm_per_unit must be > 0")
        if self.labels not in LABEL_FRAMES:
            raise ValueError(f"labels must be one of {LABEL_FRAMES}")
        if self.ensemble < 0:
            raise ValueError("ensemble must be >= 0")
        if self.shift_px < 0:
            raise ValueError("shift_px must be >= 0")
        if self.keep not in KEEP:
            raise ValueError(f"keep must be one of {KEEP}")
        if self.level_scale is not None and (
            len(self.level_scale) != 2 or not all(x > 0 for x in self.level_scale)
        ):
            raise ValueError("level_scale must be two factors > 0 (x, y)")

    @classmethod
    def for_preset(cls, name: str, **overrides: Any) -> TrainConfig:
        """The preset's training defaults (the paper's for the paper presets), overridden."""
        base = train_defaults(name)
        base.update({k: v for k, v in overrides.items() if v is not None})
        return cls(preset=name, **base)


class TrainError(GrainctlError):
    """Training cannot start or continue (bad data, mismatched resume state)."""
