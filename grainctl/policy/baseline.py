"""The paper's non-learning baseline.

It picks one of the obstacles still to handle at random and excavates, again and
again, at the available location closest to that obstacle's target (a pit at the
target draws an obstacle upslope of it down into it), until the obstacle

- is within the success radius of its target (2.5 cm), or
- was taken away from its target by the last excavation (its distance to the target
  grew by more than ``away_tolerance_cm``, 0.1 cm, which keeps perception's jitter of
  a resting obstacle from counting as a move), or
- moved at most ``stall_cm`` (0.5 cm) in total over its last ``stall_steps`` (3)
  excavations: the paper's second criterion, per obstacle, so that one stuck obstacle
  does not end a trial before the others had their turn.

Then it picks the next one; when every obstacle has been handled once it stops. Each
(obstacle, target) pair is handled once, so a sequential task's second target makes
its obstacle eligible again; an obstacle already within the radius of its target when
its turn would come is handled without digging. What the last excavations did comes
from the trial's ``history``; the choice of obstacle is the policy's only state.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from grainctl.policy.base import XY, Decision, DecisionInput

logger = logging.getLogger(__name__)

_Key = tuple[int, XY]


class BaselinePolicy:
    """One obstacle at a time, excavating at the location closest to its target."""

    def __init__(
        self,
        name: str = "baseline",
        success_radius_cm: float = 2.5,
        away_tolerance_cm: float = 0.1,
        stall_steps: int = 3,
        stall_cm: float = 0.5,
        seed: int = 0,
    ) -> None:
        if not success_radius_cm > 0:
            raise ValueError("success_radius_cm must be > 0")
        if not away_tolerance_cm >= 0:
            raise ValueError("away_tolerance_cm must be >= 0")
        if stall_steps < 1:
            raise ValueError("stall_steps must be >= 1")
        if not stall_cm >= 0:
            raise ValueError("stall_cm must be >= 0")
        self.name = name
        self.success_radius_cm = float(success_radius_cm)
        self.away_tolerance_cm = float(away_tolerance_cm)
        self.stall_steps = int(stall_steps)
        self.stall_cm = float(stall_cm)
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._current: _Key | None = None
        self._started = 0  # len(history) when the current obstacle was picked
        self._handled: set[_Key] = set()

    @property
    def current(self) -> int | None:
        """The obstacle being manipulated (None before the first pick and after the last)."""
        return None if self._current is None else self._current[0]

    # --- the criteria --------------------------------------------------------------------

    def _done_because(self, key: _Key, inp: DecisionInput) -> str | None:
        """Why the current obstacle is finished, or None while it is not."""
        ident, target = key
        if math.dist(inp.positions[ident], target) < self.success_radius_cm:
            return "reached its target"
        steps = [s for s in inp.history[self._started :] if ident in s.before and ident in s.after]
        if not steps:
            return None
        last = steps[-1]
        d_before = math.dist(last.before[ident], target)
        d_after = math.dist(last.after[ident], target)
        if d_after > d_before + self.away_tolerance_cm:
            return (
                f"was taken away from its target by the last excavation "
                f"({d_before:.1f} -> {d_after:.1f} cm)"
            )
        if len(steps) >= self.stall_steps:
            moved = sum(
                math.dist(s.before[ident], s.after[ident]) for s in steps[-self.stall_steps :]
            )
            if moved <= self.stall_cm:
                return f"moved {moved:.2f} cm over its last {self.stall_steps} excavations"
        return None

    # --- deciding ------------------------------------------------------------------------

    def decide(self, inp: DecisionInput) -> Decision:
        if not inp.candidates:
            return Decision(None, (), None, "no excavation is available")
        if len(inp.history) < self._started:
            # a history shorter than the one the pick was made with: a new trial
            self.reset(int(self._rng.integers(2**31)))
        notes: list[str] = []
        live = {
            (i, (float(t[0]), float(t[1]))) for i, t in inp.targets.items() if i in inp.positions
        }
        if self._current is not None and self._current not in live:
            # lost from view, or its target was replaced (the next of a sequential task)
            self._handled.add(self._current)
            self._current = None
        if self._current is not None:
            why = self._done_because(self._current, inp)
            if why is not None:
                notes.append(f"obstacle {self._current[0]} {why}")
                self._handled.add(self._current)
                self._current = None
        while self._current is None:
            remaining = sorted(k for k in live if k not in self._handled)
            if not remaining:
                notes.append("stop: every obstacle was handled")
                return Decision(None, (), None, "; ".join(notes))
            key = remaining[int(self._rng.integers(len(remaining)))]
            if math.dist(inp.positions[key[0]], key[1]) < self.success_radius_cm:
                notes.append(f"obstacle {key[0]} is already at its target")
                self._handled.add(key)
                continue
            self._current = key
            self._started = len(inp.history)
            notes.append(f"picked obstacle {key[0]}")
        ident, target = self._current
        dist = [math.dist(c.at_cm, target) for c in inp.candidates]
        best = int(np.argmin(dist))
        cand = inp.candidates[best]
        notes.append(
            f"excavate at {cand.index}, the location closest to obstacle {ident}'s target "
            f"({dist[best]:.1f} cm from it)"
        )
        return Decision(cand, tuple(-d for d in dist), None, "; ".join(notes))
