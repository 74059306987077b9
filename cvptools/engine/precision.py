"""The compute precision a device runs well, and a description of the CPU for reports.

``precision="auto"`` (:attr:`cvptools.models.CVPConfig.precision`) resolves per device with
:func:`resolve_precision`: bfloat16 where the hardware computes it natively (a CPU with
AMX or AVX512-BF16 whose oneDNN bfloat16 kernels pass :func:`~cvptools.engine.probe_onednn`;
a CUDA device that supports bfloat16), float32 elsewhere. On a CPU without native bfloat16
every bfloat16 convolution is emulated: an explicit ``"bf16"`` there is honoured, with a
warning that names the CPU and the measured slowdown.
"""

from __future__ import annotations

import functools
import platform
import warnings

import torch

from cvptools.engine.fastconv import probe_onednn

__all__ = [
    "PRECISION_NAMES",
    "EMULATED_BF16_SLOWDOWN",
    "cpu_flags",
    "cpu_model",
    "describe_cpu",
    "native_bfloat16",
    "resolve_precision",
]

#: Accepted precision names of :func:`resolve_precision`.
PRECISION_NAMES = ("auto", "fp32", "bf16")

#: Measured slowdown of bare torch bfloat16 conv2d / conv3d against float32 on a CPU without
#: native bfloat16 (an AVX2-only AMD EPYC, torch 2.13): named in the warning.
EMULATED_BF16_SLOWDOWN = "55-125x"

#: CPU feature flags (``/proc/cpuinfo``) that give native bfloat16 matrix arithmetic.
_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.cache  # the CPU does not change while the process runs
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from ``/proc/cpuinfo`` (Linux); empty where unavailable."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``'s ``model name``, else ``platform``'s)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def describe_cpu() -> str:
    """One line naming the CPU, torch's CPU capability (the vector ISA its kernels use) and
    whether bfloat16 is native, e.g. ``"AMD EPYC 7B13, torch CPU capability AVX2, bf16
    emulated"``."""
    native, _ = native_bfloat16(torch.device("cpu"))
    return (f"{cpu_model()}, torch CPU capability {torch.backends.cpu.get_cpu_capability()}, "
            f"bf16 {'native' if native else 'emulated'}")


def native_bfloat16(device: torch.device | str) -> tuple[bool, str]:
    """Whether ``device`` computes bfloat16 convolutions natively, and why not.

    Args:
        device: a torch device (only its type and index are read).

    Returns:
        ``(native, reason)``; ``reason`` is empty when native.
    """
    device = torch.device(device)
    if device.type == "cuda":
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
            return True, ""
        return False, "this CUDA device has no bfloat16 support"
    if device.type != "cpu":
        return False, f"no bfloat16 detection for device type {device.type!r}"
    flags = cpu_flags()
    if not any(f in flags for f in _BF16_FLAGS):
        return False, f"{cpu_model()} has neither AMX nor AVX512-BF16"
    probe = probe_onednn()
    if not (probe.ok and probe.bfloat16):
        return False, f"oneDNN bfloat16 kernels failed their check ({probe.bfloat16_reason})"
    return True, ""


def resolve_precision(name: str, device: torch.device | str, warn: bool = True) -> str:
    """``"fp32"`` or ``"bf16"`` for a precision name on ``device``.

    Args:
        name: ``"auto"`` (bf16 where :func:`native_bfloat16`, else fp32), ``"fp32"`` or
            ``"bf16"``.
        device: where the computation runs.
        warn: warn about emulated bfloat16 (below); False for a caller that only reports
            the precision (the computation that follows warns itself).

    Returns:
        The precision to compute in.

    Raises:
        ValueError: an unknown name.

    Warns:
        RuntimeWarning: ``"bf16"`` on a device without native bfloat16 (once per call
            site under Python's default warning filters): it runs, emulated, many times
            slower than float32.
    """
    if name not in PRECISION_NAMES:
        raise ValueError(f"precision must be one of {PRECISION_NAMES}, got {name!r}")
    if name == "fp32":
        return name
    native, reason = native_bfloat16(device)
    if name == "auto":
        return "bf16" if native else "fp32"
    if not native and warn:
        warnings.warn(
            f"precision='bf16' on {torch.device(device)}: {reason}, so bfloat16 is emulated "
            f"there ({EMULATED_BF16_SLOWDOWN} slower than float32 measured for bare "
            f"convolutions on such a CPU); precision='auto' or 'fp32' runs float32",
            RuntimeWarning, stacklevel=2,
        )
    return "bf16"
