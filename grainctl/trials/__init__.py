"""Manipulation trials: tasks, the perceive-predict-excavate runner, evaluation.

- :mod:`grainctl.trials.tasks`: the paper's tasks and the seeded draw of starts and
  targets inside the action space.
- :mod:`grainctl.trials.runner`: :class:`TrialRequest`, :class:`TrialRunner` (one trial
  on an open rig into the trial store) and :class:`TrialOutcome`.
- :mod:`grainctl.trials.evaluate`: ``grainctl evaluate``, the paper's table on the
  simulated rig.
"""

from grainctl.trials.runner import (
    DEFAULT_MAX_STEPS,
    RunnerOptions,
    TrialError,
    TrialOutcome,
    TrialRequest,
    TrialRunner,
    outcome_from_store,
)
from grainctl.trials.tasks import SPECS, TASKS, TaskSpec, Workspace

__all__ = [
    "DEFAULT_MAX_STEPS",
    "SPECS",
    "TASKS",
    "RunnerOptions",
    "TaskSpec",
    "TrialError",
    "TrialOutcome",
    "TrialRequest",
    "TrialRunner",
    "Workspace",
    "outcome_from_store",
]
