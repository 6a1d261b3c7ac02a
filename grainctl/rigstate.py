"""The daemon's states (see :mod:`grainctl.daemon`)."""

from __future__ import annotations

import enum


class RigState(enum.StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    AWAITING_RESET = "awaiting_reset"
    FAULT = "fault"
    ESTOPPED = "estopped"
