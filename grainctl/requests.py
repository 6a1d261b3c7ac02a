"""Trial requests: what ``POST /api/trials``, the queue and the CLI ask the daemon for.

:class:`TrialBody` is the HTTP body; :func:`collect_request` and
:func:`manipulate_request` turn it into the request the collection
(:class:`CollectRequest`) or the manipulation runner (:class:`TrialRequest`)
validates and runs. Errors name the field (:class:`InvalidRequest`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from grainctl.policy.methods import METHODS
from grainctl.trials.plan import GROUPS, PAPER_GROUP_TRIALS, PlanConfig
from grainctl.trials.tasks import MAX_OBSTACLES, XY, Workspace, check_kind, spec_of
from rigspec.obstacles import KINDS, shape_of

DEFAULT_MAX_STEPS = 20
MAX_STEPS = 500  # excavations of one trial, at most (the API's schema states the same)


class InvalidRequest(ValueError):
    """A trial request out of range; ``field`` names the request's field (HTTP 422)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


# --- the manipulation runner's request -----------------------------------------------


def _xy(value: Any, name: str) -> XY:
    try:
        u, v = (float(c) for c in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (u_cm, v_cm)") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"{name} must be finite")
    return (u, v)


@dataclass(frozen=True)
class TrialRequest:
    """What to run. ``obstacles`` (simulator: placed as ``(kind, u_cm, v_cm)``) and
    ``targets`` (per obstacle, ``p`` or ``(p, q)``, slope cm) are drawn from ``seed`` when
    None; ``k`` defaults to the task's. Field errors raise ValueError naming the field."""

    task: str = "single"
    method: str = "grain"
    k: int | None = None
    obstacles: tuple[tuple[str, float, float], ...] | None = None
    targets: tuple[tuple[XY, ...], ...] | None = None
    max_steps: int = DEFAULT_MAX_STEPS
    seed: int = 0

    @classmethod
    def methods(cls) -> tuple[str, ...]:
        """The methods a request may name."""
        return METHODS

    def __post_init__(self) -> None:
        spec = spec_of(self.task)
        methods = self.methods()
        if self.method not in methods:
            raise ValueError(f"method must be one of {', '.join(methods)}, not {self.method!r}")
        k = self.k
        if k is None:
            given = self.obstacles if self.obstacles is not None else self.targets
            k = len(given) if given is not None else spec.k
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_OBSTACLES:
            raise ValueError(f"k must be an integer within 1-{MAX_OBSTACLES}")
        object.__setattr__(self, "k", k)
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int):
            raise ValueError("max_steps must be an integer")
        if not 1 <= self.max_steps <= MAX_STEPS:
            raise ValueError(f"max_steps must be within 1-{MAX_STEPS}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError("seed must be an integer >= 0")
        if self.obstacles is not None:
            obs = []
            if len(self.obstacles) != k:
                raise ValueError(f"obstacles must hold k = {k} placements")
            for i, o in enumerate(self.obstacles):
                try:
                    kind, u, v = o
                except (TypeError, ValueError):
                    raise ValueError(f"obstacles[{i}] must be (kind, u_cm, v_cm)") from None
                try:
                    check_kind(str(kind))
                except ValueError as err:
                    raise ValueError(f"obstacles[{i}]: {err}") from None
                uu, vv = _xy((u, v), f"obstacles[{i}]")
                if uu < 0.0 or vv < 0.0:  # the far walls are the rig's (check_tank)
                    raise ValueError(f"obstacles[{i}] must lie inside the tank (u, v >= 0 cm)")
                obs.append((str(kind), uu, vv))
            object.__setattr__(self, "obstacles", tuple(obs))
        if self.targets is not None:
            if len(self.targets) != k:
                raise ValueError(f"targets must hold one entry per obstacle (k = {k})")
            tg = []
            for i, ts in enumerate(self.targets):
                if not isinstance(ts, (tuple, list)) or not 1 <= len(ts) <= 2:
                    raise ValueError(f"targets[{i}] must hold 1 or 2 targets (p, or p then q)")
                if len(ts) == 2 and all(isinstance(c, (int, float)) for c in ts):
                    raise ValueError(f"targets[{i}] must be a list of (u_cm, v_cm) targets")
                tg.append(tuple(_xy(t, f"targets[{i}][{j}]") for j, t in enumerate(ts)))
            object.__setattr__(self, "targets", tuple(tg))

    def check_tank(self, tank_cm: tuple[float, float]) -> None:
        """ValueError naming the first placed obstacle outside the tank ``tank_cm``
        (across, downhill cm: the rig's ``perception.tank_cm``)."""
        tu, tv = tank_cm
        for i, (_, u, v) in enumerate(self.obstacles or ()):
            if not (0.0 <= u <= tu and 0.0 <= v <= tv):
                raise ValueError(
                    f"obstacles[{i}] must lie inside the tank (u within 0-{tu:g}, "
                    f"v within 0-{tv:g} cm)"
                )

    def check_workspace(self, space: Workspace) -> None:
        """ValueError naming the first target outside ``space``."""
        for i, ts in enumerate(self.targets or ()):
            for j, (u, v) in enumerate(ts):
                if not space.contains((u, v)):
                    raise ValueError(
                        f"targets[{i}][{j}] = ({u:.2f}, {v:.2f}) cm lies outside the workspace "
                        f"({space.describe()})"
                    )

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# --- the collection's request ---------------------------------------------------------


@dataclass(frozen=True)
class CollectRequest:
    """One trial of the paper's collection protocol, run by
    :class:`grainctl.trials.collect.Collector`.

    ``method`` is the plan group (``same_location``, ``same_start``, ``vary_both``; None
    draws it as the paper's proportions do for the seed); ``max_steps`` excavations;
    ``seed`` seeds the plan (obstacle start, locations, the simulated slope);
    ``obstacles`` (simulated rig only) places the obstacles at these ``(u, v)`` cm
    instead of the plan's starts (held to the rig's tank by :meth:`check_tank`);
    ``confirm_reset`` waits for :meth:`grainctl.daemon.Daemon.continue_` before the
    trial (None: on hardware only).
    """

    method: str | None = None
    max_steps: int = 10
    seed: int = 0
    obstacle: str = "hemisphere"
    n_obstacles: int = 1
    obstacles: tuple[tuple[float, float], ...] = ()
    confirm_reset: bool | None = None

    def __post_init__(self) -> None:
        if self.method is not None and self.method not in GROUPS:
            raise InvalidRequest("method", f"method must be one of {', '.join(GROUPS)} or null")
        if self.obstacle not in KINDS:
            raise InvalidRequest("obstacle", f"obstacle must be one of {', '.join(KINDS)}")
        if self.obstacles:
            if len(self.obstacles) > MAX_OBSTACLES:
                raise InvalidRequest("obstacles", f"obstacles: at most {MAX_OBSTACLES} (K <= 4)")
            if self.n_obstacles != len(self.obstacles):
                raise InvalidRequest("obstacles", "n_obstacles must equal len(obstacles)")
            r = shape_of(self.obstacle).radius_cm
            for i, (u, v) in enumerate(self.obstacles):
                if not (math.isfinite(u) and math.isfinite(v)):
                    raise InvalidRequest("obstacles", f"obstacles[{i}] must be finite")
                for j, (a, b) in enumerate(self.obstacles[:i]):
                    if math.hypot(u - a, v - b) < 2 * r:
                        raise InvalidRequest(
                            "obstacles", f"obstacles[{j}] and obstacles[{i}] overlap"
                        )
        try:
            self.plan_config()
        except ValueError as err:
            name, _, rest = str(err).partition(" ")
            name = {"steps": "max_steps", "obstacles": "n_obstacles"}.get(name, name)
            raise InvalidRequest(name, f"{name} {rest}") from None

    def check_tank(self, tank_cm: tuple[float, float]) -> None:
        """:class:`InvalidRequest` unless every placed obstacle lies wholly inside the
        tank ``tank_cm`` (across, downhill cm: the rig's ``perception.tank_cm``)."""
        r = shape_of(self.obstacle).radius_cm
        tank_u, tank_v = tank_cm
        for i, (u, v) in enumerate(self.obstacles):
            if not (r <= u <= tank_u - r and r <= v <= tank_v - r):
                raise InvalidRequest(
                    "obstacles",
                    f"obstacles[{i}] ({u:g}, {v:g}) cm is outside the tank "
                    f"(u within {r:g}-{tank_u - r:g}, v within {r:g}-{tank_v - r:g} cm)",
                )

    def plan_config(self) -> Any:
        weights = PAPER_GROUP_TRIALS
        if self.method is not None:
            weights = tuple(int(g == self.method) for g in GROUPS)  # type: ignore[assignment]
        return PlanConfig(
            trials=1,
            steps=self.max_steps,
            seed=self.seed,
            obstacle=self.obstacle,
            obstacles=self.n_obstacles,
            group_weights=weights,
        )

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["obstacles"] = [list(p) for p in self.obstacles]
        return d


# --- the HTTP body ------------------------------------------------------------------

Finite = Annotated[float, Field(allow_inf_nan=False)]


class SlopePoint(BaseModel):
    """A position on the slope in cm (``x_cm`` across, ``y_cm`` downhill); ``id`` is the
    obstacle it belongs to (targets) or gets (placed obstacles)."""

    model_config = ConfigDict(extra="forbid")
    id: int | None = Field(default=None, ge=0, le=1000)
    x_cm: Finite
    y_cm: Finite


class TrialBody(BaseModel):
    """``POST /api/trials``. ``kind`` and ``method`` are always named, and a
    ``manipulate`` trial names its ``task``: nothing moves on a guessed default.
    ``manipulate``: ``method`` (a policy), ``task``, explicit ``targets`` or drawn ones,
    ``max_steps``; ``collect``: one trial of the collection protocol (``method`` is the
    plan group, null to draw it as the paper's proportions; ``seed`` the plan's).
    ``obstacles`` places the obstacles on the simulated rig (``obstacle`` is their
    kind)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["manipulate", "collect"]
    method: str | None = Field(max_length=64)
    task: str | None = Field(
        default=None, max_length=64, description="required for manipulate; none for collect"
    )
    obstacles: list[SlopePoint] | None = Field(default=None, max_length=64)
    targets: list[SlopePoint] | None = Field(default=None, max_length=64)
    # the one rule for both kinds (the runner's, the dashboard's form)
    max_steps: int | None = Field(default=None, ge=1, le=MAX_STEPS)
    seed: int | None = Field(default=None, ge=0, le=2**63 - 1)
    obstacle: str | None = Field(default=None, max_length=64)
    n_obstacles: int | None = Field(default=None, ge=0, le=64)
    k: int | None = Field(default=None, ge=0, le=64)
    confirm_reset: bool | None = None


def collect_request(body: TrialBody) -> CollectRequest:
    """The collection trial a body asks for (:class:`InvalidRequest` naming the field)."""
    if body.targets:
        raise InvalidRequest("targets", "targets: a collect trial takes no targets")
    if body.task is not None:
        raise InvalidRequest("task", "task: a collect trial takes no task")
    if body.k is not None:
        raise InvalidRequest("k", "k: a collect trial takes n_obstacles")
    placed = tuple((p.x_cm, p.y_cm) for p in body.obstacles or ())
    n = body.n_obstacles if body.n_obstacles is not None else (len(placed) or 1)
    return CollectRequest(
        method=body.method,
        max_steps=10 if body.max_steps is None else body.max_steps,
        seed=0 if body.seed is None else body.seed,
        obstacle=body.obstacle or "hemisphere",
        n_obstacles=n,
        obstacles=placed,
        confirm_reset=body.confirm_reset,
    )


def manipulate_request(body: TrialBody) -> TrialRequest:
    """The manipulation runner's ``TrialRequest`` for a body; the runner's own validation
    decides what is in range (ValueError naming the field).

    ``targets`` are grouped by ``id`` (the obstacle's index, 0 to K-1; default: its
    position in the list), in order: two targets of one obstacle are ``p`` then ``q``
    (the sequential task). ``obstacles`` are placed (simulated rig) as ``obstacle``
    (default: the task's kind)."""
    for name in ("confirm_reset", "n_obstacles"):
        if getattr(body, name) is not None:
            raise InvalidRequest(name, f"{name}: only for collect trials")
    if body.task is None:
        raise InvalidRequest("task", "task: a manipulate trial names its task")
    if body.method is None:
        raise InvalidRequest("method", "method: a manipulate trial names its method (policy)")
    kwargs: dict[str, Any] = {"method": body.method, "task": body.task}
    if body.k is not None:
        kwargs["k"] = body.k
    if body.targets is not None:
        groups: dict[int, list[tuple[float, float]]] = {}
        for i, t in enumerate(body.targets):
            groups.setdefault(i if t.id is None else t.id, []).append((t.x_cm, t.y_cm))
        if sorted(groups) != list(range(len(groups))):
            raise InvalidRequest("targets", "targets: ids must number the obstacles 0 to K-1")
        kwargs["targets"] = tuple(tuple(groups[i]) for i in range(len(groups)))
    if body.obstacles is not None:
        try:
            kind = body.obstacle or spec_of(body.task).kind
        except ValueError as err:
            raise InvalidRequest("task", str(err)) from None
        kwargs["obstacles"] = tuple((kind, o.x_cm, o.y_cm) for o in body.obstacles)
    elif body.obstacle is not None:
        raise InvalidRequest("obstacle", "obstacle: the kind of the obstacles given")
    if body.max_steps is not None:
        kwargs["max_steps"] = body.max_steps
    if body.seed is not None:
        kwargs["seed"] = body.seed
    try:
        return TrialRequest(**kwargs)
    except ValueError as err:
        name = str(err).split(" ", 1)[0].split("[", 1)[0].rstrip(":")
        if name == "k" and body.k is None:
            name = "obstacles" if body.obstacles is not None else "targets"
        raise InvalidRequest(name if name in TrialBody.model_fields else "", str(err)) from None


def trial_request(body: Mapping[str, Any]) -> Any:
    """The daemon's request for a trial body, validated as ``POST /api/trials`` does
    (pydantic's ``ValidationError``, :class:`InvalidRequest` or ``ValueError``)."""
    parsed = TrialBody.model_validate(body)
    return collect_request(parsed) if parsed.kind == "collect" else manipulate_request(parsed)
