"""Which float precision to compute in: bf16 only where the hardware runs it natively.

On a CUDA GPU with bf16, or a CPU with AMX or AVX512-BF16, bf16 halves the memory traffic and
runs on dedicated units. Elsewhere (e.g. an AVX2-only CPU) bf16 is emulated: a training step of the
paper's base head took ~40x, a policy step ~2x and the kNN labelling ~7x the fp32 time on an AMD
EPYC with AVX2 (benchmarks/policy_train_step.py, policy_step.py, knn_speed.py print both). So
``"auto"`` -- the default everywhere -- picks bf16 only where it is native, and an explicit
``"bf16"`` elsewhere is honoured with one warning that says what it costs.
"""

from __future__ import annotations

import warnings
from functools import cache

import torch

from bridge.errors import ConfigError

PRECISIONS = ("auto", "bf16", "fp32")
_warned: set[str] = set()


@cache
def _cpu_native_bf16() -> bool:
    cpu = getattr(torch, "cpu", None)
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(cpu, probe, None)
        if fn is not None:
            try:
                if fn():
                    return True
            except RuntimeError:  # pragma: no cover - a torch build without the probe
                pass
    try:  # older torch without the probes: the kernel's own flags
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:  # pragma: no cover - not Linux
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def cpu_model() -> str:
    """The CPU's model name (benchmarks print it: a figure from another machine is no reference)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:  # pragma: no cover - not Linux
        pass
    import platform

    return platform.processor() or platform.machine() or "unknown CPU"


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """True where bf16 arithmetic runs natively on ``device`` (CUDA with bf16; AMX / AVX512-BF16 CPUs)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        return _cpu_native_bf16()
    return False


def resolve(precision: str, device: torch.device | str = "cpu", what: str = "computation") -> str:
    """``"bf16"`` or ``"fp32"`` for a requested ``precision`` (``auto`` | ``bf16`` | ``fp32``).

    ``what`` names the work in the warning an explicit bf16 on non-native hardware gets (once per
    ``what``).
    """
    if precision not in PRECISIONS:
        raise ConfigError(f"precision: {precision!r} is not one of {', '.join(PRECISIONS)}")
    if precision == "fp32":
        return "fp32"
    native = native_bf16(device)
    if precision == "auto":
        return "bf16" if native else "fp32"
    if not native and what not in _warned:
        _warned.add(what)
        warnings.warn(f"{what}: bf16 requested on {torch.device(device).type} without native bf16 (no AMX / "
                      "AVX512-BF16 / CUDA bf16): it runs emulated, much slower than fp32 (a training step ~40x "
                      "on an AVX2 CPU); use precision: auto or fp32", RuntimeWarning, stacklevel=2)
    return "bf16"
