"""tune_cpu_allocator: freed large buffers go back to the system (glibc)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from cvptools.runtime import tune_cpu_allocator

# Allocate, touch and free a 24 MiB buffer twice; print how much resident memory stayed.
# glibc's default raises its mmap threshold after the first free, so the second buffer comes
# from the heap and stays resident; with the fixed threshold both are unmapped on free.
PROBE = r"""
import sys, torch
from cvptools.runtime import tune_cpu_allocator
if sys.argv[1] == "tuned":
    assert tune_cpu_allocator()
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096
small = [torch.ones(1000) for _ in range(100)]
before = rss()
for _ in range(2):
    x = torch.ones(6 << 20)  # 24 MiB, every page touched
    small.append(torch.ones(1000))  # a live block above it on the heap
    del x
print((rss() - before) / 2**20)
"""


def _retained_mib(mode: str) -> float:
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_MMAP_THRESHOLD_"}
    env["OMP_NUM_THREADS"] = "1"
    out = subprocess.run([sys.executable, "-c", PROBE, mode], env=env, capture_output=True,
                         text=True, timeout=120, check=True)
    return float(out.stdout.split()[-1])


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                    reason="the allocator tuning applies to glibc only")
def test_freed_large_buffers_return_to_the_system():
    assert _retained_mib("default") > 16  # the default keeps the second buffer resident
    assert _retained_mib("tuned") < 4


def test_rejects_out_of_range_thresholds():
    with pytest.raises(ValueError, match="mmap_threshold"):
        tune_cpu_allocator(100)
    with pytest.raises(ValueError, match="mmap_threshold"):
        tune_cpu_allocator(64 << 20)


def test_user_environment_wins(monkeypatch):
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "131072")
    assert tune_cpu_allocator() is False
