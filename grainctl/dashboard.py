"""What the daemon shows, cached: the depth and slope pictures of the latest frame with
the trial's points, the trial history's pages, a trial's video and plot, and the
camera's geometry.

Every open dashboard polls these, so each is computed once per version of what it
shows (a frame number and the points' version, the store's version) and requests that
come while it is computed share that computation. Renders, store reads and video
builds run in worker threads (the event loop feeds the legs' watchdog).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

from grainctl import presenters, views
from grainctl.errors import Conflict, NotFound, Unavailable
from grainctl.perception import Observation
from grainctl.perception.slope_view import SlopeLayout, points
from grainctl.rigstate import RigState
from grainctl.store import StepRecord, StoreError, TrialNotFound, TrialRecord, TrialStore
from grainctl.store.filters import TrialFilter
from grainctl.trial_media import Media, MediaError, build_media, plot_png

if TYPE_CHECKING:
    from drivers.realsense import DepthFrame
    from grainctl.daemon import Daemon

logger = logging.getLogger(__name__)

MEDIA_DIR = "media"  # per-trial videos, beside the store (a disposable cache)
_IDLE_OBSERVE_S = 1.0  # at most one idle observation (for the views) this often
_TRIALS_PAGES_KEPT = 8  # trial-history pages (limit, offset, filters) kept encoded
_PageKey = tuple[int, int, TrialFilter | None]


class Dashboard:
    """The daemon's views. The points drawn (``obstacles``, ``targets``,
    ``predictions``: slope cm ``{id, x_cm, y_cm}``) are the trial under way's, set by
    the daemon through :meth:`show`; while no trial runs, the obstacles are those of an
    idle observation of the frame shown."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.obstacles: list[dict[str, Any]] = []
        self.targets: list[dict[str, Any]] = []
        self.predictions: list[dict[str, Any]] = []
        self._version = 0  # of the points: a picture is rendered again when it changes
        self._geometry: dict[str, Any] | None = None  # once calibrated
        # view name -> ((frame number, points' version), its rendering)
        self._views: dict[str, tuple[tuple[int, int], asyncio.Future[bytes]]] = {}
        self._media: dict[int, asyncio.Future[Media]] = {}  # videos being built, by trial
        # (limit, offset, filters) -> (store version, the page's JSON)
        self._trials_pages: dict[_PageKey, tuple[int, asyncio.Future[bytes]]] = {}
        self._idle_obs: Observation | None = None
        self._idle_observed_at = -math.inf

    # --- the points drawn -------------------------------------------------------------

    def show(
        self,
        *,
        obstacles: list[dict[str, Any]] | None = None,
        targets: list[dict[str, Any]] | None = None,
        predictions: list[dict[str, Any]] | None = None,
    ) -> None:
        """Draw these points from now on (each left as it is when None)."""
        if obstacles is not None:
            self.obstacles = obstacles
        if targets is not None:
            self.targets = targets
        if predictions is not None:
            self.predictions = predictions
        self._version += 1

    def trial_ended(self) -> None:
        """The next trial's targets are placed on a clean view (the ended trial's stay in
        its record); the obstacles are observed afresh."""
        self.show(targets=[], predictions=[])
        self._idle_obs = None
        self._idle_observed_at = -math.inf

    async def close(self) -> None:
        """Wait for the renders, reads and video builds under way."""
        await asyncio.gather(*(fut for _, fut in self._views.values()), return_exceptions=True)
        await asyncio.gather(*self._media.values(), return_exceptions=True)
        await asyncio.gather(*(f for _, f in self._trials_pages.values()), return_exceptions=True)

    # --- the trial history ------------------------------------------------------------

    async def trials_page(
        self, limit: int = 50, offset: int = 0, filters: TrialFilter | None = None
    ) -> bytes:
        """Trials newest first, ``{trials: [...], total, limit, offset}`` as JSON (with
        ``filters``: those it selects, ``total`` counting them). A page is read and
        encoded once per version of the store, and requests that come while it is being
        read share that read."""
        store = self._store()
        version = store.version  # read before the page, so a later write re-reads it
        key = (limit, offset, filters if filters is not None and not filters.empty else None)
        slot = self._trials_pages.get(key)
        if slot is None or slot[0] != version:
            fut = asyncio.ensure_future(
                asyncio.to_thread(presenters.trials_page, store, limit, offset, key[2])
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
        out = presenters.trial_summary(trial)
        out["config"] = trial.config
        out["excavations"] = sum(s.action_index is not None for s in steps)
        out["steps"] = [presenters.step_json(s) for s in steps]
        live = self.daemon.trial
        out["live"] = live is not None and live.id == trial_id
        return out

    def _store(self) -> TrialStore:
        store = self.daemon.store
        if store is None:
            raise Unavailable("the trial store is not open")
        return store

    # --- the pictures of the latest frame ---------------------------------------------

    def _latest_frame(self) -> DepthFrame:
        rig = self.daemon.rig
        frame = rig.camera.latest() if rig is not None and rig.camera is not None else None
        if frame is None:
            raise Unavailable("no camera frame yet")
        return frame

    async def _view_png(self, name: str, render: Callable[[DepthFrame], Awaitable[bytes]]) -> bytes:
        """View ``name`` of the latest frame, rendered once per frame and points'
        version; concurrent requests share one rendering."""
        frame = self._latest_frame()
        key = (int(frame.frame_number), self._version)
        cached = self._views.get(name)
        if cached is not None and cached[0] == key:
            return await asyncio.shield(cached[1])
        fut = asyncio.ensure_future(render(frame))
        self._views[name] = (key, fut)
        return await asyncio.shield(fut)

    async def _observe_if_idle(self, frame: DepthFrame) -> None:
        """The obstacles the views draw while no trial runs: ``frame`` observed when the
        rig is idle and calibrated, at most every ``_IDLE_OBSERVE_S``."""
        daemon = self.daemon
        calib = daemon.calibration
        if not (
            daemon.trial is None
            and calib is not None
            and daemon.state is RigState.IDLE
            and time.monotonic() - self._idle_observed_at >= _IDLE_OBSERVE_S
        ):
            return
        self._idle_observed_at = time.monotonic()
        gantry = daemon.rig.gantry if daemon.rig is not None else None
        gantry_mm = tuple(gantry.position_mm) if gantry is not None else None
        obs = await asyncio.to_thread(views.observe_idle, frame, calib, self._idle_obs, gantry_mm)
        if obs is not None and daemon.trial is None:
            self._idle_obs = obs
            self.obstacles = [
                {"id": o.id, "x_cm": round(o.u_cm, 2), "y_cm": round(o.v_cm, 2)}
                for o in obs.obstacles
                if o.missed == 0
            ]

    async def depth_png(self) -> bytes:
        """The latest frame as a PNG with obstacles, targets and predictions drawn
        (:class:`Unavailable` before the first frame)."""
        return await self._view_png("depth", self._render_depth)

    async def _render_depth(self, frame: DepthFrame) -> bytes:
        await self._observe_if_idle(frame)
        view = views.DepthView(
            frame=frame,
            calib=self.daemon.calibration,
            obstacles=tuple(self.obstacles),
            targets=tuple(self.targets),
            predictions=tuple(self.predictions),
        )
        return await asyncio.to_thread(views.render_depth_view, view)

    async def slope_png(self) -> bytes:
        """The slope view of the latest frame as a PNG, with the trial under way's
        obstacles, targets, predictions and trajectories (:class:`Unavailable` before the
        first frame)."""
        return await self._view_png("slope", self._render_slope)

    async def _render_slope(self, frame: DepthFrame) -> bytes:
        await self._observe_if_idle(frame)
        calib, live, store = self.daemon.calibration, self.daemon.trial, self.daemon.store
        live_id = live.id if live is not None else None
        layout = self.slope_layout()
        overlays = {
            "obstacles": points(self.obstacles),
            "targets": points(self.targets),
            "predictions": points(self.predictions),
        }

        def render() -> bytes:
            steps: list[StepRecord] = []
            if live_id is not None and store is not None:
                with contextlib.suppress(StoreError):
                    steps = store.steps(live_id)
            return views.render_slope(frame, calib, layout, overlays, steps)

        return await asyncio.to_thread(render)

    # --- a trial's video and plot -----------------------------------------------------

    async def trial_media(self, trial_id: int) -> tuple[Media, bytes]:
        """The trial's slope-view video (MP4, or GIF without a codec), built from its
        stored frames and cached in ``<data dir>/media``; :class:`NotFound` for no such
        trial or one without steps."""
        store = self._store()
        fut = self._media.get(trial_id)
        if fut is None:
            calib, layout = self.daemon.calibration, self.slope_layout()
            cache = self.daemon.data_dir / MEDIA_DIR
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
        calib, layout = self.daemon.calibration, self.slope_layout()
        try:
            return await asyncio.to_thread(plot_png, store, trial_id, calib, layout)
        except TrialNotFound:
            raise NotFound(f"trial {trial_id} not found") from None
        except MediaError as err:
            raise NotFound(str(err)) from None

    # --- geometry -----------------------------------------------------------------------

    def camera_geometry(self) -> dict[str, Any]:
        """:func:`grainctl.views.camera_geometry` of the daemon's calibration (computed
        once, when calibrated)."""
        if self._geometry is not None:
            return self._geometry
        calib = self.daemon.calibration
        out = views.camera_geometry(self.daemon.settings, calib)
        if calib is not None:
            self._geometry = out
        return out

    def slope_layout(self) -> SlopeLayout:
        """The tank, the workspace and the dig locations of the slope view."""
        daemon = self.daemon
        return views.slope_layout(daemon.settings, daemon.calibration, self.camera_geometry())
