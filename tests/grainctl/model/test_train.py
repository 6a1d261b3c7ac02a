"""Training end to end on a tiny synthetic release folder: loss, resume, eval, DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from grainctl.data import load_dataset
from grainctl.data.synthetic import synthetic_release
from grainctl.model.checkpoint import load_checkpoint, load_model
from grainctl.model.cli import main as model_cli
from grainctl.model.train import last_path, shift_across, train
from grainctl.model.train_config import TrainConfig, TrainError

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthetic_release(tmp_path_factory.mktemp("syn") / "r", n_trials=7, steps=6, seed=3)


@pytest.fixture(scope="module")
def trained(synth: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("run") / "m.pt"
    cfg = TrainConfig.for_preset(
        "small",
        data=(str(synth),),
        out=str(out),
        epochs=16,
        lr=3e-3,
        progress=False,
        threads=1,
        ensemble=1,
    )
    return out, train(cfg)


def test_tiny_training_run_decreases_the_loss(trained: tuple[Path, dict]) -> None:
    out, result = trained
    hist = [h["train_loss_cm"] for h in result["history"]]
    assert len(hist) == 16
    assert min(hist[-3:]) < 0.8 * hist[0]
    assert result["split"]["test"] and not set(result["split"]["test"]) & set(
        result["split"]["train"]
    )
    ckpt = load_checkpoint(out)
    assert ckpt.preset == "small" and ckpt.train["epochs"] == 16
    assert ckpt.provenance["n_samples"] == 35 and ckpt.provenance["fingerprint"]
    assert ckpt.metrics["best_epoch"] == result["best_epoch"]
    assert ckpt.preprocessing.cm_per_unit == 40.0
    assert last_path(out).is_file() and load_checkpoint(last_path(out)).resume["epoch"] == 16


def test_resume_continues_where_the_last_checkpoint_stopped(synth: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.pt"
    base = dict(data=(str(synth),), out=str(out), progress=False, threads=1, seed=5, ensemble=1)
    train(TrainConfig.for_preset("small", epochs=2, **base))
    first = load_checkpoint(last_path(out)).resume["history"]
    result = train(TrainConfig.for_preset("small", epochs=3, resume=True, **base))
    assert result["epochs_run"] == 3
    assert result["history"][:2] == first
    other = synthetic_release(tmp_path / "other", n_trials=3, steps=4, seed=9)
    bad = dict(base, data=(str(other),))
    with pytest.raises(TrainError, match="other data"):
        train(TrainConfig.for_preset("small", epochs=4, resume=True, **bad))
    with pytest.raises(TrainError, match="cannot resume"):
        train(
            TrainConfig.for_preset(
                "small", epochs=4, resume=True, **dict(base, out=str(tmp_path / "n.pt"))
            )
        )


def test_eval_model_reports_model_and_no_motion_errors_and_plots(
    trained: tuple[Path, dict], synth: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, result = trained
    plot = tmp_path / "p.png"
    args = ["eval-model", "--checkpoint", str(out), "--data", str(synth), "--json"]
    assert model_cli([*args, "--split", "test", "--plot", str(plot)]) == 0
    rep = json.loads(capsys.readouterr().out)
    for key in ("n_pairs", "mae_cm", "euclid_cm", "no_motion_mae_cm", "no_motion_euclid_cm"):
        assert isinstance(rep[key], int | float)
    assert rep["n_pairs"] == result["test"]["n_pairs"]
    assert rep["model"]["arch"] == "cnn" and rep["model"]["labels"] == "release"
    assert rep["model"]["trained_on"] and "note" not in rep["model"]
    assert rep["mae_cm"] == pytest.approx(result["test"]["mae_cm"], rel=1e-4)
    assert sum(a["n"] for a in rep["per_action"].values()) == rep["n_pairs"]
    # The model's predictions depend on the action (the synthetic motion does).
    assert rep["action_spread_cm"] > 0.0
    assert rep["action_spread_cm"] == pytest.approx(result["test"]["action_spread_cm"], rel=1e-3)
    img = cv2.imread(str(plot))
    assert img is not None and img.shape[0] == 384 and img.shape[1] % 384 == 0
    assert model_cli([*args]) == 0
    assert json.loads(capsys.readouterr().out)["n_pairs"] == len(load_dataset(synth).dataset)
    assert (
        model_cli(["eval-model", "--checkpoint", str(tmp_path / "x.pt"), "--data", str(synth)]) == 2
    )
    assert "checkpoint not found" in capsys.readouterr().err


def test_two_process_torchrun_on_cpu(synth: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp.pt"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",  # torchrun
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "grainctl.model.cli",
        "train",
        "--preset",
        "small",
        "--ensemble",
        "1",
        "--data",
        str(synth),
        "--epochs",
        "2",
        "--out",
        str(out),
        "--threads",
        "1",
        "--no-progress",
        "--json",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["world_size"] == 2 and result["epochs_run"] == 2
    assert load_checkpoint(out).metrics["world_size"] == 2


def test_fine_tuning_starts_from_a_checkpoint(
    trained: tuple[Path, dict], synth: Path, tmp_path: Path
) -> None:
    src, _ = trained
    base = dict(data=(str(synth),), progress=False, threads=1, epochs=1, ensemble=1)
    result = train(
        TrainConfig.for_preset("small", out=str(tmp_path / "ft.pt"), init_from=str(src), **base)
    )
    assert load_checkpoint(tmp_path / "ft.pt").provenance["init_from"]["path"] == str(src)
    assert result["epochs_run"] == 1
    with pytest.raises(TrainError, match="do not fit"):
        train(
            TrainConfig.for_preset(
                "small-vit", out=str(tmp_path / "x.pt"), init_from=str(src), **base
            )
        )


def test_shifting_across_the_slope_moves_images_actions_and_positions_together() -> None:
    images = torch.zeros((2, 7, 8, 10), dtype=torch.uint8)  # (B, C, H, W)
    images[:, :, 3, 4] = 200  # a mark at column 4
    images[:, :, 5, 0] = 90  # and one on the left edge
    pos = torch.tensor([[10.0, 5.0], [12.0, 6.0]])
    target = pos + torch.tensor([[0.5, 2.0], [0.0, 1.0]])
    axy = torch.tensor([[64.0, 72.0], [80.0, 88.0]])
    out, pos2, axy2, target2 = shift_across(images, pos, axy, target, torch.tensor([3, -2]), 2.0)
    assert out[0, :, 3, 7].eq(200).all() and out[0, :, 3, 4].eq(0).all()
    assert out[1, :, 3, 2].eq(200).all()
    assert out[0, :, 5, :4].eq(90).all()  # the edge column repeated into the gap
    torch.testing.assert_close(pos2, torch.tensor([[11.5, 5.0], [11.0, 6.0]]))
    torch.testing.assert_close(axy2, torch.tensor([[67.0, 72.0], [78.0, 88.0]]))
    torch.testing.assert_close(target2 - pos2, target - pos)  # the displacement is kept


def test_training_with_shifts(synth: Path, tmp_path: Path) -> None:
    base = dict(data=(str(synth),), progress=False, threads=1, epochs=2, ensemble=1)
    result = train(TrainConfig.for_preset("small", out=str(tmp_path / "s.pt"), shift_px=4, **base))
    assert load_checkpoint(tmp_path / "s.pt").train["shift_px"] == 4
    assert result["epochs_run"] == 2
    with pytest.raises(ValueError, match="shift_px"):
        TrainConfig.for_preset("small", shift_px=-1)


def test_the_largest_moves_share_of_the_error() -> None:
    import numpy as np

    from grainctl.model.evaluate import largest_moves

    pos = np.zeros((40, 2))
    truth = np.zeros((40, 2))
    truth[:, 1] = 1.0  # every pair moves 1 cm downhill
    truth[0, 1] = 9.0  # the top 5 %: 2 of 40 pairs
    truth[1, 1] = 5.0
    pred = truth.copy()
    pred[:2] = 0.0  # a model that misses the two big moves entirely
    pred[2:, 1] = 0.5  # and halves the others
    out = largest_moves(pred, pos, truth)
    assert out["top5_moves_share_of_no_motion"] == pytest.approx(14 / 52)
    assert out["top5_moves_share_of_error"] == pytest.approx(14 / (14 + 19))
    assert out["ratio_without_top5_moves"] == pytest.approx(0.5)
    assert largest_moves(pos, pos, pos) == {}  # nothing moved


def test_keeping_the_last_epoch(synth: Path, tmp_path: Path) -> None:
    cfg = TrainConfig.for_preset(
        "small",
        data=(str(synth),),
        out=str(tmp_path / "m.pt"),
        epochs=3,
        progress=False,
        threads=1,
        ensemble=1,
        keep="last",
    )
    result = train(cfg)
    assert result["best_epoch"] == 2 and "val_mae_cm" in result["history"][0]
    assert load_checkpoint(tmp_path / "m.pt").train["keep"] == "last"
    with pytest.raises(ValueError, match="keep"):
        TrainConfig(keep="first")


def test_a_quantile_model_s_interval_is_scaled_to_cover_80_percent_of_held_out_trials(
    synth: Path, tmp_path: Path
) -> None:
    from grainctl.model import build_model, preset
    from grainctl.model.checkpoint import Checkpoint, load_model, save_checkpoint
    from grainctl.model.evaluate import calibrate_levels, level_metrics, predict

    data = load_dataset([synth])
    ds = data.dataset
    torch.manual_seed(0)
    model = build_model(preset("small-quantile")).eval()
    torch.nn.init.normal_(model.head.fc2.weight, std=0.05)
    taus = model.levels
    truth = ds.target_cm.numpy()
    before = level_metrics(predict(model, ds, levels=True), taus, truth)["coverage_80"]
    median = predict(model, ds)
    scale = calibrate_levels(model, ds)
    assert scale is not None and model.level_scale.tolist() == pytest.approx(list(scale))
    q = predict(model, ds, levels=True)  # (N, L, 2)
    after = level_metrics(q, taus, truth)["coverage_80"]
    # the conformal quantile: at least 80 % per axis, at most one coordinate more
    assert 0.8 <= after <= 0.8 + 1.0 / len(ds) + 1e-9, (before, after)
    torch.testing.assert_close(torch.from_numpy(predict(model, ds)), torch.from_numpy(median))
    assert (q[:, 1:] >= q[:, :-1]).all()  # the levels still never cross
    # kept by the checkpoint; one written before the factor existed loads it as 1
    ck = Checkpoint(model.cfg, model.state_dict(), data.preprocessing, preset="small-quantile")
    loaded, _ = load_model(save_checkpoint(tmp_path / "q.pt", ck))
    assert loaded.level_scale.tolist() == pytest.approx(list(scale))
    old = {k: v for k, v in model.state_dict().items() if k != "level_scale"}
    save_checkpoint(tmp_path / "old.pt", Checkpoint(model.cfg, old, data.preprocessing))
    assert load_model(tmp_path / "old.pt")[0].level_scale.tolist() == [1.0, 1.0]
    assert calibrate_levels(build_model(preset("small")), ds) is None  # a point model


def test_training_a_quantile_model_fits_its_interval_on_the_validation_trials(
    synth: Path, tmp_path: Path
) -> None:
    base = dict(data=(str(synth),), progress=False, threads=1, epochs=2, ensemble=2)
    fitted = train(TrainConfig.for_preset("small-quantile", out=str(tmp_path / "a.pt"), **base))
    assert fitted["level_scale_from"] == "validation"
    assert fitted["val"]["coverage_80"] >= 0.8
    model = load_model(tmp_path / "a.pt")[0]
    for member in model.members:
        assert member.level_scale.tolist() == pytest.approx(fitted["level_scale"])
    given = train(
        TrainConfig.for_preset(
            "small-quantile", out=str(tmp_path / "b.pt"), level_scale=(1.5, 2.0), **base
        )
    )
    assert given["level_scale"] == [1.5, 2.0] and given["level_scale_from"] == "given"
    assert load_model(tmp_path / "b.pt")[0].members[1].level_scale.tolist() == [1.5, 2.0]
    with pytest.raises(ValueError, match="level_scale"):
        TrainConfig.for_preset("small-quantile", level_scale=(1.0, 0.0))
