"""A trial's life in the store, one place for the manipulation runner and the collection.

``life = TrialLife(rig, store, faults)``; ``trial = await life.create(...)``; steps are
recorded with ``await life.record(trial.id, frame, ...)``; the trial ends with
``await life.complete(trial.id, success=...)`` or, from an ``except BaseException``,
with ``end = await life.end(trial.id, exc)``, which stops the rig as the exception
demands and records the end:

- a device fault: every actuator e-stopped, the trial ``fault`` with the first fault
  latched (:meth:`FaultLatch.cause`); ``end.by_device`` is true;
- the end of a recording played (``camera.playback``): the rig stopped, ``aborted``
  with that reason; ``end.by_device`` is true (nothing failed);
- :class:`Withdrawn` (the technician declined a reset): ``aborted`` with its reason,
  nothing stopped (nothing moves while a technician works);
- a cancellation or Ctrl-C: the rig stopped, ``aborted`` "stopped by the operator";
- anything else: the rig stopped, ``aborted`` with the exception.

Every store write goes through :func:`durably`: a cancellation cannot cut it short.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

from drivers.faults import CameraPlaybackEnded, DeviceFault
from grainctl.errors import GrainctlError
from grainctl.stepping import FaultLatch
from grainctl.store import TrialStatus

if TYPE_CHECKING:
    from grainctl.rig import Rig
    from grainctl.store import StepRecord, TrialRecord, TrialStore

logger = logging.getLogger(__name__)

_T = TypeVar("_T")
OPERATOR_STOP = "stopped by the operator"


async def durably(fn: Callable[..., _T], *args: Any, **kwargs: Any) -> _T:
    """Run a store write in a worker thread; if the caller is cancelled meanwhile, the
    write still completes (or fails) before the cancellation goes on."""
    write = asyncio.ensure_future(asyncio.to_thread(fn, *args, **kwargs))
    try:
        return await asyncio.shield(write)
    except asyncio.CancelledError:
        with contextlib.suppress(Exception):
            await write
        raise


async def end_trial(store: Any, trial_id: int, status: str, reason: str) -> None:
    """Record how a trial ended; a store that refuses is logged, never raised (the
    trial is over either way, and the next start reads it ``interrupted``)."""

    try:
        record = await durably(store.set_status, trial_id, status, reason=reason)
    except GrainctlError as err:
        logger.error("trial %d: cannot record %s (%s): %s", trial_id, status, reason, err)
        return
    # as recorded: a daemon's store may record another end (an e-stop's, a shutdown's)
    status, reason = str(getattr(record, "status", status)), getattr(record, "reason", reason)
    logger.warning("trial %d %s: %s", trial_id, status, reason)


class Withdrawn(Exception):
    """Raised inside a trial to end it ``aborted`` with ``reason``, nothing stopped."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class TrialEnd:
    """How :meth:`TrialLife.end` ended a trial."""

    status: TrialStatus
    reason: str
    by_device: bool  # a device fault or the end of the recording: the trial's outcome
    fault: DeviceFault | None = None  # the fault it ended with (the first one latched)


class TrialLife:
    """Creates, records and ends trials of one rig in one store (see the module)."""

    def __init__(self, rig: Rig, store: TrialStore, faults: FaultLatch) -> None:
        self.rig = rig
        self.store = store
        self.faults = faults

    async def create(
        self,
        kind: str,
        method: str,
        *,
        task: str,
        config: dict[str, Any],
        targets: list[Any],
        seed: int,
        status: TrialStatus,
    ) -> TrialRecord:
        return await durably(
            self.store.create_trial,
            kind,
            method,
            task=task,
            config=config,
            targets=targets,
            seed=seed,
            status=status,
        )

    async def status(self, trial_id: int, status: TrialStatus) -> TrialRecord:
        return await durably(self.store.set_status, trial_id, status)

    async def record(self, trial_id: int, frame: Any, **step: Any) -> StepRecord:
        """One step (:meth:`TrialStore.add_step`), committed before anything moves."""
        return await durably(self.store.add_step, trial_id, frame, **step)

    async def complete(self, trial_id: int, *, success: bool, reason: str | None = None) -> None:
        await durably(
            self.store.set_status, trial_id, TrialStatus.COMPLETED, success=success, reason=reason
        )

    async def end(self, trial_id: int, exc: BaseException) -> TrialEnd:
        """Stop the rig as ``exc`` demands and record the trial's end (the module's
        ladder). Never raises; the caller raises ``exc`` again unless ``by_device``."""
        fault: DeviceFault | None = None
        if isinstance(exc, CameraPlaybackEnded):
            await self.rig.stop()
            end = TrialEnd(TrialStatus.ABORTED, f"{type(exc).__name__}: {exc}", True)
        elif isinstance(exc, DeviceFault):
            await self.rig.emergency_stop()
            fault = self.faults.cause(exc)
            reason = f"{type(fault).__name__}: {fault}"
            end = TrialEnd(TrialStatus.FAULT, reason, True, fault)
        elif isinstance(exc, Withdrawn):
            end = TrialEnd(TrialStatus.ABORTED, exc.reason, False)
        elif isinstance(exc, (asyncio.CancelledError, KeyboardInterrupt)):
            await self.rig.stop()
            end = TrialEnd(TrialStatus.ABORTED, OPERATOR_STOP, False)
        else:
            await self.rig.stop()
            end = TrialEnd(TrialStatus.ABORTED, f"{type(exc).__name__}: {exc}", False)
        await end_trial(self.store, trial_id, end.status, end.reason)
        return end
