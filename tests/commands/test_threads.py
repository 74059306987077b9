"""``--threads`` on every subcommand and :func:`cvptools.runtime.set_cpu_threads`."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from cvptools.cli import build_parser
from cvptools.runtime import available_cores, set_cpu_threads


def test_every_subcommand_takes_threads():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert sub.choices, "no subcommands registered"
    for name, parser in sub.choices.items():
        flags = {s for a in parser._actions for s in a.option_strings}
        assert "--threads" in flags, name


@pytest.mark.parametrize("bad", ["0", "-2", "two", "1.5"])
def test_threads_refuses_bad_values(bad):
    r = subprocess.run([sys.executable, "-m", "cvptools", "plan", "--threads", bad],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "--threads" in r.stderr and "Traceback" not in r.stderr


def test_set_cpu_threads_sets_and_restores(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    try:
        assert set_cpu_threads(1) == 1 == torch.get_num_threads()
        assert set_cpu_threads(None) == available_cores() == torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="threads must be"):
        set_cpu_threads(0)
    with pytest.raises(ValueError, match="threads must be"):
        set_cpu_threads(True)


def test_available_cores_follows_the_affinity_mask():
    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no sched_getaffinity on this OS")
    assert available_cores() == len(os.sched_getaffinity(0))
    # A process pinned to one core sees one core, whatever the machine has.
    code = ("import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
            "from cvptools.runtime import available_cores; print(available_cores())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "1"


def test_cli_applies_threads():
    code = ("import torch, cvptools.cli as c; c.COMMANDS = ('plan',); "
            "import cvptools.commands.plan as p; orig = p.run; "
            "p.run = lambda a: print('threads', torch.get_num_threads()) or 0; "
            "raise SystemExit(c.main(['plan', '--threads', '1']))")
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "threads 1" in r.stdout
