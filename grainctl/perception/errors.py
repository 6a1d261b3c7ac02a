"""The perception package's one exception."""

from __future__ import annotations

from grainctl.errors import GrainctlError


class PerceptionError(GrainctlError):
    """A depth frame or calibration that perception cannot use; says what and why."""
