"""The durable trial store (SQLite WAL + 16-bit PNG depth frames) and its release export."""

from grainctl.store.db import TrialStore
from grainctl.store.errors import (
    IllegalTransition,
    StoreError,
    StoreFull,
    StoreLocked,
    StoreReadOnly,
    TrialNotFound,
)
from grainctl.store.export import (
    ExportConfig,
    ExportReport,
    export_release,
    release_centre_from_pixel,
)
from grainctl.store.frames import FileOps
from grainctl.store.integrity import IntegrityReport
from grainctl.store.records import (
    TERMINAL,
    TRANSITIONS,
    ObstaclePos,
    StepRecord,
    TrialKind,
    TrialRecord,
    TrialStatus,
)
from grainctl.store.schema import SCHEMA_VERSION

__all__ = [
    "SCHEMA_VERSION",
    "TERMINAL",
    "TRANSITIONS",
    "ExportConfig",
    "ExportReport",
    "FileOps",
    "IllegalTransition",
    "IntegrityReport",
    "ObstaclePos",
    "StepRecord",
    "StoreError",
    "StoreFull",
    "StoreLocked",
    "StoreReadOnly",
    "TrialKind",
    "TrialNotFound",
    "TrialRecord",
    "TrialStatus",
    "TrialStore",
    "export_release",
    "release_centre_from_pixel",
]
