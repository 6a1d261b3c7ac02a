"""The number-format decision: what the processor says, what oneDNN says, what a matmul
shows, and the fp32 fallback it leads to."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator

import pytest
import torch

from grainctl.config import parse_settings
from grainctl.errors import ConfigError
from grainctl.model import build_model, preset
from grainctl.model import precision as prec
from grainctl.model import vit as vit_module
from grainctl.model.inference import decide, prepare_for_inference
from grainctl.representations import ActionGrid, action_images

# /proc/cpuinfo excerpts (first processor) of the three kinds of machine
EPYC = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 avx fma avx2 bmi2 sha_ni
"""
SAPPHIRE_RAPIDS = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz
flags\t\t: fpu avx2 fma avx512f avx512_bf16 amx_bf16 amx_tile amx_int8
"""
GRAVITON3 = """processor\t: 0
BogoMIPS\t: 2100.00
Features\t: fp asimd evtstrm aes sve bf16 i8mm
CPU part\t: 0xd40
"""
NEOVERSE_N1 = """processor\t: 0
Features\t: fp asimd evtstrm aes crc32
CPU part\t: 0xd0c
"""


@pytest.fixture
def fresh_verdict() -> Iterator[None]:
    """The once-per-process verdict decided again inside the test, and after it."""
    prec.cpu_native_bf16.cache_clear()
    yield
    prec.cpu_native_bf16.cache_clear()


def _pretend(
    monkeypatch: pytest.MonkeyPatch, cpuinfo: str, machine: str, onednn: bool, ratio: float
) -> list[int]:
    """This process sees ``cpuinfo``; returns the list the timed matmul appends to."""
    timed: list[int] = []

    def speed() -> float:
        timed.append(1)
        return ratio

    monkeypatch.setattr(prec, "cpu_info", lambda: prec.parse_cpuinfo(cpuinfo, machine))
    monkeypatch.setattr(prec, "_onednn_says_bf16", lambda: onednn)
    monkeypatch.setattr(prec, "bf16_speed_ratio", speed)
    return timed


def test_cpuinfo_flags_of_each_kind_of_processor() -> None:
    epyc = prec.parse_cpuinfo(EPYC, "x86_64")
    assert epyc.model == "AMD EPYC"
    assert epyc.relevant_flags() == {
        "avx2": True,
        "fma": True,
        "avx512f": False,
        "avx512_bf16": False,
        "amx_bf16": False,
    }
    assert prec.flags_say_bf16(epyc) is False
    assert prec.flags_say_bf16(prec.parse_cpuinfo(SAPPHIRE_RAPIDS, "x86_64")) is True
    graviton = prec.parse_cpuinfo(GRAVITON3, "aarch64")
    assert graviton.relevant_flags() == {"asimd": True, "sve": True, "bf16": True}
    assert prec.flags_say_bf16(graviton) is True
    assert prec.flags_say_bf16(prec.parse_cpuinfo(NEOVERSE_N1, "aarch64")) is False
    # no flag list (another kernel): the flags abstain
    assert prec.flags_say_bf16(prec.parse_cpuinfo("", "x86_64")) is None


def test_an_avx2_processor_gets_fp32_without_timing_anything(
    monkeypatch: pytest.MonkeyPatch, fresh_verdict: None
) -> None:
    timed = _pretend(monkeypatch, EPYC, "x86_64", onednn=True, ratio=10.0)
    verdict = prec.cpu_native_bf16()
    assert not verdict.native and "amx_bf16 or avx512_bf16 missing" in verdict.reason
    assert timed == []
    path = prec.inference_path("auto")
    assert (path.name, path.dtype, path.native_bf16) == ("fp32", torch.float32, False)
    assert path.to_json()["cpu"]["flags"]["avx2"] is True


@pytest.mark.parametrize(
    ("cpuinfo", "machine", "onednn", "ratio", "native", "why"),
    [
        (SAPPHIRE_RAPIDS, "x86_64", True, 6.5, True, "native bf16"),
        (SAPPHIRE_RAPIDS, "x86_64", False, 6.5, False, "oneDNN"),
        (SAPPHIRE_RAPIDS, "x86_64", True, 0.004, False, "emulated"),
        (GRAVITON3, "aarch64", True, 2.0, True, "native bf16"),
        (NEOVERSE_N1, "aarch64", True, 2.0, False, "bf16 missing"),
        ("", "x86_64", True, 0.004, False, "emulated"),  # no flags: the matmul decides
        ("", "x86_64", True, 3.0, True, "native bf16"),
    ],
)
def test_bf16_is_native_only_where_every_signal_agrees(
    monkeypatch: pytest.MonkeyPatch,
    fresh_verdict: None,
    cpuinfo: str,
    machine: str,
    onednn: bool,
    ratio: float,
    native: bool,
    why: str,
) -> None:
    _pretend(monkeypatch, cpuinfo, machine, onednn, ratio)
    verdict = prec.cpu_native_bf16()
    assert verdict.native is native and why in verdict.reason
    assert prec.inference_path("auto").name == ("bf16" if native else "fp32")
    assert prec.inference_path("fp32").name == "fp32"


def test_the_verdict_is_decided_once_per_process(
    monkeypatch: pytest.MonkeyPatch, fresh_verdict: None
) -> None:
    timed = _pretend(monkeypatch, SAPPHIRE_RAPIDS, "x86_64", onednn=True, ratio=6.5)
    for _ in range(3):
        prec.inference_path("auto")
        prec.fused_bf16_linears(torch.zeros(1, dtype=torch.bfloat16))
    assert timed == [1]


def test_forced_bf16_where_emulated_is_honoured_with_a_warning(
    monkeypatch: pytest.MonkeyPatch, fresh_verdict: None, caplog: pytest.LogCaptureFixture
) -> None:
    _pretend(monkeypatch, EPYC, "x86_64", onednn=False, ratio=0.004)
    with caplog.at_level(logging.WARNING, logger="grainctl.model.precision"):
        path = prec.inference_path("bf16")
    assert path.name == "bf16" and not path.native_bf16 and path.reason.startswith("forced")
    assert "not native" in caplog.text
    with pytest.raises(ValueError, match="precision must be one of"):
        prec.inference_path("fp16")
    # the fused oneDNN primitives, which cannot be created there, are never chosen
    assert not prec.fused_bf16_linears(torch.zeros(2, dtype=torch.bfloat16))


def test_without_native_bf16_decisions_run_in_fp32_and_match_the_reference(
    monkeypatch: pytest.MonkeyPatch, fresh_verdict: None
) -> None:
    _pretend(monkeypatch, EPYC, "x86_64", onednn=False, ratio=0.004)
    torch.manual_seed(0)
    cfg = dataclasses.replace(preset("paper"), depth=2, width=96, heads=2, mlp_dim=128)
    grid = ActionGrid()
    obs = torch.randint(0, 255, (3, 6, 128, 128), dtype=torch.uint8)
    acts, axy = torch.from_numpy(action_images(grid)), torch.from_numpy(grid.centers())
    pos = torch.tensor([[20.0, 12.0], [24.0, 15.0], [18.0, 20.0]])
    for c in (cfg, preset("small")):
        model = build_model(c).eval()
        torch.nn.init.normal_(model.head.fc2.weight, std=0.1)
        ref = decide(model, obs, pos, acts, axy)
        prepare_for_inference(model)  # the default: what inference_path chose
        assert all(p.dtype == torch.float32 for p in model.parameters())
        out = decide(model, obs, pos, acts, axy)
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
        if c is cfg:
            assert ref.std(1).max() > 0.01  # the actions matter to the ViT's head


def test_a_forced_bf16_vit_runs_unfused_where_bf16_is_not_native(
    monkeypatch: pytest.MonkeyPatch, fresh_verdict: None
) -> None:
    _pretend(monkeypatch, EPYC, "x86_64", onednn=False, ratio=0.004)

    def refuse(*args: object, **kwargs: object) -> torch.Tensor:
        raise RuntimeError("could not create a primitive descriptor")  # what oneDNN says

    monkeypatch.setattr(vit_module, "_POINTWISE", refuse)
    torch.manual_seed(0)
    cfg = dataclasses.replace(preset("paper"), depth=2, width=96, heads=2, mlp_dim=128)
    model = build_model(cfg).eval()
    torch.nn.init.normal_(model.head.fc2.weight, std=0.002)
    grid = ActionGrid()
    obs = torch.randint(0, 255, (2, 6, 128, 128), dtype=torch.uint8)
    acts, axy = torch.from_numpy(action_images(grid)), torch.from_numpy(grid.centers())
    pos = torch.tensor([[20.0, 12.0], [24.0, 15.0]])
    ref = decide(model, obs, pos, acts, axy)
    out = decide(prepare_for_inference(model, torch.bfloat16), obs, pos, acts, axy)
    assert model.patch.weight.dtype == torch.bfloat16
    assert (out - ref).abs().max().item() < 0.1


def test_the_config_forces_a_format_and_rejects_others() -> None:
    assert parse_settings({}).rig.model_dtype == "auto"
    assert parse_settings({"rig": {"model_dtype": "fp32"}}).rig.model_dtype == "fp32"
    with pytest.raises(ConfigError, match=r"rig\.model_dtype"):
        parse_settings({"rig": {"model_dtype": "fp16"}})
