"""The evaluation's report (``grainctl evaluate``, :mod:`grainctl.trials.evaluate`):
the measures per task and method (paper Table 1) with their Wilson intervals, the
markdown table, ``report.md`` / ``report.json``, and one trajectory plot per trial.
Lengths in cm (slope frame); plots are BGR PNG at :data:`_PX_PER_CM`.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from grainctl.errors import EvaluateError
from grainctl.policy.methods import METHOD_LABELS as _LABELS
from grainctl.store.records import jsonable
from grainctl.trials.tasks import SPECS, TASKS
from rigspec.tank import TANK_CM

if TYPE_CHECKING:
    from grainctl.store import StepRecord, TrialStore
    from grainctl.trials.evaluate import EvaluateResult
    from grainctl.trials.outcome import TrialOutcome
    from grainctl.trials.runner import TrialRunner

METHOD_LABELS = {**_LABELS, "oracle": "Oracle (perfect model)"}


# --- measures ---------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % for ``z`` 1.96)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    mean = float(statistics.fmean(values))
    std = float(statistics.pstdev(values)) if len(values) > 1 else 0.0
    return mean, std


def summarize(outcomes: Sequence[TrialOutcome]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{task: {method: {success_rate, ci95, n, mae_pred_cm, mae_pred_std_cm,
    mae_final_cm, mae_final_std_cm, trials, successes}}}``; ``ci95`` is the Wilson
    interval of the success rate, ``n`` the trials (as ``trials``)."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    cells: dict[tuple[str, str], list[TrialOutcome]] = {}
    for o in outcomes:
        cells.setdefault((o.task, o.method), []).append(o)
    for (task, method), runs in cells.items():
        preds = [e for o in runs for e in o.pred_errors_cm]
        finals = [o.mae_final_cm for o in runs if o.mae_final_cm is not None]
        ok = sum(1 for o in runs if o.success)
        mp, sp = _mean_std(preds)
        mf, sf = _mean_std(finals)
        out.setdefault(task, {})[method] = {
            "success_rate": ok / len(runs),
            "ci95": list(wilson_interval(ok, len(runs))),
            "n": len(runs),
            "mae_pred_cm": mp,
            "mae_pred_std_cm": sp,
            "mae_final_cm": mf,
            "mae_final_std_cm": sf,
            "trials": len(runs),
            "successes": ok,
        }
    return out


def _cm(mean: float | None, std: float | None) -> str:
    return "N/A" if mean is None else f"{mean:.2f} (± {std or 0.0:.2f})"


def markdown_table(summary: dict[str, dict[str, dict[str, Any]]], methods: Sequence[str]) -> str:
    lines = [
        "| Task | Method | MAE pred† (cm) | MAE final§ (cm) | Success rate | 95 % interval‡ |",
        "|---|---|---|---|---|---|",
    ]
    for task in TASKS:
        if task not in summary:
            continue
        for m in methods:
            c = summary[task].get(m)
            if c is None:
                continue
            lines.append(
                f"| {SPECS[task].description} | {METHOD_LABELS.get(m, m)} | "
                f"{_cm(c['mae_pred_cm'], c['mae_pred_std_cm'])} | "
                f"{_cm(c['mae_final_cm'], c['mae_final_std_cm'])} | "
                f"{100 * c['success_rate']:.0f}% ({c['successes']}/{c['trials']}) | "
                f"{100 * c['ci95'][0]:.0f}-{100 * c['ci95'][1]:.0f}% |"
            )
    lines += [
        "",
        "† predicted vs perceived centre after the chosen excavation (every prediction); "
        "§ final centre vs (last) target, per trial; mean (± std); "
        "‡ Wilson score interval of the success rate.",
    ]
    return "\n".join(lines)


# --- the trajectory plot ----------------------------------------------------------------

_PX_PER_CM = 12
_MIN_WIDTH_PX = 440
_COLOURS = [(200, 80, 20), (30, 130, 230), (150, 40, 160), (20, 160, 160)]  # BGR


def trajectory_png(
    steps: Sequence[StepRecord],
    outcome: TrialOutcome,
    candidates: Sequence[tuple[int, float, float]],
    regions: Sequence[tuple[float, float, float, float]],
    success_cm: float = 2.5,
) -> bytes:
    """A plain slope diagram of one trial (PNG): the action space (grey boxes), the
    candidates (grey crosses), the targets (shaded squares, ``success_cm`` half-side),
    each obstacle's start (circle), path (line through its perceived centres) and end
    (filled dot), and the predictions for each chosen action (small green dots)."""
    import cv2

    paths: list[list[tuple[float, float]]] = [[] for _ in outcome.targets]
    preds: list[tuple[float, float]] = []
    ids: list[int] = []
    for s in steps:
        rec = s.decision
        if rec is None:
            continue
        ids = list(rec.obstacle_ids or ids)
        pos = rec.positions or {}
        for i, ident in enumerate(ids):
            p = pos.get(ident)
            if p is not None and i < len(paths):
                paths[i].append(p)
        preds.extend(rec.chosen_predictions().values())
    pts = [p for path in paths for p in path] + [t for ts in outcome.targets for t in ts]
    pts += [(u, v) for _, u, v in candidates] + preds
    us = [p[0] for p in pts] or [TANK_CM / 2]
    vs = [p[1] for p in pts] or [TANK_CM / 2]
    u0, u1 = max(min(us) - 6, 0.0), min(max(us) + 6, TANK_CM)
    v0, v1 = max(min(vs) - 6, 0.0), min(max(vs) + 6, TANK_CM)
    k = _PX_PER_CM
    if (u1 - u0) * k < _MIN_WIDTH_PX:  # room for the captions
        pad = (_MIN_WIDTH_PX / k - (u1 - u0)) / 2.0
        u0, u1 = u0 - pad, u1 + pad
    w, h = round((u1 - u0) * k), round((v1 - v0) * k) + 40
    img = np.full((h, w, 3), 245, np.uint8)

    def px(p: tuple[float, float]) -> tuple[int, int]:
        return round((p[0] - u0) * k), round((p[1] - v0) * k) + 40

    for bu0, bv0, bu1, bv1 in regions:
        cv2.rectangle(img, px((bu0, bv0)), px((bu1, bv1)), (200, 200, 200), 1)
    shade = img.copy()
    for ts in outcome.targets:
        for j, t in enumerate(ts):
            a, b = (t[0] - success_cm, t[1] - success_cm), (t[0] + success_cm, t[1] + success_cm)
            cv2.rectangle(
                shade, px(a), px(b), (90, 90, 235) if j == len(ts) - 1 else (160, 160, 240), -1
            )
    cv2.addWeighted(shade, 0.45, img, 0.55, 0, img)
    for i, ts in enumerate(outcome.targets):
        col = _COLOURS[i % len(_COLOURS)]
        for j, t in enumerate(ts):
            a, b = (t[0] - success_cm, t[1] - success_cm), (t[0] + success_cm, t[1] + success_cm)
            cv2.rectangle(img, px(a), px(b), col, 1)
            label = f"{'pq'[j]}{i}" if len(ts) > 1 else f"T{i}"
            org = px((t[0] - success_cm + 0.2, t[1] - success_cm + 1.2))
            cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA)
    for _, u, v in candidates:
        c = px((u, v))
        cv2.drawMarker(img, c, (150, 150, 150), cv2.MARKER_CROSS, 8, 1)
    for p in preds:
        cv2.circle(img, px(p), 2, (40, 170, 40), -1, cv2.LINE_AA)
    for i, path in enumerate(paths):
        if not path:
            continue
        col = _COLOURS[i % len(_COLOURS)]
        cv2.circle(img, px(path[0]), round(2.5 * k), col, 1, cv2.LINE_AA)
        if len(path) > 1:
            cv2.polylines(
                img, [np.array([px(p) for p in path], np.int32)], False, col, 1, cv2.LINE_AA
            )
        cv2.circle(img, px(path[-1]), 4, col, -1, cv2.LINE_AA)
    verdict = {True: "success", False: "failure", None: outcome.status}[outcome.success]
    dists = ", ".join("--" if d is None else f"{d:.1f}" for d in outcome.final_distances_cm)
    text = f"{outcome.task} / {outcome.method} / trial {outcome.trial_id}: {verdict}"
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    sub = f"{outcome.steps} excavations, stop {outcome.stop}, final {dists} cm"
    cv2.putText(img, sub, (6, 33), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise EvaluateError("cannot encode a trajectory plot")
    return buf.tobytes()


def write_report(result: EvaluateResult, out: Path) -> dict[str, Any]:
    """``report.md`` and ``report.json`` in ``out``; returns the JSON document."""
    summary = result.summary()
    doc = {
        "summary": summary,
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(result.config).items()},
        "wall_s": result.wall_s,
        "sim_s": result.sim_s,
        "sim_speedup": result.sim_s / result.wall_s if result.wall_s > 0 else None,
        "faults_between_trials": result.idle_faults,
        # per task whose draws the oracle checks: draws tried and rejected
        "feasibility": result.feasibility,
        "faulted_trials": [
            {"trial_id": o.trial_id, "task": o.task, "method": o.method, "reason": o.reason}
            for o in result.faulted
        ],
        "trials": [
            {
                "trial_id": o.trial_id,
                "task": o.task,
                "method": o.method,
                "status": o.status,
                "success": o.success,
                "steps": o.steps,
                "stop": o.stop,
                "targets": o.targets,
                "final_cm": o.final_cm,
                "final_distances_cm": o.final_distances_cm,
                "true_final_distances_cm": o.true_final_distances_cm,
                "mae_pred_cm": o.mae_pred_cm,
                "mae_final_cm": o.mae_final_cm,
                "wall_s": o.wall_s,
                "sim_s": o.sim_s,
            }
            for o in result.outcomes
        ],
    }
    out.mkdir(parents=True, exist_ok=True)

    (out / "report.json").write_text(json.dumps(jsonable(doc), indent=2) + "\n")
    cfg = result.config
    rig = "the world excavated directly (--fast)" if cfg.fast else f"speedup {cfg.speedup:g}"
    md = [
        "# Manipulation on the simulated rig",
        "",
        f"{cfg.trials} trials per method and task, seed {cfg.seed}, {rig}, at most "
        f"{cfg.max_steps} excavations.",
        "",
        markdown_table(summary, cfg.methods),
        "",
    ]
    for task, f in result.feasibility.items():
        md.append(
            f"{task}: the oracle completed {f['checked'] - f['rejected']} of {f['checked']} "
            f"drawn placements; the {f['rejected']} others were drawn again."
        )
    md += trials_table(result.outcomes, plots=cfg.plots)
    (out / "report.md").write_text("\n".join(md))
    return doc


def trials_table(outcomes: list[TrialOutcome], *, plots: bool) -> list[str]:
    """``report.md``'s lines on each trial: its outcome and its trajectory plot."""
    if not outcomes:
        return []
    lines = [
        "",
        "## Trials",
        "",
        "| trial | task | method | outcome | excavations | final distance cm | plot |",
        "|---|---|---|---|---|---|---|",
    ]
    for o in outcomes:
        verdict = {True: "success", False: "failure", None: o.status}[o.success]
        dists = ", ".join("--" if d is None else f"{d:.1f}" for d in o.final_distances_cm)
        plot = f"[plot](plots/{plot_name(o)})" if plots else ""
        lines.append(
            f"| {o.trial_id} | {o.task} | {o.method} | {verdict} | {o.steps} | {dists} | {plot} |"
        )
    return [*lines, ""]


def plot_name(outcome: TrialOutcome) -> str:
    """The file name of a trial's trajectory plot in ``plots/``."""
    return f"{outcome.task}-{outcome.trial_id:05d}-{outcome.method}.png"


def plot_trial(store: TrialStore, outcome: TrialOutcome, runner: TrialRunner, out: Path) -> Path:
    steps = store.steps(outcome.trial_id)
    cands = [(c.index, c.at_cm[0], c.at_cm[1]) for c in runner.candidates]
    png = trajectory_png(steps, outcome, cands, runner.workspace.regions, runner.options.success_cm)
    out.mkdir(parents=True, exist_ok=True)
    path = out / plot_name(outcome)
    path.write_bytes(png)
    return path
