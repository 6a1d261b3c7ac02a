from __future__ import annotations

import io
import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from grainctl.cli import main
from grainctl.resources import SHIPPED_MODELS
from grainctl.trials.evaluate import (
    EvalProgress,
    EvaluateConfig,
    EvaluateError,
    build_policies,
    check_checkpoints,
    schedule,
)
from grainctl.trials.outcome import TrialOutcome
from grainctl.trials.report import markdown_table, summarize

ROOT = Path(__file__).resolve().parents[3]
SHIPPED = SHIPPED_MODELS["grain-release-small"]


def _outcome(method: str, success: bool, final: float, preds: tuple[float, ...]) -> TrialOutcome:
    return TrialOutcome(
        trial_id=1,
        task="single",
        method=method,
        status="completed",
        success=success,
        steps=len(preds),
        stop="reached",
        reason="reached",
        targets=(((30.0, 33.0),),),
        final_cm=((30.0, 33.0 + final),),
        final_distances_cm=(final,),
        mae_pred_cm=float(np.mean(preds)) if preds else None,
        mae_final_cm=final,
        pred_errors_cm=preds,
    )


def test_the_schedule_is_balanced_shuffled_and_seeded() -> None:
    cfg = EvaluateConfig(tasks=("single", "multi"), trials=5, seed=3)
    order = schedule(cfg, "single")
    assert Counter(m for m, _ in order) == {m: 5 for m in cfg.methods}
    assert [m for m, _ in order] != [m for m in cfg.methods for _ in range(5)]
    assert schedule(cfg, "single") == order
    assert schedule(cfg, "multi") != order
    seeds = [s for _, s in order] + [s for _, s in schedule(cfg, "multi")]
    assert len(set(seeds)) == len(seeds)  # every trial its own placement


def test_config_rejects_bad_values_by_name() -> None:
    with pytest.raises(ValueError, match="tasks"):
        EvaluateConfig(tasks=("juggle",))
    with pytest.raises(ValueError, match="methods"):
        EvaluateConfig(methods=("magic",))
    with pytest.raises(ValueError, match="trials"):
        EvaluateConfig(trials=0)
    with pytest.raises(ValueError, match="plan_depth"):
        EvaluateConfig(plan_depth=3)
    with pytest.raises(ValueError, match="plan_samples"):
        EvaluateConfig(plan_samples="mean")


def test_summary_and_table_follow_the_paper() -> None:
    outs = [
        _outcome("grain", True, 1.0, (1.0, 2.0)),
        _outcome("grain", False, 3.0, (3.0,)),
        _outcome("baseline", True, 2.0, ()),
    ]
    s = summarize(outs)
    g = s["single"]["grain"]
    assert g["success_rate"] == 0.5 and g["trials"] == 2 and g["successes"] == 1
    assert g["mae_pred_cm"] == pytest.approx(2.0)  # over every prediction of the cell
    assert g["mae_pred_std_cm"] == pytest.approx(np.std([1.0, 2.0, 3.0]))
    assert g["mae_final_cm"] == pytest.approx(2.0) and g["mae_final_std_cm"] == pytest.approx(1.0)
    assert s["single"]["baseline"]["mae_pred_cm"] is None
    table = markdown_table(s, ("grain", "baseline"))
    assert (
        "| Single obstacle, single task | GRAIN | 2.00 (± 0.82) | 2.00 (± 1.00) | 50% (1/2) |"
        in table
    )
    assert "| Baseline | N/A |" in table


def test_progress_counts_successes_per_method() -> None:
    out = io.StringIO()
    p = EvalProgress(4, ("grain", "baseline"), stream=out, tty=False)
    p.start_task("multi")
    p.trial_done("grain", True)
    p.trial_done("baseline", False)
    assert "evaluate multi" in p.line() and "2/4" in p.line()
    assert "grain 1/1" in p.line() and "baseline 0/1" in p.line()


def test_a_missing_checkpoint_is_named() -> None:
    cfg = EvaluateConfig(methods=("grain",), checkpoint=Path("models/nope.pt"))
    with pytest.raises(EvaluateError, match=r"models/nope\.pt does not exist"):
        build_policies(cfg, calib=None)  # type: ignore[arg-type]
    # grain-plan takes its own model: the image checkpoint does not stand in for it
    plan = EvaluateConfig(methods=("grain", "grain-plan"), plan_checkpoint=Path("models/q.pt"))
    with pytest.raises(EvaluateError, match=r"plan checkpoint models/q\.pt .*--plan-checkpoint"):
        check_checkpoints(plan)


@pytest.mark.skipif(not SHIPPED.is_file(), reason="the shipped small checkpoint is absent")
def test_evaluate_command_writes_table_report_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "config.toml"
    config.write_text(
        "[sim]\nspeedup = 100.0\n[gantry]\nfeed_mm_min = 6000.0\n[legs]\nencoder_timeout_s = 0.3\n"
    )
    out = tmp_path / "eval"
    args = ["evaluate", "--config", str(config), "--task", "single", "--method", "baseline,grain"]
    args += ["--trials", "1", "--seed", "4", "--max-steps", "3", "--speedup", "100"]
    args += ["--checkpoint", str(SHIPPED), "--out", str(out), "--json", "--no-progress"]
    assert main(args) == 0
    doc: dict[str, Any] = json.loads(capsys.readouterr().out)
    cell = doc["single"]
    assert set(cell) == {"baseline", "grain"}
    for m in ("baseline", "grain"):
        assert cell[m]["trials"] == 1 and 0.0 <= cell[m]["success_rate"] <= 1.0
        assert cell[m]["mae_final_cm"] is not None
    assert cell["baseline"]["mae_pred_cm"] is None
    report = json.loads((out / "report.json").read_text())
    assert report["summary"] == doc and len(report["trials"]) == 2
    assert "| Single obstacle, single task | GRAIN |" in (out / "report.md").read_text()
    plots = sorted((out / "plots").glob("*.png"))
    assert len(plots) == 2 and all(p.stat().st_size > 1000 for p in plots)
    md = (out / "report.md").read_text()
    assert "## Trials" in md and all(f"[plot](plots/{p.name})" in md for p in plots)
    assert (out / "store" / "trials.sqlite").is_file()
