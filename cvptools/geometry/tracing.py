"""Whether the code runs under a graph exporter, for the checks that read tensor values.

Input checks such as "all entries finite" or "every depth > 0" read values and branch in
Python. ``torch.export`` (and so ``torch.onnx.export(..., dynamo=True)``) refuses to branch
on data it only knows symbolically, and the TorchScript tracer would record just the branch
taken for the example input. The functions that validate values skip those checks while
:func:`is_tracing` is true; every normal call keeps them. Checks of shapes, dtypes and
devices are static and always run.
"""

from __future__ import annotations

import torch

__all__ = ["is_tracing"]


def is_tracing() -> bool:
    """True while ``torch.export`` / the dynamo ONNX exporter or the TorchScript tracer
    records the running code, False otherwise (also under ``torch.compile``, whose graph
    breaks handle value checks).

    Returns:
        Whether the value-reading input checks should be skipped.

    Example:
        >>> if not is_tracing():
        ...     check_finite(intrinsics, "intrinsics")
    """
    if torch.jit.is_tracing():
        return True
    exporting = getattr(torch.compiler, "is_exporting", None)  # torch >= 2.5
    return bool(exporting()) if exporting is not None else False
