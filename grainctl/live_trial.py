"""The trial the daemon runs: what it knows of it while it runs, how a request becomes
the trial's code (checked against the rig first: nothing moves, nothing is recorded
before), and the end recorded for a trial whose code could not record one.

The trial's code is the CLI's: :class:`grainctl.trials.collect.Collector` for a collection,
:class:`grainctl.trials.runner.TrialRunner` for a manipulation trial.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from drivers.faults import CameraPlaybackEnded, DeviceFault
from grainctl.errors import Conflict, GrainctlError, TrialError
from grainctl.perception import Calibration
from grainctl.predictors import Predictors
from grainctl.requests import CollectRequest, InvalidRequest, TrialRequest
from grainctl.rig import Rig
from grainctl.stepping import FaultLatch
from grainctl.store import StepRecord, StoreError, TrialStore
from grainctl.trials.collect import CollectError, CollectOptions, Collector
from grainctl.trials.outcome import TrialOutcome
from grainctl.trials.plan import build_plan
from grainctl.trials.runner import TrialRunner
from grainctl.trials.tasks import spec_of
from grainctl.views import rig_workspace

if TYPE_CHECKING:
    from grainctl.trials.plan import PlanEntry

# a trial's code, ready to run
TrialRun = Callable[[], Awaitable[None]]
StepSeen = Callable[[StepRecord], None]  # a step recorded (on the event loop)


@dataclass
class LiveTrial:
    """The trial the daemon runs (at most one)."""

    kind: str
    method: str
    task_name: str | None
    request: dict[str, Any]
    faults: FaultLatch
    created: asyncio.Future[int]
    id: int | None = None
    status: str = "pending"
    steps: int = 0  # steps recorded (the final observation of a collection included)
    excavations: int = 0  # steps with an action: what "steps" means to the operator
    awaiting: bool = False
    # set by an abort or e-stop: the status and reason the trial's end is recorded with
    override: tuple[str, str] | None = None
    resume: asyncio.Event = field(default_factory=asyncio.Event)
    task: asyncio.Task[None] | None = None
    error: Exception | None = None
    success: bool | None = None  # as recorded (completed trials)
    reason: str | None = None  # as recorded

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "method": self.method,
            "task": self.task_name,
            "status": self.status,
            "step": self.steps,
            "excavations": self.excavations,
            "awaiting_reset": self.awaiting,
            "success": self.success,
            "reason": self.reason,
        }


class TrialFault(GrainctlError):
    """The trial's code ended the trial ``fault`` (a device fault) and returned."""


def device_fault(err: BaseException | None) -> DeviceFault | None:
    """The device fault behind an error (the error itself or one of its causes)."""
    seen = 0
    while err is not None and seen < 10:
        if isinstance(err, DeviceFault):
            return err
        err = err.__cause__ or err.__context__
        seen += 1
    return None


def unrecorded_end(live: LiveTrial) -> tuple[str, str]:
    """The status and reason of a trial whose code ended without recording its end: an
    abort's or e-stop's, a device fault's or a store error's (``fault``), else
    ``aborted`` (a recording played to its end is no fault)."""
    err = live.error
    if live.override is not None:
        return live.override
    if isinstance(device_fault(err), CameraPlaybackEnded):
        return "aborted", f"{type(err).__name__}: {err}"
    if err is not None and (device_fault(err) is not None or isinstance(err, StoreError)):
        return "fault", f"{type(err).__name__}: {err}"
    return "aborted", f"{type(err).__name__}: {err}" if err else "ended"


def collect_run(
    rig: Rig,
    store: TrialStore,
    calib: Calibration,
    live: LiveTrial,
    request: CollectRequest,
    *,
    confirm_reset: Callable[[], Awaitable[bool]],
    on_step: StepSeen,
) -> TrialRun:
    """A collection request's trial; ``confirm_reset`` is the reset dialogue."""
    settings = rig.settings
    if request.obstacles and not rig.scene.resets_itself:
        raise InvalidRequest("obstacles", "obstacle placement is for the simulated rig only")
    request.check_tank(settings.perception.tank_cm)
    try:
        plan = build_plan(request.plan_config(), settings.perception)
    except ValueError as err:
        raise InvalidRequest("obstacles", str(err)) from None
    if request.obstacles:
        entry = dataclasses.replace(
            plan.entries[0],
            obstacles=tuple(
                (request.obstacle, round(u, 2), round(v, 2)) for u, v in request.obstacles
            ),
        )
        plan = dataclasses.replace(plan, entries=(entry,))

    async def confirm(index: int, entry: PlanEntry) -> bool:
        return await confirm_reset()

    try:
        collector = Collector(
            rig,
            store,
            plan,
            calib,
            CollectOptions(confirm_resets=request.confirm_reset),
            confirm_reset=confirm,
            on_step=lambda trial, step: on_step(step),
            faults=live.faults,
            resume=False,  # a request, never the resumption of a plan
        )
    except CollectError as err:
        raise Conflict(str(err)) from None

    async def run() -> None:
        await collector.run()

    return run


async def manipulate_run(
    rig: Rig,
    store: TrialStore,
    calib: Calibration,
    live: LiveTrial,
    request: TrialRequest,
    *,
    predictors: Predictors,
    on_step: StepSeen,
) -> TrialRun:
    """A manipulation request's trial: the request checked against this rig (the task,
    the tank, the workspace), then its policy (a learned one's model loaded off the
    event loop), then its runner."""
    settings = rig.settings
    mode = settings.rig.mode
    if spec_of(request.task).quadruped != (mode == "quadruped"):
        raise InvalidRequest(
            "task", f"task {request.task!r} cannot run on this rig (rig.mode = {mode!r})"
        )
    try:
        request.check_tank(calib.config.tank_cm)
    except ValueError as err:
        raise InvalidRequest("obstacles", str(err)) from None
    try:
        workspace = rig_workspace(settings, calib)
    except TrialError as err:
        raise Conflict(str(err)) from None
    assert workspace is not None
    try:
        request.check_workspace(workspace)
    except ValueError as err:
        raise InvalidRequest("targets", str(err)) from None
    policy = await predictors.policy(str(request.method), calib)
    try:
        runner = TrialRunner(
            rig,
            store,
            calib,
            policy,
            on_step=lambda trial, step, *_: on_step(step),
            faults=live.faults,
        )
    except TrialError as err:
        raise Conflict(str(err)) from None

    async def run() -> None:
        outcome: TrialOutcome = await runner.run(request)
        if outcome.status == "fault":
            raise TrialFault(str(outcome.reason))

    return run
