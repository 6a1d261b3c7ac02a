"""Checkpoints describe themselves, round-trip, and fail clearly."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from grainctl.errors import GrainctlError
from grainctl.model import build_model, preset
from grainctl.model.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    load_model,
    save_checkpoint,
)
from grainctl.representations import Preprocessing


def _ckpt() -> Checkpoint:
    torch.manual_seed(0)
    cfg = preset("small")
    model = build_model(cfg)
    torch.nn.init.normal_(model.head.fc2.weight, std=0.1)
    return Checkpoint(
        config=cfg,
        state_dict=model.state_dict(),
        preprocessing=Preprocessing(near_mm=540.0, cm_per_unit=41.0),
        preset="small",
        provenance={"source": "/data/x", "fingerprint": "abc", "trials": ["a", "b"]},
        metrics={"val": {"mae_cm": 0.5}, "split": {"test": ["b"]}},
        train={"epochs": 3},
    )


def test_round_trip_keeps_config_preprocessing_provenance_and_weights(tmp_path: Path) -> None:
    ck = _ckpt()
    path = save_checkpoint(tmp_path / "sub" / "m.pt", ck)
    assert sorted(p.name for p in path.parent.iterdir()) == ["m.pt"]  # no temp file left
    back = load_checkpoint(path)
    assert back.config == ck.config and back.preset == "small"
    assert back.preprocessing == ck.preprocessing
    assert back.preprocessing.grid.n_actions == 15
    assert back.provenance["trials"] == ["a", "b"] and back.metrics["val"]["mae_cm"] == 0.5
    assert back.created
    model, _ = load_model(path)
    ref = build_model(ck.config)
    ref.load_state_dict(ck.state_dict)
    ref.eval()
    x = torch.rand(2, 7, 128, 128)
    pos, axy = torch.rand(2, 2) * 30, torch.rand(2, 2) * 100
    with torch.no_grad():
        torch.testing.assert_close(model(x, pos, axy), ref(x, pos, axy))
    assert not model.training


def test_missing_checkpoint_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.pt"
    with pytest.raises(CheckpointError, match=r"not found: .*absent\.pt"):
        load_checkpoint(path)
    assert issubclass(CheckpointError, GrainctlError)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "foreign", "empty"])
def test_corrupt_checkpoints_raise_a_clear_error(tmp_path: Path, damage: str) -> None:
    good = save_checkpoint(tmp_path / "good.pt", _ckpt())
    path = tmp_path / f"{damage}.pt"
    if damage == "garbage":
        path.write_bytes(b"\x00not a checkpoint" * 100)
    elif damage == "truncated":
        path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif damage == "foreign":
        torch.save({"weights": torch.zeros(3)}, path)
    else:
        path.write_bytes(b"")
    with pytest.raises(CheckpointError, match=str(path.name)):
        load_checkpoint(path)


def test_weights_that_do_not_fit_the_config_are_reported(tmp_path: Path) -> None:
    ck = _ckpt()
    ck.state_dict = {k: v for k, v in ck.state_dict.items() if not k.startswith("head")}
    path = save_checkpoint(tmp_path / "partial.pt", ck)
    with pytest.raises(CheckpointError, match=r"partial\.pt: weights do not match"):
        load_model(path)
