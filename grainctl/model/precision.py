"""The one place that decides the model's number format: bf16 where the processor does
it natively, fp32 everywhere else.

bfloat16 halves the memory a decision moves and, on AMX (Sapphire Rapids and later) or
AVX512-BF16, multiplies several times faster than fp32. Without those instructions
PyTorch still computes in bf16, but emulated: about 250x slower than fp32 on an AVX2
EPYC, and oneDNN's fused bf16 primitives (``torch.ops.mkldnn._linear_pointwise``) cannot
be created at all. So bf16 is chosen only where three signals agree, checked once per
process (:func:`cpu_native_bf16`):

1. the processor says so: ``amx_bf16`` or ``avx512_bf16`` on x86, ``bf16`` on ARMv8.6+
   (``/proc/cpuinfo``; where it cannot be read, this signal abstains);
2. oneDNN says so (``torch.ops.mkldnn._is_mkldnn_bf16_supported()``);
3. a small timed matmul: bf16 at least half as fast as fp32 (run only when 1 and 2
   agree, about a millisecond where bf16 is native).

Dynamic int8 quantisation of the linear layers was measured as the third option and
not taken (docs/MODEL.md, "Number formats"). :func:`inference_path` turns a request
(``auto``, ``bf16``, ``fp32``: ``rig.model_dtype``, ``--precision``) into the path that
training, evaluation, the predictor and ``bench model`` all use.
"""

from __future__ import annotations

import functools
import logging
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

logger = logging.getLogger(__name__)

PRECISIONS = ("auto", "bf16", "fp32")
_DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}
# flags worth reporting, by architecture family
_X86_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16")
_ARM_FLAGS = ("asimd", "sve", "bf16")
_X86_BF16 = ("amx_bf16", "avx512_bf16")
_PROBE_N = 256  # the timed matmul's side (33.6 MFLOP)
_PROBE_MIN_RATIO = 0.5  # bf16 rate / fp32 rate below this: emulated


@dataclass(frozen=True)
class CpuInfo:
    """The processor as the kernel describes it."""

    model: str
    machine: str  # platform.machine(): x86_64, aarch64, ...
    flags: frozenset[str]  # empty where the kernel's list could not be read

    @property
    def arm(self) -> bool:
        return self.machine.lower() in ("aarch64", "arm64")

    def relevant_flags(self) -> dict[str, bool]:
        """The flags that decide the model's path, each present or not."""
        return {f: f in self.flags for f in (_ARM_FLAGS if self.arm else _X86_FLAGS)}

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "machine": self.machine, "flags": self.relevant_flags()}


def parse_cpuinfo(text: str, machine: str) -> CpuInfo:
    """``/proc/cpuinfo`` -> :class:`CpuInfo` (the first processor's entries)."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip().lower(), value.strip())
    model = fields.get("model name") or fields.get("hardware") or fields.get("cpu part", "")
    flags = fields.get("flags") or fields.get("features", "")
    return CpuInfo(model or platform.processor() or "unknown", machine, frozenset(flags.split()))


@functools.cache
def cpu_info() -> CpuInfo:
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        text = ""
    return parse_cpuinfo(text, platform.machine())


def flags_say_bf16(info: CpuInfo) -> bool | None:
    """Whether the processor's flags show native bf16 matmuls; None when there are none."""
    if not info.flags:
        return None
    if info.arm:
        return "bf16" in info.flags
    return any(f in info.flags for f in _X86_BF16)


def _onednn_says_bf16() -> bool:
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def _best_ms(a: torch.Tensor, reps: int = 5) -> float:
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        torch.mm(a, a)
        best = min(best, time.perf_counter() - t)
    return best * 1000.0


def bf16_speed_ratio() -> float:
    """bf16 / fp32 rate of a small square matmul on this processor (best of 5 each)."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(_PROBE_N, _PROBE_N, generator=g)
    with torch.inference_mode():
        torch.mm(a, a)
        fp32 = _best_ms(a)
        b = a.to(torch.bfloat16)
        torch.mm(b, b)
        return fp32 / _best_ms(b)


@dataclass(frozen=True)
class Bf16Verdict:
    native: bool
    reason: str


@functools.cache
def cpu_native_bf16() -> Bf16Verdict:
    """Whether this processor multiplies bf16 natively (decided once per process)."""
    info = cpu_info()
    flags = flags_say_bf16(info)
    if flags is False:
        want = "bf16" if info.arm else "amx_bf16 or avx512_bf16"
        return Bf16Verdict(False, f"{info.model}: no native bf16 ({want} missing)")
    if not _onednn_says_bf16():
        return Bf16Verdict(False, f"{info.model}: oneDNN has no bf16 kernels here")
    ratio = bf16_speed_ratio()
    if ratio < _PROBE_MIN_RATIO:
        return Bf16Verdict(False, f"{info.model}: bf16 matmul at {ratio:.2f}x fp32 (emulated)")
    return Bf16Verdict(True, f"{info.model}: native bf16 (matmul {ratio:.1f}x fp32)")


def native_bf16(device: torch.device | str = "cpu") -> bool:
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    return cpu_native_bf16().native


@dataclass(frozen=True)
class InferencePath:
    """The number format the model runs in, and why."""

    name: str  # "bf16" | "fp32"
    requested: str  # one of PRECISIONS
    device: str  # "cpu", "cuda", ...
    native_bf16: bool
    reason: str

    @property
    def dtype(self) -> torch.dtype:
        return _DTYPES[self.name]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "dtype": self.name,
            "requested": self.requested,
            "device": self.device,
            "native_bf16": self.native_bf16,
            "reason": self.reason,
        }
        if self.device == "cpu":
            out["cpu"] = cpu_info().to_json()
        return out


def inference_path(requested: str = "auto", device: torch.device | str = "cpu") -> InferencePath:
    """The path for ``requested`` on ``device``: ``auto`` takes bf16 only where it is
    native; ``bf16`` or ``fp32`` forces that format (a forced bf16 where it is emulated
    is honoured, slowly, with a warning)."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, not {requested!r}")
    dev = torch.device(device)
    native = native_bf16(dev)
    if dev.type == "cpu":
        why = cpu_native_bf16().reason
    else:
        why = f"{dev.type}: bf16 {'supported' if native else 'not supported'}"
    if requested == "auto":
        name = "bf16" if native else "fp32"
        reason = f"auto: {why}"
    else:
        name = requested
        reason = f"forced {requested}: {why}"
        if name == "bf16" and not native:
            logger.warning("bf16 forced where it is not native (%s): expect slow decisions", why)
    return InferencePath(name, requested, dev.type, native, reason)


def fused_bf16_linears(x: torch.Tensor) -> bool:
    """Whether oneDNN's fused bf16 linear primitives serve ``x``: a CPU bf16 tensor on a
    processor with native bf16 (elsewhere they fail to be created)."""
    return x.device.type == "cpu" and x.dtype == torch.bfloat16 and cpu_native_bf16().native
