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
(:class:`grainctl.collect.Collector` for ``collect``, the manipulation runner of
:mod:`grainctl.trials.runner` for ``manipulate``). The trial's own code records its
life cycle in the store; the daemon watches those writes (to publish them and to learn
the trial's id) and decides the outcome of what it ends itself: an abort records the
trial ``aborted``, an e-stop ``estopped``, whatever the trial's code was doing then.

The store opens at start in the data directory (trials a dead process left unfinished
become ``interrupted``). The calibration is ``<data dir>/calibration.json`` when
present; otherwise, on the simulated rig, it is computed at start from a frame of the
empty slope, as ``grainctl calibrate`` does; on hardware without one, trials are
refused until ``grainctl calibrate`` has written it.

Nothing slow runs on the event loop (the legs' watchdog feed must never wait): store
writes and reads, perception and PNG encoding run in worker threads.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import json
import logging
import math
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

# Everything a request or a trial may need is imported here, at start: an import on the
# event loop (compiling a module, say) could hold it past the legs' watchdog.
from drivers.faults import CameraPlaybackEnded, DeviceFault
from grainctl.collect import (
    CollectError,
    CollectOptions,
    Collector,
    FaultLatch,
    calibration_frame,
)
from grainctl.collect_plan import build_plan
from grainctl.config import Settings, config_base
from grainctl.errors import Conflict, GrainctlError, NotFound, Unavailable
from grainctl.events import EventBus
from grainctl.notify import Notifier
from grainctl.perception import Calibration, Observation, PerceptionError, calibrate, observe
from grainctl.perception.config import PerceptionConfig
from grainctl.perception.slope_view import (
    SlopeLayout,
    height_map,
    points,
    predicted_outcomes,
    render_png,
    trajectories,
    view_geometry,
)
from grainctl.policy import METHOD_MODEL, make_policy
from grainctl.provenance import code_version, trial_provenance
from grainctl.queue import QueueRunner
from grainctl.representations import depth_to_jet
from grainctl.requests import CollectRequest, InvalidRequest
from grainctl.resources import SHIPPED_MODELS
from grainctl.rig import Rig
from grainctl.rigstate import RigState
from grainctl.store import (
    StepRecord,
    StoreError,
    TrialNotFound,
    TrialRecord,
    TrialStatus,
    TrialStore,
)
from grainctl.store.filters import TrialFilter
from grainctl.store.records import jsonable
from grainctl.trial_media import Media, MediaError, build_media, plot_png
from grainctl.trials.runner import TrialError, TrialRunner, leg_positions
from grainctl.trials.tasks import (
    TASKS,
    gantry_workspace,
    quadruped_workspace,
    spec_of,
)

if TYPE_CHECKING:
    from drivers.realsense import DepthFrame
    from grainctl.collect_plan import PlanEntry
    from grainctl.queue import QueueRunner

logger = logging.getLogger(__name__)

CALIBRATION_FILE = "calibration.json"
MEDIA_DIR = "media"  # per-trial videos, beside the store (a disposable cache)
# the dynamics models of the learned policies (grainctl.policy.METHOD_MODEL): ``grain``
# and ``grain-plus`` the image-action model (trained on the simulated rig's data for the
# simulated rig, fine-tuned on the release for hardware), ``vector`` the vector-action
# ablation (trained on simulated data only), ``grain-plan`` the quantile model of the
# outcome on the simulated rig (on hardware, until one is trained on the release, the
# image-action ensemble, its members as the samples)
_MODELS = SHIPPED_MODELS
DEFAULT_CHECKPOINTS: dict[str, dict[str, Path]] = {
    "sim": {
        "image": _MODELS["grain-sim-small"],
        "vector": _MODELS["grain-sim-vector"],
        "plan": _MODELS["grain-sim-quantile"],
    },
    "hardware": {
        "image": _MODELS["grain-release-small"],
        "vector": _MODELS["grain-sim-vector"],
        "plan": _MODELS["grain-release-small"],
    },
}
# the depth view: an obstacle's circle (the hemisphere's radius), a target's square (half
# its side: the paper's success distance)
OBSTACLE_RADIUS_CM = 2.5
TARGET_HALF_CM = 2.5
_IDLE_OBSERVE_S = 1.0  # at most one idle observation (for the depth view) this often
_TRIALS_PAGES_KEPT = 8  # trial-history pages (limit, offset, filters) kept encoded
_PageKey = tuple[int, int, TrialFilter | None]
_WIND_DOWN_S = 10.0  # an abort or a reset waits this long for the trial to record its end
# an e-stop's reply waits at most this long for the trial's end and the devices' reports
# after the stop (a leg's heartbeat every 0.1 s, the gantry's status at 5 Hz)
_ESTOP_SETTLE_S = 1.0


def _load_predictor(
    checkpoint: Path | str, calib: Calibration, threads: int, precision: str
) -> Any:
    """The model predictor, imported and loaded off the event loop (importing torch
    there would stall the legs' watchdog feed)."""
    from grainctl.policy.predictor import ModelPredictor

    return ModelPredictor(checkpoint, calib, threads=threads, precision=precision)


# --- a trial under way ---------------------------------------------------------------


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


class _WatchedStore:
    """The store as a trial's code sees it: every call goes to the real store; status
    writes of the live trial are published (and an abort's or e-stop's outcome
    replaces the one the trial's code records). Methods run in worker threads."""

    def __init__(
        self,
        store: TrialStore,
        live: LiveTrial,
        loop: asyncio.AbstractEventLoop,
        on_record: Callable[[LiveTrial, TrialRecord], None],
        *,
        hide_history: bool = False,
    ) -> None:
        self._store = store
        self._live = live
        self._loop = loop
        self._on_record = on_record
        self._hide_history = hide_history
        self._trial_id: int | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._store, name)

    def create_trial(self, *args: Any, **kwargs: Any) -> TrialRecord:
        record = self._store.create_trial(*args, **kwargs)
        if self._trial_id is None:
            self._trial_id = record.id
        self._loop.call_soon_threadsafe(self._on_record, self._live, record)
        return record

    def set_status(
        self,
        trial_id: int,
        status: str,
        *,
        success: bool | None = None,
        reason: str | None = None,
    ) -> TrialRecord:
        override = self._live.override
        if override is not None and trial_id == self._trial_id and TrialStatus(status).terminal:
            status, reason = override
            success = None
        record = self._store.set_status(trial_id, status, success=success, reason=reason)
        self._loop.call_soon_threadsafe(self._on_record, self._live, record)
        return record

    def list_trials(self, *args: Any, **kwargs: Any) -> list[TrialRecord]:
        # a trial started here is one request, never the resumption of a plan
        if self._hide_history:
            return []
        return self._store.list_trials(*args, **kwargs)


# --- the depth view --------------------------------------------------------------------


@dataclass(frozen=True)
class DepthView:
    """What the depth picture shows: slope cm positions, each ``{id, x_cm, y_cm}``."""

    frame: DepthFrame
    calib: Calibration | None
    obstacles: tuple[dict[str, Any], ...]
    targets: tuple[dict[str, Any], ...]
    predictions: tuple[dict[str, Any], ...]


def render_depth_view(view: DepthView) -> bytes:
    """The depth frame as JET (near..far mm) with obstacles (circles and ids), targets
    (squares) and predicted positions (dots) drawn; PNG bytes."""
    cfg = view.calib.config if view.calib is not None else PerceptionConfig()
    mm = np.asarray(view.frame.depth, dtype=np.float32) * np.float32(
        view.frame.depth_scale_m * 1000.0
    )
    img = np.ascontiguousarray(depth_to_jet(mm, cfg.near_mm, cfg.far_mm)[:, :, ::-1])
    calib = view.calib
    if calib is not None:
        white, black, magenta = (255, 255, 255), (0, 0, 0), (255, 0, 255)

        def px(u: float, v: float, h: float = 0.0) -> tuple[int, int]:
            x, y = calib.slope_to_pixel(u, v, h)
            return round(float(x)), round(float(y))

        def scale(u: float, v: float) -> float:  # px per cm around (u, v)
            a, b = px(u - 0.5, v), px(u + 0.5, v)
            return max(math.hypot(b[0] - a[0], b[1] - a[1]), 1.0)

        for t in view.targets:
            c = px(t["x_cm"], t["y_cm"])
            half = round(TARGET_HALF_CM * scale(t["x_cm"], t["y_cm"]))
            cv2.rectangle(img, (c[0] - half, c[1] - half), (c[0] + half, c[1] + half), white, 2)
            if t.get("id") is not None:
                cv2.putText(
                    img, str(t["id"]), (c[0] + half + 2, c[1] + half),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, white, 1, cv2.LINE_AA,
                )  # fmt: skip
        for o in view.obstacles:
            c = px(o["x_cm"], o["y_cm"], cfg.label_height_cm)
            r = round(OBSTACLE_RADIUS_CM * scale(o["x_cm"], o["y_cm"]))
            cv2.circle(img, c, r, black, 2, cv2.LINE_AA)
            cv2.putText(
                img, str(o["id"]), (c[0] - 4, c[1] + 4),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, white, 1, cv2.LINE_AA,
            )  # fmt: skip
        for p in view.predictions:
            c = px(p["x_cm"], p["y_cm"], cfg.label_height_cm)
            cv2.circle(img, c, 4, magenta, -1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise GrainctlError("cannot encode the depth view as PNG")
    return bytes(buf.tobytes())


def predicted_points(predictions: Any, action: int | None) -> list[dict[str, Any]]:
    """The predicted next centre of every obstacle for the chosen action, from a step's
    recorded ``predictions``: the manipulation runner's ``{"decision": {"predictions":
    {id: [[x, y] per candidate]}}, "chosen": column}``, a bare decision's
    ``{"predictions": {...}, "action": i}``, or ``{"predicted": {id: [x, y]}}``."""
    if not isinstance(predictions, Mapping):
        return []
    out: list[dict[str, Any]] = []
    direct = predictions.get("predicted")
    if isinstance(direct, Mapping):
        for k, xy in direct.items():
            with contextlib.suppress(TypeError, ValueError, IndexError):
                out.append({"id": int(k), "x_cm": float(xy[0]), "y_cm": float(xy[1])})
        return out
    decision = predictions.get("decision")
    doc = decision if isinstance(decision, Mapping) else predictions
    per = doc.get("predictions")
    col = predictions.get("chosen")
    if not isinstance(col, int):
        col = doc.get("action", action)
    if not isinstance(per, Mapping) or not isinstance(col, int):
        return []
    for k, rows in per.items():
        with contextlib.suppress(TypeError, ValueError, IndexError):
            xy = rows[col]
            out.append({"id": int(k), "x_cm": float(xy[0]), "y_cm": float(xy[1])})
    return out


def decision_reason(predictions: Any) -> str | None:
    """Why a step's excavation was chosen, or why the trial ended there (the policy's
    stop or one of the runner's rules), from the step's recorded ``predictions`` (the
    manipulation runner's ``{"decision": {"reason": ...}}``)."""
    decision = predictions.get("decision") if isinstance(predictions, Mapping) else None
    reason = decision.get("reason") if isinstance(decision, Mapping) else None
    return reason if isinstance(reason, str) and reason else None


def _step_targets(predictions: Any) -> list[dict[str, Any]] | None:
    """The current targets of a manipulation step, ``{track id: [x, y]}`` in its record."""
    doc = predictions.get("targets") if isinstance(predictions, Mapping) else None
    if not isinstance(doc, Mapping):
        return None
    out = []
    for k, xy in doc.items():
        with contextlib.suppress(TypeError, ValueError, IndexError):
            out.append({"id": int(k), "x_cm": float(xy[0]), "y_cm": float(xy[1])})
    return out


def _record_targets(targets: Any) -> list[dict[str, Any]]:
    """A manipulate trial's recorded targets (per obstacle, ``[[x, y], ...]``)."""
    out: list[dict[str, Any]] = []
    for ts in targets if isinstance(targets, list) else ():
        with contextlib.suppress(TypeError, ValueError, IndexError):
            for xy in ts:
                out.append({"id": None, "x_cm": float(xy[0]), "y_cm": float(xy[1])})
    return out


def _positions(values: Any) -> list[dict[str, Any]]:
    """``{id, x_cm, y_cm}`` dicts from obstacle records, mappings or ``(id, x, y)``."""
    out = []
    for i, v in enumerate(values or ()):
        with contextlib.suppress(TypeError, ValueError, KeyError, IndexError):
            if hasattr(v, "to_json"):
                v = v.to_json()
            if isinstance(v, Mapping):
                ident = v.get("id", i)
                x, y = float(v["x_cm"]), float(v["y_cm"])
            elif len(v) == 3:
                ident, x, y = v
            else:
                ident, (x, y) = i, v
            out.append({"id": None if ident is None else int(ident), "x_cm": float(x),
                        "y_cm": float(y)})  # fmt: skip
    return out


def step_event(step: StepRecord) -> dict[str, Any]:
    """The ``step`` event of one recorded step."""
    return {
        "trial_id": step.trial_id,
        "index": step.index,
        "action": step.action_index,
        "action_pos_mm": None if step.action_pos_mm is None else list(step.action_pos_mm),
        "obstacles_before": [o.to_json() for o in step.obstacles_before],
        "obstacles_after": [o.to_json() for o in step.obstacles_after],
        "predictions": step.predictions,
        "predicted": predicted_points(step.predictions, step.action_index),
        "why": decision_reason(step.predictions),
        "started_at": step.started_at,
        "ended_at": step.ended_at,
    }


# --- the daemon --------------------------------------------------------------------------


class Daemon:
    """The rig, the trial store, the calibration and the one trial under way.

    ``data_dir`` (default: the settings' data directory, relative to the default config's
    folder) holds the trial store and ``calibration.json``; ``checkpoint`` and
    ``vector_checkpoint`` are the dynamics models of the learned policies, image-action
    and vector-action (default: the shipped ones for the backend,
    :data:`DEFAULT_CHECKPOINTS`; grain-plan takes the shipped planner's model, or
    ``checkpoint`` when one is given). ``preload_model`` imports
    the model's libraries (torch) at start, before the devices open: imported during a
    trial, they would take the CPU from the drivers' keep-alive traffic.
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
        # what the depth view shows (slope cm)
        self.obstacles: list[dict[str, Any]] = []
        self.targets: list[dict[str, Any]] = []
        self.predictions: list[dict[str, Any]] = []
        self._view_version = 0
        self._geometry: dict[str, Any] | None = None
        shipped = DEFAULT_CHECKPOINTS["sim" if settings.rig.simulated else "hardware"]
        self.checkpoint = checkpoint if checkpoint is not None else shipped["image"]
        self.vector_checkpoint = (
            vector_checkpoint if vector_checkpoint is not None else shipped["vector"]
        )
        # grain-plan's model: the shipped one, or the image checkpoint given instead
        self.plan_checkpoint = shipped["plan"] if checkpoint is None else self.checkpoint
        self._predictors: dict[Path | str, Any] = {}  # by checkpoint, loaded on first use
        # the model's number format (InferencePath.to_json()), once torch is imported
        self.inference: dict[str, Any] | None = None
        self.preload_model = preload_model
        # view name -> ((frame number, view version), its rendering)
        self._views: dict[str, tuple[tuple[int, int], asyncio.Future[bytes]]] = {}
        self._media: dict[int, asyncio.Future[Media]] = {}  # videos being built, by trial
        # (limit, offset, filters) -> (store version, the page's JSON)
        self._trials_pages: dict[_PageKey, tuple[int, asyncio.Future[bytes]]] = {}
        self._idle_obs: Observation | None = None
        self._idle_observed_at = -math.inf
        self._background: set[asyncio.Task[None]] = set()
        self._shutdown_done = False
        self.queue: QueueRunner | None = None  # the trial queue, from start()

    # --- start ------------------------------------------------------------------------

    async def start(self) -> None:
        """Open the store and the rig, load or compute the calibration. A device that
        fails to open leaves the daemon up, in ``fault``; a store that cannot be opened
        (another process holds it, say) stops start-up."""
        # imported here, before the devices open: grainctl.queue reads trial bodies as
        # the API does, and the API imports this module

        self.queue = QueueRunner(self)
        # first, so that a device fault at open is sent too
        await self.notifier.start(self.events)
        self.store = await asyncio.to_thread(TrialStore, self.data_dir)
        # the trial queue's file; entries a dead process left running are settled
        await self.queue.open()
        # every new trial records what runs it (in the store write's worker thread)
        self.store.provenance_of = lambda kind, method: self.provenance(method)
        await asyncio.to_thread(code_version)  # once per process (git), before any trial
        if self.preload_model:
            self.inference = await asyncio.to_thread(_preload_model, self.settings.rig.model_dtype)
        if self.store.recovered:
            logger.warning(
                "trials %s were left unfinished: now interrupted", list(self.store.recovered)
            )
            if self.notifier.enabled:
                for trial_id in self.store.recovered:
                    record = await asyncio.to_thread(self.store.get_trial, trial_id)
                    self.notifier.send("trial.interrupted", {"trial": trial_summary(record)})
        self.rig = Rig(self.settings, on_fault=self._on_device_fault, data_dir=self.data_dir)
        try:
            await self.rig.open()
        except DeviceFault as fault:
            self._latch_fault(fault)
        except OSError as err:
            self._latch(RigState.FAULT, f"rig failed to open: {err}")
        await self._load_calibration()
        self.queue.start()  # it starts queued trials whenever the rig is idle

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
            or rig.simulator is None
            or rig.camera is None
            or self.state is not RigState.IDLE
        ):
            if rig is not None and rig.simulator is None:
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

    async def start_trial(self, request: Any) -> int:
        """Start a trial (a :class:`CollectRequest`, or the manipulation runner's
        ``TrialRequest``) in the background; returns its id once it is recorded.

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
        collect = isinstance(request, CollectRequest)
        live = LiveTrial(
            kind="collect" if collect else "manipulate",
            method=(request.method or "plan") if collect else str(getattr(request, "method", "")),
            task_name=None if collect else getattr(request, "task", None),
            request=request.to_json() if collect else _request_json(request),
            faults=FaultLatch(),
            created=loop.create_future(),
        )
        # validated against this rig first (nothing moves, nothing is recorded)
        if isinstance(request, CollectRequest):
            run = self._collect_runner(live, request)
        else:
            run = await self._manipulate_runner(live, request)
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
        self.targets = [] if collect else _positions(getattr(request, "targets", None))
        self.predictions = []
        self._touch_view()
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
        return await self.get_trial(trial_id)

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
            trial = await self.get_trial(trial_id)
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
        await asyncio.gather(*(fut for _, fut in self._views.values()), return_exceptions=True)
        await asyncio.gather(*self._media.values(), return_exceptions=True)
        await asyncio.gather(*(f for _, f in self._trials_pages.values()), return_exceptions=True)
        if self.rig is not None:
            await self.rig.close()
        await self.notifier.close()
        if self.store is not None:
            await asyncio.to_thread(self.store.close)

    # --- queries ----------------------------------------------------------------------

    async def trials_page(
        self, limit: int = 50, offset: int = 0, filters: TrialFilter | None = None
    ) -> bytes:
        """Trials newest first, ``{trials: [...], total, limit, offset}`` as JSON (with
        ``filters``: those it selects, ``total`` counting them). A page is read and
        encoded once per version of the store, and requests that come while it is being
        read share that read: every open dashboard polls it."""
        store = self._store()
        version = store.version  # read before the page, so a later write re-reads it
        key = (limit, offset, filters if filters is not None and not filters.empty else None)
        slot = self._trials_pages.get(key)
        if slot is None or slot[0] != version:
            fut = asyncio.ensure_future(
                asyncio.to_thread(_trials_page, store, limit, offset, key[2])
            )
            fut.add_done_callback(functools.partial(self._forget_failed_page, key))
            self._trials_pages.pop(key, None)
            self._trials_pages[key] = slot = (version, fut)
            while len(self._trials_pages) > _TRIALS_PAGES_KEPT:
                del self._trials_pages[next(iter(self._trials_pages))]
        return await asyncio.shield(slot[1])

    def _forget_failed_page(self, key: _PageKey, fut: asyncio.Future[bytes]) -> None:
        failed = fut.cancelled() or fut.exception() is not None
        slot = self._trials_pages.get(key)
        if failed and slot is not None and slot[1] is fut:  # read again next time
            del self._trials_pages[key]

    async def get_trial(self, trial_id: int) -> dict[str, Any]:
        """The trial as stored, with its steps; :class:`NotFound` when there is none."""
        store = self._store()

        def read() -> tuple[TrialRecord, list[StepRecord]]:
            return store.get_trial(trial_id), store.steps(trial_id)

        try:
            trial, steps = await asyncio.to_thread(read)
        except TrialNotFound:
            raise NotFound(f"trial {trial_id} not found") from None
        out = trial_summary(trial)
        out["config"] = trial.config
        out["excavations"] = sum(s.action_index is not None for s in steps)
        out["steps"] = [_step_json(s) for s in steps]
        live = self.trial
        out["live"] = live is not None and live.id == trial_id
        return out

    def _store(self) -> TrialStore:
        if self.store is None:
            raise Unavailable("the trial store is not open")
        return self.store

    def status(self) -> dict[str, Any]:
        rig = self.rig
        devices: dict[str, Any] = {}
        gantry_position = None
        if rig is not None:
            if rig.gantry is not None:
                g = rig.gantry
                st = g.status()
                devices[g.config.device] = {
                    "state": st.state_text if st else ("fault" if g.fault else "opening"),
                    "homed": g.homed,
                    "fault": str(g.fault) if g.fault else None,
                }
                gantry_position = list(g.position_mm) if st else None
            if rig.legs is not None:
                for leg in rig.legs.legs:
                    devices[leg.name] = {
                        "state": leg.state.name.lower() if leg.state is not None else "unknown",
                        "position_rev": leg.position_rev,
                        "fault": str(rig.legs.fault) if rig.legs.fault else None,
                    }
            if rig.camera is not None:
                cam = rig.camera
                stats = cam.stats
                ended = getattr(cam, "playback_ended", False)
                devices[rig.settings.camera.device] = {
                    "state": "fault" if cam.fault else ("ended" if ended else "streaming"),
                    "frames": stats.frames_received,
                    # frame numbers skipped between frames received, and how often
                    "dropped_frames": stats.dropped_frames,
                    "frame_gaps": stats.frame_gaps,
                    "playback": rig.settings.camera.playback or None,
                    "fault": str(cam.fault) if cam.fault else None,
                }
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
            "obstacles": list(self.obstacles),
            "targets": list(self.targets),
            "predicted": list(self.predictions),
            "tasks": list(self.tasks()),
            "calibrated": self.calibration is not None,
            "calibration_source": self.calibration_source,
            # the learned models' number format; null until torch is loaded
            "inference": self.inference,
            "uptime_s": round(time.time() - self.started_at, 3),
            "queue": self.queue.summary() if self.queue is not None else None,
        }

    # --- the depth view ---------------------------------------------------------------

    def _latest_frame(self) -> DepthFrame:
        rig = self.rig
        frame = rig.camera.latest() if rig is not None and rig.camera is not None else None
        if frame is None:
            raise Unavailable("no camera frame yet")
        return frame

    async def _view_png(self, name: str, render: Callable[[DepthFrame], Awaitable[bytes]]) -> bytes:
        """View ``name`` of the latest frame, rendered once per frame and view version;
        concurrent requests share one rendering."""
        frame = self._latest_frame()
        key = (int(frame.frame_number), self._view_version)
        cached = self._views.get(name)
        if cached is not None and cached[0] == key:
            return await asyncio.shield(cached[1])
        fut = asyncio.ensure_future(render(frame))
        self._views[name] = (key, fut)
        return await asyncio.shield(fut)

    async def _observe_if_idle(self, frame: DepthFrame) -> None:
        """The obstacles the views draw while no trial runs: ``frame`` observed when the
        rig is idle and calibrated, at most every ``_IDLE_OBSERVE_S``."""
        calib = self.calibration
        if not (
            self.trial is None
            and calib is not None
            and self.state is RigState.IDLE
            and time.monotonic() - self._idle_observed_at >= _IDLE_OBSERVE_S
        ):
            return
        self._idle_observed_at = time.monotonic()
        rig = self.rig
        gantry = rig.gantry if rig is not None else None
        gantry_mm = tuple(gantry.position_mm) if gantry is not None else None
        obs = await asyncio.to_thread(self._observe_idle, frame, calib, self._idle_obs, gantry_mm)
        if obs is not None and self.trial is None:
            self._idle_obs = obs
            self.obstacles = [
                {"id": o.id, "x_cm": round(o.u_cm, 2), "y_cm": round(o.v_cm, 2)}
                for o in obs.obstacles
                if o.missed == 0
            ]

    async def depth_png(self) -> bytes:
        """The latest frame as a PNG with obstacles, targets and predictions drawn
        (:class:`Unavailable` before the first frame), rendered off the event loop."""
        return await self._view_png("depth", self._render)

    async def _render(self, frame: DepthFrame) -> bytes:
        await self._observe_if_idle(frame)
        calib = self.calibration
        view = DepthView(
            frame=frame,
            calib=calib,
            obstacles=tuple(self.obstacles),
            targets=tuple(self.targets),
            predictions=tuple(self.predictions),
        )
        return await asyncio.to_thread(render_depth_view, view)

    @staticmethod
    def _observe_idle(
        frame: DepthFrame,
        calib: Calibration,
        prev: Observation | None,
        gantry_mm: tuple[float, ...] | None,
    ) -> Observation | None:
        at = (float(gantry_mm[0]), float(gantry_mm[1])) if gantry_mm is not None else None
        try:
            return observe(frame, calib, prev, gantry_mm=at)
        except PerceptionError as err:
            logger.debug("idle observation failed: %s", err)
            return None

    # --- the slope view and per-trial media ------------------------------------------

    def slope_layout(self) -> SlopeLayout:
        """The tank, the workspace and the dig locations, as :meth:`camera_geometry` has
        them (the tank alone before a calibration)."""
        calib = self.calibration
        cfg = calib.config if calib is not None else self.settings.perception
        geo = self.camera_geometry()
        regions = (geo.get("workspace") or {}).get("regions") or ()
        return SlopeLayout(
            tank_cm=(float(cfg.tank_cm[0]), float(cfg.tank_cm[1])),
            roi_cm=cfg.roi_cm,
            regions=tuple((float(b[0]), float(b[1]), float(b[2]), float(b[3])) for b in regions),
            grid=tuple((int(g["index"]), g["x_cm"], g["y_cm"]) for g in geo.get("grid", ())),
        )

    async def slope_png(self) -> bytes:
        """The slope view of the latest frame as a PNG, with the trial under way's
        obstacles, targets, predictions and trajectories (:class:`Unavailable` before the
        first frame), rendered off the event loop."""
        return await self._view_png("slope", self._render_slope)

    async def _render_slope(self, frame: DepthFrame) -> bytes:
        await self._observe_if_idle(frame)
        calib = self.calibration
        live = self.trial
        live_id = live.id if live is not None else None
        layout = self.slope_layout()
        overlays = {
            "obstacles": points(self.obstacles),
            "targets": points(self.targets),
            "predictions": points(self.predictions),
        }
        store = self.store

        def render() -> bytes:
            heights = None
            if calib is not None:
                try:
                    heights = height_map(calib.check_frame(frame), calib)
                except PerceptionError as err:
                    logger.debug("slope view without heights: %s", err)
            paths: dict[int, list[tuple[float, float]]] = {}
            if live_id is not None and store is not None:
                with contextlib.suppress(StoreError):
                    steps = store.steps(live_id)
                    paths = trajectories(steps)
                    # the last dig's predicted outcomes, with their spread when recorded
                    if steps and predicted_outcomes(steps[-1].predictions):
                        overlays["predictions"] = predicted_outcomes(steps[-1].predictions)
            return render_png(layout.scene(heights=heights, paths=paths, **overlays))

        return await asyncio.to_thread(render)

    async def trial_media(self, trial_id: int) -> tuple[Media, bytes]:
        """The trial's slope-view video (MP4, or GIF without a codec), built off the event
        loop from its stored frames and cached in ``<data dir>/media``; :class:`NotFound`
        for no such trial or one without steps."""
        store = self._store()
        fut = self._media.get(trial_id)
        if fut is None:
            calib, layout = self.calibration, self.slope_layout()
            cache = self.data_dir / MEDIA_DIR
            fut = asyncio.ensure_future(
                asyncio.to_thread(build_media, store, trial_id, calib, layout, cache)
            )
            self._media[trial_id] = fut
            fut.add_done_callback(lambda _: self._media.pop(trial_id, None))
        try:
            media = await asyncio.shield(fut)
            # read here: a later build (more steps) replaces the file
            return media, await asyncio.to_thread(media.path.read_bytes)
        except TrialNotFound:
            raise NotFound(f"trial {trial_id} not found") from None
        except MediaError as err:
            raise NotFound(str(err)) from None
        except FileNotFoundError:
            raise Conflict(f"trial {trial_id}'s video was being rebuilt; try again") from None

    async def trial_plot(self, trial_id: int) -> bytes:
        """The trial's trajectory plot (PNG): its last step's slope view with every
        obstacle's path; :class:`NotFound` for no such trial or one without steps."""
        store = self._store()
        calib, layout = self.calibration, self.slope_layout()
        try:
            return await asyncio.to_thread(plot_png, store, trial_id, calib, layout)
        except TrialNotFound:
            raise NotFound(f"trial {trial_id} not found") from None
        except MediaError as err:
            raise NotFound(str(err)) from None

    def tasks(self) -> tuple[str, ...]:
        """The manipulation tasks this rig runs (the quadruped's on the quadruped only)."""
        quadruped = self.settings.rig.mode == "quadruped"
        return tuple(t for t in TASKS if spec_of(t).quadruped == quadruped)

    def camera_geometry(self) -> dict[str, Any]:
        """How the depth picture maps to the slope, for a client that places targets by
        clicking on it: 3x3 homographies between pixels and slope cm (on the prepared
        surface, h = 0), the tank, the action grid and the ``workspace`` where targets
        may lie (``regions``: ``[u0, v0, u1, v1]`` boxes, slope cm), as trials check it."""
        if self._geometry is not None:
            return self._geometry
        calib = self.calibration
        cam = self.settings.camera
        out: dict[str, Any] = {
            "width": cam.width,
            "height": cam.height,
            "calibrated": calib is not None,
            "tank_cm": list(self.settings.perception.tank_cm),
            # the slope view (/api/camera/slope.png): pixels <-> slope cm, affine
            "slope_view": view_geometry(
                (calib.config if calib is not None else self.settings.perception).tank_cm
            ),
        }
        if calib is None:
            return out
        u0, v0 = 0.0, 0.0
        u1, v1 = calib.config.tank_cm
        uv = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1], [u1 / 2, v1 / 2]], np.float64)
        x, y = calib.slope_to_pixel(uv[:, 0], uv[:, 1])
        xy = np.stack([x, y], -1)
        h_px_to_cm, _ = cv2.findHomography(xy, uv)
        grid = calib.grid_slope_cm()
        gx, gy = calib.slope_to_pixel(grid[:, 0], grid[:, 1])
        tank = calib.config.tank_cm
        if self.settings.rig.mode == "quadruped":
            workspace = quadruped_workspace(list(leg_positions(self.settings).values()), tank)
        else:
            workspace = gantry_workspace([(float(u), float(v)) for u, v in grid], tank)
        out.update(
            {
                "width": calib.width,
                "height": calib.height,
                "pixel_to_slope": np.asarray(h_px_to_cm).round(9).tolist(),
                "slope_to_pixel": np.linalg.inv(h_px_to_cm).round(9).tolist(),
                "workspace": {
                    "regions": [[round(float(c), 3) for c in box] for box in workspace.regions],
                    "describe": workspace.describe(),
                },
                "grid": [
                    {
                        "index": i,
                        "x_cm": round(float(grid[i, 0]), 3),
                        "y_cm": round(float(grid[i, 1]), 3),
                        "px": round(float(gx[i]), 2),
                        "py": round(float(gy[i]), 2),
                    }
                    for i in range(len(grid))
                ],
            }
        )
        self._geometry = out
        return out

    # --- running a trial ------------------------------------------------------------------

    def _collect_runner(self, live: LiveTrial, request: CollectRequest) -> Callable[[], Any]:
        rig, calib = self.rig, self.calibration
        assert rig is not None and calib is not None and self.store is not None
        if request.obstacles and rig.simulator is None:
            raise InvalidRequest("obstacles", "obstacle placement is for the simulated rig only")
        request.check_tank(self.settings.perception.tank_cm)
        try:
            plan = build_plan(request.plan_config(), self.settings.perception)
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
        store = _WatchedStore(
            self.store, live, asyncio.get_running_loop(), self._on_record, hide_history=True
        )

        async def confirm(index: int, entry: PlanEntry) -> bool:
            return await self._await_reset(live)

        try:
            collector = Collector(
                rig,
                store,  # type: ignore[arg-type]
                plan,
                calib,
                CollectOptions(confirm_resets=request.confirm_reset),
                confirm_reset=confirm,
                on_step=lambda trial, step: self._on_step(live, step),
                faults=live.faults,
            )
        except CollectError as err:
            raise Conflict(str(err)) from None

        async def run() -> None:
            await collector.run()

        return run

    async def _manipulate_runner(self, live: LiveTrial, request: Any) -> Callable[[], Any]:
        rig, calib = self.rig, self.calibration
        assert rig is not None and calib is not None and self.store is not None
        store = _WatchedStore(self.store, live, asyncio.get_running_loop(), self._on_record)
        try:
            runner = TrialRunner(
                rig,
                store,  # type: ignore[arg-type]
                calib,
                _NoPolicy(),
                on_step=lambda trial, step, *_: self._on_step(live, step),
                faults=live.faults,
            )
        except TrialError as err:
            raise Conflict(str(err)) from None
        if spec_of(request.task).quadruped != runner.quadruped:
            raise InvalidRequest(
                "task", f"task {request.task!r} cannot run on this rig (rig.mode = {runner.mode!r})"
            )
        try:
            request.check_tank(runner.tank_cm)
        except ValueError as err:
            raise InvalidRequest("obstacles", str(err)) from None
        try:
            request.check_workspace(runner.workspace)
        except ValueError as err:
            raise InvalidRequest("targets", str(err)) from None
        runner.policy = await self._policy(str(request.method), calib)

        async def run() -> None:
            outcome = await runner.run(request)
            if getattr(outcome, "status", None) == "fault":
                raise _TrialFault(str(outcome.reason))

        return run

    def method_checkpoint(self, method: str | None) -> Path | str | None:
        """The model checkpoint a method's trials use (None: no model)."""
        model = METHOD_MODEL.get(method) if method is not None else None
        if model is None:
            return None
        paths = {
            "image": self.checkpoint,
            "vector": self.vector_checkpoint,
            "plan": self.plan_checkpoint,
        }
        return paths[model]

    def provenance(self, method: str | None) -> dict[str, str | None]:
        """What a trial of ``method`` runs with (a collection's plan group: no model);
        reads files: call it in a worker thread."""
        return trial_provenance(
            self.settings,
            checkpoint=self.method_checkpoint(method),
            config_path=self.config_path,
        )

    async def _policy(self, method: str, calib: Calibration) -> Any:
        """The policy of ``method``; learned ones share the predictor of their model's
        checkpoint, loaded (off the event loop) on first use."""
        predictor = None
        if method in METHOD_MODEL:
            checkpoint = {
                "image": self.checkpoint,
                "vector": self.vector_checkpoint,
                "plan": self.plan_checkpoint,
            }[METHOD_MODEL[method]]
            predictor = self._predictors.get(checkpoint)
            if predictor is None:
                try:
                    loaded = await asyncio.to_thread(
                        _load_predictor,
                        checkpoint,
                        calib,
                        self.settings.rig.model_threads,
                        self.settings.rig.model_dtype,
                    )
                except GrainctlError as err:  # a missing or corrupt checkpoint
                    raise Conflict(f"cannot start a {method} trial: {err}") from None
                self._predictors[checkpoint] = predictor = loaded
                self.inference = loaded.inference.to_json()
        try:
            return make_policy(method, predictor)
        except ValueError as err:
            raise InvalidRequest("method", str(err)) from None

    async def _await_reset(self, live: LiveTrial) -> bool:
        """The collection's reset dialogue: wait for :meth:`continue_`."""
        live.awaiting = True
        live.resume.clear()
        if self.state is RigState.RUNNING:
            self._set_state(
                RigState.AWAITING_RESET,
                f"trial {live.id}: reset the tank, then continue the trial",
            )
        self.events.publish("trial", self._trial_event(live))
        try:
            await live.resume.wait()
        finally:
            live.awaiting = False
        if self.state is RigState.AWAITING_RESET:
            self._set_state(RigState.RUNNING, "")
        return True

    async def _run_trial(self, live: LiveTrial, run: Callable[[], Any]) -> None:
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
            fault = _device_fault(err)
            if isinstance(err, _TrialFault):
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
        """A trial whose code could not record its end is recorded here."""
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
            if live.override is not None:
                status, reason = live.override
            elif isinstance(_device_fault(live.error), CameraPlaybackEnded):
                status, reason = "aborted", f"{type(live.error).__name__}: {live.error}"
            elif live.error is not None and (
                _device_fault(live.error) is not None or isinstance(live.error, StoreError)
            ):
                status, reason = "fault", f"{type(live.error).__name__}: {live.error}"
            else:
                status = "aborted"
                reason = f"{type(live.error).__name__}: {live.error}" if live.error else "ended"
            record = await asyncio.to_thread(store.set_status, trial_id, status, reason=reason)
            logger.warning("trial %d %s: %s", trial_id, record.status, record.reason)
            self._on_record(live, record)
        except GrainctlError as err:
            logger.error("trial %d: cannot record its end: %s", trial_id, err)

    def _trial_ended(self, live: LiveTrial) -> None:
        if self.trial is live:
            self.trial = None
        self.last_trial = live.to_json()
        # the depth view draws the trial under way: the next one's targets are placed
        # on a clean view (the ended trial's stay in its record)
        self.predictions = []
        self.targets = []
        self._touch_view()
        self._idle_obs = None
        self._idle_observed_at = -math.inf
        if self.state in (RigState.RUNNING, RigState.AWAITING_RESET):
            self._set_state(RigState.IDLE, "")
        if not live.created.done():
            live.created.cancel()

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
        self.events.publish("trial", self._trial_event(live))
        if record.status.terminal:
            self.last_trial = live.to_json()
        if not live.created.done():
            live.created.set_result(record.id)
            if live.kind == "manipulate" and record.targets:
                self.targets = _record_targets(record.targets)
                self._touch_view()

    def _trial_event(self, live: LiveTrial) -> dict[str, Any]:
        return live.to_json()

    def _on_step(self, live: LiveTrial, step: StepRecord) -> None:
        """A step of the live trial was recorded (called on the event loop)."""
        live.steps = step.index + 1
        if step.action_index is not None:
            live.excavations += 1
        seen = step.obstacles_after if step.action_index is not None else step.obstacles_before
        self.obstacles = [o.to_json() for o in seen]
        event = step_event(step)
        self.predictions = event["predicted"]
        targets = _step_targets(step.predictions)
        if targets:
            self.targets = targets
        self._touch_view()
        self.events.publish("step", event)

    def _touch_view(self) -> None:
        self._view_version += 1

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


def _preload_model(precision: str) -> dict[str, Any] | None:
    """Import the learned policies' code (torch) and decide their number format."""
    try:
        import grainctl.policy.predictor  # noqa: F401
        from grainctl.model.precision import inference_path
    except ImportError as err:
        logger.warning("learned policies unavailable: %s", err)
        return None
    path = inference_path(precision)
    logger.info("model: %s (%s)", path.name, path.reason)
    return path.to_json()


class _NoPolicy:
    """Stands in until the trial's policy is built (the runner takes one at once)."""

    name = "none"

    def reset(self, seed: int) -> None:
        pass

    def decide(self, inp: Any) -> Any:
        raise GrainctlError("no policy")


class _TrialFault(GrainctlError):
    """The trial's code ended the trial ``fault`` (a device fault) and returned."""


def _device_fault(err: BaseException | None) -> DeviceFault | None:
    """The device fault behind an error (the error itself or one of its causes)."""
    seen = 0
    while err is not None and seen < 10:
        if isinstance(err, DeviceFault):
            return err
        err = err.__cause__ or err.__context__
        seen += 1
    return None


def _trials_page(
    store: TrialStore, limit: int, offset: int, filters: TrialFilter | None = None
) -> bytes:
    trials = store.list_trials(offset=offset, limit=limit, filters=filters)
    dug = store.excavations([t.id for t in trials])
    doc: dict[str, Any] = {
        "trials": [{**trial_summary(t), "excavations": dug.get(t.id, 0)} for t in trials],
        "total": store.count_trials(filters=filters),
        "limit": limit,
        "offset": offset,
    }
    if filters is not None and not filters.empty:
        doc["filters"] = filters.to_json()
    return encode_json(doc)


def encode_json(doc: Any) -> bytes:
    """A response body: compact JSON, NaN refused."""
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()


def trial_summary(t: TrialRecord) -> dict[str, Any]:
    return {
        "id": t.id,
        "kind": t.kind,
        "method": t.method,
        "task": t.task,
        "status": str(t.status),
        "success": t.success,
        "reason": t.reason,
        "seed": t.seed,
        "targets": t.targets,
        "created_at": t.created_at,
        "started_at": t.started_at,
        "ended_at": t.ended_at,
        "n_steps": t.n_steps,
        "checkpoint": t.checkpoint,
        "checkpoint_sha256": t.checkpoint_sha256,
        "settings_sha256": t.settings_sha256,
        "config_sha256": t.config_sha256,
        "code_version": t.code_version,
    }


def _step_json(s: StepRecord) -> dict[str, Any]:
    d = s.to_json()
    d["action"] = d.pop("action_index")
    d["predicted"] = predicted_points(s.predictions, s.action_index)
    d["why"] = decision_reason(s.predictions)
    return d


def _request_json(request: Any) -> dict[str, Any]:
    with contextlib.suppress(TypeError):
        if dataclasses.is_dataclass(request) and not isinstance(request, type):
            return dict(jsonable(dataclasses.asdict(request)))
    return {}
