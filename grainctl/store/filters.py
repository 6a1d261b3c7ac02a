"""Which trials a history query or an export selects: :class:`TrialFilter`, as SQL.

Times are compared with a trial's ``created_at`` (Unix seconds, UTC): ``since`` is
inclusive, ``until`` exclusive. The text forms (:func:`parse_time`) are Unix seconds
(``1766030400`` or ``1766030400.5``) or ISO 8601 (``2026-12-18``, ``2026-12-18T04:00:00Z``,
``2026-12-18T05:00:00+01:00``; without an offset, UTC). Every other field is a set of
values (text form: a comma list); a trial matches when its value is one of them.
``ids`` (a comma list of trial ids) selects those trials.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from grainctl.store.records import TrialKind, TrialStatus

MAX_VALUES = 32  # values in one field's list
MAX_VALUE_LEN = 64
MAX_IDS = 500  # ids in one selection


class FilterError(ValueError):
    """A filter value out of range; ``field`` names the query parameter."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def parse_time(field: str, text: str) -> float:
    """Unix seconds from ``text``: a number of seconds or an ISO 8601 date or time."""
    raw = text.strip()
    try:
        value = float(raw)
    except ValueError:
        try:
            when = datetime.fromisoformat(raw)
        except ValueError:
            raise FilterError(
                field,
                f"{field}: {text!r} is neither Unix seconds nor an ISO 8601 date/time "
                "(e.g. 2026-12-18T04:00:00Z)",
            ) from None
        if when.tzinfo is None:
            when = when.replace(tzinfo=UTC)
        value = when.timestamp()
    if not math.isfinite(value) or value < 0:
        raise FilterError(field, f"{field}: {text!r} is not a time after 1970")
    return value


def parse_list(field: str, text: str | None) -> tuple[str, ...]:
    """A comma list's values (blank items dropped); () for None or an empty text."""
    if text is None:
        return ()
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if len(values) > MAX_VALUES:
        raise FilterError(field, f"{field}: at most {MAX_VALUES} values")
    for v in values:
        if len(v) > MAX_VALUE_LEN:
            raise FilterError(field, f"{field}: a value is longer than {MAX_VALUE_LEN}")
    return values


def parse_ids(text: str | None) -> tuple[int, ...]:
    """Trial ids from a comma list (at most :data:`MAX_IDS`)."""
    values = tuple(v.strip() for v in (text or "").split(",") if v.strip())
    if len(values) > MAX_IDS:
        raise FilterError("ids", f"ids: at most {MAX_IDS}")
    try:
        ids = tuple(int(v) for v in values)
    except ValueError:
        raise FilterError("ids", f"ids: {text!r} is not a comma list of trial ids") from None
    if any(not 1 <= i < 2**63 for i in ids):
        raise FilterError("ids", "ids must be trial ids (integers >= 1)")
    return ids


@dataclass(frozen=True)
class TrialFilter:
    """Trials created in ``[since, until)`` (Unix s) whose status, method, task, kind
    and id are each among the values given (an empty tuple: any)."""

    since: float | None = None
    until: float | None = None
    status: tuple[str, ...] = ()
    method: tuple[str, ...] = ()
    task: tuple[str, ...] = ()
    kind: tuple[str, ...] = ()
    ids: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if any(not isinstance(i, int) or i < 1 for i in self.ids):
            raise FilterError("ids", "ids must be trial ids (integers >= 1)")
        for name in ("since", "until"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise FilterError(name, f"{name} must be finite")
        if self.since is not None and self.until is not None and self.until < self.since:
            raise FilterError("until", "until must not be before since")
        statuses = [str(s) for s in TrialStatus]
        for s in self.status:
            if s not in statuses:
                raise FilterError("status", f"status: {s!r} is not one of {', '.join(statuses)}")
        kinds = [str(k) for k in TrialKind]
        for k in self.kind:
            if k not in kinds:
                raise FilterError("kind", f"kind: {k!r} is not one of {', '.join(kinds)}")

    @classmethod
    def parse(
        cls,
        *,
        since: str | None = None,
        until: str | None = None,
        status: str | None = None,
        method: str | None = None,
        task: str | None = None,
        kind: str | None = None,
        ids: str | None = None,
    ) -> TrialFilter:
        """From the text forms (query parameters); :class:`FilterError` names the bad one."""
        return cls(
            since=None if since in (None, "") else parse_time("since", str(since)),
            until=None if until in (None, "") else parse_time("until", str(until)),
            status=parse_list("status", status),
            method=parse_list("method", method),
            task=parse_list("task", task),
            kind=parse_list("kind", kind),
            ids=parse_ids(ids),
        )

    @property
    def empty(self) -> bool:
        return self == TrialFilter()

    def where(self) -> tuple[str, tuple[Any, ...]]:
        """``("WHERE ...", args)`` over the ``trials`` table (``("", ())`` when empty)."""
        terms: list[str] = []
        args: list[Any] = []
        if self.since is not None:
            terms.append("created_at >= ?")
            args.append(self.since)
        if self.until is not None:
            terms.append("created_at < ?")
            args.append(self.until)
        if self.ids:
            terms.append(f"id IN ({','.join('?' * len(self.ids))})")
            args.extend(self.ids)
        for column in ("status", "method", "task", "kind"):
            values: tuple[str, ...] = getattr(self, column)
            if values:
                terms.append(f"{column} IN ({','.join('?' * len(values))})")
                args.extend(values)
        if not terms:
            return "", ()
        return "WHERE " + " AND ".join(terms), tuple(args)

    def to_json(self) -> dict[str, Any]:
        return {
            "since": self.since,
            "until": self.until,
            "status": list(self.status),
            "method": list(self.method),
            "task": list(self.task),
            "kind": list(self.kind),
            "ids": list(self.ids),
        }
