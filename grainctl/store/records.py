"""What the trial store holds: trial statuses and their life cycle, trial and step records."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from grainctl.store.decision import DecisionRecord


class TrialStatus(StrEnum):
    PENDING = "pending"
    RUNNING = "running"
    AWAITING_RESET = "awaiting_reset"
    COMPLETED = "completed"
    ABORTED = "aborted"
    FAULT = "fault"
    ESTOPPED = "estopped"
    INTERRUPTED = "interrupted"

    @property
    def terminal(self) -> bool:
        return self in TERMINAL


class TrialKind(StrEnum):
    MANIPULATE = "manipulate"
    COLLECT = "collect"


TERMINAL = frozenset(
    {
        TrialStatus.COMPLETED,
        TrialStatus.ABORTED,
        TrialStatus.FAULT,
        TrialStatus.ESTOPPED,
        TrialStatus.INTERRUPTED,
    }
)
# Unfinished statuses: found at start-up, they mean the process died during the trial.
LIVE = frozenset({TrialStatus.PENDING, TrialStatus.RUNNING, TrialStatus.AWAITING_RESET})

_ENDINGS = {TrialStatus.ABORTED, TrialStatus.FAULT, TrialStatus.ESTOPPED, TrialStatus.INTERRUPTED}
TRANSITIONS: Mapping[TrialStatus, frozenset[TrialStatus]] = {
    TrialStatus.PENDING: frozenset({TrialStatus.RUNNING, TrialStatus.AWAITING_RESET} | _ENDINGS),
    TrialStatus.RUNNING: frozenset({TrialStatus.AWAITING_RESET, TrialStatus.COMPLETED} | _ENDINGS),
    TrialStatus.AWAITING_RESET: frozenset({TrialStatus.RUNNING, TrialStatus.COMPLETED} | _ENDINGS),
    **{s: frozenset() for s in TERMINAL},
}


def allowed(old: TrialStatus, new: TrialStatus) -> bool:
    return new in TRANSITIONS[old]


@dataclass(frozen=True)
class ObstaclePos:
    """One obstacle's centre on the slope: ``x_cm`` across, ``y_cm`` downhill."""

    id: int
    x_cm: float
    y_cm: float

    @classmethod
    def coerce(cls, value: ObstaclePos | Mapping[str, Any] | tuple[Any, ...]) -> ObstaclePos:
        """From an ``ObstaclePos``, a mapping ``{id, x_cm, y_cm}`` or a tuple ``(id, x, y)``."""
        if isinstance(value, ObstaclePos):
            out = value
        elif isinstance(value, Mapping):
            out = cls(int(value["id"]), float(value["x_cm"]), float(value["y_cm"]))
        else:
            ident, x, y = value
            out = cls(int(ident), float(x), float(y))
        if not (math.isfinite(out.x_cm) and math.isfinite(out.y_cm)):
            raise ValueError(f"obstacle {out.id}: x_cm and y_cm must be finite")
        return cls(int(out.id), float(out.x_cm), float(out.y_cm))

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "x_cm": self.x_cm, "y_cm": self.y_cm}


@dataclass(frozen=True)
class TrialRecord:
    """One trial as stored. Times are Unix seconds (UTC); ``success`` only when completed."""

    id: int
    kind: str
    method: str
    task: str | None
    config: dict[str, Any]
    targets: Any
    seed: int | None
    status: TrialStatus
    success: bool | None
    reason: str | None
    created_at: float
    started_at: float | None
    ended_at: float | None
    n_steps: int
    # what ran it (None for trials recorded before these were kept): the model
    # checkpoint's file name and SHA-256 (None for methods without a model), the SHA-256
    # of the resolved settings (canonical JSON) and of the config file, the code version
    checkpoint: str | None = None
    checkpoint_sha256: str | None = None
    settings_sha256: str | None = None
    config_sha256: str | None = None
    code_version: str | None = None

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["status"] = str(self.status)
        return d


@dataclass(frozen=True)
class StepRecord:
    """One committed step. ``action_pos_mm`` is the excavation point in gantry mm;
    ``frame_path`` is relative to the store root (16-bit PNG, depth in mm)."""

    trial_id: int
    index: int
    started_at: float | None
    ended_at: float | None
    recorded_at: float
    action_index: int | None
    action_pos_mm: tuple[float, float] | None
    obstacles_before: tuple[ObstaclePos, ...]
    obstacles_after: tuple[ObstaclePos, ...]
    predictions: Any
    frame_path: str | None
    frame_sha256: str | None
    ground_truth: Any

    @property
    def decision(self) -> DecisionRecord | None:
        """``predictions`` as the typed record (None: a step without a decision record,
        a collection's); ValueError for a malformed one."""
        return DecisionRecord.read(self.predictions)

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["obstacles_before"] = [o.to_json() for o in self.obstacles_before]
        d["obstacles_after"] = [o.to_json() for o in self.obstacles_after]
        return d


def jsonable(value: Any) -> Any:
    """Plain JSON types from numpy values, tuples and dataclasses; NaN and inf become None
    (so that every stored document is strict JSON)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, ObstaclePos):
        return value.to_json()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    raise TypeError(f"cannot store a {type(value).__name__} as JSON")
