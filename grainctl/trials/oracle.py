"""The evaluation's ceiling: the planner with a perfect model, copies of the simulated world.

``oracle`` is :class:`grainctl.policy.plan.PlanPolicy` over :class:`WorldOutcomes`: each
candidate is dug in a copy of the world as it is (the same hidden angle field and the
same random draws the trial's next dig will meet), and the obstacles' true positions
after it are the one sample. It reads the simulator, so it exists only here, for the
table's upper bound; the API and the daemon never offer it.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from grainctl.errors import EvaluateError
from grainctl.perception import assign
from grainctl.policy.base import Candidate, DecisionInput
from grainctl.policy.plan import PlanConfig, PlanPolicy, PlanState

if TYPE_CHECKING:
    from grainctl.perception import Calibration
    from grainctl.policy.base import Policy
    from grainctl.rig import Rig

ORACLE_DEPTH = 2


def _settled(world: Any) -> None:
    while not world.advance_avalanche(1.0):
        pass


class WorldOutcomes:
    """Outcomes dug in copies of ``world`` (a :class:`drivers.sim.world.LockedWorld` over
    a granular world). ``dig(world, candidate)`` digs one candidate in a copy."""

    name = "copies of the simulated world"

    def __init__(self, world: Any, dig: Callable[[Any, Candidate], None]) -> None:
        self.world = world
        self.dig = dig

    def root(self, inp: DecisionInput, stages: dict[int, int]) -> PlanState:

        with self.world.lock:
            _settled(self.world.inner)
            inner = copy.deepcopy(self.world.inner)
        poses = inner.obstacle_poses()
        ids = list(stages)
        # the world's obstacles by track id: the nearest to each perceived centre
        cost = np.array(
            [[math.dist(inp.positions[i], (p.u_cm, p.v_cm)) for p in poses] for i in ids]
        )
        pairs = dict(assign(cost))
        mapping = {ids[k]: j for k, j in pairs.items()}
        positions = {i: (poses[j].u_cm, poses[j].v_cm) for i, j in mapping.items()}
        return PlanState(positions, stages, (inner, mapping))

    def sample(self, state: PlanState, candidates: Sequence[Candidate]) -> list[list[PlanState]]:
        inner, mapping = state.handle
        out = []
        for cand in candidates:
            w = copy.deepcopy(inner)
            self.dig(w, cand)
            poses = w.obstacle_poses()
            positions = {i: (poses[j].u_cm, poses[j].v_cm) for i, j in mapping.items()}
            out.append([PlanState(positions, state.stages, (w, mapping))])
        return out


def gantry_digger(
    grid_mm: Sequence[tuple[float, float]], node_id: int
) -> Callable[[Any, Candidate], None]:
    """Dig a grid candidate: the gantry to its location, one revolution of the leg."""

    def dig(world: Any, cand: Candidate) -> None:
        world.set_gantry(*grid_mm[cand.index])
        world.turn_leg(node_id, 1.0)
        _settled(world)

    return dig


def leg_digger(world: Any, cand: Candidate) -> None:
    """Dig with the quadruped's leg ``cand.index`` where it stands."""
    world.turn_leg(cand.index, 1.0)
    _settled(world)


def oracle_policy(
    world: Any, dig: Callable[[Any, Candidate], None], depth: int = ORACLE_DEPTH
) -> PlanPolicy:
    return PlanPolicy(WorldOutcomes(world, dig), name="oracle", config=PlanConfig(depth=depth))


def oracle_for(rig: Rig | None, calib: Calibration) -> Policy:
    """The oracle policy on ``rig``'s simulated world (gantry or quadruped)."""
    world = rig.scene.world if rig is not None else None
    if rig is None or world is None:
        raise EvaluateError("the oracle needs the simulated rig's world")
    if rig.gantry is None:
        return oracle_policy(world, leg_digger)
    grid = [(float(x), float(y)) for x, y in calib.grid_gantry_mm()]
    return oracle_policy(world, gantry_digger(grid, rig.settings.legs.node_ids[0]))
