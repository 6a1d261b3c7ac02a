"""The paper's manipulation tasks and the seeded draw of obstacle starts and targets.

Tasks (paper Sec. 5 and 6): ``single`` (K = 1, one target ``p``), ``sequential``
(K = 1, ``p`` then ``q``), ``multi`` (K = 4), ``unseen`` (K = 1, the star: another
shape, twice the mass) and ``quadruped`` (K = 3, only the two front legs dig).

Where targets are drawn (the "action space", slope cm, ``u`` across, ``v`` downhill):

- On the gantry rig, a box spanning the 15 grid locations across the slope and, along
  it, from :data:`REST_UPHILL_CM` above the grid's first row down to its last row. An
  excavation carries the obstacles above it downhill into its pit, and an obstacle in
  the leg's column comes to rest against the parked leg and its hub, 4 cm (hub
  half-length 1.5 cm + obstacle radius 2.5 cm) above the leg's axis; one beside the
  column slides past the leg. So the positions the 15 excavations deliver obstacles to
  reach 4 cm above the first row, and that strip is as much part of the action space
  as the grid itself (on the simulated slope, an oracle that looks one excavation
  ahead brings a hemisphere within 1 cm of targets drawn anywhere in this box in 1-6
  excavations).
- On the quadruped, one lane above each front leg: within :data:`LEG_LANE_HALF_CM`
  across of the leg's axis (obstacles drift little across the slope, and within about
  2 cm of a pit's column they are drawn into it) and from :data:`REST_UPHILL_CM` to
  ``REST_UPHILL_CM + LEG_LANE_LENGTH_CM`` above it: the legs cannot move an obstacle
  anywhere else, since obstacles only move downhill into the pit of a dig.

Targets are drawn uniformly in that region (the union of the lanes: a lane with
probability in proportion to its area), each farther than an obstacle diameter plus
:attr:`TaskSampling.target_gap_cm` from every other. A sequential task's second target
``q`` lies downhill of ``p`` (3.5-7 cm down, at most 2 cm across, inside the region):
obstacles never move uphill.

Starts make every task possible: each obstacle starts ``start_upslope_cm`` (4-11 cm)
above its (first) target and at most ``start_across_cm`` (1.5 cm) across from it, its
contact circle at least ``start_gap_cm`` from every other and from the tank's walls;
two obstacles whose lanes overlap across the slope (starts or targets closer than a
diameter plus the gap across) keep their order along the slope (the one starting
further downhill has the target further downhill), since one cannot pass the other.
Draws are rejection sampled from ``numpy.random.default_rng(seed)``: the same seed
gives the same placement.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rigspec.obstacles import KINDS, shape_of
from rigspec.tank import TANK_CM

if TYPE_CHECKING:
    from grainctl.requests import TrialRequest

XY = tuple[float, float]
Box = tuple[float, float, float, float]  # (u0, v0, u1, v1) cm

TASKS = ("single", "sequential", "multi", "unseen", "quadruped")
MAX_OBSTACLES = 4
REST_UPHILL_CM = 4.0  # an obstacle stopped by a parked leg rests this far above its axis
LEG_LANE_HALF_CM = 3.0
LEG_LANE_LENGTH_CM = 8.0
_TRIES = 20000


class SamplingError(ValueError):
    """No placement satisfying the task's constraints was found."""


@dataclass(frozen=True)
class TaskSpec:
    name: str
    k: int  # obstacles
    kind: str  # obstacle kind placed on the simulated slope
    targets_per_obstacle: int  # 2: sequential (p, then q)
    quadruped: bool  # the front legs are the actions (no gantry)
    description: str


SPECS: dict[str, TaskSpec] = {
    "single": TaskSpec("single", 1, "hemisphere", 1, False, "Single obstacle, single task"),
    "sequential": TaskSpec(
        "sequential", 1, "hemisphere", 2, False, "Single obstacle, sequential tasks"
    ),
    "multi": TaskSpec("multi", 4, "hemisphere", 1, False, "Multiple obstacles (K=4)"),
    "unseen": TaskSpec("unseen", 1, "star", 1, False, "Unseen obstacle"),
    "quadruped": TaskSpec("quadruped", 3, "hemisphere", 1, True, "Quadruped, K=3"),
}


def spec_of(task: str) -> TaskSpec:
    try:
        return SPECS[task]
    except KeyError:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, not {task!r}") from None


@dataclass(frozen=True)
class Workspace:
    """Where targets may lie: the union of ``regions`` (slope cm), inside the tank."""

    regions: tuple[Box, ...]
    tank_cm: tuple[float, float] = (TANK_CM, TANK_CM)

    def __post_init__(self) -> None:
        if not self.regions:
            raise ValueError("regions must hold at least one box")
        for u0, v0, u1, v1 in self.regions:
            if not (u1 > u0 and v1 > v0):
                raise ValueError("regions must be (u0, v0, u1, v1) boxes with u1 > u0, v1 > v0")

    def contains(self, p: XY, tol: float = 1e-6) -> bool:
        u, v = p
        return any(
            u0 - tol <= u <= u1 + tol and v0 - tol <= v <= v1 + tol
            for u0, v0, u1, v1 in self.regions
        )

    def in_tank(self, p: XY, margin: float = 0.0) -> bool:
        u, v = p
        return margin <= u <= self.tank_cm[0] - margin and margin <= v <= self.tank_cm[1] - margin

    def describe(self) -> str:
        return " or ".join(
            f"u {u0:.1f}-{u1:.1f} cm, v {v0:.1f}-{v1:.1f} cm" for u0, v0, u1, v1 in self.regions
        )

    def sample(self, rng: np.random.Generator) -> XY:
        areas = np.array([(b[2] - b[0]) * (b[3] - b[1]) for b in self.regions])
        u0, v0, u1, v1 = self.regions[int(rng.choice(len(areas), p=areas / areas.sum()))]
        return (float(rng.uniform(u0, u1)), float(rng.uniform(v0, v1)))

    def to_json(self) -> dict[str, object]:
        return {"regions": [list(b) for b in self.regions], "tank_cm": list(self.tank_cm)}


def gantry_workspace(
    grid_cm: Sequence[XY], tank_cm: tuple[float, float] = (TANK_CM, TANK_CM)
) -> Workspace:
    """The gantry rig's target region from its grid locations (slope cm)."""
    us = [p[0] for p in grid_cm]
    vs = [p[1] for p in grid_cm]
    return Workspace(((min(us), min(vs) - REST_UPHILL_CM, max(us), max(vs)),), tank_cm)


def quadruped_workspace(
    legs_cm: Sequence[XY], tank_cm: tuple[float, float] = (TANK_CM, TANK_CM)
) -> Workspace:
    """The quadruped's target region: a lane above each front leg (slope cm)."""
    boxes = tuple(
        (
            u - LEG_LANE_HALF_CM,
            v - REST_UPHILL_CM - LEG_LANE_LENGTH_CM,
            u + LEG_LANE_HALF_CM,
            v - REST_UPHILL_CM,
        )
        for u, v in legs_cm
    )
    return Workspace(boxes, tank_cm)


# --- the draw ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskSampling:
    """Constraints of the draw (cm)."""

    target_gap_cm: float = 0.5  # between two targets, beyond an obstacle diameter
    start_gap_cm: float = 1.0  # between two starts' contact circles (and the walls)
    # start above its first target: at most 15 cm above the dig that brings it there, as
    # the first excavations of a fresh slope barely reach obstacles farther up (and
    # rule (ii) ends a trial whose obstacles do not move in three excavations)
    start_upslope_cm: tuple[float, float] = (4.0, 11.0)
    start_across_cm: float = 1.5  # start across from its first target, at most
    second_down_cm: tuple[float, float] = (3.5, 7.0)  # q below p
    second_across_cm: float = 2.0  # q across from p, at most

    def __post_init__(self) -> None:
        for name in ("target_gap_cm", "start_gap_cm", "start_across_cm", "second_across_cm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 30):
                raise ValueError(f"{name} must be within 0-30")
        for name in ("start_upslope_cm", "second_down_cm"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi <= 50):
                raise ValueError(f"{name} must be (lo, hi) with 0 <= lo <= hi <= 50")


@dataclass(frozen=True)
class Placement:
    """Obstacles placed (kind, u, v) and their targets (one or two each, in order)."""

    obstacles: tuple[tuple[str, float, float], ...]
    targets: tuple[tuple[XY, ...], ...]


def sample_targets(
    spec: TaskSpec,
    space: Workspace,
    rng: np.random.Generator,
    *,
    k: int | None = None,
    kind: str | None = None,
    config: TaskSampling | None = None,
) -> tuple[tuple[XY, ...], ...]:
    """Targets for ``k`` obstacles (default the task's): one each, or ``(p, q)``."""
    cfg = config or TaskSampling()
    k = spec.k if k is None else k
    r = shape_of(kind or spec.kind).radius_cm
    sep = 2 * r + cfg.target_gap_cm
    for _ in range(_TRIES):
        firsts: list[XY] = []
        for _ in range(k):
            p = space.sample(rng)
            if all(math.dist(p, o) > sep for o in firsts):
                firsts.append(p)
            else:
                break
        if len(firsts) < k:
            continue
        if spec.targets_per_obstacle == 1:
            return tuple((p,) for p in firsts)
        out: list[tuple[XY, ...]] = []
        for p in firsts:
            q = _second(p, space, rng, cfg)
            if q is None:
                break
            out.append((p, q))
        if len(out) == k and _apart([t[-1] for t in out], sep):
            return tuple(out)
    raise SamplingError(f"no {k} targets {sep:.1f} cm apart fit in {space.describe()}")


def _second(p: XY, space: Workspace, rng: np.random.Generator, cfg: TaskSampling) -> XY | None:
    for _ in range(200):
        q = (
            p[0] + float(rng.uniform(-cfg.second_across_cm, cfg.second_across_cm)),
            p[1] + float(rng.uniform(*cfg.second_down_cm)),
        )
        if space.contains(q):
            return q
    return None


def _apart(points: Sequence[XY], sep: float) -> bool:
    return all(
        math.dist(points[i], points[j]) > sep
        for i in range(len(points))
        for j in range(i + 1, len(points))
    )


def sample_starts(
    targets: Sequence[Sequence[XY]],
    space: Workspace,
    rng: np.random.Generator,
    kind: str,
    config: TaskSampling | None = None,
) -> tuple[tuple[str, float, float], ...]:
    """Starts that make the targets reachable (see the module docstring)."""
    cfg = config or TaskSampling()
    r = shape_of(kind).radius_cm
    sep = 2 * r + cfg.start_gap_cm
    lane = 2 * r + cfg.start_gap_cm
    firsts = [t[0] for t in targets]
    for _ in range(_TRIES):
        starts: list[XY] = []
        for tu, tv in firsts:
            s = (
                tu + float(rng.uniform(-cfg.start_across_cm, cfg.start_across_cm)),
                tv - float(rng.uniform(*cfg.start_upslope_cm)),
            )
            if not space.in_tank(s, r + cfg.start_gap_cm):
                break
            if any(math.dist(s, o) <= sep for o in starts):
                break
            starts.append(s)
        if len(starts) < len(firsts):
            continue
        if _ordered(starts, firsts, lane):
            return tuple((kind, round(u, 3), round(v, 3)) for u, v in starts)
    raise SamplingError(f"no starts found for targets {firsts}")


def _ordered(starts: Sequence[XY], targets: Sequence[XY], lane: float) -> bool:
    """Obstacles sharing a lane keep their order along the slope."""
    for i in range(len(starts)):
        for j in range(i + 1, len(starts)):
            close = (
                abs(starts[i][0] - starts[j][0]) < lane or abs(targets[i][0] - targets[j][0]) < lane
            )
            if close and (starts[i][1] < starts[j][1]) != (targets[i][1] < targets[j][1]):
                return False
    return True


def sample_targets_for(
    spec: TaskSpec,
    starts: Sequence[XY],
    space: Workspace,
    rng: np.random.Generator,
    *,
    kind: str | None = None,
    config: TaskSampling | None = None,
) -> tuple[tuple[XY, ...], ...]:
    """Targets reachable from obstacles already placed at ``starts``: each first target
    ``start_upslope_cm`` below its start, at most ``start_across_cm`` across, inside the
    workspace and apart from the others (lane order kept); ``q`` as for a full draw."""
    cfg = config or TaskSampling()
    r = shape_of(kind or spec.kind).radius_cm
    sep = 2 * r + cfg.target_gap_cm
    lane = 2 * r + cfg.start_gap_cm
    for _ in range(_TRIES):
        firsts: list[XY] = []
        for su, sv in starts:
            p = (
                su + float(rng.uniform(-cfg.start_across_cm, cfg.start_across_cm)),
                sv + float(rng.uniform(*cfg.start_upslope_cm)),
            )
            if not space.contains(p) or any(math.dist(p, o) <= sep for o in firsts):
                break
            firsts.append(p)
        if len(firsts) < len(starts) or not _ordered(starts, firsts, lane):
            continue
        if spec.targets_per_obstacle == 1:
            return tuple((p,) for p in firsts)
        out: list[tuple[XY, ...]] = []
        for p in firsts:
            q = _second(p, space, rng, cfg)
            if q is None:
                break
            out.append((p, q))
        if len(out) == len(firsts) and _apart([t[-1] for t in out], sep):
            return tuple(out)
    raise SamplingError(
        f"no targets in {space.describe()} are reachable from the obstacles at "
        + ", ".join(f"({u:.1f}, {v:.1f})" for u, v in starts)
        + " cm; place them 4-11 cm above the action space"
    )


def sample_placement(
    spec: TaskSpec,
    space: Workspace,
    seed: int,
    *,
    k: int | None = None,
    config: TaskSampling | None = None,
) -> Placement:
    """Targets, then starts that make them reachable, drawn from ``seed``."""
    rng = np.random.default_rng([int(seed), 0x7A5C])
    targets = sample_targets(spec, space, rng, k=k, config=config)
    starts = sample_starts(targets, space, rng, spec.kind, config)
    rounded = tuple(tuple((round(u, 3), round(v, 3)) for u, v in t) for t in targets)
    return Placement(starts, rounded)


def check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"obstacle kind must be one of {', '.join(KINDS)}, not {kind!r}")


# --- a request's draws ------------------------------------------------------------------


def request_placement(
    request: TrialRequest, space: Workspace, sampling: TaskSampling | None = None
) -> Placement:
    """The simulator's placement of ``request``: its obstacles and targets where given,
    the others drawn from its seed (starts for given targets, targets for given starts)."""
    spec = spec_of(request.task)
    assert request.k is not None
    if request.obstacles is None:
        if request.targets is None:
            return sample_placement(spec, space, request.seed, k=request.k, config=sampling)
        rng = np.random.default_rng([request.seed, 0x57A7])
        starts = sample_starts(request.targets, space, rng, spec.kind, sampling)
        return Placement(starts, request.targets)
    targets = request.targets
    if targets is None:
        starts_cm = [(u, v) for _, u, v in request.obstacles]
        kind = request.obstacles[0][0]
        targets = request_targets(request, starts_cm, space, sampling, kind=kind)
    return Placement(request.obstacles, targets)


def request_targets(
    request: TrialRequest,
    starts: Sequence[XY],
    space: Workspace,
    sampling: TaskSampling | None = None,
    *,
    kind: str | None = None,
) -> tuple[tuple[XY, ...], ...]:
    """Targets for obstacles at ``starts`` (slope cm), drawn from the request's seed."""
    rng = np.random.default_rng([request.seed, 0x7A26])
    return sample_targets_for(spec_of(request.task), starts, space, rng, kind=kind, config=sampling)
