"""The model benchmark: its FLOP counts against PyTorch's own counter, and what it prints."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from bench.model import vit_decision_gflop, vit_gflop
from grainctl.model import build_model, preset
from grainctl.representations import ActionGrid, action_images

_CFG = dataclasses.replace(preset("paper"), depth=2, width=96, heads=2, mlp_dim=128, head_hidden=64)


def _counted_gflop(fn: object) -> float:
    # the math attention is made of counted matmuls; the fused CPU kernels are not counted
    with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as fc:
        fn()  # type: ignore[operator]
    return fc.get_total_flops() / 1e9


def test_the_decision_s_flops_are_those_the_vit_computes() -> None:
    model = build_model(_CFG).eval()
    grid = ActionGrid()
    obs, pos = torch.rand(3, 6, 128, 128), torch.rand(3, 2)
    acts = torch.from_numpy(action_images(grid)).float()
    axy = torch.from_numpy(grid.centers()).float()
    counted = _counted_gflop(lambda: model.decide(obs, pos, acts, axy))
    assert abs(counted - vit_decision_gflop(_CFG, 3, 15)) < 1e-6 * counted
    # one full forward per candidate (every block over every token) computes more
    assert vit_gflop(_CFG, 45) > 1.5 * counted


def test_a_full_forward_computes_all_but_the_last_block_s_other_tokens() -> None:
    model = build_model(_CFG).eval()
    images, pos, axy = torch.rand(4, 7, 128, 128), torch.rand(4, 2), torch.rand(4, 2)
    counted = _counted_gflop(lambda: model(images, pos, axy))
    t, c, m = 65, _CFG.width, _CFG.mlp_dim
    # per candidate: the last block's query, attention, projection and MLP, for 64 tokens
    skipped = 4 * 64 * (2 * c * c + 2 * 2 * t * c + 2 * c * c + 2 * 2 * c * m) / 1e9
    assert abs(counted - (vit_gflop(_CFG, 4) - skipped)) < 1e-6 * counted


@pytest.mark.slow
def test_the_benchmark_prints_what_the_targets_are_judged_on() -> None:
    from bench.model import run
    from grainctl.model.precision import inference_path

    out = run(quick=True)
    assert out["dtype"] == inference_path().name  # the decisions' own path
    assert set(out["cpu"]["flags"]) >= (
        {"bf16"}
        if out["cpu"]["machine"] == "aarch64"
        else {
            "avx2",
            "avx512f",
            "avx512_bf16",
            "amx_bf16",
        }
    )
    for key in ("paper_decision_ms_p50", "small_decision_ms_p50", "matmul_peak_gflops"):
        assert out[key] > 0, key
    assert out["paper_gflop_per_decision"] < out["paper_gflop_full_forward"]
    for key in ("decision_efficiency", "plain_transformer_efficiency"):
        assert 0.0 < out[key] < 1.5, (key, out[key])  # above 1: a wrong count or peak
    assert 0.0 <= out["fast_vs_fp32_max_diff_cm"] < 1.0
    assert out["bf16_vs_fp32_max_diff_cm"] == out["fast_vs_fp32_max_diff_cm"]  # the old name
    assert out["train_samples_per_s"]["paper"] > 0 and out["train_samples_per_s"]["small"] > 0
