"""Single-threaded CPU workers for independent pieces of work (feature tiles, blocks).

OpenMP splits each of torch's CPU operators evenly over its threads, and the operator ends
when its slowest thread does. When another process shares one of the cores, every operator
waits for the thread on that core. Handing whole pieces of work (tiles) to single-threaded
workers instead lets each worker take the next piece when it is free. A worker that shares
its core does fewer pieces, and nothing waits for it.

A worker limits only its own thread: it sets the OpenMP runtime's per-thread thread count
(``omp_set_num_threads`` called from that thread). The caller's thread count and torch's
process-wide setting stay as they are. That needs torch's ATen parallel backend to be
OpenMP and the runtime to be found among the libraries mapped into the process (Linux).
:func:`worker_support` says whether it holds, and why not.
"""

from __future__ import annotations

import ctypes
import functools
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import torch

from cvptools._int_checks import check_int

__all__ = ["SingleThreadWorkers", "check_workers", "resolve_workers", "worker_support"]

T = TypeVar("T")

#: Library names of the OpenMP runtimes torch is built with (GNU, Intel, LLVM).
_OPENMP_NAMES = ("libgomp", "libiomp5", "libomp")


@functools.lru_cache(maxsize=1)  # the process's loaded libraries do not change under it
def _openmp_runtime() -> tuple[ctypes.CDLL | None, str]:
    if "ATen parallel backend: OpenMP" not in torch.__config__.parallel_info():
        return None, "torch's ATen parallel backend is not OpenMP"
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "/" in line}
    except OSError:
        return None, "the process's mapped libraries cannot be read (not Linux)"
    for path in sorted(paths):
        name = path.rsplit("/", 1)[-1]
        if name.startswith(_OPENMP_NAMES) and ".so" in name:
            try:
                lib = ctypes.CDLL(path)  # already loaded: the same runtime torch runs on
                lib.omp_set_num_threads.argtypes = [ctypes.c_int]
                return lib, f"OpenMP runtime {name}"
            except (OSError, AttributeError) as exc:
                return None, f"the OpenMP runtime {path} cannot be called: {exc}"
    return None, "no OpenMP runtime is mapped into the process"


def worker_support() -> tuple[bool, str]:
    """Whether :class:`SingleThreadWorkers` can run here, and the reason.

    Returns:
        ``(True, "OpenMP runtime <library>")``, or ``(False, why not)``.
    """
    lib, why = _openmp_runtime()
    return lib is not None, why


def check_workers(workers: object) -> None:
    """Raise ``ValueError`` unless ``workers`` is ``"auto"``, None, 0 or an int >= 2 (one
    single-threaded worker would only be slower than the calling thread)."""
    if not (workers is None or workers == "auto" or (
            isinstance(workers, int) and not isinstance(workers, bool)
            and (workers == 0 or workers >= 2))):
        raise ValueError(f"workers must be 'auto', None, 0 or an int >= 2, got {workers!r}")


def resolve_workers(workers: int | str | None) -> int:
    """The worker count a setting gives in the calling thread (0: no workers).

    Args:
        workers: ``"auto"`` (the calling thread's ``torch.get_num_threads()`` when that is
            at least 2 and :func:`worker_support` holds, else 0); None or 0 (none: the work
            runs in the calling thread on torch's threads); or an int >= 2.

    Returns:
        The count, 0 or >= 2.

    Raises:
        ValueError: ``workers`` is not one of these (:func:`check_workers`).
        RuntimeError: an int is asked for and :func:`worker_support` does not hold.
    """
    check_workers(workers)
    if not workers:
        return 0
    supported, why = worker_support()
    if workers == "auto":
        n = torch.get_num_threads()
        return n if n >= 2 and supported else 0
    if not supported:
        raise RuntimeError(f"workers={workers} cannot run here: {why}")
    return workers


class SingleThreadWorkers:
    """``n`` threads, each running torch's CPU operators on one OpenMP thread.

    :meth:`map` runs ``fn(item)`` for every item, each in whichever worker is free, under the
    calling thread's grad mode, inference mode and CPU autocast state (all thread-local in
    torch). Use as a context manager: the threads end on exit.

    Args:
        n: the number of workers, >= 1.

    Raises:
        RuntimeError: :func:`worker_support` does not hold, or (from :meth:`map`) a worker's
            thread count did not become 1.

    Example:
        >>> with SingleThreadWorkers(2) as workers:      # doctest: +SKIP
        ...     tiles = workers.map(net, pieces)
    """

    def __init__(self, n: int) -> None:
        check_int(n, "n")
        lib, why = _openmp_runtime()
        if lib is None:
            raise RuntimeError(f"single-threaded workers cannot run here: {why}")
        self._lib, self.n = lib, n
        self._ready = threading.local()
        self._pool = ThreadPoolExecutor(n, thread_name_prefix="cvptools-worker")

    def __enter__(self) -> SingleThreadWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the worker threads: work not yet started is dropped (an interrupted
        :meth:`map` stops after the pieces in progress), the pieces running finish."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def _one_thread(self) -> None:
        if getattr(self._ready, "done", False):
            return
        torch.get_num_threads()  # torch's lazy per-thread set-up first, or it resets the count
        self._lib.omp_set_num_threads(1)
        if torch.get_num_threads() != 1:
            raise RuntimeError("a worker's OpenMP thread count did not become 1")
        self._ready.done = True

    def map(self, fn: Callable[[Any], T], items: Iterable[Any]) -> list[T]:
        """``[fn(item) for item in items]``, computed by the workers.

        Raises:
            Exception: the first (in item order) that a call raised, after all calls ended.
        """
        grad = torch.is_grad_enabled()
        inference = torch.is_inference_mode_enabled()
        autocast = torch.is_autocast_enabled("cpu")
        dtype = torch.get_autocast_dtype("cpu")

        def call(item: Any) -> T:
            self._one_thread()
            with torch.inference_mode(inference), torch.set_grad_enabled(grad), \
                    torch.autocast("cpu", dtype=dtype, enabled=autocast):
                return fn(item)

        futures = [self._pool.submit(call, item) for item in items]
        errors = [f.exception() for f in futures]
        for e in errors:
            if e is not None:
                raise e
        return [f.result() for f in futures]
