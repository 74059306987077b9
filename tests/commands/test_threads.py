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


# ------------------------------------------------------------------ ThreadGovernor
class _Host:
    """Scripted contention: each unit of work adds (run, wait) ns to one thread."""

    def __init__(self, monkeypatch):
        import cvptools.runtime as rt

        self.run = self.wait = 0
        self.set = []
        monkeypatch.setattr(rt, "cpu_wait_times", lambda: {1: (self.run, self.wait)})
        monkeypatch.setattr(rt, "set_cpu_threads", lambda n: self.set.append(n) or n)

    def unit(self, gov, seconds, share):
        self.run += int(1e9 * seconds * (1 - share))
        self.wait += int(1e9 * seconds * share)
        return gov.finished(seconds, items=2.0)


def test_governor_drops_a_thread_under_contention_and_comes_back(monkeypatch):
    from cvptools.runtime import ThreadGovernor

    host = _Host(monkeypatch)
    gov = ThreadGovernor(max_threads=2, probe_every=3)
    assert gov.start() == 2 and host.set == [2]
    assert host.unit(gov, 10.0, share=0.35) == 1  # contended: one thread less is tried
    assert host.unit(gov, 6.0, share=0.01) == 1   # faster: kept
    assert host.unit(gov, 6.0, share=0.01) == 1
    assert host.unit(gov, 6.0, share=0.01) == 2   # 3 units since the change: try one more
    assert host.unit(gov, 9.0, share=0.30) == 1   # slower than 6 s: back
    for _ in range(2):
        assert host.unit(gov, 6.0, share=0.0) == 1
    assert host.unit(gov, 6.0, share=0.0) == 2    # the busy process has gone
    assert host.unit(gov, 3.5, share=0.02) == 2   # faster: kept
    assert host.unit(gov, 3.5, share=0.02) == 2   # at the maximum, nothing to try
    assert host.set == [2, 1, 2, 1, 2]
    assert gov.history[0] == (2, 5.0, pytest.approx(0.35))  # seconds per item, share


def test_governor_keeps_the_count_when_dropping_does_not_help(monkeypatch):
    from cvptools.runtime import ThreadGovernor

    host = _Host(monkeypatch)
    gov = ThreadGovernor(max_threads=2, probe_every=4)
    gov.start()
    assert host.unit(gov, 4.0, share=0.5) == 1
    assert host.unit(gov, 8.0, share=0.0) == 2  # slower with one: back, and hold
    for _ in range(3):  # waiting, but no drop is tried again for probe_every units
        assert host.unit(gov, 4.0, share=0.5) == 2
    assert host.unit(gov, 4.0, share=0.5) == 1  # tried again
    one = ThreadGovernor(max_threads=1)
    one.start()
    assert host.unit(one, 4.0, share=0.9) == 1  # nothing below one thread


def test_governor_refuses_bad_settings():
    from cvptools.runtime import ThreadGovernor

    for kwargs, name in (({"max_threads": 0}, "max_threads"), ({"max_threads": True},
                         "max_threads"), ({"max_wait_share": 1.0}, "max_wait_share"),
                         ({"max_wait_share": 0}, "max_wait_share"),
                         ({"probe_every": 0}, "probe_every")):
        with pytest.raises(ValueError, match=name):
            ThreadGovernor(**kwargs)


def test_cpu_wait_times_see_waiting_beside_busy_processes():
    """This process's thread waits for a CPU while more busy processes than cores run."""
    import threading
    import time

    from cvptools.runtime import _wait_share, cpu_wait_times

    before = cpu_wait_times()
    if before is None:
        pytest.skip("no /proc/self/task/*/schedstat (not Linux or no scheduler statistics)")
    assert threading.get_native_id() in before
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(2 * available_cores())]
    try:
        time.sleep(0.5)  # the busy processes are running
        before = cpu_wait_times()
        end = time.perf_counter() + 1.0
        while time.perf_counter() < end:
            pass
        after = cpu_wait_times()
    finally:
        for p in busy:
            p.kill()
            p.wait()
    mine = threading.get_native_id()
    assert after[mine][0] > before[mine][0]  # it ran
    # with 2 busy processes per core a spinning thread gets at most ~1/3 of a core
    assert _wait_share({mine: before[mine]}, {mine: after[mine]}) > 0.3


@pytest.mark.parametrize("command, flags, omp, governed, threads", [
    ("infer", ["--threads", "auto"], None, True, None),
    ("infer", [], None, True, None),  # the default of the per-view commands
    ("reconstruct", [], None, True, None),
    ("infer", [], "1", False, 1),  # OMP_NUM_THREADS fixes the count
    ("infer", ["--threads", "1"], None, False, 1),
    ("plan", ["--threads", "auto"], None, False, None),
    ("plan", [], None, False, None),
])
def test_cli_threads(command, flags, omp, governed, threads):
    """``--threads auto`` (the default where ``OMP_NUM_THREADS`` is unset): the cores
    available, and a governor for the per-view commands."""
    argv = ([command, "x", "--out", "y"] if command in ("infer", "reconstruct")
            else [command]) + flags
    code = (f"import torch, cvptools.cli as c; c.COMMANDS = ({command!r},); "
            f"import cvptools.commands.{command} as m; "
            "m.run = lambda a: print('threads', torch.get_num_threads(), "
            "type(getattr(a, 'thread_governor', None)).__name__) or 0; "
            f"raise SystemExit(c.main({argv!r}))")
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    if omp is not None:
        env["OMP_NUM_THREADS"] = omp
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    want = "ThreadGovernor" if governed else "NoneType"
    assert f"threads {threads or available_cores()} {want}" in r.stdout


def test_cli_restores_the_count_the_governor_changed(monkeypatch):
    """A caller of ``main()`` in its own process is left with the count ``main()`` set, not
    with the governor's last one."""
    import cvptools.cli as cli
    import cvptools.commands.infer as infer_command

    if available_cores() < 2:
        pytest.skip("one core: the governor cannot drop a thread")
    seen = []

    def run(args):
        args.thread_governor.threads = set_cpu_threads(1)  # as a drop under contention does
        seen.append(torch.get_num_threads())
        return 0

    monkeypatch.setattr(infer_command, "run", run)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    try:
        assert cli.main(["infer", "x", "--out", "y"]) == 0
        assert seen == [1] and torch.get_num_threads() == available_cores()
    finally:
        torch.set_num_threads(before)
