"""The learned policies' dynamics models as the daemon runs them: the checkpoint each
method takes, its predictor (loaded off the event loop on first use, shared by the
methods of one checkpoint) and the number format the models run in.

torch is imported only here and in what this loads, inside functions: importing it on
the event loop (a first trial's model, say) would stall the legs' watchdog feed.
"""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from grainctl.config import Settings
from grainctl.errors import Conflict, GrainctlError
from grainctl.perception import Calibration
from grainctl.policy import METHOD_MODEL, make_policy
from grainctl.policy.base import Policy
from grainctl.policy.methods import SHIPPED_FOR
from grainctl.requests import InvalidRequest
from grainctl.resources import SHIPPED_MODELS

if TYPE_CHECKING:
    from grainctl.policy.predictor import ModelPredictor

logger = logging.getLogger(__name__)

# the dynamics models of the learned policies, per backend and model kind, as files
# (what each is: grainctl.policy.methods.SHIPPED_FOR)
DEFAULT_CHECKPOINTS: dict[str, dict[str, Path]] = {
    rig: {kind: SHIPPED_MODELS[name] for kind, name in kinds.items()}
    for rig, kinds in SHIPPED_FOR.items()
}


def _load_predictor(
    checkpoint: Path | str, calib: Calibration, threads: int, precision: str
) -> ModelPredictor:
    """The model predictor, imported and loaded (in a worker thread)."""
    from grainctl.policy.predictor import ModelPredictor

    return ModelPredictor(checkpoint, calib, threads=threads, precision=precision)


def _preload(precision: str) -> dict[str, Any] | None:
    """Import the learned policies' code (torch) and decide their number format
    (``InferencePath.to_json()``); None without torch."""
    try:
        import grainctl.policy.predictor  # noqa: F401
        from grainctl.model.precision import inference_path
    except ImportError as err:
        logger.warning("learned policies unavailable: %s", err)
        return None
    path = inference_path(precision)
    logger.info("model: %s (%s)", path.name, path.reason)
    return path.to_json()


class Predictors:
    """The models of one rig's learned policies. ``checkpoint`` and
    ``vector_checkpoint`` are the image-action and vector-action models (default: the
    shipped ones for the backend, :data:`DEFAULT_CHECKPOINTS`); grain-plan takes the
    shipped planner's model, or ``checkpoint`` when one is given."""

    def __init__(
        self,
        settings: Settings,
        *,
        checkpoint: Path | str | None = None,
        vector_checkpoint: Path | str | None = None,
    ) -> None:
        self.settings = settings
        shipped = DEFAULT_CHECKPOINTS["sim" if settings.rig.simulated else "hardware"]
        self.checkpoint = checkpoint if checkpoint is not None else shipped["image"]
        self.vector_checkpoint = (
            vector_checkpoint if vector_checkpoint is not None else shipped["vector"]
        )
        # grain-plan's model: the shipped one, or the image checkpoint given instead
        self.plan_checkpoint = shipped["plan"] if checkpoint is None else self.checkpoint
        self._loaded: dict[Path | str, ModelPredictor] = {}  # by checkpoint
        # the models' number format (InferencePath.to_json()), once torch is imported
        self.inference: dict[str, Any] | None = None

    def checkpoint_of(self, method: str | None) -> Path | str | None:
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

    async def preload(self) -> None:
        """Import the models' libraries (torch) now, off the event loop: imported during
        a trial, they would take the CPU from the drivers' keep-alive traffic."""
        self.inference = await asyncio.to_thread(_preload, self.settings.rig.model_dtype)

    async def policy(self, method: str, calib: Calibration) -> Policy:
        """The policy of ``method``; a learned one gets the predictor of its model's
        checkpoint (:class:`Conflict` for a missing or corrupt one)."""
        predictor = None
        checkpoint = self.checkpoint_of(method)
        if checkpoint is not None:
            predictor = self._loaded.get(checkpoint)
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
                self._loaded[checkpoint] = predictor = loaded
                self.inference = loaded.inference.to_json()
        try:
            return make_policy(method, predictor)
        except ValueError as err:
            raise InvalidRequest("method", str(err)) from None
