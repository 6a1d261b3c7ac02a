"""Benchmark of perception on the simulated slope (ground truth from the world).

``run()`` returns one JSON-able dict:

- ``observe_ms_p50`` / ``observe_ms_p90``: wall time from one 640x480 frame to an
  observation (rectified height map, detections, tracking, ``x_t`` and ``Δx_t``);
  ``observe_cpu_ms_p50``: the process's CPU time for it (less sensitive to other load);
- ``obstacle_error_cm_median`` / ``_p90`` / ``_max``: distance between detected and
  true centres over many noisy frames: trials with K = 1..4 obstacles of every kind
  placed at random without overlap, the gantry at the last excavation (its arm and leg
  in view), one excavation at a random grid location between frames. Each true
  obstacle is paired with a detection by minimum total distance; an obstacle with no
  detection within 3 cm counts as missed. Obstacles partly under the gantry (their
  footprint within 1 cm of the gantry mask) are counted apart (``occluded_*``): the
  camera cannot see all of them. Per kind medians are listed too.
- ``id_swaps``: over 20 trials with K = 4 and 10 excavations each (the world driven
  directly: the gantry moves to a random grid location, the leg digs, the gantry
  parks at home, out of the tank, and the frame is taken), the number of times a track
  seen in a frame follows a different obstacle than before (tracks and true obstacles
  paired by minimum total distance at every step), and ``id_lost``: true obstacles
  without a seen track within 3 cm, summed over steps. ``id_swaps_gantry_in_view`` and
  ``id_lost_gantry_in_view``: the same trials with the frame taken while the gantry
  stays at the excavation (its arm hides what lies under it). ``id_error_cm_median`` /
  ``_max``: the tracked centres' error over the parked trials' steps.
- ``collect_steps_per_s``: a short collection through the drivers on the simulated rig,
  recorder on (:func:`measure_collect_steps_per_s`), with its phases.

``python -m bench.perception --json [--quick]`` prints the dict.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from drivers.sim.granular import GranularWorld
from grainctl.config import load_settings
from grainctl.perception.calibration import Calibration, calibrate
from grainctl.perception.config import PerceptionConfig
from grainctl.perception.observe import Grid, Observation, gantry_mask, observe
from grainctl.perception.sim import render_frame
from grainctl.perception.tracking import assign
from grainctl.trials.collect import collect
from grainctl.trials.plan import PlanConfig
from grainctl.trials.profiles import sim_settings
from rigspec.obstacles import KINDS, shape_of

logger = logging.getLogger(__name__)

MATCH_CM = 3.0
PARK_MM = (0.0, 0.0)  # the gantry's home: arm, motor and leg outside the tank
PLACE_U_CM = (10.0, 50.0)
PLACE_V_CM = (10.0, 54.0)


def place(
    rng: np.random.Generator, kinds: list[str], gap_cm: float = 0.3
) -> list[tuple[str, float, float]]:
    """Random non-overlapping placements ``(kind, u, v)`` (contact circles apart)."""
    out: list[tuple[str, float, float, float]] = []
    for kind in kinds:
        r = shape_of(kind).radius_cm
        for _ in range(1000):
            u = float(rng.uniform(*PLACE_U_CM))
            v = float(rng.uniform(*PLACE_V_CM))
            if all(math.hypot(u - a, v - b) > r + rb + gap_cm for _, a, b, rb in out):
                out.append((kind, u, v, r))
                break
        else:
            raise RuntimeError("cannot place the obstacles without overlap")
    return [(k, u, v) for k, u, v, _ in out]


def _pairs(
    truth: list[tuple[float, float]], found: list[tuple[float, float]]
) -> list[tuple[int, int, float]]:
    if not truth or not found:
        return []
    d = np.hypot(
        np.array([t[0] for t in truth])[:, None] - np.array([f[0] for f in found])[None, :],
        np.array([t[1] for t in truth])[:, None] - np.array([f[1] for f in found])[None, :],
    )
    return [(i, j, float(d[i, j])) for i, j in assign(d)]


def _occluded(
    calib: Calibration, grid: Grid, gantry: tuple[float, float], u: float, v: float, r: float
) -> bool:
    m = gantry_mask(calib, grid, gantry)
    near = (np.hypot(grid.uc[None, :] - u, grid.vc[:, None] - v) <= r + 1.0) & m
    return bool(near.any())


def _world_and_calibration(seed: int) -> tuple[GranularWorld, Calibration]:
    world = GranularWorld(seed=seed)
    world.set_gantry(0.0, 0.0)
    calib = calibrate(render_frame(world), PerceptionConfig())
    return world, calib


Hook = Callable[[int, int, GranularWorld, Observation, tuple[float, float]], None]


def accuracy(
    world: GranularWorld,
    calib: Calibration,
    trials: int,
    frames: int,
    seed: int,
    hook: Hook | None = None,
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    grid_mm = calib.grid_gantry_mm()
    grid = Grid(calib.config)
    errs: list[float] = []
    errs_occ: list[float] = []
    by_kind: dict[str, list[float]] = defaultdict(list)
    missed = missed_occ = false_pos = seen = 0
    times: list[tuple[float, float]] = []
    worst: tuple[float, str] = (0.0, "")
    for t in range(trials):
        k = 1 + t % 4
        kinds = [str(rng.choice(KINDS)) for _ in range(k)]
        world.reset(seed + 1000 + t, obstacles=place(rng, kinds))
        gantry = (0.0, 0.0)
        world.set_gantry(*gantry)
        prev: Observation | None = None
        for f in range(frames):
            if f:
                a = int(rng.integers(0, len(grid_mm)))
                gantry = (float(grid_mm[a, 0]), float(grid_mm[a, 1]))
                world.set_gantry(*gantry)
                u, v = calib.gantry_to_slope(*gantry)
                world.excavate_at(float(u), float(v), int(rng.choice([1, 1, 1, -1])))
            frame = render_frame(world, f)
            t0, c0 = time.perf_counter(), time.process_time()
            obs = observe(frame, calib, prev, gantry_mm=gantry, expected=k)
            times.append(((time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3))
            prev = obs
            if hook is not None:
                hook(t, f, world, obs, gantry)
            poses = world.obstacle_poses()
            truth = [(p.u_cm, p.v_cm) for p in poses]
            found = [(d.u_cm, d.v_cm) for d in obs.detections]
            got = {i: (j, e) for i, j, e in _pairs(truth, found) if e <= MATCH_CM}
            false_pos += len(found) - len(got)
            for i, p in enumerate(poses):
                occ = _occluded(calib, grid, gantry, p.u_cm, p.v_cm, shape_of(p.kind).radius_cm)
                seen += 1
                if i not in got:
                    if occ:
                        missed_occ += 1
                    else:
                        missed += 1
                        logger.info(
                            "missed %s at (%.1f, %.1f), trial %d frame %d",
                            p.kind,
                            p.u_cm,
                            p.v_cm,
                            t,
                            f,
                        )
                    continue
                e = got[i][1]
                if occ:
                    errs_occ.append(e)
                    continue
                errs.append(e)
                by_kind[p.kind].append(e)
                if e > worst[0]:
                    worst = (e, f"{p.kind} at ({p.u_cm:.1f}, {p.v_cm:.1f}) trial {t} frame {f}")
    return {
        "times": times[1:],
        "obstacle_error_cm_median": statistics.median(errs) if errs else None,
        "obstacle_error_cm_p90": float(np.percentile(errs, 90)) if errs else None,
        "obstacle_error_cm_max": max(errs) if errs else None,
        "obstacle_error_worst": worst[1],
        "obstacle_error_cm_median_by_kind": {
            k: statistics.median(v) for k, v in sorted(by_kind.items())
        },
        "obstacle_samples": len(errs),
        "obstacle_missed": missed,
        "false_detections": false_pos,
        "occluded_samples": len(errs_occ) + missed_occ,
        "occluded_missed": missed_occ,
        "occluded_error_cm_median": statistics.median(errs_occ) if errs_occ else None,
        "occluded_error_cm_max": max(errs_occ) if errs_occ else None,
        "ground_truth_obstacles": seen,
    }


def identity(
    world: GranularWorld,
    calib: Calibration,
    trials: int,
    steps: int,
    seed: int,
    park: bool,
    hook: Hook | None = None,
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    grid_mm = calib.grid_gantry_mm()
    swaps = lost = 0
    times: list[tuple[float, float]] = []
    errs: list[float] = []
    for t in range(trials):
        kinds = [str(rng.choice(KINDS)) for _ in range(4)]
        world.reset(seed + 5000 + t, obstacles=place(rng, kinds))
        gantry = (0.0, 0.0)
        world.set_gantry(*gantry)
        obs = observe(render_frame(world, 0), calib, None, gantry_mm=gantry, expected=4)
        owner: dict[int, int] = {}
        for step in range(steps + 1):
            if step:
                a = int(rng.integers(0, len(grid_mm)))
                gantry = (float(grid_mm[a, 0]), float(grid_mm[a, 1]))
                world.set_gantry(*gantry)
                u, v = calib.gantry_to_slope(*gantry)
                world.excavate_at(float(u), float(v), 1)
                if park:
                    gantry = PARK_MM
                    world.set_gantry(*gantry)
                frame = render_frame(world, step)
                t0, c0 = time.perf_counter(), time.process_time()
                obs = observe(frame, calib, obs, gantry_mm=gantry)
                times.append(((time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3))
            if hook is not None:
                hook(t, step, world, obs, gantry)
            poses = world.obstacle_poses()
            truth = [(p.u_cm, p.v_cm) for p in poses]
            tracks = [o for o in obs.obstacles if o.missed == 0]
            pairs = _pairs(truth, [(o.u_cm, o.v_cm) for o in tracks])
            matched = {i for i, _, e in pairs if e <= MATCH_CM}
            lost += len(truth) - len(matched)
            for i, j, e in pairs:
                if e > MATCH_CM:
                    continue
                errs.append(e)
                tid = tracks[j].id
                if tid not in owner:
                    owner[tid] = poses[i].id
                elif owner[tid] != poses[i].id:
                    swaps += 1
                    logger.warning(
                        "id swap: track %d on obstacle %d, trial %d step %d",
                        tid,
                        poses[i].id,
                        t,
                        step,
                    )
                    owner[tid] = poses[i].id
    return {
        "times": times,
        "id_swaps": swaps,
        "id_lost": lost,
        "id_trials": trials,
        "id_steps": steps,
        "error_cm_median": statistics.median(errs) if errs else None,
        "error_cm_max": max(errs) if errs else None,
    }


def measure_collect_steps_per_s(quick: bool = False) -> dict[str, Any]:
    """The collection on the simulated rig, full stack (emulators, drivers, perception,
    store with fsyncs), into a temporary store. ``collect_steps_per_s`` counts
    excavations over the whole wall time (rig start and calibration included)."""

    settings = sim_settings(load_settings(), None)
    trials, steps = (2, 5) if quick else (6, 10)
    with tempfile.TemporaryDirectory(prefix="grainctl-collect-") as tmp:
        t0 = time.monotonic()
        result = asyncio.run(
            collect(settings, PlanConfig(trials=trials, steps=steps, seed=1), Path(tmp) / "store")
        )
        wall = time.monotonic() - t0
    s = result.summary()
    return {
        "collect_steps_per_s": result.steps / wall,
        "collect_steps_per_s_in_trials": s["steps_per_s"],
        "collect_steps": result.steps,
        "collect_wall_s": wall,
        "collect_speedup": settings.sim.speedup,
        "collect_phase_ms_per_step": {
            k: 1000.0 * v / max(result.steps, 1) for k, v in sorted(result.phase_s.items())
        },
        "collect_obstacle_error_cm_median": s["obstacle_error_cm_median"],
        "collect_obstacle_error_cm_max": s["obstacle_error_cm_max"],
    }


def run(quick: bool = False) -> dict[str, Any]:
    world, calib = _world_and_calibration(seed=7)
    acc = accuracy(world, calib, trials=12 if quick else 60, frames=4 if quick else 6, seed=11)
    n_id = 4 if quick else 20
    ids = identity(world, calib, trials=n_id, steps=10, seed=13, park=True)
    in_view = identity(world, calib, trials=n_id, steps=10, seed=13, park=False)
    times = acc.pop("times") + ids.pop("times") + in_view.pop("times")
    wall = [w for w, _ in times]
    cpu = [c for _, c in times]
    return {
        "observe_ms_p50": statistics.median(wall),
        "observe_ms_p90": float(np.percentile(wall, 90)),
        "observe_cpu_ms_p50": statistics.median(cpu),
        "observe_samples": len(wall),
        **acc,
        "id_swaps": ids["id_swaps"],
        "id_lost": ids["id_lost"],
        "id_trials": ids["id_trials"],
        "id_steps": ids["id_steps"],
        "id_error_cm_median": ids["error_cm_median"],
        "id_error_cm_max": ids["error_cm_max"],
        "id_swaps_gantry_in_view": in_view["id_swaps"],
        "id_lost_gantry_in_view": in_view["id_lost"],
        "calibration_distance_mm": calib.distance_mm,
        "calibration_tilt_deg": calib.tilt_deg,
        "grid_agreement_px": calib.grid_agreement_px(),
        **measure_collect_steps_per_s(quick),
        "quick": quick,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench.perception", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (the default)")
    ap.add_argument("--quick", action="store_true", help="fewer trials")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    print(json.dumps(run(quick=args.quick), sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
