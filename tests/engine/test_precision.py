"""``precision="auto"``: bfloat16 only where the hardware computes it natively."""

from __future__ import annotations

import warnings

import pytest
import torch

from cvptools.engine import OneDNNProbe
from cvptools.engine import precision as P
from cvptools.models import CVPConfig


def test_fp32_is_always_fp32_and_names_are_checked():
    assert P.resolve_precision("fp32", "cpu") == "fp32"
    with pytest.raises(ValueError, match="precision must be one of"):
        P.resolve_precision("fp16", "cpu")
    with pytest.raises(ValueError, match="precision must be one of"):
        CVPConfig(precision="fp16")
    assert CVPConfig().precision == "auto"


@pytest.mark.parametrize("flags,native", [
    (frozenset({"avx2", "fma"}), False),
    (frozenset({"avx512f", "avx512_bf16"}), True),
    (frozenset({"amx_tile", "amx_bf16"}), True),
])
def test_auto_follows_the_cpu_flags(monkeypatch, flags, native):
    monkeypatch.setattr(P, "cpu_flags", lambda: flags)
    probe = P.probe_onednn()
    expect = native and probe.ok and probe.bfloat16
    got, reason = P.native_bfloat16("cpu")
    assert got == expect and (reason == "") == expect
    assert P.resolve_precision("auto", "cpu") == ("bf16" if expect else "fp32")


def test_bf16_without_native_support_warns_and_says_how_slow(monkeypatch):
    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"avx2"}))
    with pytest.warns(RuntimeWarning, match="emulated.*55-125x slower"):
        assert P.resolve_precision("bf16", "cpu") == "bf16"


def test_bf16_with_native_support_does_not_warn(monkeypatch):
    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"amx_bf16"}))
    monkeypatch.setattr(P, "probe_onednn", lambda: OneDNNProbe(True, bfloat16=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert P.resolve_precision("bf16", "cpu") == "bf16"
        assert P.resolve_precision("auto", "cpu") == "bf16"


def test_cuda_without_bf16_is_fp32_under_auto(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert P.native_bfloat16("cuda")[0] is False
    assert P.resolve_precision("auto", "cuda") == "fp32"


def test_describe_cpu_names_model_and_capability():
    text = P.describe_cpu()
    assert P.cpu_model() in text
    assert torch.backends.cpu.get_cpu_capability() in text
    assert ("bf16 native" in text) != ("bf16 emulated" in text)


def test_cpu_flags_read_proc_cpuinfo():
    try:
        with open("/proc/cpuinfo") as fh:
            text = fh.read()
    except OSError:
        pytest.skip("no /proc/cpuinfo on this system")
    line = next((ln for ln in text.splitlines() if ln.startswith(("flags", "Features"))), None)
    if line is None:
        pytest.skip("/proc/cpuinfo lists no flags")
    assert P.cpu_flags() == frozenset(line.split(":", 1)[1].split())


def test_resolving_without_warning(monkeypatch):
    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"avx2"}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert P.resolve_precision("bf16", "cpu", warn=False) == "bf16"
        assert P.resolve_precision("auto", "cpu", warn=False) == "fp32"


def test_describe_execution_names_what_runs_and_leaves_the_warning_to_the_forward(
        monkeypatch):
    from cvptools.engine import resolve_engine
    from cvptools.models import CVPMVSNet
    from cvptools.pipeline.infer import describe_execution

    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"avx2"}))  # no native bf16
    net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=8, precision="bf16"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        line = describe_execution(net, "cpu")
    engine = resolve_engine(net.config.engine, torch.device("cpu")).name
    if engine == "fast":  # the workers it runs with (FastEngine.workers)
        from cvptools.engine.workers import resolve_workers, worker_support

        n = resolve_workers("auto")
        engine += f" engine with {n} workers" if n else " engine without workers"
        if not worker_support()[0]:
            engine += f" ({worker_support()[1]})"
    else:
        engine += " engine"
    assert line.startswith(f"cpu ({P.describe_cpu()}), {torch.get_num_threads()} threads, ")
    assert "bf16 emulated" in line
    assert line.endswith(f", bf16, {engine}, norm_stats={net.config.norm_stats}")
    fp32 = CVPMVSNet(CVPConfig(levels=2, coarse_planes=8, precision="auto"))
    assert f", fp32, {engine}," in describe_execution(fp32, "cpu")
