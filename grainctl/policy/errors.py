"""The policy package's one exception."""

from __future__ import annotations

from grainctl.errors import GrainctlError


class PolicyError(GrainctlError):
    """A policy or predictor that cannot decide with what it was given; says what and why."""
