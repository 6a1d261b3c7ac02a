"""The trial history as files: CSV and JSON (one row per trial, with what ran it) and
a zip of the release's folder format for a selection of trials.

CSV columns are :data:`CSV_FIELDS`: times are ISO 8601 UTC, ``success`` is ``true``,
``false`` or empty (not completed), ``final_error_cm`` the mean distance of the final
step's obstacles to their last targets (manipulate trials whose final step saw them;
empty otherwise), digests are SHA-256 hex (empty: not recorded). Rows are by trial id.

Everything here reads the store (and renders images, for the release) and is called in
a worker thread.
"""

from __future__ import annotations

import asyncio
import csv
import io
import json
import logging
import math
import shutil
import tempfile
import weakref
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from grainctl.daemon import Daemon
from grainctl.errors import Conflict, NotFound, Unavailable
from grainctl.presenters import trial_summary
from grainctl.store import (
    ExportConfig,
    StepRecord,
    TrialNotFound,
    TrialRecord,
    TrialStore,
    export_release,
)
from grainctl.store.export import CentreMap
from grainctl.store.filters import FilterError, TrialFilter
from grainctl.trials.calibrate import legs_pixel_mask

logger = logging.getLogger(__name__)

CSV_FIELDS = (
    "id",
    "created_at",
    "started_at",
    "ended_at",
    "kind",
    "task",
    "method",
    "seed",
    "status",
    "success",
    "steps",
    "excavations",
    "final_error_cm",
    "reason",
    "checkpoint",
    "checkpoint_sha256",
    "settings_sha256",
    "config_sha256",
    "code_version",
)
FORMATS = ("csv", "json", "release")
MAX_RELEASE_TRIALS = 100  # trials in one release zip (their images are rendered)
_BATCH = 500  # trial ids per query (SQLite's bound parameters)
_ALL = 2**62  # "no limit" for list_trials
TRIALS_CSV = "trials.csv"  # in the release zip: the selected trials' rows
REPORT_JSON = "export.json"  # in the release zip: what was exported and skipped


def iso(t: float | None) -> str | None:
    """Unix seconds -> ISO 8601 UTC with milliseconds (``...Z``)."""
    if t is None:
        return None
    text = datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds")
    return text.replace("+00:00", "Z")


def final_error_cm(trial: TrialRecord, last: StepRecord | None) -> float | None:
    """Mean distance (cm) of the final step's perceived obstacles to their last targets
    (a manipulate trial's final observation lists its tracked ``obstacle_ids``); None
    when not recorded."""
    if last is None or trial.kind != "manipulate" or not isinstance(trial.targets, list):
        return None
    rec = last.decision
    ids = rec.obstacle_ids if rec is not None else None
    if not ids:
        return None
    seen = {o.id: (o.x_cm, o.y_cm) for o in last.obstacles_before}
    dists = []
    for ident, ts in zip(ids, trial.targets, strict=False):
        p = seen.get(ident)
        try:
            goal = (float(ts[-1][0]), float(ts[-1][1]))  # ts: [[x, y], ...] cm
        except (TypeError, ValueError, IndexError):
            return None
        if p is None:
            return None
        dists.append(math.dist(p, goal))
    return round(sum(dists) / len(dists), 4) if dists else None


def _batches(ids: Sequence[int]) -> Iterator[Sequence[int]]:
    for i in range(0, len(ids), _BATCH):
        yield ids[i : i + _BATCH]


def trial_rows(store: TrialStore, filters: TrialFilter | None = None) -> list[dict[str, Any]]:
    """The trials ``filters`` select, by id: the API's summary of each with
    ``excavations`` and ``final_error_cm``."""
    trials = sorted(store.list_trials(limit=_ALL, filters=filters), key=lambda t: t.id)
    ids = [t.id for t in trials]
    dug: dict[int, int] = {}
    last: dict[int, StepRecord] = {}
    for batch in _batches(ids):
        dug.update(store.excavations(batch))
        last.update(store.last_steps(batch))
    return [
        {
            **trial_summary(t),
            "excavations": dug.get(t.id, 0),
            "final_error_cm": final_error_cm(t, last.get(t.id)),
        }
        for t in trials
    ]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def to_csv(rows: Sequence[dict[str, Any]]) -> bytes:
    """One CSV row per trial (:data:`CSV_FIELDS`), UTF-8, a header first."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\r\n")
    writer.writerow(CSV_FIELDS)
    for r in rows:
        cells = {
            **r,
            "created_at": iso(r["created_at"]),
            "started_at": iso(r["started_at"]),
            "ended_at": iso(r["ended_at"]),
            "steps": r["n_steps"],
        }
        writer.writerow([_cell(cells.get(f)) for f in CSV_FIELDS])
    return buf.getvalue().encode("utf-8")


def to_json(rows: Sequence[dict[str, Any]], filters: TrialFilter | None = None) -> bytes:
    """``{trials: [...], total, filters}``, compact JSON."""
    doc = {
        "trials": list(rows),
        "total": len(rows),
        "filters": (filters or TrialFilter()).to_json(),
    }
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()


@dataclass(frozen=True)
class ReleaseOptions:
    """How the release images are made: the export's config, the slope -> release
    centre map (None: the release's convention) and the pixels to blank (quadruped)."""

    config: ExportConfig
    to_release: CentreMap | None = None
    blank: np.ndarray | None = None


def release_zip(
    store: TrialStore, filters: TrialFilter, options: ReleaseOptions, folder: Path
) -> Path:
    """Export the trials ``filters`` select (at most :data:`MAX_RELEASE_TRIALS`, by id)
    in the release format to ``folder`` (a new temporary folder the caller removes) and
    zip it, with :data:`TRIALS_CSV` and :data:`REPORT_JSON` beside; the zip's path."""
    for trial_id in filters.ids:
        store.get_trial(trial_id)  # TrialNotFound for one that does not exist
    rows = trial_rows(store, filters)
    if len(rows) > MAX_RELEASE_TRIALS:
        raise FilterError(
            "ids",
            f"a release export takes at most {MAX_RELEASE_TRIALS} trials; {len(rows)} "
            "match: give ids or narrower filters",
        )
    tree = folder / "release"
    report = export_release(
        store,
        tree,
        [r["id"] for r in rows],
        config=options.config,
        to_release=options.to_release,
        blank=options.blank,
    )
    (tree / TRIALS_CSV).write_bytes(to_csv(rows))
    doc = {
        "trials": list(report.trials),
        "rows": report.n_rows,
        "skipped": list(report.skipped),
        "warnings": list(report.warnings),
        "filters": filters.to_json(),
    }
    (tree / REPORT_JSON).write_text(json.dumps(doc, indent=2))
    out = folder / "release.zip"
    # PNGs are compressed already: stored as they are
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as zf:
        for path in sorted(p for p in tree.rglob("*") if p.is_file()):
            compress = zipfile.ZIP_STORED if path.suffix == ".png" else zipfile.ZIP_DEFLATED
            zf.write(path, path.relative_to(tree).as_posix(), compress_type=compress)
    return out


def temp_folder() -> Path:
    return Path(tempfile.mkdtemp(prefix="grainctl-export-"))


def remove_folder(folder: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)


# --- the daemon's exports ------------------------------------------------------------

_exporting: weakref.WeakSet[Daemon] = weakref.WeakSet()  # a release export under way


@dataclass(frozen=True)
class Export:
    """An export to answer: ``body`` (CSV, JSON) or ``file``, open for reading, of
    ``size`` bytes (the release zip, whose folder is already removed: the file goes
    when it is closed, however the answer ends)."""

    media_type: str
    filename: str
    body: bytes | None = None
    file: BinaryIO | None = None
    size: int = 0


def release_options(daemon: Daemon, every_obstacle: bool) -> ReleaseOptions:
    """The release images as ``grainctl collect --export`` makes them on this rig: the
    calibration's depth range, crop and centre map (without one, the release's
    convention); the quadruped's legs blanked."""
    calib = daemon.calibration
    if calib is None:
        return ReleaseOptions(ExportConfig(every_obstacle=every_obstacle))
    blank = None
    if daemon.settings.rig.mode == "quadruped":
        blank = legs_pixel_mask(daemon.settings, calib)
    cfg = ExportConfig(
        near_mm=calib.config.near_mm,
        far_mm=calib.config.far_mm,
        crop=calib.config.crop,
        every_obstacle=every_obstacle,
    )
    return ReleaseOptions(cfg, to_release=calib.to_release, blank=blank)


def _rows_file(store: TrialStore, fmt: str, filters: TrialFilter) -> bytes:
    rows = trial_rows(store, filters)
    return to_csv(rows) if fmt == "csv" else to_json(rows, filters)


def _release(
    daemon: Daemon, store: TrialStore, filters: TrialFilter, every_obstacle: bool
) -> tuple[BinaryIO, int]:
    """The release zip, open for reading, and its size; nothing is left on disk."""
    folder = temp_folder()
    try:
        path = release_zip(store, filters, release_options(daemon, every_obstacle), folder)
        f = path.open("rb")
        return f, path.stat().st_size
    finally:
        remove_folder(folder)


async def export_trials(
    daemon: Daemon, fmt: str, filters: TrialFilter, *, every_obstacle: bool = False
) -> Export:
    """The trials ``filters`` select as ``fmt`` (:data:`FORMATS`), built off the event
    loop. ``release``: at most :data:`MAX_RELEASE_TRIALS` trials (FilterError beyond),
    one export at a time (:class:`Conflict`), :class:`NotFound` for an id not stored."""
    store = daemon.store
    if store is None:
        raise Unavailable("the trial store is not open")
    if fmt in ("csv", "json"):
        body = await asyncio.to_thread(_rows_file, store, fmt, filters)
        media = "text/csv; charset=utf-8" if fmt == "csv" else "application/json"
        return Export(media, f"grainctl-trials.{fmt}", body=body)
    if fmt != "release":
        raise FilterError("format", f"format must be one of {', '.join(FORMATS)}")
    if daemon in _exporting:
        raise Conflict("a release export is under way; try again when it has finished")
    _exporting.add(daemon)
    work = asyncio.ensure_future(
        asyncio.to_thread(_release, daemon, store, filters, every_obstacle)
    )
    work.add_done_callback(lambda _: _exporting.discard(daemon))
    try:
        f, size = await asyncio.shield(work)
    except asyncio.CancelledError:  # the client left: the zip is closed once made
        work.add_done_callback(_close_unclaimed)
        raise
    except TrialNotFound as err:
        raise NotFound(str(err)) from None
    logger.info("release export of %s: %d bytes", filters.to_json(), size)
    return Export("application/zip", "grainctl-release.zip", file=f, size=size)


def _close_unclaimed(work: asyncio.Future[tuple[BinaryIO, int]]) -> None:
    """The zip of an export whose client left before it was made: closed (so removed)."""
    if not work.cancelled() and work.exception() is None:
        work.result()[0].close()
