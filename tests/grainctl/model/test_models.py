"""Model presets: sizes, shapes of every formulation, configs, the fast inference path."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from grainctl.model import (
    PRESETS,
    CNNConfig,
    EnsembleConfig,
    ViTConfig,
    build_model,
    config_from_dict,
    config_to_dict,
    count_parameters,
    preset,
    with_formulation,
)
from grainctl.model.cli import main as model_cli
from grainctl.model.inference import (
    decide,
    decision_inputs,
    predict_batch,
    prepare_for_inference,
)
from grainctl.model.precision import cpu_native_bf16
from grainctl.representations import ActionGrid, action_image, action_images

# bf16 emulated (no AMX / AVX512-BF16) is about 250x slower than fp32, and oneDNN's fused
# bf16 primitives fail there: the paper-width bf16 paths are checked where bf16 is native
needs_native_bf16 = pytest.mark.skipif(
    not cpu_native_bf16().native, reason=f"bf16 is not native here ({cpu_native_bf16().reason})"
)


def _inputs(b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    images = torch.rand((b, 7, 128, 128), generator=g)
    pos = torch.rand((b, 2), generator=g) * 10 + 15
    axy = torch.rand((b, 2), generator=g) * 30 + 64
    return images, pos, axy


def test_paper_preset_is_the_papers_46_3m_parameter_vit() -> None:
    cfg = preset("paper")
    assert isinstance(cfg, ViTConfig)
    assert (cfg.in_channels, cfg.image_size, cfg.patch_size, cfg.n_patches) == (7, 128, 16, 64)
    assert (cfg.width, cfg.depth, cfg.heads, cfg.mlp_dim, cfg.head_hidden) == (
        768,
        6,
        6,
        3072,
        3072,
    )
    assert cfg.dropout == 0.1 and cfg.target == "absolute"
    model = build_model(cfg)
    assert abs(count_parameters(model) - 46.3e6) / 46.3e6 < 0.01
    assert tuple(model.pos_embed.shape) == (1, 65, 768)
    assert model.patch.stride == (16, 16)
    vector = build_model(preset("paper-vector"))
    assert vector.patch.in_channels == 6
    assert abs(count_parameters(vector) - 46.3e6) / 46.3e6 < 0.01


def test_model_info_prints_parameters(capsys: pytest.CaptureFixture[str]) -> None:
    assert model_cli(["model-info", "--preset", "paper", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert abs(info["parameters"] - 46.3e6) / 46.3e6 < 0.01
    assert info["config"]["arch"] == "vit"


@pytest.mark.parametrize("name", sorted(PRESETS))
@pytest.mark.parametrize("target", ["absolute", "displacement"])
def test_every_preset_and_formulation_maps_inputs_to_positions(name: str, target: str) -> None:
    cfg = with_formulation(preset(name), target=target)
    if isinstance(cfg, ViTConfig) and cfg.width > 256:
        cfg = dataclasses.replace(cfg, width=96, heads=2, mlp_dim=128, head_hidden=64, depth=1)
    model = build_model(cfg).eval()
    images, pos, axy = _inputs(3)
    with torch.no_grad():
        out = model(images, pos, axy)
    assert out.shape == (3, 2) and out.dtype == torch.float32
    if cfg.target == "displacement" and isinstance(cfg, CNNConfig):
        # The CNN's last layer starts at zero: it starts as the no-motion predictor.
        torch.testing.assert_close(out, pos)
    # The vector-action models ignore the action channel and use the vector instead.
    images2 = images.clone()
    images2[:, 6] = 1.0 - images2[:, 6]
    axy2 = axy + 5
    with torch.no_grad():
        for p in model.head.fc2.parameters():
            torch.nn.init.normal_(p, std=0.1)
        a = model(images, pos, axy)
        b = model(images2, pos, axy)
        c = model(images, pos, axy2)
        fa, fb = (
            (model.features(im, pos, axy) if isinstance(cfg, CNNConfig) else model.features(im))
            for im in (images, images2)
        )
    change = ((fa - fb).norm() / fa.norm()).item()
    if cfg.action_input == "vector":
        assert change == 0.0
        torch.testing.assert_close(a, b)
        assert (a - c).abs().max() > 1e-5
    else:
        assert change > 1e-3
        if cfg.target == "absolute":
            torch.testing.assert_close(a, c)


def test_formulation_switch_adjusts_channels_and_position_inputs() -> None:
    cfg = with_formulation(preset("small"), target="absolute", action_input="vector")
    assert isinstance(cfg, CNNConfig)
    assert (cfg.in_channels, cfg.target, cfg.pos_channel) == (6, "absolute", False)
    with pytest.raises(ValueError, match="in_channels"):
        ViTConfig(in_channels=6)
    with pytest.raises(ValueError, match="target"):
        CNNConfig(target="velocity")
    with pytest.raises(ValueError, match="pos_channel"):
        CNNConfig(target="absolute", pos_channel=True)
    with pytest.raises(ValueError, match="patch_size"):
        ViTConfig(patch_size=15)


def test_config_dict_round_trip_and_unknown_fields() -> None:
    for name in PRESETS:
        cfg = preset(name)
        assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    with pytest.raises(ValueError, match="unknown"):
        config_from_dict({"arch": "cnn", "colour": 3})
    with pytest.raises(ValueError, match="arch"):
        config_from_dict({"arch": "mlp"})


@needs_native_bf16
def test_bf16_inference_path_agrees_with_float32() -> None:
    torch.manual_seed(0)
    cfg = dataclasses.replace(preset("paper"), depth=2)
    model = build_model(cfg).eval()
    torch.nn.init.normal_(model.head.fc2.weight, std=0.002)
    images, pos, axy = _inputs(4)
    with torch.inference_mode():
        ref = model(images, pos, axy)
    prepare_for_inference(model)  # bf16: native here
    assert (
        model.patch.weight.dtype == torch.bfloat16 and model.head.fc1.weight.dtype == torch.float32
    )
    out = predict_batch(model, (images * 255).round().to(torch.uint8), pos, axy)
    assert out.dtype == torch.float32
    assert (out - ref).abs().max().item() < 0.1
    small = build_model(preset("small")).eval()
    torch.nn.init.normal_(small.head.fc2.weight, std=0.05)
    with torch.inference_mode():
        ref = small(images, pos, axy)
    prepare_for_inference(small)
    assert (predict_batch(small, images, pos, axy) - ref).abs().max().item() < 0.1


# bf16 runs here on every CPU: where it is not native, through PyTorch's own (emulated)
# linear layers at this small width; where it is, through oneDNN's fused primitives
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_the_vit_s_last_block_gives_the_cls_token_the_full_block_gives_it(
    dtype: torch.dtype,
) -> None:
    torch.manual_seed(0)
    cfg = dataclasses.replace(preset("paper"), depth=1, width=96, heads=2, mlp_dim=128)
    block = build_model(cfg).blocks[0].eval()
    for w in block.parameters():  # weights that change the token a lot
        torch.nn.init.normal_(w, std=0.1)
    block.to(dtype)
    x = torch.randn(5, 65, 96).to(dtype)  # (B, T, C)
    with torch.inference_mode():  # bf16: the oneDNN-fused path
        full, cls = block(x)[:, 0], block.forward_cls(x)
    assert cls.shape == (5, 96)
    # bf16: roundings of 2^-8 relative, in a different order
    tol = 1e-5 if dtype == torch.float32 else 3e-2
    torch.testing.assert_close(cls.float(), full.float(), atol=tol, rtol=tol)
    assert (cls - x[:, 0]).abs().mean() > 0.1  # the block changed the token


@needs_native_bf16
def test_a_bf16_vit_decision_agrees_with_float32() -> None:
    torch.manual_seed(0)
    model = build_model(dataclasses.replace(preset("paper"), depth=2)).eval()
    torch.nn.init.normal_(model.head.fc2.weight, std=0.002)
    grid = ActionGrid()
    obs = torch.randint(0, 255, (4, 6, 128, 128), dtype=torch.uint8)
    acts, axy = torch.from_numpy(action_images(grid)), torch.from_numpy(grid.centers())
    pos = torch.tensor([[20.0, 12.0], [24.0, 15.0], [18.0, 20.0], [30.0, 22.0]])
    ref = decide(model, obs, pos, acts, axy)
    low = decide(prepare_for_inference(model), obs, pos, acts, axy)
    images = torch.cat([obs.repeat_interleave(15, 0), acts.repeat(4, 1, 1)[:, None]], dim=1)
    low_forward = predict_batch(model, images, pos.repeat_interleave(15, 0), axy.repeat(4, 1))
    assert ref.std(1).max() > 0.01  # the actions matter to this head
    err = (low - ref).abs().max().item()
    # the split patch embedding rounds no worse than one bf16 forward per candidate
    assert err < 0.1 and err < 1.5 * (low_forward.view(4, 15, 2) - ref).abs().max().item()


def test_repeated_decisions_reuse_their_memory() -> None:
    import resource

    torch.manual_seed(0)
    model = prepare_for_inference(build_model(preset("small")))
    grid = ActionGrid()
    obs = torch.randint(0, 255, (4, 6, 128, 128), dtype=torch.uint8)
    acts = torch.from_numpy(action_images(grid))  # (15, H, W)
    axy = torch.from_numpy(grid.centers())
    pos = torch.full((4, 2), 20.0)
    faults = []
    for i in range(8):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        decide(model, obs, pos, acts, axy)
        if i >= 3:  # after the first decisions have sized the heap
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    # glibc's default maps each large activation afresh: about 4000 page faults here
    assert sorted(faults)[len(faults) // 2] < 400, faults


def test_decision_inputs_mask_the_other_obstacles() -> None:
    x = torch.randint(0, 255, (128, 128, 3), dtype=torch.uint8).numpy()
    dx = torch.randint(0, 255, (128, 128, 3), dtype=torch.uint8).numpy()
    obs = decision_inputs(x, dx, [(30.0, 30.0), (90.0, 40.0)], 6.0)
    assert obs.shape == (2, 6, 128, 128) and obs.dtype == np.uint8
    # Obstacle 0's query masks obstacle 1 (zero in Δx there), and vice versa.
    assert (obs[0, 0:3, 40, 90] == 0).all() and (obs[1, 0:3, 30, 30] == 0).all()
    assert (obs[0, 0:3, 30, 30] == dx[30, 30]).all()


@pytest.mark.parametrize(
    "cfg",
    [
        preset("small"),
        CNNConfig(),
        CNNConfig(action_stage=3, readout="roi"),
        CNNConfig(pool=2, channels=(16, 32, 64), convs_per_stage=1, readout="roi"),
        preset("small-vector"),
        dataclasses.replace(preset("paper"), depth=1, width=96, heads=2, mlp_dim=128),
        dataclasses.replace(preset("paper-vector"), depth=2, width=96, heads=2, mlp_dim=128),
        dataclasses.replace(preset("paper-displacement"), depth=2, width=96, heads=2, mlp_dim=128),
    ],
    ids=[
        "small",
        "cnn-early",
        "cnn-late",
        "cnn-pool",
        "cnn-vector",
        "vit",
        "vit-vector",
        "vit-displacement",
    ],
)
def test_decide_equals_one_forward_per_candidate(cfg: CNNConfig | ViTConfig) -> None:
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    torch.nn.init.normal_(model.head.fc2.weight, std=0.1)
    grid = ActionGrid()
    obs = torch.randint(0, 255, (3, 6, 128, 128), dtype=torch.uint8)
    acts = torch.from_numpy(action_images(grid))  # (15, H, W)
    axy = torch.from_numpy(grid.centers())
    pos = torch.tensor([[20.0, 12.0], [24.0, 15.0], [18.0, 20.0]])
    out = decide(model, obs, pos, acts, axy)
    assert out.shape == (3, 15, 2)
    images = torch.cat([obs.repeat_interleave(15, 0), acts.repeat(3, 1, 1)[:, None]], dim=1)
    ref = predict_batch(model, images, pos.repeat_interleave(15, 0), axy.repeat(3, 1))
    torch.testing.assert_close(out.reshape(-1, 2), ref, atol=1e-4, rtol=1e-5)


def test_an_ensemble_averages_its_members_everywhere() -> None:
    torch.manual_seed(0)
    cfg = EnsembleConfig(member=preset("small"), size=3)
    assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    assert (cfg.arch, cfg.action_input, cfg.target) == ("ensemble", "image", "displacement")
    assert with_formulation(cfg, action_input="vector").member.in_channels == 6
    model = build_model(cfg).eval()
    assert count_parameters(model) == 3 * count_parameters(build_model(preset("small")))
    for m in model.members:
        torch.nn.init.normal_(m.head.fc2.weight, std=0.1)
    images, pos, axy = _inputs(4)
    with torch.no_grad():
        outs = torch.stack([m(images, pos, axy) for m in model.members])
        torch.testing.assert_close(model(images, pos, axy), outs.mean(0))
    assert outs.std(0).max() > 1e-3  # the members differ
    grid = ActionGrid()
    obs = (images[:2, :6] * 255).to(torch.uint8)
    acts = torch.from_numpy(action_images(grid))
    out = decide(model, obs, pos[:2], acts, torch.from_numpy(grid.centers()))
    ref = torch.stack(
        [decide(m, obs, pos[:2], acts, torch.from_numpy(grid.centers())) for m in model.members]
    ).mean(0)
    torch.testing.assert_close(out, ref)
    prepare_for_inference(model, torch.bfloat16)  # forced: emulated where not native
    assert all(m.head.fc1.weight.dtype == torch.float32 for m in model.members)
    assert all(m.stages[0][0][0].weight.dtype == torch.bfloat16 for m in model.members)
    low = decide(model, obs, pos[:2], acts, torch.from_numpy(grid.centers()))
    assert (low - out).abs().max().item() < 0.1
    with pytest.raises(ValueError, match="member"):
        config_from_dict({"arch": "ensemble", "size": 2, "member": config_to_dict(cfg)})


def _trained_like(cfg: CNNConfig) -> torch.nn.Module:
    """A CNN whose batch norms hold running statistics and affine terms of their own."""
    torch.manual_seed(1)
    model = build_model(cfg).eval()
    for m in model.modules():
        if isinstance(m, torch.nn.Conv2d):  # wide enough that the actions matter
            fan_in = m.weight[0].numel()
            torch.nn.init.normal_(m.weight, std=2.0 / fan_in**0.5)
        if isinstance(m, torch.nn.BatchNorm2d):
            torch.nn.init.normal_(m.weight, 1.0, 0.3)
            torch.nn.init.normal_(m.bias, 0.0, 0.3)
            m.running_mean.normal_(0.0, 0.3)
            m.running_var.uniform_(0.5, 2.0)
    torch.nn.init.normal_(model.head.fc2.weight, std=1.0)
    return model


@pytest.mark.parametrize(
    "cfg",
    [preset("small"), CNNConfig(channels=(16, 24, 32), convs_per_stage=1)],
    ids=["small", "two-convs-a-stage"],
)
def test_a_cnn_decision_computes_only_where_each_action_reaches(cfg: CNNConfig) -> None:
    """Actions at the image's edges and corners, one blank and one covering half the
    image (too big to save work): the same numbers as one full forward per candidate,
    before and after the batch norms are folded into the convolutions."""
    model = _trained_like(cfg)
    centres = [(5.0, 5.0), (122.0, 3.0), (64.0, 125.0), (0.0, 70.0), (90.0, 40.0)]
    acts = [torch.from_numpy(action_image(c)) for c in centres]
    acts.append(torch.zeros(128, 128, dtype=torch.uint8))  # no excavation drawn
    wide = torch.zeros(128, 128, dtype=torch.uint8)
    wide[10:100, 20:110] = 255
    obs = torch.randint(0, 255, (3, 6, 128, 128), dtype=torch.uint8)
    pos = torch.tensor([[20.0, 12.0], [24.0, 15.0], [18.0, 20.0]])
    for imgs in (torch.stack(acts), torch.stack([*acts, wide])):
        axy = torch.tensor([[64.0, 64.0]]).repeat(len(imgs), 1)
        images = torch.cat([obs.repeat_interleave(len(imgs), 0), imgs.repeat(3, 1, 1)[:, None]], 1)
        ref = predict_batch(model, images, pos.repeat_interleave(len(imgs), 0), axy.repeat(3, 1))
        out = decide(model, obs, pos, imgs, axy)
        assert ref.view(3, -1, 2).std(1).max() > 1e-3  # the actions matter to this model
        torch.testing.assert_close(out.reshape(-1, 2), ref, atol=1e-4, rtol=1e-5)
    prepare_for_inference(model, torch.float32)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    torch.testing.assert_close(
        decide(model, obs, pos, imgs, axy).reshape(-1, 2), ref, atol=1e-4, rtol=1e-5
    )


def test_a_quantile_model_s_levels_never_cross_and_its_decision_matches_its_forward() -> None:
    from grainctl.model import QUANTILE_LEVELS
    from grainctl.model.inference import decide_levels, levels_of, median_level

    cfg = preset("small-quantile")
    assert isinstance(cfg, CNNConfig) and cfg.quantiles == QUANTILE_LEVELS
    model = _trained_like(cfg)
    images, pos, axy = _inputs(6)
    with torch.inference_mode():
        q = model(images, pos, axy, levels=True)  # (B, L, 2)
        assert q.shape == (6, 5, 2) and (q.diff(dim=1) > 0).all()
        torch.testing.assert_close(model(images, pos, axy), q[:, 2])  # the point: the median
    assert levels_of(model) == QUANTILE_LEVELS and median_level(model) == 2
    grid = ActionGrid()
    obs = (images[:3, :6] * 255).to(torch.uint8)
    acts, centres = torch.from_numpy(action_images(grid)), torch.from_numpy(grid.centers())
    out = decide_levels(model, obs, pos[:3], acts, centres)  # (1, K, A, L, 2)
    imgs = torch.cat([obs.repeat_interleave(15, 0), acts.repeat(3, 1, 1)[:, None]], dim=1)
    with torch.inference_mode():
        ref = model(
            imgs.float() / 255, pos[:3].repeat_interleave(15, 0), centres.repeat(3, 1), levels=True
        )
    torch.testing.assert_close(out[0].reshape(-1, 5, 2), ref, atol=1e-4, rtol=1e-5)
    with pytest.raises(ValueError, match="median"):
        CNNConfig(quantiles=(0.1, 0.9))
    with pytest.raises(ValueError, match="increasing"):
        CNNConfig(quantiles=(0.5, 0.3))
    assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg


def test_the_quantile_loss_and_the_scores_of_a_distribution() -> None:
    from grainctl.model.common import pinball_loss
    from grainctl.model.evaluate import level_metrics

    target = torch.tensor([[1.0, -2.0]])
    med = torch.tensor([[[0.0, 0.0]]])  # (B, L = 1, 2)
    # at the median alone the quantile loss is half the L1 loss
    assert pinball_loss(med, target, torch.tensor([0.5])).item() == pytest.approx(0.75)
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(20000, 2))
    taus = (0.1, 0.3, 0.5, 0.7, 0.9)
    from statistics import NormalDist

    exact = np.array([NormalDist().inv_cdf(t) for t in taus])
    calibrated = np.broadcast_to(exact[None, :, None], (len(truth), 5, 2))
    good = level_metrics(calibrated, taus, truth)
    assert abs(good["coverage_80"] - 0.8) < 0.01
    narrow = level_metrics(calibrated * 0.3, taus, truth)
    assert narrow["coverage_80"] < 0.4 and narrow["crps_cm"] > good["crps_cm"]
    point = np.abs(truth).mean()  # the CRPS of a point prediction at 0: its absolute error
    assert good["crps_cm"] < point
    # a calibrated normal forecast's mean CRPS is 1/sqrt(pi) (a point at 0: E|X| = 0.798)
    assert good["crps_cm"] == pytest.approx(1 / np.sqrt(np.pi), abs=0.05)


def test_tail_levels_stand_for_their_cells_of_the_probability_axis() -> None:
    from statistics import NormalDist

    from grainctl.model import TAIL_QUANTILE_LEVELS
    from grainctl.model.common import level_weights
    from grainctl.model.evaluate import level_metrics

    np.testing.assert_allclose(level_weights((0.1, 0.3, 0.5, 0.7, 0.9)), [0.2] * 5)
    w = level_weights(TAIL_QUANTILE_LEVELS)
    assert w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w[-3:], [0.135, 0.0475, 0.0175])
    assert isinstance(preset("small-tail"), CNNConfig)
    # a calibrated normal forecast at the tail levels: weighted by their cells, its CRPS
    # is the exact 1/sqrt(pi); averaged as if the levels were equally likely, it is not
    truth = np.random.default_rng(1).normal(size=(20000, 2))
    exact = np.array([NormalDist().inv_cdf(t) for t in TAIL_QUANTILE_LEVELS])
    pred = np.broadcast_to(exact[None, :, None], (len(truth), len(exact), 2))
    crps = level_metrics(pred, TAIL_QUANTILE_LEVELS, truth)["crps_cm"]
    t = np.asarray(TAIL_QUANTILE_LEVELS)[None, :, None]
    err = truth[:, None, :] - pred
    unweighted = float(2.0 * np.maximum(t * err, (t - 1.0) * err).mean(1).mean())
    assert crps == pytest.approx(1 / np.sqrt(np.pi), abs=0.03)
    assert abs(unweighted - 1 / np.sqrt(np.pi)) > 2 * abs(crps - 1 / np.sqrt(np.pi))
