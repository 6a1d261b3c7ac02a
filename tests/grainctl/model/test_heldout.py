"""The held-out benchmark and the label frames, on a tiny synthetic release folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from bench import heldout
from grainctl.cli import main as grainctl_main
from grainctl.data.synthetic import synthetic_release
from grainctl.model.checkpoint import load_checkpoint
from grainctl.model.train import train, view_label_map
from grainctl.model.train_config import TrainConfig
from grainctl.representations import Preprocessing


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthetic_release(tmp_path_factory.mktemp("syn") / "r", n_trials=7, steps=5, seed=4)


def test_heldout_reports_each_split_and_the_mean(synth: Path, tmp_path: Path) -> None:
    out = tmp_path / "ck"
    result = heldout.run(
        data=[str(synth)], seeds=(0, 1), epochs=2, ensemble=2, threads=1, out_dir=str(out)
    )
    assert [r["split_seed"] for r in result["per_seed"]] == [0, 1]
    for row in result["per_seed"]:
        assert row["n_trials"]["train"] + row["n_trials"]["val"] + row["n_trials"]["test"] == 7
        assert row["ratio"] == pytest.approx(row["mae_cm"] / row["no_motion_mae_cm"])
        assert row["median_motion_ratio"] == pytest.approx(
            row["median_motion_mae_cm"] / row["no_motion_mae_cm"]
        )
        # Averaging predictions cannot do worse than the members' mean error.
        assert row["ratio"] <= row["member_ratio"] + 1e-6
        assert len(row["members"]) == 2 and all(1 <= e <= 2 for e in row["best_epochs"])
    mean = result["mean"]
    assert mean["ratio"] == pytest.approx(sum(r["ratio"] for r in result["per_seed"]) / 2)
    # The kept checkpoints: the ensemble, and each member with its own seed.
    ck = load_checkpoint(out / "small-split1.pt")
    assert ck.config.arch == "ensemble" and ck.config.size == 2  # type: ignore[union-attr]
    assert ck.train["split_seed"] == 1 and ck.metrics["split"]["test"]
    member = load_checkpoint(out / "small-split1.members" / "m1.pt")
    assert member.train["split_seed"] == 1 and member.train["seed"] == 1
    # Fine-tuning an ensemble from one: member j starts from member j.
    ft = tmp_path / "ft.pt"
    cfg = TrainConfig.for_preset(
        "small",
        data=(str(synth),),
        out=str(ft),
        epochs=1,
        lr=1e-12,
        ensemble=2,
        init_from=str(out / "small-split1.pt"),
        progress=False,
        threads=1,
    )
    train(cfg)
    tuned = load_checkpoint(ft)
    assert tuned.provenance["init_from"]["path"] == str(out / "small-split1.pt")
    for j in range(2):
        key = f"members.{j}.stages.0.0.0.weight"
        torch.testing.assert_close(tuned.state_dict[key], ck.state_dict[key])
    assert not torch.equal(
        ck.state_dict["members.0.stages.0.0.0.weight"],
        ck.state_dict["members.1.stages.0.0.0.weight"],
    )


def test_bench_heldout_runs_from_the_command_line(
    synth: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["bench", "heldout", "--json", "--data", str(synth), "--seeds", "2", "--epochs", "1"]
    assert grainctl_main([*argv, "--threads", "1"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["seeds"] == [2] and result["epochs"] == 1
    assert result["ensemble"] == 3  # the small preset trains as an ensemble of 3
    assert set(result["mean"]) >= {"mae_cm", "no_motion_mae_cm", "ratio", "median_motion_ratio"}
    assert "split 2: mae" in captured.err
    assert grainctl_main(["bench", "model", "--data", str(synth)]) == 2
    assert "takes no options" in capsys.readouterr().err


def test_view_labels_place_the_position_channel_in_the_depth_view(
    synth: Path, tmp_path: Path
) -> None:
    pre = Preprocessing()
    sx, ox, sy, oy = view_label_map(pre)
    x0, y0, x1, y1 = pre.crop
    # A depth pixel u is labelled (u - x0) / (x1 - x0) units; the crop's first and last
    # pixel centres land symmetrically about the model image's centre.
    for scale, offset, n in ((sx, ox, x1 - x0), (sy, oy, y1 - y0)):
        first = 0 / n * pre.cm_per_unit * scale + offset
        last = (n - 1) / n * pre.cm_per_unit * scale + offset
        assert first + last == pytest.approx(pre.image_size - 1)
        assert last - first == pytest.approx((n - 1) * pre.image_size / n)
    out = tmp_path / "v.pt"
    cfg = TrainConfig.for_preset(
        "small", data=(str(synth),), out=str(out), epochs=1, progress=False, threads=1, ensemble=1
    )
    train(TrainConfig(**{**cfg.__dict__, "labels": "view"}))
    ck = load_checkpoint(out)
    assert ck.preprocessing.label_to_view == pytest.approx((sx, ox, sy, oy))
    assert ck.config.px_per_cm == pytest.approx((sx, sy))  # type: ignore[union-attr]
    assert ck.provenance["labels"] == "view" and ck.train["labels"] == "view"
    with pytest.raises(ValueError, match="labels"):
        TrainConfig(labels="camera")
