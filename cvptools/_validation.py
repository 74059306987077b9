"""Input checks shared by the public functions: each raises ``ValueError`` naming the argument."""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "check_tensor",
    "check_shape",
    "check_finite",
    "check_positive",
    "check_same_device",
    "check_batch",
]


def check_tensor(x: object, name: str) -> torch.Tensor:
    """Raise ``ValueError`` unless ``x`` is a floating-point tensor."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    return x


def check_shape(x: torch.Tensor, name: str, shape: Sequence[int | str | None]) -> None:
    """Check ``x`` against a pattern such as ``("B", 3, 3)``; ``"..."`` matches leading dims.

    Integers must match exactly; strings and ``None`` match any size (strings are only
    used in the error message). ``"..."`` as the first entry matches zero or more dims.
    """
    check_tensor(x, name)
    pattern = list(shape)
    leading = bool(pattern) and pattern[0] == "..."
    if leading:
        pattern = pattern[1:]
    ok = x.dim() >= len(pattern) if leading else x.dim() == len(pattern)
    if ok:
        tail = x.shape[x.dim() - len(pattern):]
        ok = all(not isinstance(p, int) or p == s for p, s in zip(pattern, tail))
    if not ok:
        want = "(" + ", ".join(str(p) for p in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or infinity."""
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} must be finite (found NaN or inf)")


def check_positive(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` unless every entry of ``x`` is finite and > 0."""
    check_finite(x, name)
    if not bool((x > 0).all()):
        raise ValueError(f"{name} must be > 0 everywhere (min {float(x.min()):g})")


def check_same_device(*named: tuple[str, torch.Tensor]) -> None:
    """Raise ``ValueError`` unless all tensors live on one device."""
    devices = {str(t.device) for _, t in named}
    if len(devices) > 1:
        desc = ", ".join(f"{n} on {t.device}" for n, t in named)
        raise ValueError(f"tensors must be on the same device: {desc}")


def check_batch(expected: int, got: int, name: str) -> None:
    """Raise ``ValueError`` if a batch size ``got`` of ``name`` differs from ``expected``."""
    if expected != got:
        raise ValueError(f"{name} has batch size {got}, expected {expected}")
