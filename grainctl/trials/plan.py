"""The paper's data-collection plan, drawn deterministically from a seed.

The paper collects 100 trials of 10 excavations each: 36 trials excavate at one
location with the obstacle placed at different starts (``same_location``), 30 place it
at one start and excavate at different locations (``same_start``), 34 vary both, the
location changing at every excavation (``vary_both``). The release's trials follow
the same pattern: the ``20240418`` trials all dig at location 2 (top row, middle) with
starts spread over 15 x 13 cm upslope of the grid; the ``20240507`` trials start the
obstacle at one spot and dig at one location per trial, a different one each trial.

:func:`build_plan` keeps these proportions for any trial count (largest remainders),
shuffles the groups into one order (so that a partial collection is balanced too) and
draws for every trial its obstacle start(s), the location of each excavation and the
seed of the simulated slope. Starts lie upslope of the action grid, as in the release:
across the grid's columns (plus a margin) and ``start_upslope_cm`` above its first row.
Slope frame as everywhere: ``u`` across, ``v`` downhill, cm; locations are indices into
the grid (``row * cols + col``, row 0 uphill) at gantry mm.

``locations`` restricts the excavations to some grid locations, as on the quadruped,
whose two front legs stand at two of them: every excavation digs at one of these (a
``same_location`` trial at one drawn per trial, ``same_start`` trials at each in turn),
and the starts lie in a lane upslope of each (``lane_half_cm`` across of its column,
``start_upslope_cm`` above its own row), the fixed start in the first one's lane.

A plan is identified by its :attr:`Plan.digest`, a hash of everything it contains
(version, seed, counts, grid, entries): the collector stores it in every trial and, on
restart, skips the entries whose trial completed.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from grainctl.perception.config import PerceptionConfig
from rigspec.obstacles import KINDS, shape_of
from rigspec.tank import gantry_to_slope, slope_to_gantry

PLAN_VERSION = 1
GROUPS = ("same_location", "same_start", "vary_both")
PAPER_GROUP_TRIALS = (36, 30, 34)  # of the paper's 100 trials, in GROUPS order
_GAP_CM = 1.0  # between the contact circles of two obstacles placed together


@dataclass(frozen=True)
class PlanConfig:
    """What a collection plan is drawn from (lengths in cm on the slope)."""

    trials: int = 100
    steps: int = 10  # excavations per trial
    seed: int = 0
    obstacle: str = "hemisphere"  # kind placed, for every obstacle
    obstacles: int = 1  # per trial
    direction: int = 1  # leg rotation: +1 throws the grains downhill
    group_weights: tuple[int, int, int] = PAPER_GROUP_TRIALS
    fixed_location: int = 2  # of ``same_location`` trials (the release's dominant action)
    start_margin_cm: float = 2.0  # starts reach this far across beyond the outer columns
    start_upslope_cm: tuple[float, float] = (8.0, 22.0)  # above the grid's first row
    fixed_start_upslope_cm: float = 16.0  # ``same_start``: on the centre column, this far up
    locations: tuple[int, ...] = ()  # the only locations dug at (empty: every one)
    lane_half_cm: float = 3.0  # with ``locations``: starts this far across of their columns

    def __post_init__(self) -> None:
        if not 1 <= self.trials <= 100_000:
            raise ValueError("trials must be within 1-100000")
        if not 1 <= self.steps <= 1000:
            raise ValueError("steps must be within 1-1000")
        if not 0 <= self.seed < 2**63:
            raise ValueError("seed must be within 0 .. 2**63-1")
        if self.obstacle not in KINDS:
            raise ValueError(f"obstacle must be one of {', '.join(KINDS)}")
        if not 1 <= self.obstacles <= 4:
            raise ValueError("obstacles must be within 1-4")
        if self.direction not in (1, -1):
            raise ValueError("direction must be +1 or -1")
        if len(self.group_weights) != 3 or min(self.group_weights) < 0:
            raise ValueError("group_weights must be three counts >= 0")
        if sum(self.group_weights) <= 0:
            raise ValueError("group_weights must not all be 0")
        if self.fixed_location < 0:
            raise ValueError("fixed_location must be >= 0")
        if not (math.isfinite(self.start_margin_cm) and self.start_margin_cm >= 0):
            raise ValueError("start_margin_cm must be >= 0")
        lo, hi = self.start_upslope_cm
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise ValueError("start_upslope_cm must be (near, far) with 0 <= near < far")
        if not (math.isfinite(self.fixed_start_upslope_cm) and self.fixed_start_upslope_cm >= 0):
            raise ValueError("fixed_start_upslope_cm must be >= 0")
        if len(set(self.locations)) != len(self.locations) or min(self.locations, default=0) < 0:
            raise ValueError("locations must be distinct grid locations (>= 0)")
        if not (math.isfinite(self.lane_half_cm) and self.lane_half_cm > 0):
            raise ValueError("lane_half_cm must be > 0")


@dataclass(frozen=True)
class PlanEntry:
    """One planned trial."""

    index: int  # position in the plan, 0-based
    group: str  # one of GROUPS
    obstacles: tuple[tuple[str, float, float], ...]  # (kind, u_cm, v_cm) starts
    actions: tuple[int, ...]  # grid location of each excavation
    world_seed: int  # seed of the simulated slope's reset (smoothing, angles, noise)

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "group": self.group,
            "obstacles": [list(o) for o in self.obstacles],
            "actions": list(self.actions),
            "world_seed": self.world_seed,
        }


@dataclass(frozen=True)
class Plan:
    config: PlanConfig
    grid_mm: tuple[tuple[float, float], ...]  # gantry (x, y) mm of each location
    gantry_origin_cm: tuple[float, float]  # slope (u, v) of gantry (0, 0)
    entries: tuple[PlanEntry, ...]

    def to_json(self) -> dict[str, Any]:
        cfg = asdict(self.config)
        if not self.config.locations:  # plans over the whole grid keep their digests
            del cfg["locations"], cfg["lane_half_cm"]
        return {
            "version": PLAN_VERSION,
            "config": {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()},
            "grid_mm": [list(p) for p in self.grid_mm],
            "gantry_origin_cm": list(self.gantry_origin_cm),
            "entries": [e.to_json() for e in self.entries],
        }

    @property
    def digest(self) -> str:
        """sha256 (hex) of the plan's canonical JSON."""
        text = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def identity(self) -> dict[str, Any]:
        """What a trial stores to say which plan it belongs to."""
        return {
            "version": PLAN_VERSION,
            "seed": self.config.seed,
            "trials": self.config.trials,
            "steps": self.config.steps,
            "digest": self.digest,
        }

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(GROUPS, 0)
        for e in self.entries:
            out[e.group] += 1
        return out

    def location_mm(self, action: int) -> tuple[float, float]:
        return self.grid_mm[action]

    def gantry_mm(self, u_cm: float, v_cm: float) -> tuple[float, float]:
        """Gantry position (mm) above slope point ``(u, v)`` cm."""
        return slope_to_gantry(self.gantry_origin_cm, u_cm, v_cm)


def apportion(total: int, weights: tuple[int, ...]) -> tuple[int, ...]:
    """Split ``total`` in proportion to ``weights`` (largest remainders; ties to the first)."""
    w = sum(weights)
    exact = [total * k / w for k in weights]
    out = [math.floor(x) for x in exact]
    order = sorted(range(len(weights)), key=lambda i: (-(exact[i] - out[i]), i))
    for i in order[: total - sum(out)]:
        out[i] += 1
    return tuple(out)


def _seed_of(seed: int, index: int) -> int:
    state = np.random.SeedSequence([seed, PLAN_VERSION, index]).generate_state(1)
    return int(state[0]) & 0x7FFFFFFF


def build_plan(config: PlanConfig, perception: PerceptionConfig | None = None) -> Plan:
    """The plan of ``config`` on the action grid of ``perception``."""
    pc = perception or PerceptionConfig()
    grid = tuple((round(x, 4), round(y, 4)) for x, y in pc.grid_locations_mm())
    n_loc = len(grid)
    if config.fixed_location >= n_loc:
        raise ValueError(f"fixed_location must be below the grid's {n_loc} locations")
    if any(a >= n_loc for a in config.locations):
        raise ValueError(f"locations must be below the grid's {n_loc} locations")
    ou, ov = pc.gantry_origin_cm
    us = [gantry_to_slope((ou, ov), x, y)[0] for x, y in grid]
    vs = [gantry_to_slope((ou, ov), x, y)[1] for x, y in grid]
    top_v = min(vs)
    near, far = config.start_upslope_cm
    if config.locations:
        lane = config.lane_half_cm
        regions = [
            (us[a] - lane, vs[a] - far, us[a] + lane, vs[a] - near) for a in config.locations
        ]
    else:
        m = config.start_margin_cm
        regions = [(min(us) - m, top_v - far, max(us) + m, top_v - near)]
    tank_u, tank_v = pc.tank_cm
    radius = shape_of(config.obstacle).radius_cm
    for u_lo, v_lo, u_hi, v_hi in regions:
        if not (radius <= u_lo and u_hi <= tank_u - radius and radius <= v_lo and v_hi <= tank_v):
            raise ValueError("the start region upslope of the grid does not fit in the tank")

    rng = np.random.default_rng([config.seed, PLAN_VERSION])
    counts = apportion(config.trials, config.group_weights)
    groups = [g for g, n in zip(GROUPS, counts, strict=True) for _ in range(n)]
    order = rng.permutation(len(groups))
    groups = [groups[i] for i in order]

    def starts(first: tuple[float, float] | None) -> tuple[tuple[str, float, float], ...]:
        placed: list[tuple[float, float]] = [first] if first is not None else []
        for _ in range(200_000):
            if len(placed) == config.obstacles:
                break
            # one region draws nothing, so that whole-grid plans keep their entries
            j = int(rng.integers(len(regions))) if len(regions) > 1 else 0
            u_lo, v_lo, u_hi, v_hi = regions[j]
            u = float(rng.uniform(u_lo, u_hi))
            v = float(rng.uniform(v_lo, v_hi))
            if all(math.hypot(u - a, v - b) >= 2 * radius + _GAP_CM for a, b in placed):
                placed.append((u, v))
        else:
            raise ValueError("cannot place the obstacles apart in the start region")
        return tuple((config.obstacle, round(u, 2), round(v, 2)) for u, v in placed)

    if config.locations:
        allowed = list(config.locations)
        first = allowed[0]
        fixed = starts((us[first], vs[first] - config.fixed_start_upslope_cm))
    else:
        allowed = list(range(n_loc))
        centre_u = us[(pc.grid_cols - 1) // 2]
        fixed = starts((centre_u, top_v - config.fixed_start_upslope_cm))
    # same_start trials: each location in turn, in one shuffled order
    location_order = [allowed[int(i)] for i in rng.permutation(len(allowed))]
    entries: list[PlanEntry] = []
    n_same_start = 0
    for index, group in enumerate(groups):
        if group == "same_location":
            obstacles = starts(None)
            if config.locations:  # one of them, drawn per trial
                loc = allowed[int(rng.integers(len(allowed)))]
            else:
                loc = config.fixed_location
            actions = (loc,) * config.steps
        elif group == "same_start":
            obstacles = fixed
            loc = location_order[n_same_start % len(allowed)]
            n_same_start += 1
            actions = (loc,) * config.steps
        else:
            obstacles = starts(None)
            picks = rng.integers(0, len(allowed), size=config.steps)
            actions = tuple(allowed[int(a)] for a in picks)
        entries.append(PlanEntry(index, group, obstacles, actions, _seed_of(config.seed, index)))
    return Plan(config, grid, (float(ou), float(ov)), tuple(entries))
