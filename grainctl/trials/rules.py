"""The state of a running manipulation trial and its stop rules (see
:mod:`grainctl.trials.runner`): the perceived centres by track id, the target each
obstacle pursues (a sequential obstacle within ``success_cm`` of ``p`` goes on to ``q``),
and the runner's own ends: ``reached``, ``step_cap`` and rule (ii) ``still``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from grainctl.policy.base import StepSummary, movements, still
from grainctl.trials.tasks import XY

if TYPE_CHECKING:
    from grainctl.requests import TrialRequest
    from grainctl.stepping import View
    from grainctl.store import StepRecord, TrialRecord
    from grainctl.trials.runner import RunnerOptions

logger = logging.getLogger(__name__)


@dataclass
class RunState:
    """What a trial gathered so far (kept for the outcome whatever ends it), and the
    rules that read it: where the obstacles are, which target each pursues, and when
    the trial ends."""

    request: TrialRequest
    trial: TrialRecord
    targets: tuple[tuple[XY, ...], ...]
    ids: list[int] = field(default_factory=list)  # track id per obstacle
    stage: list[int] = field(default_factory=list)  # index of the target pursued
    last_pos: dict[int, XY] = field(default_factory=dict)
    history: list[StepSummary] = field(default_factory=list)
    steps: list[StepRecord] = field(default_factory=list)
    timing: list[dict[str, float]] = field(default_factory=list)
    truth: list[Any] | None = None
    stop: str | None = None
    t0: float = 0.0

    def positions(self, view: View) -> dict[int, XY]:
        """Perceived centres of the trial's obstacles (held tracks included; an obstacle
        perception lost stays where it was last seen)."""
        now = view.obs.centres_cm()
        for ident in self.ids:
            if ident in now:
                self.last_pos[ident] = (float(now[ident][0]), float(now[ident][1]))
        return {ident: self.last_pos[ident] for ident in self.ids if ident in self.last_pos}

    def pursued(self, positions: dict[int, XY], tol: float) -> dict[int, XY]:
        """The target every tracked obstacle has now, placed ones included: a sequential
        obstacle within ``success_cm`` of ``p`` goes on to ``q``."""
        out: dict[int, XY] = {}
        for i, ident in enumerate(self.ids):
            ts = self.targets[i]
            p = positions.get(ident)
            if p is None:
                continue
            while self.stage[i] < len(ts) - 1 and math.dist(p, ts[self.stage[i]]) < tol:
                self.stage[i] += 1
                logger.info(
                    "trial %d: obstacle %d reached target %d", self.trial.id, i, self.stage[i]
                )
            out[ident] = ts[self.stage[i]]
        return out

    def rule_stop(self, o: RunnerOptions, max_steps: int) -> tuple[str, str] | None:
        """``(stop, why)`` when one of the runner's own rules ends the trial now."""
        if self.success(o.success_cm):
            return "reached", f"every obstacle is within {o.success_cm:g} cm of its target"
        if len(self.history) >= max_steps:
            return "step_cap", (
                f"the trial's cap of {max_steps} excavation{'s' if max_steps != 1 else ''}"
            )
        if self.is_still(o):
            return "still", (
                f"the obstacles moved at most {o.still_cm:g} cm in total over the last "
                f"{o.still_steps} excavations"
            )
        return None

    def is_still(self, o: RunnerOptions) -> bool:
        """Rule (ii): every obstacle moved at most ``still_cm`` in total over the last
        ``still_steps`` excavations."""
        moves = [movements(s) for s in self.history[-o.still_steps :]]
        return still(moves, self.ids, o.still_cm, o.still_steps)

    def success(self, tol: float) -> bool:
        """Every obstacle within ``tol`` cm of its last target, the earlier ones reached."""
        for i, ident in enumerate(self.ids):
            p = self.last_pos.get(ident)
            ts = self.targets[i]
            if p is None or self.stage[i] < len(ts) - 1 or math.dist(p, ts[-1]) >= tol:
                return False
        return True
