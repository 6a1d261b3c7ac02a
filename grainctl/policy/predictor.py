"""The learned dynamics model behind the grain, vector and grain-plus policies.

:class:`ModelPredictor` answers, for one observation, the next centre of every tracked
obstacle for every candidate excavation, in slope cm, with one batched model call:

1. Observations (Alg. 2): one ``(6, S, S)`` input per obstacle, ``Δx_t`` and ``x_t`` with
   every other obstacle masked (:func:`grainctl.model.inference.decision_inputs`), at the
   obstacles' ``model_xy`` with the largest ``radius_model_px`` among them.
2. Actions: a grid candidate (``index`` a grid location and ``at_cm`` on it) gets the
   checkpoint's own action image of that index when the calibration projects the
   location within ``grid_tolerance_px`` of the checkpoint's grid, else an image built at
   the projected point; any other candidate (a quadruped's leg, ``index`` its node id)
   gets :func:`grainctl.representations.action_image` centred where it digs (the slope
   point ``at_cm`` projected into the model image). Vector-action models get the same
   centres as ``(x, y)`` model pixels. Both are built once per candidate set and reused.
3. Positions: the model's own frame is the checkpoint's preprocessing, ``cm = unit *
   cm_per_unit`` with a unit a pixel of the ``view_size`` view of the crop divided by
   ``view_size``; for frames of our rig that is :meth:`Calibration.release_map`, the
   depth pixel of the point ``label_height_cm`` above the slope (``position_frame =
   "release"``, what our exported data are labelled with). ``"image"`` instead goes
   through the model image with the checkpoint's ``label_to_view`` (the relation the
   release's colour-camera labels have to its depth view). Both are affine in the
   depth pixel, so the way back is exact: the affine inverse, then the ray through that
   pixel meets the plane ``label_height_cm`` above the slope
   (:meth:`Calibration.pixel_to_slope`).
4. :func:`grainctl.model.inference.decide` once, the model prepared with
   :func:`~grainctl.model.inference.prepare_for_inference` in the format
   :func:`~grainctl.model.precision.inference_path` chose (bf16 only where native).
"""

from __future__ import annotations

import logging
import math
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from grainctl.model import inference
from grainctl.model.checkpoint import Checkpoint, CheckpointError, load_model
from grainctl.model.common import level_weights
from grainctl.model.precision import InferencePath, inference_path
from grainctl.perception import Calibration, Observation
from grainctl.policy.base import XY, Candidate
from grainctl.policy.errors import PolicyError
from grainctl.representations import action_image

logger = logging.getLogger(__name__)

POSITION_FRAMES = ("release", "image")
_GRID_MATCH_CM = 0.5  # a candidate this close to its index's grid location is that location
_CACHE_SIZE = 8  # candidate sets whose action tensors are kept
_DEFAULT_RADIUS_CM = 2.5  # the standard hemisphere, for an obstacle perception lacks


class ModelPredictor:
    """A dynamics checkpoint as a :class:`grainctl.policy.base.Predictor`.

    ``checkpoint``: path of a grainctl dynamics checkpoint; ``calibration``: the camera's
    (it places the slope in the model image). Raises :class:`CheckpointError` for a
    missing or unusable checkpoint and :class:`PolicyError` when the calibration's
    representations differ from those the model was trained on. ``precision``: ``auto``
    (bf16 where native, else fp32), ``bf16`` or ``fp32`` (:func:`inference_path`).
    """

    def __init__(
        self,
        checkpoint: Path | str,
        calibration: Calibration,
        *,
        name: str | None = None,
        position_frame: str = "release",
        precision: str = "auto",
        grid_tolerance_px: float = 3.0,
        threads: int | None = None,
    ) -> None:
        if threads is not None and threads < 1:
            raise ValueError("threads must be >= 1")
        if position_frame not in POSITION_FRAMES:
            raise ValueError(f"position_frame must be one of {POSITION_FRAMES}")
        if not grid_tolerance_px >= 0:
            raise ValueError("grid_tolerance_px must be >= 0")
        try:
            model, ckpt = load_model(checkpoint)
        except CheckpointError as err:
            raise CheckpointError(
                f"{err}; give the path of a checkpoint written by `grainctl-model train` "
                "(the shipped one is grainctl/models/grain-release-small.pt)"
            ) from None
        self.checkpoint: Checkpoint = ckpt
        self.calibration = calibration
        self.name = name or (ckpt.preset or Path(checkpoint).stem)
        self.action_input: str = ckpt.config.action_input
        self.position_frame = position_frame
        self._check_representations(ckpt, calibration)
        self.inference: InferencePath = inference_path(precision)
        self._model = inference.prepare_for_inference(model, self.inference.dtype)
        # the quantile levels it predicts ((0.5,): the median only)
        self.levels: tuple[float, ...] = inference.levels_of(self._model)
        self.members = len(getattr(self._model, "members", ())) or 1
        pre = ckpt.preprocessing
        self._size = pre.image_size
        self._side = pre.action_side
        self._height_cm = calibration.config.label_height_cm
        self._scale, self._offset = self._frame_affine(ckpt, calibration, position_frame)
        self._grid_cm = calibration.grid_slope_cm()  # (n, 2)
        self._grid_px = self._grid_images(ckpt, calibration, grid_tolerance_px)
        self._cache: OrderedDict[tuple[Candidate, ...], tuple[torch.Tensor, torch.Tensor]] = (
            OrderedDict()
        )
        # torch's intra-op threads in the thread that predicts (None: torch's own count);
        # torch keeps the count per thread, so it is set where the model runs
        self.threads = threads
        self.calls = 0  # model calls made (one per predict)
        self.last_timing_ms: dict[str, float] = {}
        logger.info(
            "predictor %s: %s model from %s (%s actions, positions in the %s frame), %s (%s)",
            self.name,
            ckpt.config.arch,
            ckpt.path,
            self.action_input,
            position_frame,
            self.inference.name,
            self.inference.reason,
        )

    # --- construction ------------------------------------------------------------------

    @staticmethod
    def _check_representations(ckpt: Checkpoint, calib: Calibration) -> None:
        pre, cfg = ckpt.preprocessing, calib.config
        mismatch = [
            f"{what} {mine!r} (checkpoint {theirs!r})"
            for what, mine, theirs in (
                ("crop", tuple(cfg.crop), tuple(pre.crop)),
                ("model_size", cfg.model_size, pre.image_size),
                ("near_mm", cfg.near_mm, pre.near_mm),
                ("far_mm", cfg.far_mm, pre.far_mm),
            )
            if mine != theirs
        ]
        if mismatch:
            raise PolicyError(
                f"{ckpt.path}: the perception settings make other images than the model was "
                f"trained on: {', '.join(mismatch)}; set perception to the checkpoint's values "
                "or use a checkpoint trained with these"
            )

    @staticmethod
    def _frame_affine(
        ckpt: Checkpoint, calib: Calibration, frame: str
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis ``(scale, offset)``: model-frame cm = depth px * scale + offset."""
        pre = ckpt.preprocessing
        x0, y0, x1, y1 = calib.config.crop
        span = np.array([x1 - x0, y1 - y0], dtype=np.float64)
        start = np.array([x0, y0], dtype=np.float64)
        if frame == "release":
            scale = pre.cm_per_unit / span
            return scale, -start * scale
        sx, ox, sy, oy = pre.label_to_view
        s = np.array([sx, sy], dtype=np.float64)
        o = np.array([ox, oy], dtype=np.float64)
        px_scale = pre.image_size / span  # depth px -> model px (pixel centres aligned)
        scale = px_scale / s
        offset = ((0.5 - start) * px_scale - 0.5 - o) / s
        return scale, offset

    def _grid_images(self, ckpt: Checkpoint, calib: Calibration, tol_px: float) -> np.ndarray:
        """``(n, 2)`` model px where each grid location's action image is centred: the
        checkpoint's grid where the calibration agrees with it, else the projection."""
        grid = ckpt.preprocessing.grid
        projected = calib.grid_model_px()  # (n, 2)
        out = projected.copy()
        n = min(grid.n_actions, len(projected))
        ckpt_px = grid.centers().astype(np.float64)[:n]
        dist = np.hypot(*(projected[:n] - ckpt_px).T)
        agree = dist <= tol_px
        out[:n][agree] = ckpt_px[agree]
        if not agree.all() or grid.n_actions != len(projected):
            logger.warning(
                "the calibration's grid differs from the checkpoint's (up to %.1f px, %d "
                "and %d locations): action images are built at the projected locations",
                float(dist.max(initial=0.0)),
                len(projected),
                grid.n_actions,
            )
        return out

    # --- frames ------------------------------------------------------------------------

    def to_model_frame(self, uv_cm: np.ndarray) -> np.ndarray:
        """``(..., 2)`` slope cm -> ``(..., 2)`` the model's position frame (cm)."""
        uv = np.asarray(uv_cm, dtype=np.float64)
        px, py = self.calibration.slope_to_pixel(uv[..., 0], uv[..., 1], self._height_cm)
        return np.stack([px, py], -1) * self._scale + self._offset

    def from_model_frame(self, m: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_model_frame`: ``(..., 2)`` model frame -> slope cm."""
        px = (np.asarray(m, dtype=np.float64) - self._offset) / self._scale
        u, v = self.calibration.pixel_to_slope(px[..., 0], px[..., 1], self._height_cm)
        return np.stack([u, v], -1)

    # --- actions -----------------------------------------------------------------------

    def action_center_px(self, cand: Candidate) -> tuple[float, float]:
        """Model-image ``(x, y)`` px where the action image of ``cand`` is centred."""
        i = cand.index
        if (
            0 <= i < len(self._grid_cm)
            and math.dist(cand.at_cm, self._grid_cm[i]) <= _GRID_MATCH_CM
        ):
            x, y = self._grid_px[i]
        else:
            x, y = self.calibration.slope_to_model(cand.at_cm[0], cand.at_cm[1], 0.0)
        return float(x), float(y)

    def action_tensors(
        self, candidates: tuple[Candidate, ...]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(A, S, S)`` uint8 action images and ``(A, 2)`` float32 centres (model px)."""
        hit = self._cache.get(candidates)
        if hit is not None:
            self._cache.move_to_end(candidates)
            return hit
        centres = [self.action_center_px(c) for c in candidates]
        imgs = np.stack([action_image(c, self._side, self._size) for c in centres])
        out = (torch.from_numpy(imgs), torch.tensor(centres, dtype=torch.float32))
        self._cache[candidates] = out
        while len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return out

    # --- prediction --------------------------------------------------------------------

    def predict(
        self, obs: Observation, positions: dict[int, XY], candidates: tuple[Candidate, ...]
    ) -> dict[int, np.ndarray]:
        """``{id: (A, 2) slope cm}``: every obstacle of ``positions`` after each candidate
        (the median; an ensemble's mean of its members', taken in the model's frame)."""
        out = self._predict(obs, positions, candidates, True)
        return {i: p[:, 0, 0] for i, p in out.items()}

    def predict_samples(
        self, obs: Observation, positions: dict[int, XY], candidates: tuple[Candidate, ...]
    ) -> dict[int, np.ndarray]:
        """``{id: (A, N, 2) slope cm}``: N joint outcomes of every obstacle per candidate,
        as likely as :meth:`sample_weights` says. Each ensemble member contributes its
        quantile levels (the median alone for a point model): sample ``j`` of a member
        takes level ``j`` downhill for every obstacle (one dig's avalanche carries all of
        them farther or less far) and, across the slope (sideways drift does not follow
        it), level ``(3 k + 1) mod n`` of the ``n`` levels within 0.1-0.9, or the median
        for a level beyond them (0.97, 0.995: a long run-out, not a wide one)."""
        out = self._predict(obs, positions, candidates, False)  # {id: (A, S, L, 2)}
        core = [j for j, t in enumerate(self.levels) if 0.1 <= t <= 0.9]
        n = len(core)
        pick = {c: core[(3 * k + 1) % n] if n > 2 else c for k, c in enumerate(core)}
        median = self.levels.index(0.5)
        across = [pick.get(j, median) for j in range(len(self.levels))]
        samples = {}
        for i, p in out.items():
            v = p[:, :, :, 1]  # (A, S, L)
            u = p[:, :, across, 0]
            samples[i] = np.stack([u, v], -1).reshape(p.shape[0], -1, 2)  # (A, S * L, 2)
        return samples

    def sample_weights(self) -> np.ndarray:
        """``(N,)`` the probability of each of :meth:`predict_samples`' outcomes (summing
        to 1): members alike, each level by its cell of the probability axis."""
        w = np.tile(level_weights(self.levels), self.members)
        return w / w.sum()

    def _predict(
        self,
        obs: Observation,
        positions: dict[int, XY],
        candidates: tuple[Candidate, ...],
        median: bool,
    ) -> dict[int, np.ndarray]:
        """``{id: (A, S, L, 2) slope cm}``: members by quantile levels; with ``median``
        the members' mean at the median ``(A, 1, 1, 2)``."""
        if not positions or not candidates:
            return {i: np.zeros((len(candidates), 1, 1, 2)) for i in positions}
        t0 = time.perf_counter()
        if obs.x_t.shape[:2] != (self._size, self._size):
            raise PolicyError(
                f"observation images are {obs.x_t.shape[1]}x{obs.x_t.shape[0]}, the model "
                f"takes {self._size}x{self._size}"
            )
        ids = list(positions)
        # every tracked obstacle is masked, also those not asked for
        extra = [o for o in obs.obstacles if o.id not in positions]
        centres: list[tuple[float, float]] = []
        radii: list[float] = []
        for ident in ids:
            o = obs.obstacle(ident)
            if o is not None:
                centres.append(o.model_xy)
                radii.append(o.radius_model_px)
            else:
                u, v = positions[ident]
                mx, my = self.calibration.slope_to_model(u, v, self._height_cm)
                centres.append((float(mx), float(my)))
                sx, sy = self.calibration.model_scale_px_per_cm()
                radii.append(_DEFAULT_RADIUS_CM * 0.5 * (abs(sx) + abs(sy)))
        centres += [o.model_xy for o in extra]
        radii += [o.radius_model_px for o in extra]
        x = inference.decision_inputs(obs.x_t, obs.dx_t, centres, max(radii))[: len(ids)]
        s_cm = np.array([positions[i] for i in ids], dtype=np.float64)  # (K, 2)
        pos = torch.from_numpy(self.to_model_frame(s_cm).astype(np.float32))  # (K, 2)
        act, axy = self.action_tensors(candidates)
        if self.threads is not None and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        t1 = time.perf_counter()
        out = inference.decide_levels(self._model, torch.from_numpy(x), pos, act, axy)
        if median:  # (S, K, A, L, 2) -> (1, K, A, 1, 2)
            m = self.levels.index(0.5)
            out = out[:, :, :, m : m + 1].mean(0, keepdim=True)
        self.calls += 1
        t2 = time.perf_counter()
        # (S, K, A, L, 2) model frame -> (K, A, S, L, 2) slope cm
        pred = self.from_model_frame(out.permute(1, 2, 0, 3, 4).numpy().astype(np.float64))
        t3 = time.perf_counter()
        self.last_timing_ms = {
            "inputs_ms": (t1 - t0) * 1e3,
            "model_ms": (t2 - t1) * 1e3,
            "frames_ms": (t3 - t2) * 1e3,
            "total_ms": (t3 - t0) * 1e3,
        }
        return {ident: pred[k] for k, ident in enumerate(ids)}
