"""The typed record of a manipulation step's decision, as the store keeps it in the
step's ``predictions`` JSON column (:attr:`StepRecord.predictions`; the document the
runner writes is unchanged, so existing stores read as before).

The runner's document (``DecisionRecord.to_json``)::

    {"obstacle_ids": [track id per obstacle],
     "positions": {id: [u, v]}, "targets": {id: [u, v]}, "stage": [target index per obstacle],
     "decision": {"action": candidate index | None, "scores": [per candidate],
                  "predictions": {id: [[u, v] per candidate]} | None, "reason": str,
                  "spread": {id: [[su, sv] per candidate]}  (when the model gives one)},
     "candidates": [[index, u, v] per candidate],
     "chosen": column of the chosen candidate  |  "stop": why the trial ended}

``decision`` and ``candidates`` are absent on a trial's final step without a decision.
Two older shapes read too (:meth:`DecisionRecord.read`): a bare decision,
``{"predictions": {...}, "action": i}`` (the chosen column is the action), and the
chosen action's predictions alone, ``{"predicted": {id: [u, v]}}``. All lengths in cm,
slope frame (``u`` across, ``v`` downhill).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

XY = tuple[float, float]
Rows = dict[int, tuple[XY, ...]]  # per obstacle id, one (u, v) per candidate


def _xy(value: Any, where: str) -> XY:
    try:
        u, v = value
        return (float(u), float(v))
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be [u, v], not {value!r}") from None


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{where} must be an integer, not {value!r}")
    return value


def _points(doc: Any, where: str) -> dict[int, XY]:
    if not isinstance(doc, Mapping):
        raise ValueError(f"{where} must map track ids to [u, v]")
    return {int(k): _xy(v, f"{where}[{k}]") for k, v in doc.items()}


def _rows(doc: Any, where: str) -> Rows | None:
    if doc is None:
        return None
    if not isinstance(doc, Mapping):
        raise ValueError(f"{where} must map track ids to rows of [u, v]")
    out: Rows = {}
    for k, rows in doc.items():
        if not isinstance(rows, (list, tuple)):
            raise ValueError(f"{where}[{k}] must be a list of [u, v]")
        out[int(k)] = tuple(_xy(r, f"{where}[{k}]") for r in rows)
    return out


def _rows_json(rows: Rows) -> dict[str, list[list[float]]]:
    return {str(k): [list(p) for p in r] for k, r in rows.items()}


@dataclass(frozen=True)
class DecisionRecord:
    """One step's decision and the trial's state around it (see the module)."""

    obstacle_ids: tuple[int, ...] | None = None  # None: not recorded (older shapes)
    positions: dict[int, XY] | None = None
    targets: dict[int, XY] | None = None
    stage: tuple[int, ...] | None = None
    decided: bool = False  # a decision is recorded (``decision`` in the document)
    action: int | None = None  # the decision's candidate index (None: stop)
    scores: tuple[float, ...] = ()
    predictions: Rows | None = None
    spread: Rows | None = None
    reason: str | None = None
    candidates: tuple[tuple[int, float, float], ...] | None = None
    chosen: int | None = None  # column of the chosen candidate in ``predictions``
    stop: str | None = None
    predicted: dict[int, XY] | None = None  # the oldest shape: the chosen column alone

    @classmethod
    def read(cls, doc: Any) -> DecisionRecord | None:
        """The record of a stored document; None for a step without one (a collection's,
        say). Raises ValueError naming the first malformed entry."""
        if not isinstance(doc, Mapping):
            return None
        if "predicted" in doc:
            return cls(predicted=_points(doc["predicted"], "predicted"))
        dec = doc.get("decision")
        if dec is None and "predictions" in doc:  # a bare decision
            dec, chosen = doc, doc.get("action")
        else:
            chosen = doc.get("chosen")
        ids, stage, cands = doc.get("obstacle_ids"), doc.get("stage"), doc.get("candidates")
        return cls.of_step(
            obstacle_ids=None if ids is None else [_int(i, "obstacle_ids") for i in ids],
            positions=None if "positions" not in doc else _points(doc["positions"], "positions"),
            targets=None if "targets" not in doc else _points(doc["targets"], "targets"),
            stage=None if stage is None else [_int(i, "stage") for i in stage],
            decision=dec,
            candidates=None if cands is None else [(c[0], c[1], c[2]) for c in cands],
            chosen=None if chosen is None else _int(chosen, "chosen"),
            stop=doc.get("stop"),
        )

    @classmethod
    def of_step(
        cls,
        *,
        obstacle_ids: Sequence[int] | None,
        positions: Mapping[int, XY] | None,
        targets: Mapping[int, XY] | None,
        stage: Sequence[int] | None,
        decision: Any,
        candidates: Sequence[tuple[int, float, float]] | None,
        chosen: int | None,
        stop: str | None,
    ) -> DecisionRecord:
        """A step's record; ``decision`` as :meth:`grainctl.policy.base.Decision.to_json`
        gives it (None: no decision)."""
        if decision is not None and not isinstance(decision, Mapping):
            raise ValueError("decision must be an object")
        dec: Mapping[str, Any] = decision or {}
        action, reason = dec.get("action"), dec.get("reason")
        return cls(
            obstacle_ids=None if obstacle_ids is None else tuple(obstacle_ids),
            positions=None if positions is None else dict(positions),
            targets=None if targets is None else dict(targets),
            stage=None if stage is None else tuple(stage),
            decided=decision is not None,
            action=None if action is None else _int(action, "decision.action"),
            scores=tuple(float(s) for s in dec.get("scores") or ()),
            predictions=_rows(dec.get("predictions"), "predictions"),
            spread=_rows(dec.get("spread"), "spread"),
            reason=reason if isinstance(reason, str) else None,
            candidates=None
            if candidates is None
            else tuple((_int(i, "candidates"), float(u), float(v)) for i, u, v in candidates),
            chosen=chosen,
            stop=stop,
        )

    def to_json(self) -> dict[str, Any]:
        """The runner's document (see the module), as the store has always kept it."""
        doc: dict[str, Any] = {
            "obstacle_ids": list(self.obstacle_ids or ()),
            "positions": {str(k): list(v) for k, v in (self.positions or {}).items()},
            "targets": {str(k): list(v) for k, v in (self.targets or {}).items()},
            "stage": list(self.stage or ()),
        }
        if self.decided:
            dec: dict[str, Any] = {
                "action": self.action,
                "scores": list(self.scores),
                "predictions": None if self.predictions is None else _rows_json(self.predictions),
                "reason": self.reason,
            }
            if self.spread is not None:
                dec["spread"] = _rows_json(self.spread)
            doc["decision"] = dec
            doc["candidates"] = [list(c) for c in self.candidates or ()]
        if self.chosen is not None:
            doc["chosen"] = self.chosen
        else:
            doc["stop"] = self.stop
        return doc

    def _column(self, rows: Rows | None) -> dict[int, XY]:
        col = self.chosen
        if rows is None or col is None:
            return {}
        return {k: r[col] for k, r in rows.items() if 0 <= col < len(r)}

    def chosen_predictions(self) -> dict[int, XY]:
        """The predicted centre of every obstacle after the chosen excavation (cm)."""
        if self.predicted is not None:
            return dict(self.predicted)
        return self._column(self.predictions)

    def chosen_spread(self) -> dict[int, XY]:
        """The spread of those predictions (cm, one standard deviation), when recorded."""
        return self._column(self.spread)
