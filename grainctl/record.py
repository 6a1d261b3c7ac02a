"""``grainctl record --out PATH --seconds N``: the depth stream recorded to a file.

The camera of the configuration is recorded through librealsense's own recorder (the
driver's ``record_to``): on hardware the pipeline's ``enable_record_to_file``; on the
simulated rig the camera twin (an ``rs.software_device``) wrapped by an ``rs.recorder``,
seeing the simulated slope (``--obstacle KIND:U:V`` places obstacles on it first).
librealsense 2.59 writes rosbag2 (``.db3``) only. The file plays back with
``camera.playback`` in the config, through the same driver path as the camera.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from grainctl.errors import GrainctlError
from rigspec.obstacles import KINDS

if TYPE_CHECKING:
    from grainctl.config import Settings

logger = logging.getLogger(__name__)

MAX_SECONDS = 3600.0


class RecordError(GrainctlError):
    """The recording cannot be made (bad arguments, no camera)."""


@dataclass(frozen=True)
class RecordResult:
    path: Path
    seconds: float  # wall time recorded, s
    frames: int  # frames received while recording
    dropped_frames: int  # frame numbers skipped on the way (not in the file either)
    source: str  # "camera" or "twin"

    def to_json(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "seconds": round(self.seconds, 3),
            "frames": self.frames,
            "dropped_frames": self.dropped_frames,
            "source": self.source,
        }


def parse_obstacle(text: str) -> tuple[str, float, float]:
    """``KIND:U:V`` (slope cm) -> ``(kind, u, v)``."""

    parts = text.split(":")
    if len(parts) != 3:
        raise RecordError(f"--obstacle {text!r}: expected KIND:U:V (cm), e.g. hemisphere:30:20")
    kind = parts[0]
    if kind not in KINDS:
        raise RecordError(f"--obstacle {text!r}: unknown kind (known: {', '.join(KINDS)})")
    try:
        u, v = float(parts[1]), float(parts[2])
    except ValueError:
        raise RecordError(f"--obstacle {text!r}: U and V are numbers (cm)") from None
    return kind, u, v


def check_arguments(settings: Settings, out: Path, seconds: float) -> None:
    """Refuse what cannot be recorded, before anything opens."""
    from drivers.realsense import RECORD_SUFFIX

    if not 0 < seconds <= MAX_SECONDS:
        raise RecordError(f"--seconds must be in (0, {MAX_SECONDS:g}], not {seconds:g}")
    if out.suffix != RECORD_SUFFIX:
        raise RecordError(f"--out {out}: librealsense 2.59 records {RECORD_SUFFIX} files only")
    if out.exists():
        raise RecordError(f"--out {out}: exists; record to a new file")
    if not out.parent.is_dir():
        raise RecordError(f"--out {out}: no folder {str(out.parent)!r}")
    if settings.camera.playback:
        raise RecordError("camera.playback is set: record the camera, not a recording")


async def record(
    settings: Settings,
    out: Path,
    seconds: float,
    *,
    obstacles: Sequence[tuple[str, float, float]] = (),
    progress: Callable[[float, int], None] | None = None,
) -> RecordResult:
    """Record ``seconds`` of the configured camera (the twin on the simulated rig) to
    ``out``; ``progress(elapsed_s, frames)`` is called about once a second."""
    from drivers.realsense import RealSenseCamera

    check_arguments(settings, out, seconds)
    if obstacles and not settings.rig.on_simulator:
        raise RecordError("--obstacle places obstacles on the simulated slope only")
    twin = None
    if settings.rig.on_simulator:
        twin = await asyncio.to_thread(_start_twin, settings, obstacles)
    try:
        async with RealSenseCamera(settings.camera, source=twin, record_to=out) as cam:
            t0 = time.monotonic()
            shown = t0
            while (now := time.monotonic()) - t0 < seconds:
                await cam.next_frame()
                if progress is not None and now - shown >= 1.0:
                    shown = now
                    progress(now - t0, cam.stats.frames_received)
            elapsed = time.monotonic() - t0
            stats = cam.stats
    finally:
        if twin is not None:
            await asyncio.to_thread(twin.close)
    if progress is not None:
        progress(elapsed, stats.frames_received)
    return RecordResult(
        out, elapsed, stats.frames_received, stats.dropped_frames, "twin" if twin else "camera"
    )


def _start_twin(settings: Settings, obstacles: Sequence[tuple[str, float, float]]) -> Any:
    """The simulated slope as the daemon's simulated rig starts it, seen by the twin."""
    from drivers.sim.realsense_twin import RealSenseTwin
    from grainctl.rig import build_world

    world = build_world(settings)
    if hasattr(world, "reset"):  # a flat world is empty and smooth already
        try:
            world.reset(settings.sim.seed, obstacles)
        except ValueError as err:
            raise RecordError(f"--obstacle: {err}") from None
    elif obstacles:
        raise RecordError("--obstacle needs sim.world = 'granular'")
    twin = RealSenseTwin(world, camera=world.camera)
    twin.start()
    return twin


# --- CLI -------------------------------------------------------------------------------


def _cmd_record(args: argparse.Namespace) -> int:
    from drivers.faults import DeviceFault
    from grainctl.config import load_settings

    settings = load_settings(args.config)
    out = Path(args.out).expanduser()
    obstacles = [parse_obstacle(o) for o in args.obstacle]

    def show(elapsed: float, frames: int) -> None:
        print(
            f"recording {out.name}: {elapsed:5.1f} / {args.seconds:g} s, {frames} frames",
            file=sys.stderr,
            flush=True,
        )

    try:
        result = asyncio.run(
            record(
                settings,
                out,
                args.seconds,
                obstacles=obstacles,
                progress=None if args.no_progress else show,
            )
        )
    except DeviceFault as fault:
        raise RecordError(f"cannot record: {fault}") from None
    print(json.dumps(result.to_json(), indent=2))
    return 0


def register(subparsers: Any) -> None:
    """Add ``record`` to the ``grainctl`` parser."""
    p = subparsers.add_parser(
        "record",
        help="record the depth camera (the twin on the simulated rig) to a .db3 file",
        description="Record the configured depth stream through librealsense's recorder; "
        "play it back with camera.playback in the config.",
    )
    p.add_argument(
        "--config", type=Path, default=None, help="TOML config (default: the built-in defaults)"
    )
    p.add_argument("--out", type=Path, required=True, help="the recording to write (.db3)")
    p.add_argument("--seconds", type=float, required=True, help="how long to record (s)")
    p.add_argument(
        "--obstacle",
        action="append",
        default=[],
        metavar="KIND:U:V",
        help="simulated rig: an obstacle on the slope (cm), e.g. hemisphere:30:20; repeatable",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_record)
