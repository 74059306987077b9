"""Process-wide glibc allocator settings for CPU inference (explicit opt-in).

A forward pass allocates and frees gigabytes of tensors. glibc's default raises its mmap
threshold each time a large block is freed (up to 32 MiB), so resident memory grows above
what one view needs; a low fixed threshold instead unmaps every large block on free, and the
next allocation faults its pages in again.

:func:`tune_cpu_allocator` by default fixes the mmap threshold at 16 MiB (smaller blocks are
recycled from the heap, larger ones mapped and unmapped) and lets the heap keep up to 1 GiB
of free memory at its top before trimming. ``mmap_threshold=None`` maps nothing: every block
is recycled from the heap (no page faults once the heap has grown; peak memory varies with
fragmentation). The ``cvptools`` command line calls it at start with the defaults.

It changes the whole process, so the library never calls it: a program embedding cvptools
calls it once if it wants the same behaviour. The same holds for :func:`set_cpu_threads`,
which the command line applies for its ``--threads`` option, and for
:class:`ThreadGovernor`, which ``--threads auto`` hands to the per-view loops.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

from cvptools._int_checks import check_int

__all__ = [
    "DEFAULT_MMAP_THRESHOLD", "DEFAULT_TRIM_THRESHOLD", "ThreadGovernor", "available_cores",
    "cpu_wait_times", "release_free_heap", "set_cpu_threads", "tune_cpu_allocator",
]

#: Blocks of at least this many bytes are mmapped (and unmapped when freed): 16 MiB.
DEFAULT_MMAP_THRESHOLD = 16 << 20
#: Free memory at the top of the heap beyond this many bytes goes back to the system: 1 GiB.
DEFAULT_TRIM_THRESHOLD = 1 << 30

# glibc's mallopt parameter numbers, and its default M_MMAP_MAX.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -3, -4
_GLIBC_MMAP_MAX = 65536
_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_MAX_")


def tune_cpu_allocator(
    mmap_threshold: int | None = DEFAULT_MMAP_THRESHOLD,
    trim_threshold: int = DEFAULT_TRIM_THRESHOLD,
) -> bool:
    """Set glibc's mmap and trim thresholds for inference-sized tensors (module doc).

    Does nothing (returns False) where the C library is not glibc (macOS, Windows, musl) or
    when the user already set ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_`` or
    ``MALLOC_MMAP_MAX_`` in the environment (their choice wins). Calling it again with the
    same values changes nothing.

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
    if mmap_threshold is not None and not 4096 <= int(mmap_threshold) <= 32 << 20:
        raise ValueError(f"mmap_threshold must be None or in [4096, {32 << 20}] bytes, "
                         f"got {mmap_threshold}")
    if int(trim_threshold) < 0:
        raise ValueError(f"trim_threshold must be >= 0 bytes, got {trim_threshold}")
    if any(name in os.environ for name in _ENV):
        return False
    want = (None if mmap_threshold is None else int(mmap_threshold), int(trim_threshold))
    libc = _glibc()
    if libc is None:
        return False
    settings = [(_M_TRIM_THRESHOLD, min(want[1], 2**31 - 1))]
    if want[0] is None:
        settings.append((_M_MMAP_MAX, 0))
    else:
        settings += [(_M_MMAP_MAX, _GLIBC_MMAP_MAX), (_M_MMAP_THRESHOLD, want[0])]
    return all(libc.mallopt(param, value) == 1 for param, value in settings)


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


def release_free_heap() -> bool:
    """Give the C heap's free pages back to the system (glibc ``malloc_trim(0)``).

    Freed tensors stay in the heap's free lists (counted in resident memory) until reused;
    before a volume-sized allocation, which the heap cannot serve from them anyway, returning
    them lowers peak memory. It changes no allocator setting and frees no live memory.

    Returns:
        True where the C library is glibc (and the call was made), else False.
    """
    libc = _glibc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one, e.g. a
    container's or ``taskset``'s share, else ``os.cpu_count()``); at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def set_cpu_threads(threads: int | None = None) -> int:
    """Set the threads torch's CPU operators use (``torch.set_num_threads``), process-wide.

    Args:
        threads: an int >= 1, or None for :func:`available_cores` (torch's own default counts
            the machine's cores, which oversubscribes a container or a ``taskset`` share);
            with None and ``OMP_NUM_THREADS`` set in the environment, that setting stays.

    Returns:
        The thread count now in effect.

    Raises:
        ValueError: ``threads`` is not None or an int >= 1.
    """
    import torch  # here: the allocator functions above must not need torch

    if threads is None:
        if os.environ.get("OMP_NUM_THREADS"):
            return torch.get_num_threads()
        threads = available_cores()
    check_int(threads, "threads", optional=True)
    torch.set_num_threads(threads)
    return torch.get_num_threads()


def cpu_wait_times() -> dict[int, tuple[int, int]] | None:
    """Per thread of this process: ``(ns on a CPU, ns runnable but waiting for one)``.

    Read from Linux's ``/proc/self/task/*/schedstat``. The waiting time grows only when the
    process has more runnable threads than the CPUs give it: other processes hold them.

    Returns:
        ``{thread id: (running ns, waiting ns)}``, or None where the kernel does not provide
        it (not Linux, or a kernel without scheduler statistics).
    """
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return None
    out = {}
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/schedstat") as f:
                fields = f.read().split()
            out[int(tid)] = (int(fields[0]), int(fields[1]))
        except (OSError, ValueError, IndexError):  # a thread that ended meanwhile
            continue
    return out or None


def _wait_share(before: dict, after: dict) -> float:
    """Share of the runnable time of the threads in both samples spent waiting for a CPU."""
    run = wait = 0
    for tid, (r, w) in after.items():
        if tid in before:
            run += r - before[tid][0]
            wait += w - before[tid][1]
    return wait / (run + wait) if run + wait > 0 else 0.0


class ThreadGovernor:
    """Chooses torch's CPU thread count between units of work (views) from contention.

    OpenMP splits each operation evenly over its threads, and a thread that shares its core
    with another process makes the others wait for it: beside one busy process on 2 cores,
    two threads are slower than one. The governor measures, over each unit of work, the share
    of this process's runnable time spent waiting for a CPU (:func:`cpu_wait_times`). Above
    ``max_wait_share`` it tries one thread less for the next unit; every ``probe_every``
    units below the maximum it tries one thread more, so the count comes back when the other
    process ends. A tried count is kept only if its unit ran faster per work item than the
    last unit at the previous count (after a drop that did not help, no drop is tried for
    ``probe_every`` units). Each change calls
    :func:`set_cpu_threads`, which is process-wide: the library uses a governor only where
    the caller hands one over (``cvptools infer`` and ``reconstruct``, whose ``--threads``
    default is ``auto``).

    Args:
        max_threads: the most threads (default: :func:`available_cores`), >= 1.
        max_wait_share: waiting share above which a thread is dropped, in (0, 1).
        probe_every: units of work between tries of one thread more, >= 1.

    Attributes:
        threads: the count now in effect (after :meth:`start`).
        history: ``(threads, seconds per item, waiting share)`` of every finished unit.

    Example:
        >>> gov = ThreadGovernor()
        >>> gov.start()                      # doctest: +SKIP
        >>> for view in views:               # doctest: +SKIP
        ...     t = time.perf_counter(); run(view)
        ...     gov.finished(time.perf_counter() - t)
    """

    def __init__(self, max_threads: int | None = None, max_wait_share: float = 0.2,
                 probe_every: int = 8) -> None:
        if max_threads is None:
            max_threads = available_cores()
        check_int(max_threads, "max_threads", optional=True)
        if not 0 < max_wait_share < 1:
            raise ValueError(f"max_wait_share must be in (0, 1), got {max_wait_share!r}")
        check_int(probe_every, "probe_every")
        self.max_threads, self.max_wait_share = max_threads, max_wait_share
        self.probe_every = probe_every
        self.threads = max_threads
        self.history: list[tuple[int, float, float]] = []
        self._since_change = 0
        self._tried_from: int | None = None  # the count before the unit being judged
        self._hold = 0  # units left in which a drop is not tried again
        self._sample: dict | None = None

    def start(self) -> int:
        """Apply the current count and begin measuring the next unit; returns the count."""
        self.threads = set_cpu_threads(self.threads)
        self._sample = cpu_wait_times()
        return self.threads

    def finished(self, seconds: float, items: float = 1.0) -> int:
        """Record a unit of ``items`` work items done in ``seconds``, choose and apply the
        count for the next unit (and begin measuring it); returns that count."""
        after = cpu_wait_times()
        share = (_wait_share(self._sample, after)
                 if self._sample is not None and after is not None else 0.0)
        per_item = seconds / max(items, 1e-12)
        n = self.threads
        self.history.append((n, per_item, share))
        self._since_change += 1
        if self._tried_from is not None:  # judge the unit after a change against the one before
            base, self._tried_from = self._tried_from, None
            nxt = n if per_item < self.history[-2][1] else base
            if nxt == base and base > n:  # dropping did not help: no drop for a while
                self._hold = self.probe_every
        elif share > self.max_wait_share and n > 1 and self._hold <= 0:
            self._tried_from, nxt = n, n - 1
        elif n < self.max_threads and self._since_change >= self.probe_every:
            self._tried_from, nxt = n, n + 1
        else:
            nxt = n
        self._hold -= 1
        if nxt != n:
            self._since_change = 0
            self.threads = set_cpu_threads(nxt)
        self._sample = cpu_wait_times()
        return self.threads
