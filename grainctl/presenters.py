"""JSON presenters: what the API and the event bus send for a trial, a step and the rig.

Slope positions are ``{id, x_cm, y_cm}`` (slope cm, ``id`` the obstacle's track id or
None). Every function here is pure: no store write, no device command.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from grainctl.store import StepRecord, TrialRecord, TrialStore
from grainctl.store.decision import DecisionRecord
from grainctl.store.filters import TrialFilter
from grainctl.store.records import jsonable

if TYPE_CHECKING:
    from grainctl.rig import Rig


def _points(points: Mapping[int, tuple[float, float]]) -> list[dict[str, Any]]:
    return [{"id": k, "x_cm": x, "y_cm": y} for k, (x, y) in points.items()]


def predicted_points(predictions: Any) -> list[dict[str, Any]]:
    """The predicted next centre of every obstacle for the chosen action, from a step's
    recorded ``predictions`` (:class:`grainctl.store.decision.DecisionRecord`, any of
    its shapes); ValueError for a malformed record."""
    rec = DecisionRecord.read(predictions)
    return _points(rec.chosen_predictions()) if rec is not None else []


def decision_reason(predictions: Any) -> str | None:
    """Why a step's excavation was chosen, or why the trial ended there (the policy's
    stop or one of the runner's rules), from the step's recorded ``predictions``."""
    rec = DecisionRecord.read(predictions)
    return (rec.reason or None) if rec is not None else None


def step_targets(predictions: Any) -> list[dict[str, Any]] | None:
    """The current targets of a manipulation step (None: its record names none)."""
    rec = DecisionRecord.read(predictions)
    return _points(rec.targets) if rec is not None and rec.targets is not None else None


def record_targets(targets: Any) -> list[dict[str, Any]]:
    """A manipulate trial's recorded targets (per obstacle, ``[[x, y], ...]``)."""
    out: list[dict[str, Any]] = []
    for ts in targets if isinstance(targets, list) else ():
        with contextlib.suppress(TypeError, ValueError, IndexError):
            for xy in ts:
                out.append({"id": None, "x_cm": float(xy[0]), "y_cm": float(xy[1])})
    return out


def positions(values: Any) -> list[dict[str, Any]]:
    """``{id, x_cm, y_cm}`` dicts from obstacle records, mappings or ``(id, x, y)``."""
    out = []
    for i, v in enumerate(values or ()):
        with contextlib.suppress(TypeError, ValueError, KeyError, IndexError):
            if hasattr(v, "to_json"):
                v = v.to_json()
            if isinstance(v, Mapping):
                ident = v.get("id", i)
                x, y = float(v["x_cm"]), float(v["y_cm"])
            elif len(v) == 3:
                ident, x, y = v
            else:
                ident, (x, y) = i, v
            out.append({"id": None if ident is None else int(ident), "x_cm": float(x),
                        "y_cm": float(y)})  # fmt: skip
    return out


def step_event(step: StepRecord) -> dict[str, Any]:
    """The ``step`` event of one recorded step."""
    return {
        "trial_id": step.trial_id,
        "index": step.index,
        "action": step.action_index,
        "action_pos_mm": None if step.action_pos_mm is None else list(step.action_pos_mm),
        "obstacles_before": [o.to_json() for o in step.obstacles_before],
        "obstacles_after": [o.to_json() for o in step.obstacles_after],
        "predictions": step.predictions,
        "predicted": predicted_points(step.predictions),
        "why": decision_reason(step.predictions),
        "started_at": step.started_at,
        "ended_at": step.ended_at,
    }


def device_status(rig: Rig) -> tuple[dict[str, Any], list[float] | None]:
    """Each open device's state by its name, and the gantry's position (mm; None before
    its first status report or without a gantry)."""
    devices: dict[str, Any] = {}
    gantry_position = None
    if rig.gantry is not None:
        g = rig.gantry
        st = g.status()
        devices[g.config.device] = {
            "state": st.state_text if st else ("fault" if g.fault else "opening"),
            "homed": g.homed,
            "fault": str(g.fault) if g.fault else None,
        }
        gantry_position = list(g.position_mm) if st else None
    if rig.legs is not None:
        for leg in rig.legs.legs:
            devices[leg.name] = {
                "state": leg.state.name.lower() if leg.state is not None else "unknown",
                "position_rev": leg.position_rev,
                "fault": str(rig.legs.fault) if rig.legs.fault else None,
            }
    if rig.camera is not None:
        cam = rig.camera
        stats = cam.stats
        ended = getattr(cam, "playback_ended", False)
        devices[rig.settings.camera.device] = {
            "state": "fault" if cam.fault else ("ended" if ended else "streaming"),
            "frames": stats.frames_received,
            # frame numbers skipped between frames received, and how often
            "dropped_frames": stats.dropped_frames,
            "frame_gaps": stats.frame_gaps,
            "playback": rig.settings.camera.playback or None,
            "fault": str(cam.fault) if cam.fault else None,
        }
    return devices, gantry_position


def trials_page(
    store: TrialStore, limit: int, offset: int, filters: TrialFilter | None = None
) -> bytes:
    trials = store.list_trials(offset=offset, limit=limit, filters=filters)
    dug = store.excavations([t.id for t in trials])
    doc: dict[str, Any] = {
        "trials": [{**trial_summary(t), "excavations": dug.get(t.id, 0)} for t in trials],
        "total": store.count_trials(filters=filters),
        "limit": limit,
        "offset": offset,
    }
    if filters is not None and not filters.empty:
        doc["filters"] = filters.to_json()
    return encode_json(doc)


def encode_json(doc: Any) -> bytes:
    """A response body: compact JSON, NaN refused."""
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()


def trial_summary(t: TrialRecord) -> dict[str, Any]:
    return {
        "id": t.id,
        "kind": t.kind,
        "method": t.method,
        "task": t.task,
        "status": str(t.status),
        "success": t.success,
        "reason": t.reason,
        "seed": t.seed,
        "targets": t.targets,
        "created_at": t.created_at,
        "started_at": t.started_at,
        "ended_at": t.ended_at,
        "n_steps": t.n_steps,
        "checkpoint": t.checkpoint,
        "checkpoint_sha256": t.checkpoint_sha256,
        "settings_sha256": t.settings_sha256,
        "config_sha256": t.config_sha256,
        "code_version": t.code_version,
    }


def step_json(s: StepRecord) -> dict[str, Any]:
    d = s.to_json()
    d["action"] = d.pop("action_index")
    d["predicted"] = predicted_points(s.predictions)
    d["why"] = decision_reason(s.predictions)
    return d


def request_json(request: Any) -> dict[str, Any]:
    with contextlib.suppress(TypeError):
        if dataclasses.is_dataclass(request) and not isinstance(request, type):
            return dict(jsonable(dataclasses.asdict(request)))
    return {}
