"""Choosing an engine, and what happens when oneDNN is unavailable or fails."""

from __future__ import annotations

import warnings

import pytest
import torch
from engine_nets import regularizer

import cvptools.engine.fastconv as fc
from cvptools.engine import ENGINES, Engine, FastEngine, OneDNNProbe, PlainEngine, resolve_engine
from cvptools.layers import FeatureNet

CPU = torch.device("cpu")
ONEDNN = pytest.mark.skipif(not fc.probe_onednn().ok, reason="the oneDNN probe fails here")


@ONEDNN
def test_engine_names():
    assert ENGINES == ("auto", "plain", "fast")
    assert resolve_engine("plain", CPU).name == "plain"
    fast = resolve_engine("fast", CPU)
    assert isinstance(fast, FastEngine) and isinstance(fast, Engine) and fast.name == "fast"
    assert resolve_engine("auto", CPU) == FastEngine()  # the probe passes on this machine
    assert resolve_engine("auto", "cpu").name == "fast"
    assert isinstance(resolve_engine("plain", CPU), PlainEngine)


@pytest.mark.parametrize("device", ["cuda", "cuda:1", "meta"])
def test_auto_is_plain_off_cpu_and_fast_is_refused(device, monkeypatch):
    """Other devices never touch CUDA (nor the probe): auto gives plain, fast is refused."""
    def boom(*args, **kwargs):
        raise AssertionError("CUDA or the probe was touched")

    monkeypatch.setattr(torch.cuda, "is_available", boom)
    monkeypatch.setattr(fc, "probe_onednn", boom)
    assert resolve_engine("auto", torch.device(device)).name == "plain"
    assert resolve_engine("plain", torch.device(device)).name == "plain"
    with pytest.raises(ValueError, match="engine='fast'.*CPU"):
        resolve_engine("fast", torch.device(device))


@pytest.mark.parametrize("name", ["Fast", "released", "", "cuda"])
def test_unknown_names_are_refused(name):
    with pytest.raises(ValueError, match="engine must be one of"):
        resolve_engine(name, CPU)


def test_fast_engine_knobs_are_checked():
    assert FastEngine(tile_pixels=None, chunk_bytes=None).chunk_bytes is None
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="tile_pixels"):
            FastEngine(tile_pixels=bad)
        with pytest.raises(ValueError, match="chunk_bytes"):
            FastEngine(chunk_bytes=bad)
    for bad in (1, None, "yes"):
        with pytest.raises(ValueError, match="views_at_once"):
            FastEngine(views_at_once=bad)
    assert FastEngine().views_at_once and not PlainEngine().views_at_once


def test_failed_probe_warns_once_and_gives_the_plain_engine(monkeypatch):
    failed = OneDNNProbe(False, "torch.ops.mkldnn._convolution_pointwise", "RuntimeError: nope")
    monkeypatch.setattr(fc, "probe_onednn", lambda: failed)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        engine = resolve_engine("auto", CPU)
    assert engine.name == "plain"
    assert len(caught) == 1
    msg = str(caught[0].message)
    assert "_convolution_pointwise" in msg and "nope" in msg
    with pytest.raises(ValueError, match="engine='fast'.*_convolution_pointwise.*nope"):
        resolve_engine("fast", CPU)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_engine("plain", CPU).name == "plain"  # plain never probes
    # The plain engine computes the module's own forward.
    net = regularizer(1)
    x = torch.randn(1, 16, 4, 8, 8)
    with torch.no_grad():
        assert torch.equal(engine.regularize(net, x), net(x))


@ONEDNN
def test_a_failing_fused_op_raises_and_leaves_no_state(monkeypatch):
    """A failure of the oneDNN op during a call propagates (no silent switch of path); once
    the op works again the next call takes the fast path and gives the same bits."""
    net = regularizer(2)
    fnet = FeatureNet(channels=(8, 8)).eval()
    x, img = torch.randn(1, 16, 4, 12, 16), torch.rand(1, 3, 12, 16)
    engine = resolve_engine("fast", CPU)
    op = torch.ops.mkldnn._convolution_pointwise
    calls = []

    def counting(*args):
        calls.append(1)
        return op(*args)

    def failing(*args):
        raise RuntimeError("DefaultCPUAllocator: not enough memory")

    with torch.no_grad():
        before, before_f = engine.regularize(net, x), engine.features(fnet, img)
        monkeypatch.setattr(torch.ops.mkldnn, "_convolution_pointwise", failing)
        with pytest.raises(RuntimeError, match="not enough memory"):
            engine.regularize(net, x)
        with pytest.raises(RuntimeError, match="not enough memory"):
            engine.features(fnet, img)
        monkeypatch.setattr(torch.ops.mkldnn, "_convolution_pointwise", counting)
        after, after_f = engine.regularize(net, x), engine.features(fnet, img)
        assert calls  # the fused op ran again: the fast path
        monkeypatch.undo()
        again = resolve_engine("auto", CPU).regularize(net, x)
    assert torch.equal(after, before) and torch.equal(after_f, before_f)
    assert torch.equal(again, before)


@ONEDNN
def test_results_do_not_depend_on_earlier_calls():
    """The path of a call depends on its tensors only: a bfloat16 call (whose oneDNN kernels
    some CPUs lack) or a failed call before a float32 call leaves its bits unchanged."""
    net = regularizer(3)
    fnet = FeatureNet(channels=(8, 8)).eval()
    x, img = torch.randn(1, 16, 4, 12, 16), torch.rand(1, 3, 12, 16)
    engine = FastEngine()
    with torch.no_grad():
        before, before_f = engine.regularize(net, x), engine.features(fnet, img)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert engine.regularize(net, x).dtype == torch.bfloat16
            assert engine.features(fnet, img).dtype == torch.bfloat16
        with pytest.raises(ValueError):
            engine.regularize(net, torch.randn(1, 16, 3, 12, 16))
        after, after_f = engine.regularize(net, x), engine.features(fnet, img)
    assert torch.equal(after, before) and torch.equal(after_f, before_f)


def test_fast_engine_releases_the_heap_before_each_cost_volume(monkeypatch):
    """The model calls ``before_volume`` before each level's cost volume and regulariser and
    before the source features it makes for the volume (all at once with ``views_at_once``,
    else each view beside it; here 2 levels, 1 source each: 3 calls a level either way); the
    fast engine then returns the heap's free pages (``release_heap``), the plain engine and
    ``release_heap=False`` not."""
    from cvptools.engine import engines
    from cvptools.models import CVPConfig, CVPMVSNet
    from cvptools.runtime import release_free_heap

    calls = []
    monkeypatch.setattr(engines, "release_free_heap", lambda: calls.append(1) or True)
    assert isinstance(release_free_heap(), bool)  # the real call: glibc or not, no error
    net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=8, residual_hypotheses=4)).eval()
    V, H, W = 2, 16, 16
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]]).expand(1, V, 3, 3).clone()
    E = torch.eye(4).expand(1, V, 4, 4).clone()
    E[0, 1, 0, 3] = 0.5
    args = (torch.rand(1, V, 3, H, W), K, E, torch.tensor([5.0]), torch.tensor([15.0]))
    for engine, want in ((engines.FastEngine(), 6), (engines.FastEngine(views_at_once=False), 6),
                         (engines.FastEngine(release_heap=False), 0), (engines.PlainEngine(), 0)):
        calls.clear()
        monkeypatch.setattr("cvptools.models.cvp.resolve_engine", lambda *a, e=engine: e)
        with torch.no_grad():
            net(*args)
        assert len(calls) == want, engine
