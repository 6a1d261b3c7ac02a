"""What may be queued: a trial body checked as ``POST /api/trials`` would check it
before starting anything, and a batch's trial bodies (every method x task x seed).

Nothing here reads the queue, the store or the rig.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from grainctl.requests import InvalidRequest, trial_request

if TYPE_CHECKING:
    from grainctl.trials.tasks import Workspace

MAX_ENTRIES = 1000  # pending entries at most (a batch beyond it is refused)


class EntryInvalid(InvalidRequest):
    """A trial body that may not be queued: ``loc`` is where it is in the queue's body
    (``("trials", 2, "task")``, ``("batch", "methods")``), as a 422 names it."""

    def __init__(self, loc: tuple[str | int, ...], message: str) -> None:
        super().__init__(str(loc[-1]) if loc else "", message)
        self.loc = loc


def check_body(
    body: Mapping[str, Any], tasks: Sequence[str], workspace: Workspace | None = None
) -> None:
    """Refuse (``ValidationError``, :class:`InvalidRequest`, ``ValueError``) a trial body
    that ``POST /api/trials`` would refuse before starting anything: out of range, a task
    that this rig does not run (``tasks``: the daemon's), obstacles outside the tank and
    targets outside ``workspace`` (the rig's, None before a calibration)."""
    request = trial_request(body)
    if workspace is not None:
        try:
            request.check_tank(workspace.tank_cm)
        except ValueError as err:  # InvalidRequest included
            raise InvalidRequest("obstacles", str(err)) from None
    if body.get("kind") != "manipulate":
        return
    if request.task not in tasks:
        raise InvalidRequest(
            "task", f"task {request.task!r} cannot run on this rig (it runs {', '.join(tasks)})"
        )
    if workspace is not None:
        try:
            request.check_workspace(workspace)
        except ValueError as err:
            raise InvalidRequest("targets", str(err)) from None


def check_bodies(
    bodies: Sequence[Mapping[str, Any]],
    tasks: Sequence[str],
    where: tuple[str | int, ...],
    workspace: Workspace | None = None,
) -> None:
    """:func:`check_body` for each; :class:`EntryInvalid` for the first refused, its
    ``loc`` ``where + (index, field)``."""
    for i, body in enumerate(bodies):
        try:
            check_body(body, tasks, workspace)
        except ValidationError as err:
            first = err.errors()[0]
            loc = tuple(first.get("loc", ()))
            raise EntryInvalid((*where, i, *loc), str(first.get("msg"))) from None
        except InvalidRequest as err:
            raise EntryInvalid(
                (*where, i, err.field) if err.field else (*where, i), str(err)
            ) from None
        except (ValueError, TypeError) as err:
            raise EntryInvalid((*where, i), str(err)) from None


# the batch's lists, and the trial body's field each fills
BATCH_AXES = {"methods": "method", "tasks": "task", "seeds": "seed"}


def expand_batch(batch: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The trial bodies of a batch: every method x task x seed, each ``repeats`` times
    (in that order: the methods outermost, a trial's repeats one after another); the
    batch's other fields are shared. Without ``tasks`` (collection trials) no task is
    named. More than :data:`MAX_ENTRIES` is refused (:class:`EntryInvalid`)."""
    methods = list(batch["methods"])
    tasks: list[Any] = list(batch.get("tasks") or [None])
    seeds = list(batch["seeds"])
    repeats = int(batch.get("repeats", 1))
    total = len(methods) * len(tasks) * len(seeds) * repeats
    if total > MAX_ENTRIES:
        raise EntryInvalid(
            ("batch",),
            f"the batch makes {total} trials ({len(methods)} methods x {len(tasks)} tasks x "
            f"{len(seeds)} seeds x {repeats} repeats); at most {MAX_ENTRIES}",
        )
    shared = {k: v for k, v in batch.items() if k not in (*BATCH_AXES, "repeats")}
    out: list[dict[str, Any]] = []
    for method in methods:
        for task in tasks:
            for seed in seeds:
                body = {**shared, "method": method, "seed": seed}
                if task is not None:
                    body["task"] = task
                out.extend(dict(body) for _ in range(repeats))
    return out


def check_batch(
    batch: Mapping[str, Any], tasks: Sequence[str], workspace: Workspace | None = None
) -> list[dict[str, Any]]:
    """The batch's trial bodies, checked; a refused one is named by the batch's field
    (``("batch", "tasks")`` for a task this rig does not run)."""
    bodies = expand_batch(batch)
    fields = {v: k for k, v in BATCH_AXES.items()}
    try:
        check_bodies(bodies, tasks, (), workspace)
    except EntryInvalid as err:
        field = next((str(p) for p in err.loc[1:] if isinstance(p, str)), "")
        name = fields.get(field, field)
        raise EntryInvalid(("batch", name) if name else ("batch",), str(err)) from None
    return bodies


def checked_bodies(
    trials: Sequence[Mapping[str, Any]] | None,
    batch: Mapping[str, Any] | None,
    tasks: Sequence[str],
    workspace: Workspace | None,
) -> list[dict[str, Any]]:
    """The trial bodies of ``POST /api/queue`` (``trials`` or a ``batch``), each checked
    (:class:`EntryInvalid` naming the first refused). Pure: a worker thread runs it, as
    a thousand entries take tens of ms."""
    if (trials is None) == (batch is None):
        raise EntryInvalid((), "give either trials or batch")
    if batch is not None:
        return check_batch(batch, tasks, workspace)
    assert trials is not None
    bodies = [dict(t) for t in trials]
    check_bodies(bodies, tasks, ("trials",), workspace)
    return bodies
