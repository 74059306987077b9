"""Process-wide runtime settings for CPU inference.

A forward pass allocates and frees gigabytes of tensors (every conv output, every tile):
4.4 GB per 640x480 / 5-view forward, 27 GB at 1600x1184. Where those come from matters:

- glibc's default raises its mmap threshold each time a large block is freed (up to 32 MiB),
  so resident memory grows well above what one view needs (peak RSS 0.92 GiB at 640x480).
- A fixed 8 MiB mmap threshold (sessions 2-5) returns every block of 8 MiB or more to the
  system on free, and the next allocation faults its pages in again, zero-filled by the
  kernel: 1.1 million page faults and ~2.5 s of system CPU time per 640x480 forward, 6.7
  million and ~15 s per 1600x1184 forward. The heap's default trim threshold (128 KiB)
  also gives back, and faults in again, the smaller blocks between tiles.

:func:`tune_cpu_allocator` by default fixes the mmap threshold at 16 MiB (the feature tiles'
~15 MiB activations and the regulariser's row chunks are recycled from the heap; volume-sized
buffers are mapped and unmapped)
and lets the heap keep up to 1 GiB of free memory at its top. Measured at 640x480 / 5 views,
fp32, 2 cores: 0.29 M page faults and ~0.6 s system time per forward, peak RSS 0.80-0.84 GiB
with tiled regularisation (session 6); 0.13-0.14 M faults, ~0.48 s system time and
0.79-0.82 GiB since the regulariser streams rows (sessions 7-8).

``mmap_threshold=None`` maps nothing: every buffer is recycled from the heap and a forward
takes no page faults once the heap has grown (1600x1184: 34.2 s against 41.9 s for the 8 MiB
threshold, alternated in one run, 3.04 GiB peak). Heap fragmentation makes its peak memory
vary from run to run (0.84-1.11 GiB at 640x480), so it is opt-in. Volume-sized inference
buffers are mapped directly in either mode (:func:`cvptools.layers._fastconv.empty_mapped`).
The ``cvptools`` command line calls it at start with the defaults.

It changes the whole process, so the library never calls it on import: a program embedding
cvptools layers calls it once if it wants the same behaviour.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

__all__ = ["DEFAULT_MMAP_THRESHOLD", "DEFAULT_TRIM_THRESHOLD", "tune_cpu_allocator"]

#: Blocks of at least this many bytes are mmapped (and unmapped when freed): 16 MiB.
DEFAULT_MMAP_THRESHOLD = 16 << 20
#: Free memory at the top of the heap beyond this many bytes goes back to the system: 1 GiB.
DEFAULT_TRIM_THRESHOLD = 1 << 30

# glibc's mallopt parameter numbers, and its default M_MMAP_MAX.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -3, -4
_GLIBC_MMAP_MAX = 65536
_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_MAX_")
_applied: tuple[int | None, int] | None = None


def tune_cpu_allocator(
    mmap_threshold: int | None = DEFAULT_MMAP_THRESHOLD,
    trim_threshold: int = DEFAULT_TRIM_THRESHOLD,
) -> bool:
    """Set glibc's mmap and trim thresholds for inference-sized tensors (module doc).

    Does nothing (returns False) where the C library is not glibc (macOS, Windows, musl) or
    when the user already set ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_`` or
    ``MALLOC_MMAP_MAX_`` in the environment (their choice wins). Calling it again with the
    same values is a no-op.

    Args:
        mmap_threshold: bytes, between 4096 and 32 MiB (glibc's limit): allocations at
            least this large are mmapped, i.e. returned to the system when freed. ``None``:
            never mmap, every block is recycled from the heap (no page faults, fastest for
            large images, peak memory varies with fragmentation).
        trim_threshold: bytes of free memory the heap keeps at its top before shrinking
            (>= 0).

    Returns:
        True when the settings are in effect.

    Raises:
        ValueError: ``mmap_threshold`` outside [4096, 32 MiB] or ``trim_threshold`` < 0.

    Example:
        >>> from cvptools.runtime import tune_cpu_allocator
        >>> tune_cpu_allocator()  # doctest: +SKIP
        True
    """
    global _applied
    if mmap_threshold is not None and not 4096 <= int(mmap_threshold) <= 32 << 20:
        raise ValueError(f"mmap_threshold must be None or in [4096, {32 << 20}] bytes, "
                         f"got {mmap_threshold}")
    if int(trim_threshold) < 0:
        raise ValueError(f"trim_threshold must be >= 0 bytes, got {trim_threshold}")
    if any(name in os.environ for name in _ENV):
        return False
    want = (None if mmap_threshold is None else int(mmap_threshold), int(trim_threshold))
    if _applied == want:
        return True
    libc = _glibc()
    if libc is None:
        return False
    settings = [(_M_TRIM_THRESHOLD, min(want[1], 2**31 - 1))]
    if want[0] is None:
        settings.append((_M_MMAP_MAX, 0))
    else:
        settings += [(_M_MMAP_MAX, _GLIBC_MMAP_MAX), (_M_MMAP_THRESHOLD, want[0])]
    if not all(libc.mallopt(param, value) == 1 for param, value in settings):
        return False
    _applied = want
    return True


@functools.lru_cache(maxsize=1)
def _glibc() -> ctypes.CDLL | None:
    """The C library when it is glibc (it has ``mallopt`` and ``malloc_trim``), else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version  # noqa: B018  (other C libraries lack it)
        libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


def _trim_heap() -> None:
    """Give the heap's free pages back to the system (glibc ``malloc_trim(0)``; else no-op)."""
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)
