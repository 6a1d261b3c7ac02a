"""Perception: depth frames -> slope height map, tracked obstacles, model representations.

- :func:`calibrate` fits the slope plane in one frame of the empty slope and returns a
  :class:`Calibration` (pixel <-> slope cm <-> gantry mm <-> model image, JSON);
  :func:`calibrate_command` also writes ``calibration.json`` and ``calibration.png``.
- :func:`observe` turns one frame into an :class:`Observation`: the rectified height
  map, obstacles with identities (:class:`Tracker`), ``x_t`` and ``Δx_t``.
"""

from grainctl.perception.calibration import Calibration, calibrate, calibrate_command, draw_grid
from grainctl.perception.config import PerceptionConfig
from grainctl.perception.errors import PerceptionError
from grainctl.perception.observe import Detection, Observation, ObstacleObs, detect, observe
from grainctl.perception.tracking import Track, Tracker, assign

__all__ = [
    "Calibration",
    "Detection",
    "Observation",
    "ObstacleObs",
    "PerceptionConfig",
    "PerceptionError",
    "Track",
    "Tracker",
    "assign",
    "calibrate",
    "calibrate_command",
    "detect",
    "draw_grid",
    "observe",
]
