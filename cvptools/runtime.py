"""Process-wide runtime settings for CPU inference.

glibc's ``malloc`` raises its mmap threshold each time a large block is freed (up to 32 MiB),
so after the first few tensors, volume-sized buffers come from the heap and stay mapped when
freed: the resident memory of a long inference grows well above what one view needs.
:func:`tune_cpu_allocator` fixes the threshold instead, so every buffer of at least a few MiB
is mapped on allocation and returned to the system when freed, while smaller ones are still
recycled from the heap. Measured with ``benchmarks/forward.py`` (640x480, 5 views, fp32,
2 cores): peak RSS 0.92 -> 0.83 GiB and slightly faster (fewer page faults than the default,
which reuses nothing from mmapped blocks). The ``cvptools`` command line calls it at start.

It changes the whole process, so the library never calls it on import: a program embedding
cvptools layers calls it once if it wants the same behaviour.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["DEFAULT_MMAP_THRESHOLD", "tune_cpu_allocator"]

#: Blocks of at least this many bytes are mmapped (and unmapped when freed): 8 MiB.
DEFAULT_MMAP_THRESHOLD = 8 << 20

_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter number
_applied: int | None = None


def tune_cpu_allocator(mmap_threshold: int = DEFAULT_MMAP_THRESHOLD) -> bool:
    """Fix glibc's mmap threshold so freed large tensors go back to the system.

    Does nothing (returns False) where the C library is not glibc (macOS, Windows, musl) or
    when the user already set ``MALLOC_MMAP_THRESHOLD_`` in the environment (their choice
    wins). Calling it again with the same value is a no-op.

    Args:
        mmap_threshold: bytes; allocations at least this large are mmapped. Between 4096 and
            32 MiB (glibc's limit).

    Returns:
        True when the threshold is in effect.

    Raises:
        ValueError: ``mmap_threshold`` outside [4096, 32 MiB].

    Example:
        >>> from cvptools.runtime import tune_cpu_allocator
        >>> tune_cpu_allocator()  # doctest: +SKIP
        True
    """
    global _applied
    if not 4096 <= int(mmap_threshold) <= 32 << 20:
        raise ValueError(f"mmap_threshold must be in [4096, {32 << 20}] bytes, "
                         f"got {mmap_threshold}")
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    if _applied == int(mmap_threshold):
        return True
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        # glibc only: other C libraries lack gnu_get_libc_version
        libc.gnu_get_libc_version  # noqa: B018
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    if mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) != 1:
        return False
    _applied = int(mmap_threshold)
    return True
