"""Dynamics-model benchmark on the CPU: one decision, its efficiency, accuracy, training.

``grainctl bench model --json`` (or ``python -m bench.model --json``) prints one object:

- ``dtype``: the decisions' number format, as :func:`grainctl.model.precision.inference_path`
  chooses it on this CPU (bf16 where native, else fp32); ``inference_reason`` why;
  ``cpu``: the processor's model name and the flags that decide it;
- ``paper_decision_ms_p50`` / ``small_decision_ms_p50``: one batched decision of 60
  candidates (15 actions x 4 obstacles), model in ``dtype`` (head in fp32), inference mode;
- ``paper_gflop_per_decision``: the matmul/conv/attention FLOPs that decision computes
  (the patch embedding split into its observation and action parts, the last block for
  the CLS token only: see ``ViTDynamics.decide``); ``paper_gflop_full_forward``: those
  of one full forward per candidate;
- ``matmul_peak_gflops``: the best matmul rate in ``dtype`` measured in this run, over square
  GEMMs and the decision's own GEMM shapes, with the same threads, each shape timed by
  its median with its runs interleaved with the decision's (so that both see the same
  load on a shared machine);
- ``decision_efficiency``: ``paper_gflop_per_decision / time / matmul_peak_gflops``;
- ``plain_transformer_efficiency``: the same for PyTorch's own ``nn.TransformerEncoder``
  at the paper's size (6 pre-norm blocks, width 768, 6 heads, MLP 3072, GELU as in the
  paper's ViT, weights in ``dtype``) over the decision's 60 x 65 tokens, timed in the same loop:
  a reference for what this CPU and PyTorch reach on such a model;
  ``plain_transformer_relu_efficiency`` with the layer's default activation, ReLU;
- ``fast_vs_fp32_max_diff_cm``: largest difference of a predicted centre, the decision
  path (``dtype``) vs fp32, over the decision inputs, for both presets (a release frame
  when present; the trained ``grainctl/models/grain-release-small.pt`` and
  ``runs/grain-release-paper.pt`` when present, else random weights); 0 where ``dtype`` is
  fp32. ``bf16_vs_fp32_max_diff_cm`` is the same number under its former name;
- ``train_samples_per_s_paper`` / ``train_samples_per_s_small``: training throughput
  (the training path of ``precision auto``: bf16 autocast where native, AdamW, L1).
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from grainctl.data.release import read_rgb
from grainctl.model import ViTConfig, build_model, preset
from grainctl.model.inference import decide, decision_inputs, prepare_for_inference
from grainctl.model.precision import InferencePath, inference_path
from grainctl.representations import ActionGrid, Preprocessing, action_images, to_model_size
from grainctl.resources import SHIPPED_MODELS

ROOT = Path(__file__).resolve().parents[1]
RELEASE = ROOT.parent / "shared" / "data" / "grain-release"
SMALL_CKPT = SHIPPED_MODELS["grain-release-small"]
PAPER_CKPT = ROOT / "runs" / "grain-release-paper.pt"


def vit_block_gflop(cfg: ViTConfig) -> float:
    """Multiply-adds x 2 of one block over one candidate's tokens (attention included)."""
    t, c, m = 1 + cfg.n_patches, cfg.width, cfg.mlp_dim
    return (2 * t * c * 3 * c + 2 * 2 * t * t * c + 2 * t * c * c + 2 * 2 * t * c * m) / 1e9


def vit_gflop(cfg: ViTConfig, batch: int) -> float:
    """Multiply-adds x 2 of one full forward per candidate: the patch embedding, every
    block over every token (attention included) and the head."""
    c = cfg.width
    patch = 2 * cfg.n_patches * cfg.in_channels * cfg.patch_size**2 * c
    head = 2 * (c * cfg.head_hidden + cfg.head_hidden * 2)
    return batch * ((patch + head) / 1e9 + cfg.depth * vit_block_gflop(cfg))


def vit_decision_gflop(cfg: ViTConfig, obstacles: int, actions: int) -> float:
    """Multiply-adds x 2 of what ``ViTDynamics.decide`` computes for an image-action ViT:
    the patch embedding's observation part per obstacle and action part per action, the
    first blocks over every token, the last block's keys and values over every token and
    the rest for the CLS token, and the head, per candidate."""
    t, n, pp = 1 + cfg.n_patches, cfg.n_patches, cfg.patch_size**2
    c, m = cfg.width, cfg.mlp_dim
    patch = 2 * n * pp * c * ((cfg.in_channels - 1) * obstacles + actions)
    last = 2 * t * c * 2 * c + 2 * c * c + 2 * 2 * t * c + 2 * c * c + 2 * 2 * c * m
    head = 2 * (c * cfg.head_hidden + cfg.head_hidden * 2)
    per_candidate = (cfg.depth - 1) * vit_block_gflop(cfg) + (last + head) / 1e9
    return patch / 1e9 + obstacles * actions * per_candidate


def _time(fn: Any, reps: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1000.0)
    return out


def _gemms(shapes: list[tuple[int, int, int]], dtype: torch.dtype) -> list[tuple[float, Any]]:
    """``(GFLOP, call)`` of one GEMM in ``dtype`` per ``(m, k, n)`` shape."""
    out = []
    for m, k, n in shapes:
        a = torch.randn(m, k, dtype=dtype)
        b = torch.randn(k, n, dtype=dtype)
        out.append((2 * m * k * n / 1e9, lambda a=a, b=b: torch.mm(a, b)))
    return out


def matmul_peak_gflops(shapes: list[tuple[int, int, int]], reps: int, dtype: torch.dtype) -> float:
    """Best GEMM rate in ``dtype`` over ``(m, k, n)`` shapes, each timed by its median."""
    with torch.inference_mode():
        gemms = _gemms(shapes, dtype)
        return max(g / (statistics.median(_time(f, reps)) / 1000.0) for g, f in gemms)


Inputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def _decision() -> Inputs:
    """One decision: 4 obstacles (the others masked) x 15 actions, on a release frame
    when the release is present, else on random images."""
    g = torch.Generator().manual_seed(0)
    grid = ActionGrid()
    raw = sorted((RELEASE / "train_images(RawD)").glob("*_depth_3.png"))[:1]
    if raw:
        x = to_model_size(read_rgb(raw[0]))
        dx = to_model_size(read_rgb(RELEASE / "train_images(D)" / raw[0].name))
    else:
        x = torch.randint(0, 256, (128, 128, 3), dtype=torch.uint8, generator=g).numpy()
        dx = torch.randint(0, 256, (128, 128, 3), dtype=torch.uint8, generator=g).numpy()
    centres = [(60.0, 40.0), (80.0, 50.0), (100.0, 40.0), (70.0, 60.0)]  # model px
    obs = torch.from_numpy(decision_inputs(x, dx, centres, 8.0))  # (4, 6, H, W)
    pre = Preprocessing()
    sx, ox, sy, oy = pre.label_to_view
    pos = torch.tensor([[(cx - ox) / sx, (cy - oy) / sy] for cx, cy in centres])  # (4, 2) cm
    acts = torch.from_numpy(action_images(grid))  # (15, H, W)
    axy = torch.from_numpy(grid.centers())  # (15, 2)
    return obs, pos.float(), acts, axy


def _fast_diff(model: nn.Module, inputs: Inputs, dtype: torch.dtype) -> float:
    """Largest difference of a predicted centre, ``dtype`` vs fp32 (cm); leaves the model
    prepared in ``dtype``."""
    model.float().eval()
    ref = decide(model, *inputs)
    prepare_for_inference(model, dtype)
    low = decide(model, *inputs)
    return float((low - ref).abs().max())


def _batch(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    obs, pos, acts, axy = _decision()
    k = torch.arange(n) % obs.shape[0]
    a = torch.arange(n) % acts.shape[0]
    images = torch.cat([obs[k], acts[a][:, None]], dim=1)  # (n, 7, H, W) uint8
    return images, pos[k], axy[a]


def _train_rate(name: str, batch: int, steps: int, bf16: bool) -> float:
    torch.manual_seed(0)
    model = build_model(preset(name)).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    images, pos, axy = _batch(batch)
    target = pos + 1.0

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = model(images.float() / 255.0, pos, axy)
        loss = (pred.float() - target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    ms = _time(step, steps, warmup=1)
    return batch / (statistics.median(ms) / 1000.0)


def _plain_transformer(cfg: ViTConfig, activation: str, dtype: torch.dtype) -> nn.Module:
    layer = nn.TransformerEncoderLayer(
        cfg.width, cfg.heads, cfg.mlp_dim, activation=activation, batch_first=True, norm_first=True
    )
    encoder = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
    return encoder.eval().to(dtype)


def _paper_model() -> tuple[nn.Module, str]:
    """The release-trained paper model when present (``runs/grain-release-paper.pt``),
    else a random one whose head spreads its outputs so that rounding differences show."""
    if PAPER_CKPT.is_file():
        from grainctl.model.checkpoint import load_model

        return load_model(PAPER_CKPT)[0], str(PAPER_CKPT)
    torch.manual_seed(0)
    model = build_model(preset("paper"))
    nn.init.normal_(model.head.fc2.weight, std=0.02)  # type: ignore[union-attr,arg-type]
    return model, "random"


def _small_model() -> nn.Module:
    if SMALL_CKPT.is_file():
        from grainctl.model.checkpoint import load_model

        return load_model(SMALL_CKPT)[0]
    torch.manual_seed(0)
    model = build_model(preset("small"))
    nn.init.normal_(model.head.fc2.weight, std=0.05)  # type: ignore[union-attr,arg-type]
    return model


def run(quick: bool = False, path: InferencePath | None = None) -> dict[str, Any]:
    """The benchmark's object; ``path``: the decisions' number format (default: the one
    :func:`inference_path` chooses here)."""
    path = path or inference_path()
    dtype = path.dtype
    reps = 3 if quick else 20
    inputs = _decision()
    if quick:  # one obstacle's 15 candidates: a fp32 CPU runs the paper's ViT in seconds
        inputs = (inputs[0][:1], inputs[1][:1], inputs[2], inputs[3])
    n_cand = inputs[0].shape[0] * inputs[2].shape[0]
    result: dict[str, Any] = {
        "threads": torch.get_num_threads(),
        "candidates": n_cand,
        "dtype": path.name,
        "inference_reason": path.reason,
        "cpu": path.to_json().get("cpu"),
    }

    paper, paper_weights = _paper_model()
    paper_cfg = paper.cfg
    assert isinstance(paper_cfg, ViTConfig)
    diff_paper = _fast_diff(paper, inputs, dtype)
    gflop = vit_decision_gflop(paper_cfg, inputs[0].shape[0], inputs[2].shape[0])
    t = 1 + paper_cfg.n_patches
    shapes = [
        (2048, 2048, 2048),
        (4096, 4096, 4096) if not quick else (2048, 2048, 2048),
        (n_cand * t, paper_cfg.width, paper_cfg.mlp_dim),
        (n_cand * t, paper_cfg.mlp_dim, paper_cfg.width),
        (n_cand * t, paper_cfg.width, 3 * paper_cfg.width),
    ]
    # The decision and the GEMMs of the peak are timed interleaved, so that both see the
    # same machine; each is summarised by its median.
    gemms = _gemms(shapes, dtype)
    plains = {a: _plain_transformer(paper_cfg, a, dtype) for a in ("gelu", "relu")}
    tokens = torch.randn(n_cand, t, paper_cfg.width, dtype=dtype)  # (B, T, C)
    paper_ms: list[float] = []
    plain_ms: dict[str, list[float]] = {a: [] for a in plains}
    gemm_ms: list[list[float]] = [[] for _ in gemms]
    with torch.inference_mode():
        for _, f in gemms:
            f()
        for _ in range(2):
            decide(paper, *inputs)
            for plain in plains.values():
                plain(tokens)
        for _ in range(reps):
            paper_ms.extend(_time(lambda: decide(paper, *inputs), 1, warmup=0))
            for a, plain in plains.items():
                plain_ms[a].extend(_time(lambda plain=plain: plain(tokens), 1, warmup=0))
            for j, (_, f) in enumerate(gemms):
                gemm_ms[j].extend(_time(f, 1, warmup=0))
    peak = max(
        g / (statistics.median(ms) / 1000.0) for (g, _), ms in zip(gemms, gemm_ms, strict=True)
    )
    p50 = statistics.median(paper_ms)
    # its blocks only: no patch embedding and no head
    plain_gflop = n_cand * paper_cfg.depth * vit_block_gflop(paper_cfg)
    plain_eff = {
        a: plain_gflop / (statistics.median(ms) / 1000.0) / peak for a, ms in plain_ms.items()
    }
    del gemms, plains

    small = _small_model()
    train_bf16 = inference_path("auto").name == "bf16"
    diff_small = _fast_diff(small, inputs, dtype)
    small_ms = _time(lambda: decide(small, *inputs), reps * 3)

    result.update(
        {
            "paper_decision_ms_p50": p50,
            "paper_decision_ms_min": min(paper_ms),
            "small_decision_ms_p50": statistics.median(small_ms),
            "paper_gflop_per_decision": gflop,
            "paper_gflop_full_forward": vit_gflop(paper_cfg, n_cand),
            "paper_decision_gflops": gflop / (p50 / 1000.0),
            "matmul_peak_gflops": peak,
            "decision_efficiency": gflop / (p50 / 1000.0) / peak,
            "plain_transformer_ms_p50": statistics.median(plain_ms["gelu"]),
            "plain_transformer_efficiency": plain_eff["gelu"],
            "plain_transformer_relu_efficiency": plain_eff["relu"],
            "fast_vs_fp32_max_diff_cm": max(diff_paper, diff_small),
            "fast_vs_fp32_max_diff_cm_paper": diff_paper,
            "fast_vs_fp32_max_diff_cm_small": diff_small,
            # the former name, kept for one release
            "bf16_vs_fp32_max_diff_cm": max(diff_paper, diff_small),
            "small_checkpoint": str(SMALL_CKPT) if SMALL_CKPT.is_file() else None,
            "paper_weights": paper_weights,
            "train_samples_per_s_paper": _train_rate(
                "paper", 2 if quick else 8, 2 if quick else 4, train_bf16
            ),
            "train_samples_per_s_small": _train_rate("small", 32, 3 if quick else 8, train_bf16),
        }
    )
    result["train_samples_per_s"] = {
        "paper": result["train_samples_per_s_paper"],
        "small": result["train_samples_per_s_small"],
    }
    return result


def main() -> int:
    quick = "--quick" in sys.argv[1:]
    compact = "--json" in sys.argv[1:]
    print(json.dumps(run(quick=quick), indent=None if compact else 2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
