"""Benchmark of manipulation trials on the simulated rig, full stack (emulators, drivers,
perception, the small model's grain policy, the store with fsyncs).

``grainctl bench trial --json`` (or ``python -m bench.trial --json [--quick]``) prints:

- ``step_overhead_ms_p50`` / ``_p90``: wall time per excavation step outside simulated
  motion: perceive (waiting for a frame rendered after the slope settled, and
  perception, for every frame of the step, the one taken aside included) + decide +
  record; ``step_compute_ms_p50`` the same without the frame waits (perception, the
  decision and the record only), and the phases' medians (``frame_ms_p50``,
  ``observe_ms_p50``, ``decide_ms_p50``, ``record_ms_p50``, ``move_ms_p50``);
- ``sim_speedup``: the trials' duration in the rig's seconds (motion at the rig's pace:
  the legs' excavations and the settling at the speedup, a gantry move's duration at its
  feed and acceleration; everything else at wall time) per wall second, over whole
  trials (reset, first frame and final record included);
- ``step_wall_ms_p50``: wall time of a whole step; ``speedup``: the emulators';
  ``moves_per_step``; ``checkpoint``: the model used (``grainctl/models/grain-sim-small.pt``,
  else the shipped ``grainctl/models/grain-release-small.pt``);
- ``plan_decide_ms_p50`` / ``_p90``: a grain-plan decision (two digs ahead) over its own
  model (``plan_checkpoint``: ``grainctl/models/grain-sim-quantile.pt`` where present, else the
  grain model), made after the trials on every decision input they gave the grain policy
  (which they follow), with torch's default threads; ``plan_decisions``.

Trials: ``single`` and ``multi`` (K = 4, the largest decision), seeded.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from grainctl.resources import MODELS_DIR

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = (MODELS_DIR / "grain-sim-small.pt", MODELS_DIR / "grain-release-small.pt")
PLAN_CHECKPOINT = MODELS_DIR / "grain-sim-quantile.pt"
OVERHEAD_PHASES = ("frame", "observe", "decide", "record")

logger = logging.getLogger(__name__)


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


async def _run(quick: bool, speedup: float | None) -> dict[str, Any]:
    from grainctl.config import load_settings
    from grainctl.policy import make_policy
    from grainctl.policy.base import Decision, DecisionInput, Policy
    from grainctl.policy.predictor import ModelPredictor  # torch, before the legs are armed
    from grainctl.requests import TrialRequest
    from grainctl.rig import Rig
    from grainctl.stepping import FaultLatch
    from grainctl.store import TrialStore
    from grainctl.trials.calibrate import calibrate_on_rig
    from grainctl.trials.profiles import SIM_SPEEDUP, sim_settings
    from grainctl.trials.runner import TrialRunner

    class Recording:
        """The grain policy, keeping every decision input it was given."""

        name = "grain"

        def __init__(self, inner: Policy) -> None:
            self.inner = inner
            self.inputs: list[DecisionInput] = []

        def reset(self, seed: int) -> None:
            self.inner.reset(seed)

        def decide(self, inp: DecisionInput) -> Decision:
            self.inputs.append(inp)
            return self.inner.decide(inp)

    ckpt = next((p for p in CHECKPOINTS if p.is_file()), None)
    if ckpt is None:
        raise FileNotFoundError(f"no small checkpoint: {', '.join(map(str, CHECKPOINTS))}")
    x = SIM_SPEEDUP if speedup is None else speedup
    settings = sim_settings(load_settings(), x)
    plan = [("single", 1, 6)] if quick else [("single", 1, 10), ("single", 2, 10), ("multi", 3, 8)]
    timings: list[dict[str, float]] = []
    counts: dict[str, int] = {}
    wall = sim = 0.0
    outcomes = []
    with tempfile.TemporaryDirectory(prefix="grainctl-bench-trial-") as tmp:
        faults = FaultLatch()
        async with Rig(settings, on_fault=faults) as rig:
            calib = await calibrate_on_rig(rig)
            predictor = await asyncio.to_thread(ModelPredictor, ckpt, calib)
            policy = Recording(make_policy("grain", predictor))
            with TrialStore(Path(tmp) / "store") as store:
                runner = TrialRunner(rig, store, calib, policy, faults=faults)
                for task, seed, steps in plan:
                    out = await runner.run(
                        TrialRequest(task=task, method="grain", seed=seed, max_steps=steps)
                    )
                    if out.status != "completed":
                        raise RuntimeError(f"trial {task}/{seed} ended {out.status}: {out.reason}")
                    outcomes.append(out)
                    timings.extend(out.step_timing_ms)
                    for k, n in out.phase_counts.items():
                        counts[k] = counts.get(k, 0) + n
                    wall += out.wall_s
                    sim += out.sim_s or 0.0
    # the rig closed: nothing to feed meanwhile
    plan_ckpt = PLAN_CHECKPOINT if PLAN_CHECKPOINT.is_file() else ckpt
    planner = make_policy("grain-plan", ModelPredictor(plan_ckpt, calib))
    plan_ms = []
    for inp in policy.inputs:
        t = time.perf_counter()
        planner.decide(inp)
        plan_ms.append((time.perf_counter() - t) * 1000.0)
    overhead = [sum(t.get(p, 0.0) for p in OVERHEAD_PHASES) for t in timings]
    compute = [sum(t.get(p, 0.0) for p in ("observe", "decide", "record")) for t in timings]
    result: dict[str, Any] = {
        "step_overhead_ms_p50": _pct(overhead, 0.5),
        "step_overhead_ms_p90": _pct(overhead, 0.9),
        "step_compute_ms_p50": _pct(compute, 0.5),
        "step_wall_ms_p50": _pct([sum(t.values()) for t in timings], 0.5),
        "sim_speedup": sim / wall if wall > 0 else None,
        "speedup": x,
        "steps": len(timings),
        "moves_per_step": counts.get("move", 0) / max(len(timings), 1),
        "frames_per_step": counts.get("frame", 0) / max(len(timings), 1),
        "trials": [
            {"task": o.task, "steps": o.steps, "stop": o.stop, "success": o.success}
            for o in outcomes
        ],
        "checkpoint": str(ckpt.relative_to(ROOT)),
        "plan_checkpoint": str(plan_ckpt.relative_to(ROOT)),
        "plan_decide_ms_p50": _pct(plan_ms, 0.5),
        "plan_decide_ms_p90": _pct(plan_ms, 0.9),
        "plan_decisions": len(plan_ms),
        "wall_s": wall,
        "sim_s": sim,
    }
    for p in ("frame", "observe", "decide", "record", "move", "dig", "wait"):
        result[f"{p}_ms_p50"] = _pct([t.get(p, 0.0) for t in timings], 0.5)
    return result


def run(quick: bool = False, speedup: float | None = None) -> dict[str, Any]:
    t = time.monotonic()
    result = asyncio.run(_run(quick, speedup))
    result["bench_wall_s"] = time.monotonic() - t
    return result


def _parser() -> Any:
    import argparse

    p = argparse.ArgumentParser(prog="python -m bench.trial")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--speedup", type=float, default=None, help="the emulators' (default 50)")
    return p


def parse_options(options: list[str]) -> dict[str, Any]:
    """``grainctl bench trial --speedup X``: the benchmark's own options."""
    return {"speedup": _parser().parse_args(options).speedup}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    out = run(quick=args.quick, speedup=args.speedup)
    print(json.dumps(out, indent=None if args.json else 2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
