"""The daemon: one state machine that owns the rig, the trial store and the trials.

Every command (HTTP or CLI) goes through :class:`Daemon`, so requests never race the
control loop. States:

- ``idle``: devices open, nothing moving;
- ``running``: a trial owns the rig;
- ``awaiting_reset``: a collection trial waits for the technician to reset the tank
  (:meth:`Daemon.continue_` confirms it);
- ``fault``: a device fault latched; everything was stopped;
- ``estopped``: an e-stop latched; everything was e-stopped.

Faults and e-stops latch: leaving them takes :meth:`Daemon.reset`, which succeeds
only when no fault is active and never starts motion.

Trials: at most one runs, as a background task, through the same code as the CLI
(:class:`grainctl.trials.collect.Collector` for ``collect``, the manipulation runner of
:mod:`grainctl.trials.runner` for ``manipulate``). The trial's own code records its
life cycle in the store; the daemon watches those writes through the store's
``on_commit`` hook (to publish them and to learn the trial's id) and decides the
outcome of what it ends itself through its ``end_override`` hook: an abort records the
trial ``aborted``, an e-stop ``estopped``, whatever the trial's code was doing then.

The store opens at start in the data directory (trials a dead process left unfinished
become ``interrupted``). The calibration is ``<data dir>/calibration.json`` when
present; otherwise, on the simulated rig, it is computed at start from a frame of the
empty slope, as ``grainctl calibrate`` does; on hardware without one, trials are
refused until ``grainctl calibrate`` has written it.

Nothing slow runs on the event loop (the legs' watchdog feed must never wait): store
writes and reads, perception and PNG encoding run in worker threads. What the daemon
shows (pictures, pages, videos) is :mod:`grainctl.dashboard`'s; the learned policies'
models are :mod:`grainctl.predictors`'.
"""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path
from typing import Any

# Everything a request or a trial may need is imported here, at start: an import on the
# event loop (compiling a module, say) could hold it past the legs' watchdog.
from drivers.faults import CameraPlaybackEnded, DeviceFault
from grainctl import presenters
from grainctl.config import Settings, config_base
from grainctl.dashboard import Dashboard
from grainctl.errors import Conflict, GrainctlError
from grainctl.events import EventBus
from grainctl.live_trial import (
    LiveTrial,
    TrialFault,
    TrialRun,
    collect_run,
    device_fault,
    manipulate_run,
    unrecorded_end,
)
from grainctl.notify import Notifier
from grainctl.perception import Calibration, PerceptionError, calibrate
from grainctl.predictors import Predictors
from grainctl.provenance import code_version, trial_provenance
from grainctl.queue import QueueRunner
from grainctl.requests import CollectRequest, InvalidRequest, TrialRequest
from grainctl.rig import Rig
from grainctl.rigstate import RigState
from grainctl.stepping import FaultLatch
from grainctl.store import StepRecord, StoreError, TrialRecord, TrialStore
from grainctl.trials.calibrate import calibration_frame
from grainctl.trials.tasks import TASKS, spec_of

logger = logging.getLogger(__name__)

CALIBRATION_FILE = "calibration.json"
_WIND_DOWN_S = 10.0  # an abort or a reset waits this long for the trial to record its end
# an e-stop's reply waits at most this long for the trial's end and the devices' reports
# after the stop (a leg's heartbeat every 0.1 s, the gantry's status at 5 Hz)
_ESTOP_SETTLE_S = 1.0


class Daemon:
    """The rig, the trial store, the calibration and the one trial under way.

    ``data_dir`` (default: the settings' data directory, relative to the default config's
    folder) holds the trial store and ``calibration.json``; ``checkpoint`` and
    ``vector_checkpoint`` are the dynamics models of the learned policies
    (:class:`grainctl.predictors.Predictors`). ``preload_model`` imports the model's
    libraries (torch) at start, before the devices open: imported during a trial, they
    would take the CPU from the drivers' keep-alive traffic.
    """

    def __init__(
        self,
        settings: Settings,
        *,
        data_dir: Path | str | None = None,
        checkpoint: Path | str | None = None,
        vector_checkpoint: Path | str | None = None,
        preload_model: bool = True,
        config_path: Path | str | None = None,
    ) -> None:
        self.settings = settings
        self.config_path = config_path  # the config file given (its digest is recorded)
        self.data_dir = (
            Path(data_dir) if data_dir is not None else settings.data_dir(config_base(config_path))
        )
        self.state = RigState.IDLE
        self.reason = ""  # why the state is fault/estopped
        self.last_fault: dict[str, str] = {}  # device name -> last fault message
        self.started_at = time.time()
        self.rig: Rig | None = None
        self.store: TrialStore | None = None
        self.calibration: Calibration | None = None
        self.calibration_source = "none"  # "file", "computed" or "none"
        self.events = EventBus()
        # webhooks ([notify]); a URL without a secret stops start-up here (ConfigError)
        self.notifier = Notifier(settings.notify)
        self.trial: LiveTrial | None = None
        self.last_trial: dict[str, Any] | None = None
        self.dashboard = Dashboard(self)  # what the depth view and the pages show
        self.predictors = Predictors(
            settings, checkpoint=checkpoint, vector_checkpoint=vector_checkpoint
        )
        self.preload_model = preload_model
        self._background: set[asyncio.Task[None]] = set()
        self._shutdown_done = False
        self.queue: QueueRunner | None = None  # the trial queue, from start()

    # --- start ------------------------------------------------------------------------

    async def start(self) -> None:
        """Open the store and the rig, load or compute the calibration. A device that
        fails to open leaves the daemon up, in ``fault``; a store that cannot be opened
        (another process holds it, say) stops start-up."""
        self.queue = queue = QueueRunner(self)
        # first, so that a device fault at open is sent too
        await self.notifier.start(self.events)
        self.store = store = await asyncio.to_thread(TrialStore, self.data_dir)
        # the trial queue's file; entries a dead process left running are settled
        await queue.open()
        # every new trial records what runs it (in the store write's worker thread)
        store.provenance_of = lambda kind, method: self.provenance(method)
        loop = asyncio.get_running_loop()
        store.on_commit = lambda record: self._committed(loop, record)
        store.end_override = self._end_override
        await asyncio.to_thread(code_version)  # once per process (git), before any trial
        if self.preload_model:
            await self.predictors.preload()
        if store.recovered:
            logger.warning("trials %s were left unfinished: now interrupted", list(store.recovered))
            if self.notifier.enabled:
                for trial_id in store.recovered:
                    record = await asyncio.to_thread(store.get_trial, trial_id)
                    self.notifier.send(
                        "trial.interrupted", {"trial": presenters.trial_summary(record)}
                    )
        self.rig = Rig(self.settings, on_fault=self._on_device_fault, data_dir=self.data_dir)
        try:
            await self.rig.open()
        except DeviceFault as fault:
            self._latch_fault(fault)
        except OSError as err:
            self._latch(RigState.FAULT, f"rig failed to open: {err}")
        await self._load_calibration()
        queue.start()  # it starts queued trials whenever the rig is idle

    async def _load_calibration(self) -> None:
        path = self.data_dir / CALIBRATION_FILE
        if path.is_file():
            try:
                self.calibration = await asyncio.to_thread(Calibration.read, path)
                self.calibration_source = "file"
                logger.info("calibration read from %s", path)
                return
            except PerceptionError as err:
                logger.error("%s; run grainctl calibrate to write a new one", err)
        rig = self.rig
        if (
            rig is None
            or not rig.scene.resets_itself
            or rig.camera is None
            or self.state is not RigState.IDLE
        ):
            if rig is not None and not rig.scene.resets_itself:
                logger.warning(
                    "no calibration in %s: trials are refused until grainctl calibrate "
                    "has written %s",
                    self.data_dir,
                    CALIBRATION_FILE,
                )
            return
        try:
            frame = await calibration_frame(rig, ask=False)
            self.calibration = await asyncio.to_thread(calibrate, frame, self.settings.perception)
            self.calibration_source = "computed"
            logger.info("calibration computed from a frame of the empty simulated slope")
        except (PerceptionError, DeviceFault, GrainctlError) as err:
            logger.error("simulated rig: calibration failed: %s", err)

    # --- commands -------------------------------------------------------------------

    async def estop(self) -> None:
        """E-stop every actuator; idempotent, never refused. A trial under way ends
        ``estopped``."""
        live = self.trial
        running = live is not None and live.task is not None and not live.task.done()
        if running:
            assert live is not None and live.task is not None
            live.override = ("estopped", "emergency stop requested")
            live.task.cancel()
        sent = time.monotonic()
        if self.rig is not None:
            await self.rig.emergency_stop()
        if self.state is not RigState.ESTOPPED:
            self._latch(RigState.ESTOPPED, "emergency stop requested")
        # what the caller reads next (the HTTP reply) is the state after the stop
        deadline = sent + _ESTOP_SETTLE_S
        if running:
            assert live is not None and live.task is not None
            await asyncio.wait({live.task}, timeout=_ESTOP_SETTLE_S)
        # the drivers offer no event for "reported": their report times are polled
        while not self._reported_since(sent) and time.monotonic() < deadline:  # noqa: ASYNC110
            await asyncio.sleep(0.01)

    def _reported_since(self, t: float) -> bool:
        """Whether every device that reports (legs' heartbeats, the gantry's status) has
        reported after ``t`` (``time.monotonic()``); a faulted device is not waited for."""
        rig = self.rig
        if rig is None:
            return True
        if rig.legs is not None and rig.legs.fault is None:
            for leg in rig.legs.legs:
                if leg.last_heartbeat is None or leg.last_heartbeat <= t:
                    return False
        if rig.gantry is not None and rig.gantry.fault is None:
            st = rig.gantry.status()
            if st is None or st.received_at <= t:
                return False
        return True

    async def reset(self) -> None:
        """Clear a latched fault or e-stop if nothing is still failing; no motion."""
        if self.state not in (RigState.FAULT, RigState.ESTOPPED):
            return
        if self.trial is not None and self.trial.task is not None:
            # the fault or e-stop is stopping it, and its record may already read as ended
            await asyncio.wait({self.trial.task}, timeout=_WIND_DOWN_S)
        if self.trial is not None:
            raise Conflict("cannot reset: the trial under way is still stopping; try again")
        rig = self.rig
        if rig is None or rig.camera is None or rig.legs is None:
            raise Conflict(f"cannot reset: {self.reason}")
        try:
            if rig.gantry is not None:
                await rig.gantry.reset()
            await rig.legs.reset()
            if rig.camera.fault is not None:
                raise rig.camera.fault
        except DeviceFault as fault:
            self._latch_fault(fault)
            raise Conflict(f"fault still active: {fault}") from None
        logger.info("reset: %s cleared", self.state)
        self._set_state(RigState.IDLE, "")

    async def start_trial(self, request: CollectRequest | TrialRequest) -> int:
        """Start a trial (a :class:`CollectRequest`, or the manipulation runner's
        :class:`TrialRequest`) in the background; returns its id once it is recorded.

        Raises :class:`InvalidRequest` for what this rig cannot do (whatever the state),
        :class:`Conflict` while another trial runs or the rig is not idle."""
        if self.store is None or self.rig is None:
            raise Conflict("the daemon is not started")
        if self.calibration is None:
            raise Conflict(
                f"no calibration: run grainctl calibrate (it writes {CALIBRATION_FILE} in "
                f"{self.data_dir}) and restart the daemon"
            )
        loop = asyncio.get_running_loop()
        faults, created = FaultLatch(), loop.create_future()
        # validated against this rig first (nothing moves, nothing is recorded)
        run: TrialRun
        if isinstance(request, CollectRequest):
            live = LiveTrial(
                kind="collect", method=request.method or "plan", task_name=None,
                request=request.to_json(), faults=faults, created=created,
            )  # fmt: skip
            run = collect_run(
                self.rig, self.store, self.calibration, live, request,
                confirm_reset=lambda: self._await_reset(live),
                on_step=lambda step: self._on_step(live, step),
            )  # fmt: skip
            targets: list[dict[str, Any]] = []
        else:
            live = LiveTrial(
                kind="manipulate", method=str(request.method), task_name=request.task,
                request=presenters.request_json(request), faults=faults, created=created,
            )  # fmt: skip
            run = await manipulate_run(
                self.rig, self.store, self.calibration, live, request,
                predictors=self.predictors, on_step=lambda step: self._on_step(live, step),
            )  # fmt: skip
            targets = presenters.positions(request.targets)
        if self.trial is not None:
            raise Conflict(f"trial {self.trial.id} is {self.trial.status}; abort it first")
        if self.state is not RigState.IDLE:
            raise Conflict(
                f"the rig is {self.state}" + (f" ({self.reason})" if self.reason else "")
                + ("; POST /api/reset first" if self.state in (RigState.FAULT,
                                                               RigState.ESTOPPED) else "")
            )  # fmt: skip
        # the trial is the daemon's from here (no await since the checks above)
        self.trial = live
        self.dashboard.show(targets=targets, predictions=[])
        self._set_state(RigState.RUNNING, "")
        live.task = loop.create_task(self._run_trial(live, run), name="trial")
        waits: set[asyncio.Future[Any]] = {live.created, live.task}
        await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        if live.created.done() and not live.created.cancelled():
            return live.created.result()
        await asyncio.wait({live.task})
        err = live.error
        if isinstance(err, InvalidRequest):
            raise err
        raise Conflict(f"the trial could not start: {err}" if err else "the trial did not start")

    async def abort(self, trial_id: int) -> dict[str, Any]:
        """Abort the trial under way (it is recorded ``aborted``); returns it as stored."""
        live = await self._live(trial_id)
        if live.task is not None and not live.task.done():
            if live.override is None:
                live.override = ("aborted", "aborted by the operator")
            live.task.cancel()
            await asyncio.wait({live.task}, timeout=_WIND_DOWN_S)
        return await self.dashboard.get_trial(trial_id)

    async def continue_(self, trial_id: int) -> dict[str, Any]:
        """The technician has reset the tank: the trial ``awaiting_reset`` goes on."""
        live = await self._live(trial_id)
        if not live.awaiting:
            raise Conflict(f"trial {trial_id} is {live.status}, not awaiting_reset")
        live.resume.set()
        return live.to_json()

    async def _live(self, trial_id: int) -> LiveTrial:
        """The trial under way if it is ``trial_id``; :class:`NotFound` for no such trial,
        :class:`Conflict` for one that has ended."""
        live = self.trial
        if live is None or live.id != trial_id:
            trial = await self.dashboard.get_trial(trial_id)
            raise Conflict(f"trial {trial_id} is {trial['status']}, not under way")
        return live

    async def shutdown(self) -> None:
        """The one shutdown path: end the trial, stop and close every device, once."""
        if self._shutdown_done:
            return
        self._shutdown_done = True
        if self.queue is not None:  # first: no queued trial starts from here
            await self.queue.stop()
        live = self.trial
        if live is not None and live.task is not None:
            if live.override is None:
                live.override = ("aborted", "the daemon shut down")
            live.task.cancel()
            await asyncio.gather(live.task, return_exceptions=True)
        for task in list(self._background):
            task.cancel()
        await asyncio.gather(*self._background, return_exceptions=True)
        await self.dashboard.close()
        if self.rig is not None:
            await self.rig.close()
        await self.notifier.close()
        if self.store is not None:
            await asyncio.to_thread(self.store.close)

    # --- queries ----------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        devices, gantry_position = (
            presenters.device_status(self.rig) if self.rig is not None else ({}, None)
        )
        view = self.dashboard
        return {
            "state": str(self.state),
            "reason": self.reason,
            "backend": self.settings.rig.backend,
            "mode": self.settings.rig.mode,
            "devices": devices,
            "last_fault": dict(self.last_fault),
            "gantry_position_mm": gantry_position,
            "trial": self.trial.to_json() if self.trial is not None else None,
            "last_trial": self.last_trial,
            "obstacles": list(view.obstacles),
            "targets": list(view.targets),
            "predicted": list(view.predictions),
            "tasks": list(self.tasks()),
            "calibrated": self.calibration is not None,
            "calibration_source": self.calibration_source,
            # the learned models' number format; null until torch is loaded
            "inference": self.predictors.inference,
            "uptime_s": round(time.time() - self.started_at, 3),
            "queue": self.queue.summary() if self.queue is not None else None,
        }

    def tasks(self) -> tuple[str, ...]:
        """The manipulation tasks this rig runs (the quadruped's on the quadruped only)."""
        quadruped = self.settings.rig.mode == "quadruped"
        return tuple(t for t in TASKS if spec_of(t).quadruped == quadruped)

    def provenance(self, method: str | None) -> dict[str, str | None]:
        """What a trial of ``method`` runs with (a collection's plan group: no model);
        reads files: call it in a worker thread."""
        return trial_provenance(
            self.settings,
            checkpoint=self.predictors.checkpoint_of(method),
            config_path=self.config_path,
        )

    # --- running a trial ------------------------------------------------------------------

    async def _await_reset(self, live: LiveTrial) -> bool:
        """The collection's reset dialogue: wait for :meth:`continue_`."""
        live.awaiting = True
        live.resume.clear()
        if self.state is RigState.RUNNING:
            self._set_state(
                RigState.AWAITING_RESET,
                f"trial {live.id}: reset the tank, then continue the trial",
            )
        self.events.publish("trial", live.to_json())
        try:
            await live.resume.wait()
        finally:
            live.awaiting = False
        if self.state is RigState.AWAITING_RESET:
            self._set_state(RigState.RUNNING, "")
        return True

    async def _run_trial(self, live: LiveTrial, run: TrialRun) -> None:
        try:
            gantry = self.rig.gantry if self.rig is not None else None
            if gantry is not None and not gantry.homed:
                # an alarm or an e-stop mid-move lost the position; reset() never moves
                await gantry.home()
            await run()
        except asyncio.CancelledError:
            logger.info("trial %s: stopped (%s)", live.id, live.override)
        except Exception as err:  # KeyboardInterrupt, SystemExit: the process is ending
            live.error = err
            fault = device_fault(err)
            if isinstance(err, TrialFault):
                self._latch_trial_fault(live, str(err))
            elif isinstance(fault, CameraPlaybackEnded):  # an event: nothing latches
                logger.warning("trial %s: %s", live.id, fault)
                if self.rig is not None:
                    await self.rig.stop()
            elif fault is not None:
                self._latch_fault(fault)
                if self.rig is not None:
                    await self.rig.emergency_stop()
            elif isinstance(err, StoreError):  # nothing more can be recorded safely
                if self.rig is not None:
                    await self.rig.stop()
                if self.state not in (RigState.FAULT, RigState.ESTOPPED):
                    self._latch(RigState.FAULT, f"trial store: {err}")
            elif not isinstance(err, (GrainctlError, InvalidRequest)):
                logger.exception("trial %s failed", live.id)
            else:
                logger.error("trial %s: %s", live.id, err)
        finally:
            try:
                await self._settle_record(live)
            finally:
                if self.rig is not None:
                    await self.rig.release_legs()
                self._trial_ended(live)

    async def _settle_record(self, live: LiveTrial) -> None:
        """A trial whose code could not record its end is recorded here (published
        through the store's ``on_commit``, as the trial's own writes are)."""
        if live.id is None or self.store is None:
            return
        store = self.store
        trial_id = live.id
        try:
            record = await asyncio.to_thread(store.get_trial, trial_id)
            if record.status.terminal:
                self._on_record(live, record)
                if record.status == "fault":
                    self._latch_trial_fault(live, str(record.reason))
                return
            status, reason = unrecorded_end(live)
            record = await asyncio.to_thread(store.set_status, trial_id, status, reason=reason)
            logger.warning("trial %d %s: %s", trial_id, record.status, record.reason)
        except GrainctlError as err:
            logger.error("trial %d: cannot record its end: %s", trial_id, err)

    def _trial_ended(self, live: LiveTrial) -> None:
        if self.trial is live:
            self.trial = None
        self.last_trial = live.to_json()
        self.dashboard.trial_ended()
        if self.state in (RigState.RUNNING, RigState.AWAITING_RESET):
            self._set_state(RigState.IDLE, "")
        if not live.created.done():
            live.created.cancel()

    def _committed(self, loop: asyncio.AbstractEventLoop, record: TrialRecord) -> None:
        """The store's ``on_commit`` (in the writing thread): the live trial's row."""
        live = self.trial
        if live is not None:
            loop.call_soon_threadsafe(self._on_record, live, record)

    def _end_override(self, trial_id: int) -> tuple[str, str] | None:
        """The store's ``end_override`` (in the writing thread): the end an abort, an
        e-stop or the shutdown gives the live trial."""
        live = self.trial
        return live.override if live is not None and live.id == trial_id else None

    def _on_record(self, live: LiveTrial, record: TrialRecord) -> None:
        """A status write of the live trial committed (called on the event loop)."""
        if live.id is None:
            live.id = record.id
        if record.id != live.id:
            return
        live.status = str(record.status)
        live.method, live.task_name = record.method, record.task
        live.steps = record.n_steps
        live.success, live.reason = record.success, record.reason
        self.events.publish("trial", live.to_json())
        if record.status.terminal:
            self.last_trial = live.to_json()
        if not live.created.done():
            live.created.set_result(record.id)
            if live.kind == "manipulate" and record.targets:
                self.dashboard.show(targets=presenters.record_targets(record.targets))

    def _on_step(self, live: LiveTrial, step: StepRecord) -> None:
        """A step of the live trial was recorded (called on the event loop)."""
        live.steps = step.index + 1
        if step.action_index is not None:
            live.excavations += 1
        seen = step.obstacles_after if step.action_index is not None else step.obstacles_before
        event = presenters.step_event(step)
        self.dashboard.show(
            obstacles=[o.to_json() for o in seen],
            predictions=event["predicted"],
            targets=presenters.step_targets(step.predictions) or None,
        )
        self.events.publish("step", event)

    # --- state ------------------------------------------------------------------------

    def _set_state(self, state: RigState, reason: str) -> None:
        changed = (state, reason) != (self.state, self.reason)
        self.state, self.reason = state, reason
        if changed:
            self.events.publish("state", {"state": str(state), "reason": reason})

    def _latch(self, state: RigState, reason: str) -> None:
        logger.warning("%s: %s", state, reason)
        self._set_state(state, reason)

    def _latch_fault(self, fault: DeviceFault) -> None:
        """Record a device fault; the state's reason stays the first fault's (what
        follows from stopping everything, a move interrupted say, is not the cause)."""
        self.last_fault[fault.device] = fault.reason
        self.events.publish("fault", {"device": fault.device, "reason": fault.reason})
        if self.state not in (RigState.FAULT, RigState.ESTOPPED):
            self._latch(RigState.FAULT, str(fault))

    def _latch_trial_fault(self, live: LiveTrial, reason: str) -> None:
        """A trial ended ``fault``: latch the devices' own faults (or the trial's reason),
        unless a fault (or an e-stop) latched already."""
        if self.state in (RigState.FAULT, RigState.ESTOPPED):
            return
        rig = self.rig
        faults = [
            getattr(d, "fault", None)
            for d in ((rig.gantry, rig.legs, rig.camera) if rig is not None else ())
        ]
        found = [f for f in faults if isinstance(f, DeviceFault)]
        for f in found:
            self._latch_fault(f)
        if not found and self.state not in (RigState.FAULT, RigState.ESTOPPED):
            self._latch(RigState.FAULT, f"trial {live.id}: {reason}")

    def _on_device_fault(self, fault: DeviceFault) -> None:
        """A device latched a fault on its own: everything else stops too."""
        if self.trial is not None:
            self.trial.faults(fault)
        self._latch_fault(fault)
        if self.rig is not None:
            task = asyncio.get_running_loop().create_task(self.rig.stop(), name="stop-on-fault")
            self._background.add(task)
            task.add_done_callback(self._background.discard)
