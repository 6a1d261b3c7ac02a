"""Feasible tasks: placements the evaluation's oracle can complete, as a technician would
only set a target the rig can reach.

A placement drawn from a trial's seed (:func:`grainctl.trials.tasks.sample_placement`)
can be impossible: on the quadruped, two of three obstacles may share a leg's lane, and
bringing the upper one down carries the placed lower one off. Each draw is therefore
tried first by the oracle (:mod:`grainctl.trials.oracle`, the planner with copies of
the world) in a trial of its own on the directly excavated world, the same slope (the
trial's seed) and the same rules; a draw it does not complete is drawn again, from
another seed. The checks are trials like any other, kept in their own store; the
evaluation reports how many draws each task rejected. Acceptance depends only on the
task, the trial's seed and the settings, so the wire-level evaluation and ``--fast``
run the same placements.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from grainctl.errors import GrainctlError
from grainctl.rig import DIRECT_SPEEDUP, DirectRig
from grainctl.store import TrialStore
from grainctl.trials.calibrate import calibrate_on_rig
from grainctl.trials.oracle import oracle_for
from grainctl.trials.profiles import quadruped_settings, sim_settings
from grainctl.trials.runner import TrialRunner
from grainctl.trials.tasks import Placement, sample_placement, spec_of

if TYPE_CHECKING:
    from grainctl.config import Settings
    from grainctl.requests import TrialRequest
    from grainctl.rig import Rig
    from grainctl.store import TrialStore

MAX_DRAWS = 25  # draws tried per trial before the evaluation gives up
_REDRAW = 64  # draw j > 0 of trial seed s is drawn from seed s * _REDRAW + j


class FeasibilityError(GrainctlError):
    """No feasible placement was found for a trial."""


def draw_seed(trial_seed: int, attempt: int) -> int:
    """The seed of a trial's ``attempt``-th draw (0: the trial's own)."""
    return trial_seed if attempt == 0 else trial_seed * _REDRAW + attempt


class Feasibility:
    """``async with Feasibility(settings, store_dir) as f``, then per task
    ``await f.open(task)`` and per trial ``await f.request(req)``: the request with the
    placement of its first feasible draw."""

    def __init__(self, settings: Settings, store_dir: Path, max_draws: int = MAX_DRAWS) -> None:
        self.settings = settings
        self.store_dir = store_dir
        self.max_draws = max_draws
        self.rejected: dict[str, int] = {}
        self.checked: dict[str, int] = {}
        self._store: TrialStore | None = None
        self._rig: Rig | None = None
        self._runner: TrialRunner | None = None
        self._task = ""

    async def __aenter__(self) -> Feasibility:

        self._store = TrialStore(self.store_dir)
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self._close_rig()
        if self._store is not None:
            self._store.close()

    async def open(self, task: str) -> None:
        """The directly excavated rig of ``task`` (gantry or quadruped), calibrated."""

        await self._close_rig()
        s = sim_settings(self.settings, DIRECT_SPEEDUP)
        if spec_of(task).quadruped:
            s = quadruped_settings(s)
        rig = DirectRig(s)
        await rig.open()
        self._rig = rig
        calib = await calibrate_on_rig(rig)
        assert self._store is not None
        self._runner = TrialRunner(rig, self._store, calib, oracle_for(rig, calib))
        self._task = task
        self.rejected.setdefault(task, 0)
        self.checked.setdefault(task, 0)

    async def _close_rig(self) -> None:
        if self._rig is not None:
            await self._rig.close()
            self._rig = self._runner = None

    def placement(self, req: TrialRequest, attempt: int) -> Placement:
        assert self._runner is not None
        spec = spec_of(req.task)
        return sample_placement(
            spec,
            self._runner.workspace,
            draw_seed(req.seed, attempt),
            k=req.k,
            config=self._runner.sampling,
        )

    async def request(self, req: Any) -> Any:
        """``req`` (a trial request of the open task) with the obstacles and targets of
        the first draw the oracle completes; raises :class:`FeasibilityError` after
        :attr:`max_draws` rejected draws."""
        assert self._runner is not None and req.task == self._task
        for attempt in range(self.max_draws):
            p = self.placement(req, attempt)
            placed = dataclasses.replace(req, obstacles=p.obstacles, targets=p.targets)
            check = dataclasses.replace(placed, method="oracle")
            self.checked[req.task] += 1
            outcome = await self._runner.run(check)
            if outcome.success:
                return placed
            self.rejected[req.task] += 1
        raise FeasibilityError(
            f"{req.task}, trial seed {req.seed}: the oracle completed none of "
            f"{self.max_draws} draws; the checks are in {self.store_dir}"
        )
