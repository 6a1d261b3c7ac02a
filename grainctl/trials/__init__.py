"""Trials on the rig: manipulation, the collection, their evaluation.

- :mod:`grainctl.trials.tasks`: the paper's tasks and the seeded draw of starts and
  targets inside the action space.
- :mod:`grainctl.trials.runner`: :class:`TrialRunner`, one manipulation trial on an
  open rig into the trial store (its request: :class:`grainctl.requests.TrialRequest`),
  with its stop rules (:mod:`grainctl.trials.rules`) and measures
  (:mod:`grainctl.trials.outcome`).
- :mod:`grainctl.trials.collect`: the paper's data collection, run from its plan
  (:mod:`grainctl.trials.plan`).
- :mod:`grainctl.trials.lifecycle`: how a trial of either kind is created, recorded
  and ended in the store.
- :mod:`grainctl.trials.evaluate`: ``grainctl evaluate``, the paper's table on the
  simulated rig; :mod:`grainctl.trials.cli`: the commands.

The package imports nothing itself, so that its light modules (the plan, the tasks)
load without the runner.
"""
