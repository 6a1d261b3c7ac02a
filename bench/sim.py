"""Benchmark and calibration of the simulated granular slope.

``run()`` measures three things and returns them as one JSON-able dict:

- speed: ``excavations_per_s`` of one excavation (dig, throw, avalanche settling,
  obstacle update) plus one 640x480 depth render, single process;
- ``mass_drift``: relative change of the grain mass over 100 excavations;
- calibration: the paper's data-collection protocol run on the world directly
  (ground-truth obstacle poses, no devices): 36 trials at one excavation location
  with varied obstacle starts, 30 with one start and varied locations, 34 varying
  both, 10 excavations each, at the 15 locations of the release's 5x3 grid, the gantry
  moving as in trials (parked at home while the slope is reset, then carrying the leg
  to each excavation, where the leg stops the obstacles that reach it); the
  per-excavation obstacle displacement (magnitude and direction) is compared with the
  one measured from the release labels (consecutive steps of one trial, one
  normalised unit = 40 cm; the ``#`` separator row and the failed detection with
  ``Center Y = 1`` are dropped).

The release's action image is 128x128 over its 400x400 crop of the 640x480 frame
(x 130-430, y 110-370); the grid's centres there are x in {64, 72, 80, 88, 96},
y in {72, 80, 88}. They are mapped onto the slope through the simulated camera, so
the grid sits where the real one sat in the real frames. Obstacles start upslope of
the leg as in the release (4-22 cm upslope, up to 7 cm across).

``python -m bench.sim --json`` prints the dict; ``--histogram PATH`` chooses where the
histogram image goes (default: the system's temporary folder).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import re
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.sim.granular import GranularConfig, GranularWorld
from rigspec.tank import slope_to_gantry

logger = logging.getLogger(__name__)

RELEASE = Path(__file__).resolve().parents[2] / "shared" / "data" / "grain-release"
REAL_UNIT_CM = 40.0
ACTION_X = (64, 72, 80, 88, 96)
ACTION_Y = (72, 80, 88)
ACTION_IMAGE = 128
CROP = (130, 110, 300, 260)  # x, y, width, height in the 640x480 depth frame
DOMINANT_ACTION = 2  # the location of the release's single-location trials
START_DU_CM = (-7.0, 7.0)  # obstacle start relative to the leg, across
START_DV_CM = (-22.0, -8.0)  # and along the slope (negative: upslope)
FIXED_START_CM = (0.0, -15.0)  # the one start of the varied-location trials
TRIALS = (36, 30, 34)
EXCAVATIONS = 10
FACTOR = 1.5


# --- real data ---------------------------------------------------------------------


def real_displacements(label_csv: Path) -> dict[str, np.ndarray]:
    """Per-excavation obstacle displacement (cm) from the release labels."""
    frames: dict[str, dict[int, tuple[float, float]]] = defaultdict(dict)
    rejected = 0
    with label_csv.open(newline="") as f:
        reader = csv.reader(f)
        next(reader)
        for row in reader:
            if not row or row[0].startswith("#"):
                rejected += 1
                continue
            m = re.fullmatch(r"(.+?)(?:_depth)?_(\d+)\.png", row[0])
            if m is None:
                rejected += 1
                continue
            x, y = float(row[1]), float(row[2])
            if y >= 1.0 or x >= 1.0 or x <= 0.0 or y <= 0.0:
                rejected += 1  # a failed detection
                continue
            frames[m.group(1)][int(m.group(2))] = (x, y)
    du, dv = [], []
    for steps in frames.values():
        for s, (x, y) in steps.items():
            if s + 1 in steps:
                x1, y1 = steps[s + 1]
                du.append((x1 - x) * REAL_UNIT_CM)
                dv.append((y1 - y) * REAL_UNIT_CM)
    logger.info("release labels: %d pairs, %d rows rejected", len(du), rejected)
    return _pack(np.array(du), np.array(dv))


def _pack(du: np.ndarray, dv: np.ndarray) -> dict[str, np.ndarray]:
    return {"du": du, "dv": dv, "mag": np.hypot(du, dv)}


# --- simulation --------------------------------------------------------------------


def action_locations(world: GranularWorld) -> list[tuple[float, float]]:
    """Slope (u, v) cm of the 15 excavation locations, index = row * 5 + column."""
    x0, y0, w, h = CROP
    out = []
    for ay in ACTION_Y:
        for ax in ACTION_X:
            px = x0 + ax / ACTION_IMAGE * w
            py = y0 + ay / ACTION_IMAGE * h
            out.append(world.renderer.pixel_to_slope(px, py))
    return out


def gantry_mm_at(config: GranularConfig, u_cm: float, v_cm: float) -> tuple[float, float]:
    """The gantry position (mm) that stands the carriage's leg at slope ``(u, v)`` cm."""
    return slope_to_gantry(config.gantry_origin_cm, u_cm, v_cm)


def simulate_protocol(
    config: GranularConfig, trials: tuple[int, int, int] = TRIALS, seed: int = 0
) -> dict[str, np.ndarray]:
    """The paper's collection protocol in simulation; per-excavation displacements (cm).

    The gantry moves as in a trial: home (0, 0) mm, off the placement, while the slope
    is reset; then to each excavation before it, so the leg digs where it stands and
    its avalanche runs with the leg there (obstacles come to rest against it)."""
    world = GranularWorld(config, seed=seed)
    locs = action_locations(world)
    centre = locs[7]
    rng = np.random.default_rng(seed)
    du: list[float] = []
    dv: list[float] = []
    trial = 0
    for group, count in enumerate(trials):
        for _ in range(count):
            trial += 1
            if group == 0:
                loc_seq = [locs[DOMINANT_ACTION]] * EXCAVATIONS
                ref = locs[DOMINANT_ACTION]
                start = _random_start(rng, ref)
            elif group == 1:
                loc = locs[int(rng.integers(0, 15))]
                loc_seq = [loc] * EXCAVATIONS
                start = (centre[0] + FIXED_START_CM[0], locs[2][1] + FIXED_START_CM[1])
            else:
                loc_seq = [locs[int(rng.integers(0, 15))] for _ in range(EXCAVATIONS)]
                start = _random_start(rng, centre)
            world.set_gantry(0.0, 0.0)  # home: the leg stands off the placement
            world.reset(seed * 100_003 + trial, [("hemisphere", start[0], start[1])])
            prev = world.obstacle_poses()[0]
            for u, v in loc_seq:
                world.set_gantry(*gantry_mm_at(config, u, v))
                world.excavate_at(u, v)
                cur = world.obstacle_poses()[0]
                du.append(cur.u_cm - prev.u_cm)
                dv.append(cur.v_cm - prev.v_cm)
                prev = cur
    return _pack(np.array(du), np.array(dv))


def _random_start(rng: np.random.Generator, ref: tuple[float, float]) -> tuple[float, float]:
    return (
        ref[0] + float(rng.uniform(*START_DU_CM)),
        ref[1] + float(rng.uniform(*START_DV_CM)),
    )


def speed(config: GranularConfig, excavations: int, seed: int = 0) -> tuple[float, float]:
    """Excavations (each with a 640x480 render) per second, and the relative mass drift."""
    world = GranularWorld(config, seed=seed)
    locs = action_locations(world)
    world.reset(seed, [("hemisphere", locs[7][0], locs[7][1] - 15.0)])
    m0 = world.total_mass()
    world.render_depth()
    t0 = time.perf_counter()
    for k in range(excavations):
        u, v = locs[k % 15]
        world.set_gantry(*gantry_mm_at(config, u, v))
        world.excavate_at(u, v)
        world.render_depth()
    dt = time.perf_counter() - t0
    return excavations / dt, abs(world.total_mass() - m0) / m0


def summary(d: dict[str, np.ndarray]) -> dict[str, float]:
    mag = d["mag"]
    moving = mag > 0.3
    return {
        "n": int(mag.size),
        "median_cm": float(np.median(mag)),
        "p75_cm": float(np.percentile(mag, 75)),
        "p90_cm": float(np.percentile(mag, 90)),
        "max_cm": float(mag.max()),
        "still_fraction": float(np.mean(~moving)),
        "downhill_fraction": float(np.mean(d["dv"][moving] > 0)) if moving.any() else 0.0,
        "mean_dv_cm": float(d["dv"].mean()),
        "mean_abs_du_cm": float(np.abs(d["du"]).mean()),
    }


# --- picture -------------------------------------------------------------------------


def histogram_png(
    path: Path, sim: dict[str, np.ndarray], real: dict[str, np.ndarray] | None
) -> None:
    """Side-by-side histograms of displacement magnitude and direction (cv2 drawing)."""
    w, h = 960, 440
    img = np.full((h, w, 3), 255, np.uint8)
    blue, red, grey, black = (200, 90, 30), (40, 40, 210), (170, 170, 170), (0, 0, 0)
    font = cv2.FONT_HERSHEY_SIMPLEX
    sets = [("simulated", sim, blue)] + ([("real release", real, red)] if real is not None else [])
    # magnitude: share of excavations per 0.5 cm bin, 12 cm and more in the last bin
    bins = np.arange(0.0, 12.5, 0.5)
    x0, y0, pw, ph = 50, 60, 500, 300
    dens = [np.histogram(np.clip(d["mag"], 0, 12.0), bins)[0] / d["mag"].size for _, d, _ in sets]
    top = max(float(x.max()) for x in dens) * 1.05
    cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), grey, 1)
    bw = pw / (len(bins) - 1)
    for k, (share_k, (_, _, col)) in enumerate(zip(dens, sets, strict=True)):
        for b, val in enumerate(share_k):
            xa = int(x0 + b * bw + k * bw / 2)
            cv2.rectangle(
                img, (xa, int(y0 + ph - val / top * ph)), (xa + int(bw / 2) - 1, y0 + ph), col, -1
            )
    for t in range(0, 13, 2):
        xt = int(x0 + t / 0.5 * bw)
        cv2.putText(img, str(t), (xt - 5, y0 + ph + 18), font, 0.45, black, 1)
    for f in (0.1, 0.2, 0.3, 0.4, 0.5):
        if f < top:
            yt = int(y0 + ph - f / top * ph)
            cv2.line(img, (x0 - 4, yt), (x0, yt), black, 1)
            cv2.putText(img, f"{f:.1f}", (x0 - 38, yt + 4), font, 0.4, black, 1)
    cv2.putText(
        img,
        "obstacle displacement per excavation (cm)",
        (x0 + 80, y0 + ph + 40),
        font,
        0.5,
        black,
        1,
    )
    for k, (name, d, col) in enumerate(sets):
        m = d["mag"]
        txt = (
            f"{name}: n={m.size}  median {np.median(m):.2f}  p75 {np.percentile(m, 75):.2f}"
            f"  p90 {np.percentile(m, 90):.2f} cm"
        )
        cv2.putText(img, txt, (x0, 22 + 20 * k), font, 0.5, col, 1 + (k == 0))
    # direction of the moving steps (> 0.3 cm): share per 22.5 degree sector, downhill down
    cx, cy, rad = 790, 230, 150
    for f in (0.25, 0.5, 0.75, 1.0):
        cv2.circle(img, (cx, cy), int(rad * math.sqrt(f)), grey, 1)
    cv2.putText(img, "direction (downhill = down)", (cx - 120, 60), font, 0.5, black, 1)
    cv2.putText(img, "across", (cx + rad - 30, cy - 6), font, 0.4, grey, 1)
    edges = np.linspace(-math.pi, math.pi, 17)
    for _, d, col in sets:
        mv = d["mag"] > 0.3
        ang = np.arctan2(d["dv"][mv], d["du"][mv])
        share = np.histogram(ang, edges)[0] / max(int(mv.sum()), 1)
        pts = []
        for s_, val in enumerate(share):
            r = rad * math.sqrt(val)  # area proportional to the share
            for a in (edges[s_], edges[s_ + 1]):
                pts.append((int(cx + r * math.cos(a)), int(cy + r * math.sin(a))))
        cv2.polylines(img, [np.array(pts, np.int32)], True, col, 2)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


# --- entry points --------------------------------------------------------------------


def run(
    quick: bool = False,
    config: GranularConfig | None = None,
    histogram: Path | None = None,
    release: Path = RELEASE,
) -> dict[str, Any]:
    """Speed, mass drift and the calibration against the real release, as one dict."""
    cfg = config or GranularConfig()
    n_speed = 100
    rate, drift = speed(cfg, n_speed)
    trials = (6, 5, 6) if quick else TRIALS
    t0 = time.perf_counter()
    sim = simulate_protocol(cfg, trials)
    calib_s = time.perf_counter() - t0
    label = release / "label" / "label.csv"
    real = real_displacements(label) if label.is_file() else None
    hist_path = histogram or Path(tempfile.gettempdir()) / "grainctl-sim-calibration.png"
    histogram_png(hist_path, sim, real)
    s = summary(sim)
    out: dict[str, Any] = {
        "excavations_per_s": round(rate, 2),
        "mass_drift": drift,
        "mass_drift_excavations": n_speed,
        "displacement_median_cm": round(s["median_cm"], 3),
        "displacement_p75_cm": round(s["p75_cm"], 3),
        "displacement_p90_cm": round(s["p90_cm"], 3),
        "sim": {k: round(v, 3) if isinstance(v, float) else v for k, v in s.items()},
        "sim_excavations": s["n"],
        "calibration_s": round(calib_s, 1),
        "quick": quick,
        "histogram_png": str(hist_path),
        "real_median_cm": None,
        "real_p90_cm": None,
        "calibrated": None,
    }
    if real is not None:
        r = summary(real)
        out["real_median_cm"] = round(r["median_cm"], 3)
        out["real_p75_cm"] = round(r["p75_cm"], 3)
        out["real_p90_cm"] = round(r["p90_cm"], 3)
        out["real"] = {k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}
        ok = all(1.0 / FACTOR <= s[k] / r[k] <= FACTOR for k in ("median_cm", "p90_cm") if r[k] > 0)
        out["calibrated"] = bool(ok)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.sim", description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object only")
    parser.add_argument("--quick", action="store_true", help="fewer trials and excavations")
    parser.add_argument("--histogram", type=Path, default=None, help="where to write the PNG")
    parser.add_argument("--release", type=Path, default=RELEASE, help="the grain-release folder")
    args = parser.parse_args(argv)
    result = run(quick=args.quick, histogram=args.histogram, release=args.release)
    if args.json:
        print(json.dumps(result, sort_keys=True))
        return 0
    print(f"excavations/s       {result['excavations_per_s']:.1f}")
    print(f"mass drift          {result['mass_drift']:.2e} over {result['mass_drift_excavations']}")
    print(f"{'displacement (cm)':20s}{'simulated':>10s}{'real':>10s}")
    for key in ("median", "p75", "p90"):
        real_v = result.get(f"real_{key}_cm")
        real_s = f"{real_v:10.2f}" if real_v is not None else f"{'-':>10s}"
        print(f"{key:20s}{result[f'displacement_{key}_cm']:10.2f}{real_s}")
    if "real" in result:
        for key in ("still_fraction", "downhill_fraction", "mean_dv_cm", "mean_abs_du_cm"):
            print(f"{key:20s}{result['sim'][key]:10.2f}{result['real'][key]:10.2f}")
    print(f"calibrated (x{FACTOR}) {result['calibrated']}")
    print(f"histogram           {result['histogram_png']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
