"""The benchmark scripts' helpers that other numbers rest on."""

from __future__ import annotations

import dataclasses
import sys
import types
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent


def test_ab_forward_imports_a_baseline_tree_under_its_own_name(tmp_path):
    """benchmarks/ab_forward.py loads another tree as ``cvpbase``: a separate copy of the
    package (its modules are not cvptools'), computing what this tree computes."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import ab_forward
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    from cvptools.models import CVPConfig, CVPMVSNet

    base = ab_forward.import_baseline(ROOT, tmp_path)
    assert base.__name__ == "cvpbase.models" and base.CVPMVSNet is not CVPMVSNet
    assert Path(base.__file__).is_relative_to(tmp_path)
    kw = dict(levels=2, coarse_planes=8, residual_hypotheses=4, feature_channels=(4, 4))
    torch.manual_seed(0)
    new = CVPMVSNet(CVPConfig(**kw)).eval()
    old = base.CVPMVSNet(base.CVPConfig(**kw)).eval()
    old.load_state_dict(new.state_dict())
    inputs = ab_forward.scene(32, 24, 2)
    with torch.inference_mode():
        torch.testing.assert_close(old(*inputs).depth, new(*inputs).depth, rtol=0, atol=0)


def _forward_module():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import forward
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return forward


def test_released_equivalent_runs_the_plain_modules_on_the_released_numerics():
    """The stand-in for the released code computes what legacy mode computes (checked against
    the released outputs in tests/models), on the plain engine (the nn.Module forwards)."""
    forward = _forward_module()
    from cvptools.engine import resolve_engine
    from cvptools.models import CVPConfig, CVPMVSNet

    torch.manual_seed(0)
    equivalent = forward.released_equivalent(CVPConfig, CVPMVSNet, levels=2)
    assert equivalent.config.legacy is not None and not equivalent.training
    assert equivalent.config.engine == "plain"
    assert equivalent.config.coarse_planes == forward.COARSE_PLANES
    assert equivalent.config.residual_hypotheses == forward.RESIDUAL
    # the same numerics on the fast engine
    fast = CVPMVSNet(dataclasses.replace(equivalent.config, engine="fast")).eval()
    fast.load_state_dict(equivalent.state_dict())
    inputs = forward.scene(64, 48, 3)
    cpu = torch.device("cpu")
    with torch.inference_mode():
        plain_engine = resolve_engine(equivalent.config.engine, cpu)
        fast_engine = resolve_engine(fast.config.engine, cpu)
        assert plain_engine.name == "plain" and fast_engine.name == "fast"
        assert not plain_engine.takes_fast_path(equivalent.feature_net)
        assert not plain_engine.takes_fast_path(equivalent.regularizer)
        assert fast_engine.takes_fast_path(fast.feature_net)
        assert fast_engine.takes_fast_path(fast.regularizer)
        plain, quick = equivalent(*inputs), fast(*inputs)
    torch.testing.assert_close(plain.depth, quick.depth, rtol=1e-4, atol=1e-3)


def test_against_released_takes_the_median_of_same_round_ratios():
    forward = _forward_module()
    case = "640x480/5"

    def run(times, rss=1.0):
        return {"case": case, "precision": "fp32", "median_s": sorted(times)[len(times) // 2],
                "times": times, "peak_rss_gib": rss}

    ours = [run([5.0, 5.0, 5.0]), run([8.0, 8.0, 8.0]), run([6.0, 6.0, 6.0], 0.8)]
    equiv = [run([12.0, 12.0, 12.0], 1.6), run([16.0, 16.0, 16.0]), run([15.0, 15.0, 15.0])]
    a = forward.against_released(ours, equiv)
    assert a["round_ratios"] == [2.4, 2.0, 2.5]
    assert a["ratio"] == 2.4  # not the ratio of pooled medians (15 / 6 = 2.5)
    assert abs(a["at_released_speed_s"] - 12.5 / 2.4) < 1e-12
    assert a["rss_ratio"] == 1.6 / 1.0
    ((name, measured, met),) = [t for t in forward.targets([], [a]) if "released" in t[0]]
    assert name.startswith("fp32 640x480/5: >= ") and "released-equivalent" in name
    assert met and measured == "2.40x"  # 2.4x meets both the AVX2 (1.5x) and AVX-512 (2x) bar
    assert forward.against_released(ours, equiv[:2]) is None  # rounds must pair up
    assert forward.against_released([{**ours[0], "case": "640x480/3"}], equiv[:1]) is None


def test_compare_heldout_pools_by_pixels_and_bootstraps_the_error_ratio(tmp_path, capsys):
    """benchmarks/compare_heldout.py: pooled MAE and share are pixel-weighted, and with B's
    errors twice A's on every scene every bootstrap draw gives A / B = 0.5."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import compare_heldout
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    import json

    rows = [{"seed": 1, "abs_error_sum": 10.0, "valid_pixels": 10, "within_2": 1.0},
            {"seed": 2, "abs_error_sum": 30.0, "valid_pixels": 5, "within_2": 0.4}]
    mae, within = compare_heldout.pooled(rows)
    assert mae == 40.0 / 15 and within == (10 + 2) / 15
    doubled = [dict(r, abs_error_sum=2 * r["abs_error_sum"]) for r in rows]
    doubled.append({"seed": 3, "abs_error_sum": 1.0, "valid_pixels": 1, "within_2": 1.0})
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"scenes": rows}))
    b.write_text(json.dumps({"scenes": doubled}))  # seed 3 is B's only: not compared
    argv = sys.argv
    sys.argv = ["compare_heldout.py", str(a), str(b), "--draws", "50"]
    try:
        compare_heldout.main()
    finally:
        sys.argv = argv
    out = capsys.readouterr().out
    assert "  2   2.667" in out and " 0.5000" in out
    assert "2.5% 0.5000, median 0.5000, 97.5% 0.5000; share above 1.02: 0.0000" in out


def test_phase_timer_counts_each_phase_once_and_a_nested_call_to_its_own_phase():
    """``--phases``: a phase called inside another counts to itself only, every wrapped
    attribute is put back afterwards (an inherited method's override removed), and an
    attribute the tree lacks is skipped."""
    forward = _forward_module()
    now = [0.0]

    def advance(dt):
        now[0] += dt

    class Base:
        def step(self):
            advance(5.0)

    class Child(Base):
        pass

    ns = types.SimpleNamespace(Child=Child)
    ns.inner = lambda: advance(2.0)

    def outer():
        advance(1.0)
        ns.inner()
        advance(3.0)

    ns.outer = outer
    inner = ns.inner
    targets = [(ns, "inner", "a"), (ns, "outer", "b"), (ns, "Child.step", "c"),
               (ns, "missing", "d"), ("no_such_module_here", "f", "e")]
    with forward.phase_timer(targets, clock=lambda: now[0]) as spent:
        ns.outer()
        ns.inner()
        Child().step()
    assert spent == {"a": 4.0, "b": 4.0, "c": 5.0}
    assert ns.inner is inner and ns.outer is outer
    assert "step" not in vars(Child) and Child.step is Base.step


def test_phase_timer_counts_workers_side_by_side_and_takes_their_share_from_the_caller():
    """A phase that runs on worker threads inside another phase of the calling thread counts
    its seconds over the threads (they run side by side), taken from the enclosing phase."""
    import threading

    forward = _forward_module()
    local = threading.local()

    def now():
        return getattr(local, "t", 0.0)

    def advance(dt):
        local.t = now() + dt

    both = threading.Barrier(2)  # both alive at once, as a pool's workers are

    def work(dt):
        advance(dt)
        both.wait()

    ns = types.SimpleNamespace(work=work)

    def outer():
        advance(1.0)
        threads = [threading.Thread(target=ns.work, args=(dt,)) for dt in (3.0, 5.0)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        advance(4.0)  # the calling thread's clock: the workers' wall time and its own

    ns.outer = outer
    with forward.phase_timer([(ns, "work", "w"), (ns, "outer", "o")], clock=now) as spent:
        ns.outer()
    assert spent == {"w": 4.0, "o": 1.0}


def test_conv_ceiling_replaces_the_conv_phases_by_their_flops_at_the_stack_rate():
    forward = _forward_module()
    phases = {"features": 4.0, "regulariser": 3.0, "cost volume": 2.0}
    flops = {"feature": 2e9, "regularizer": 1e9, "total": 3e9}
    assert forward.conv_ceiling(10.0, phases, flops, 1.0) == 3.0 + 3.0  # rest + 3 GFLOP at 1/s
    r = {"case": "640x480/5", "median_s": 10.0, "phases": phases, "flops": flops,
         "stack_gflops": 1.0, "ceiling_s": forward.conv_ceiling(10.0, phases, flops, 1.0)}
    rows = forward.phase_rows(r, {"ratio": 2.0})
    assert "| other | 1.00 | 10% |" in rows[3]  # 10 s minus the 9 s of the three phases
    assert rows[0].endswith("| 2 | 0 |") and "| features | 4.00 | 40% |" in rows[0]
    assert "3.33x" in rows[-1] and "| 6.00 | 60% |" in rows[-1]  # 2x at 10 s -> at 6 s
