"""Inference (autograd off) computes what the plain training-path forward computes."""

from __future__ import annotations

import dataclasses
import weakref

import pytest
import torch
from cvp_scenes import calibrate, plane_sample

import cvptools.engine
import cvptools.models.cvp as cvp_module
from cvptools.engine import FastEngine, PlainEngine, tiling
from cvptools.models import CVPConfig, CVPMVSNet, calibrate_level_stats


def _args(s):
    return [s[k] for k in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")]


def _use_engine(monkeypatch, engine):
    """Models resolve every engine name but "plain" to ``engine``."""
    def resolve(name, device):
        return PlainEngine() if name == "plain" else engine

    monkeypatch.setattr(cvptools.engine, "resolve_engine", resolve)
    monkeypatch.setattr(cvp_module, "resolve_engine", resolve)


def _compare(a, b, depth_rtol=1e-5):
    """Depth within ``depth_rtol`` relative; logits and confidence (softmax of ~7-unit
    logits, whose 1e-6 rounding is amplified through the levels) within 1e-4."""
    for x, y in zip(a.depths, b.depths):
        torch.testing.assert_close(x, y, rtol=0,
                                   atol=depth_rtol * float(y.detach().abs().max()))
    for x, y in zip(a.logits + a.confidences, b.logits + b.confidences):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-4 * float(y.detach().abs().max()))


def _net_and_sample(views=3):
    s = plane_sample(views=views, height=32, width=40, batch=2)
    s["depth_max"][1] = 15.0
    net = calibrate(CVPMVSNet(CVPConfig(levels=2, coarse_planes=16)), _args(s))
    return net, s


def test_inference_matches_the_plain_forward():
    net, s = _net_and_sample(views=4)
    with torch.enable_grad():  # eval mode with autograd on: the plain path, all views at once
        plain = net(*_args(s))
    with torch.no_grad():
        fast = net(*_args(s))
    _compare(fast, plain)


def test_tiled_inference_matches_untiled(monkeypatch):
    """Feature tiles of <= 150 px windows (row bands) and the regulariser streamed in 2-row
    chunks (a fast engine with those knobs) give the untiled forward's results."""
    engine = [FastEngine()]

    def resolve(name, device):
        return PlainEngine() if name == "plain" else engine[0]

    monkeypatch.setattr(cvptools.engine, "resolve_engine", resolve)
    if hasattr(cvp_module, "resolve_engine"):
        monkeypatch.setattr(cvp_module, "resolve_engine", resolve)
    planned = []

    def bands(h, w, d, budget, halo, align=1):
        planned.append((h, w))
        return max(1, 150 // w), w

    monkeypatch.setattr(tiling, "plan_tiles", bands)
    net, s = _net_and_sample()
    with torch.no_grad():
        whole = net(*_args(s))
        assert not planned
        engine[0] = FastEngine(tile_pixels=150, chunk_bytes=1, chunk_min_rows=2)
        tiled_net = CVPMVSNet(net.config).eval()
        tiled_net.load_state_dict(net.state_dict())
        tiled = tiled_net(*_args(s))
    assert planned
    _compare(tiled, whole)


@pytest.mark.parametrize("engine", [PlainEngine(), FastEngine(views_at_once=False)],
                         ids=["plain", "fast-streamed"])
def test_inference_holds_one_source_view_of_features_at_a_time(monkeypatch, engine):
    """Without ``views_at_once`` features are made one view at a time and freed after
    warping: memory does not grow with the number of views."""
    _use_engine(monkeypatch, engine)
    V = 6
    net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=8, feature_channels=(4, 4))).eval()
    s = plane_sample(views=V, height=16, width=20)
    made, alive = [], []
    inner = net.feature_net.forward

    def spy(x, **kwargs):
        assert x.shape[0] == 1, f"feature net ran on {x.shape[0]} images at once"
        # Earlier source-view features still alive (each level's first call is its reference).
        alive.append(sum(r() is not None for k, r in enumerate(made) if k % V))
        f = inner(x, **kwargs)
        made.append(weakref.ref(f))
        return f

    net.feature_net.forward = spy
    with torch.no_grad():
        net(*_args(s))
    assert len(made) == 2 * V
    assert alive == [0] * (2 * V)


def _select_net_and_sample(views, selection_views):
    s = plane_sample(views=views, height=32, width=40, batch=2)
    torch.manual_seed(3)  # noisy images: a noisy depth, discontinuities for the selection
    s["images"] = (s["images"] + 0.3 * torch.rand_like(s["images"])).clamp(0, 1)
    cfg = CVPConfig(levels=2, coarse_planes=16, upsampling="select",
                    selection_views=selection_views)
    return calibrate(CVPMVSNet(cfg), _args(s)), s


def _spy_selection(monkeypatch):
    """Record (source cameras' extrinsics, changed pixels) of every selection call."""
    calls = []
    inner = cvp_module.select_depth_candidates

    def spy(up, coarse, ref_f, src_f, ref, srcs, span, *a, **kw):
        n = src_f.shape[1] if isinstance(src_f, torch.Tensor) else len(src_f)
        assert srcs.batch_shape[1] == n
        out = inner(up, coarse, ref_f, src_f, ref, srcs, span, *a, **kw)
        calls.append((srcs.extrinsics.clone(), int((out != up).sum())))
        return out

    monkeypatch.setattr(cvp_module, "select_depth_candidates", spy)
    return calls


def test_select_inference_with_streamed_sources_matches_the_plain_forward(monkeypatch):
    """With more sources than selection_views, inference keeps the first ones' features and
    streams the rest into the cost volume; the result is the all-views-at-once forward's, and
    the selection scores on the first selection_views sources in both."""
    net, s = _select_net_and_sample(views=5, selection_views=2)
    calls = _spy_selection(monkeypatch)
    with torch.enable_grad():
        plain = net(*_args(s))
    with torch.no_grad():
        fast = net(*_args(s))
    # Noisy images and 16 coarse planes: the fast paths' float32 rounding moves the coarse
    # soft-argmax by up to ~1e-5 of the depth (9e-6 to 1.01e-5 with calibrations that differ
    # only in rounding), so 2e-5.
    _compare(fast, plain, depth_rtol=2e-5)
    assert len(calls) == 2 * (1 + net.config.propagation_passes)  # one refined level
    for extrinsics, _ in calls:
        torch.testing.assert_close(extrinsics, s["extrinsics"][:, 1:3], rtol=0, atol=0)
    assert sum(changed for _, changed in calls) > 0  # the selection did choose
    calls.clear()
    three, s3 = _select_net_and_sample(views=3, selection_views=4)
    with torch.no_grad():
        three(*_args(s3))
    for extrinsics, _ in calls:  # fewer sources than selection_views: all of them
        torch.testing.assert_close(extrinsics, s3["extrinsics"][:, 1:], rtol=0, atol=0)
    assert calls


@pytest.mark.parametrize("at_once", [False, True])
def test_select_inference_streams_the_sources_beyond_selection_views(monkeypatch, at_once):
    """With upsampling="select", inference makes the reference's and the first
    selection_views sources' features in one call and every other source's alone, none of
    those alive when the next is made; with ``views_at_once`` (their memory below the
    streamed sums') the others in one call too."""
    _use_engine(monkeypatch, FastEngine(views_at_once=at_once))
    V, K = 6, 2
    cfg = CVPConfig(levels=2, coarse_planes=8, feature_channels=(4, 4), upsampling="select",
                    selection_views=K)
    net = CVPMVSNet(cfg).eval()
    s = plane_sample(views=V, height=16, width=20)
    sizes, streamed, alive = [], [], []
    inner = net.feature_net.forward

    def spy(x, **kwargs):
        sizes.append(x.shape[0])
        f = inner(x, **kwargs)
        if x.shape[0] == 1 and len(sizes) > 1 and sizes[-2] != V:
            alive.append(sum(r() is not None for r in streamed))
            streamed.append(weakref.ref(f))
        return f

    net.feature_net.forward = spy
    with torch.no_grad():
        net(*_args(s))
    if at_once:  # coarsest level: the reference, then the sources; finer: 1 + K, the rest
        assert sizes == [1, V - 1, 1 + K, V - 1 - K]
        return
    # coarsest level: the reference, then each source alone; finer: 1 + K, then V - 1 - K
    assert sizes == [1] + [1] * (V - 1) + [1 + K] + [1] * (V - 1 - K)
    assert alive and all(n == 0 for n in alive[-(V - 1 - K):])


def test_sources_at_once_where_their_features_take_less_memory_than_streamed_sums(
        monkeypatch):
    """``views_at_once``: a level's source views are made in one call where their features
    (``(V - 1) F`` floats a pixel here) take no more than a streamed volume's running sums
    and its one view (``(F + 1) M + F``), else they are streamed one at a time; the depth is
    the streamed forward's bit for bit."""
    V, F = 6, 4  # 5 F = 20 floats a pixel
    s = plane_sample(views=V, height=16, width=20)
    inner, inner_rows = cvp_module.variance_cost_volume, cvp_module.VarianceRows
    out = {}
    for at_once in (False, True):
        _use_engine(monkeypatch, FastEngine(views_at_once=at_once))
        for residual in (8, 4, 2):  # (F + 1) M + F: 44, 24 (at once), 14 (streamed)
            torch.manual_seed(0)
            net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=8, residual_hypotheses=residual,
                                      feature_channels=(4, F))).eval()
            sources = []

            def spy(ref_f, src_f, *args, sources=sources, **kwargs):
                sources.append(type(src_f).__name__)
                return inner(ref_f, src_f, *args, **kwargs)

            def spy_rows(ref_f, src_f, *args, sources=sources, **kwargs):
                sources.append(type(src_f).__name__)
                return inner_rows(ref_f, src_f, *args, **kwargs)

            monkeypatch.setattr(cvp_module, "variance_cost_volume", spy)
            monkeypatch.setattr(cvp_module, "VarianceRows", spy_rows)
            with torch.no_grad():
                out[at_once, residual] = net(*_args(s))
            monkeypatch.setattr(cvp_module, "variance_cost_volume", inner)
            monkeypatch.setattr(cvp_module, "VarianceRows", inner_rows)
            # coarsest level (8 planes) first, then the residual level
            want = (["list", "list" if residual > 2 else "generator"] if at_once
                    else ["generator", "generator"])
            assert sources == want, (at_once, residual)
    for residual in (8, 4, 2):
        for a, b in zip(out[True, residual].depths, out[False, residual].depths):
            assert torch.equal(a, b)


@pytest.mark.parametrize("norm_stats", ["running", "level", "volume"])
def test_the_regulariser_reads_the_cost_where_it_needs_it(monkeypatch, norm_stats):
    """With the fast engine's folded regulariser, inference hands it each level's cost as a
    :class:`~cvptools.layers.VarianceRows` (split over two workers here, so the finest
    volume is never made whole); per-volume statistics get the volume. The depth and logits
    are those of an engine that takes the volume, bit for bit."""
    from cvptools.engine import workers as wk

    if not wk.worker_support()[0]:
        pytest.skip(f"no single-threaded workers: {wk.worker_support()[1]}")

    @dataclasses.dataclass(frozen=True)
    class VolumeFirst(FastEngine):
        def takes_cost_rows(self, *args, **kwargs):
            return False

    knobs = dict(workers=2, split_halo_share=10.0, chunk_bytes=1, chunk_min_rows=2)
    net, s = _net_and_sample(views=4)
    if norm_stats == "level":  # calibrated on each sample of the batch
        calibrate_level_stats(net, [[a[b:b + 1] for a in _args(s)] for b in range(2)])
    net = net.with_config(norm_stats=norm_stats)
    given = []
    regularize = FastEngine.regularize

    def spy(self, regularizer, cost, *args, **kwargs):
        given.append(type(cost).__name__)
        return regularize(self, regularizer, cost, *args, **kwargs)

    monkeypatch.setattr(FastEngine, "regularize", spy)
    out = {}
    for engine in (FastEngine(**knobs), VolumeFirst(**knobs)):
        _use_engine(monkeypatch, engine)
        given.clear()
        with torch.no_grad():
            out[type(engine)] = net(*_args(s))
        lazy = type(engine) is FastEngine and norm_stats != "volume"
        assert given == ["VarianceRows" if lazy else "Tensor"] * 2
    a, b = out[FastEngine], out[VolumeFirst]
    for x, y in zip(a.depths + a.logits, b.depths + b.logits):
        assert torch.equal(x, y)
