"""tune_cpu_allocator: which freed buffers go back to the system (glibc)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from cvptools.runtime import tune_cpu_allocator

# Allocate, touch and free a 24 MiB buffer twice with a live block above it; print how much
# resident memory stayed. glibc's default raises its mmap threshold after the first free, so
# the second buffer comes from the heap and stays resident; with the fixed threshold both are
# unmapped on free. Then allocate and free it eight times in a row and print the page faults
# of the last one: with a fixed threshold every buffer faults its pages in again; with no
# mmap at all (and no trimming) the heap soon holds a hole that fits it (the first few
# allocations may not fit the hole a small block split) and its pages are reused.
PROBE = r"""
import resource, sys, torch
from cvptools.runtime import tune_cpu_allocator
if sys.argv[1] == "tuned":  # the default: a 16 MiB threshold
    assert tune_cpu_allocator()
if sys.argv[1] == "recycle":
    assert tune_cpu_allocator(mmap_threshold=None)
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096
small = [torch.ones(1000) for _ in range(100)]
before = rss()
for i in range(2):
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.ones(6 << 20)  # 24 MiB, every page touched
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    small.append(torch.ones(1000))  # a live block above it on the heap
    del x
retained = (rss() - before) / 2**20
for i in range(8):  # the same buffer size allocated and freed again and again (tiles)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.ones(6 << 20)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    del x
print(retained, faults)
"""


def _probe(mode: str) -> tuple[float, int]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env["OMP_NUM_THREADS"] = "1"
    out = subprocess.run([sys.executable, "-c", PROBE, mode], env=env, capture_output=True,
                         text=True, timeout=120, check=True)
    retained, faults = out.stdout.split()[-2:]
    return float(retained), int(faults)


GLIBC = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
    reason="the allocator tuning applies to glibc only",
)


@GLIBC
def test_freed_large_buffers_return_to_the_system_with_a_threshold():
    assert _probe("default")[0] > 16  # the default keeps the second buffer resident
    retained, faults = _probe("tuned")
    assert retained < 4
    assert faults > 4000  # 6144 pages of 4 KiB faulted in again, every time


@GLIBC
def test_recycle_mode_reuses_pages_without_faults():
    retained, faults = _probe("recycle")
    assert retained > 16  # freed buffers stay resident, for the next allocation
    assert faults < 500


def test_rejects_out_of_range_thresholds():
    with pytest.raises(ValueError, match="mmap_threshold"):
        tune_cpu_allocator(100)
    with pytest.raises(ValueError, match="mmap_threshold"):
        tune_cpu_allocator(64 << 20)
    with pytest.raises(ValueError, match="trim_threshold"):
        tune_cpu_allocator(trim_threshold=-1)


@pytest.mark.parametrize("name", ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_",
                                  "MALLOC_MMAP_MAX_"])
def test_user_environment_wins(monkeypatch, name):
    monkeypatch.setenv(name, "131072")
    assert tune_cpu_allocator() is False


@GLIBC
def test_calling_again_is_harmless_and_nothing_else_is_touched():
    """The settings are applied again on each call (no module state), and the library has no
    other allocator hooks (no heap trimming behind the caller's back)."""
    code = ("import cvptools.runtime as r; "
            "assert r.tune_cpu_allocator() and r.tune_cpu_allocator(); "
            "assert r.tune_cpu_allocator(mmap_threshold=None); "
            "assert not hasattr(r, '_trim_heap') and not hasattr(r, '_applied')")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=120)
