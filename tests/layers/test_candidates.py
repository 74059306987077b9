"""Discontinuity-aware upsampling (select_depth_candidates) against a brute-force reference."""

from __future__ import annotations

import pytest
import torch
from naive_reference import make_rig, naive_warp

from cvptools.data.synthetic import TEST_SEEDS, make_scene
from cvptools.geometry.camera import Camera
from cvptools.layers import DepthCandidateSelection, select_depth_candidates, upsample_depth
from cvptools.models import CVPMVSNet
from cvptools.pipeline.evaluate import depth_edge_mask, depth_metrics


def _setup(seed=3, views=5):
    cams = make_rig(seed, views, [(8, 12)] * views, batch=1)
    if isinstance(cams, Camera):
        cams = [cams[:, i] for i in range(views)]
    ref, srcs = cams[0], Camera.stack(cams[1:], dim=1)
    g = torch.Generator().manual_seed(seed)
    feats = torch.rand(1, views, 4, 8, 12, generator=g, dtype=torch.float64)
    coarse = torch.full((1, 4, 6), 10.0, dtype=torch.float64)
    coarse[:, :, 3:] = 11.5  # a step between coarse columns 2 and 3
    coarse += 0.05 * torch.rand(1, 4, 6, generator=g, dtype=torch.float64)
    return ref, srcs, feats, coarse


def _best_views_cost(feats, ref, srcs, cands, best):
    """``(K, H, W)``: per candidate and pixel, the mean over the ``best`` lowest per-view
    scores (channel-mean squared difference to the reference), by loops; inf when fewer than
    ``best`` views see the sample."""
    K, H, W = cands.shape
    ref_f = feats[0, 0]
    out = torch.empty(K, H, W, dtype=torch.float64)
    for c in range(K):
        per_view = []
        for i in range(srcs.batch_shape[1]):
            warped, ok = naive_warp(feats[0, 1 + i], ref, srcs.view(i), 0, cands[c])
            score = ((warped - ref_f) ** 2).mean(0)
            per_view.append(torch.where(ok, score, torch.full_like(score, float("inf"))))
        per_view = torch.stack(per_view)
        for y in range(H):
            for x in range(W):
                vals = sorted(per_view[:, y, x].tolist())[: min(best, len(per_view))]
                out[c, y, x] = sum(vals) / len(vals)
    return out


def _brute_force(up, coarse, feats, ref, srcs, span, radius, box, keep, disc, best):
    """Loops over fine pixels and candidates."""
    _, h, w = coarse.shape
    H, W = up.shape[-2:]
    f = H // h
    k = 2 * radius + 1
    cands = [up[0]]
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            c = torch.empty(H, W, dtype=up.dtype)
            for y in range(H):
                for x in range(W):
                    cy = min(max(y // f + dy, 0), h - 1)
                    cx = min(max(x // f + dx, 0), w - 1)
                    c[y, x] = coarse[0, cy, cx]
            cands.append(c)
    cands = torch.stack(cands)  # (1 + k^2, H, W)
    cost = _best_views_cost(feats, ref, srcs, cands, best)
    pooled = torch.empty_like(cost)
    r = box // 2
    for y in range(H):
        for x in range(W):
            win = cost[:, max(0, y - r):y + r + 1, max(0, x - r):x + r + 1]
            pooled[:, y, x] = win.mean((1, 2))
    pooled[0] *= keep
    out = up[0].clone()
    for y in range(H):
        for x in range(W):
            ys = [min(max(y // f + d, 0), h - 1) for d in range(-radius, radius + 1)]
            xs = [min(max(x // f + d, 0), w - 1) for d in range(-radius, radius + 1)]
            nb = coarse[0][ys][:, xs]
            if nb.max() - nb.min() > disc * span[0, y, x]:
                out[y, x] = cands[int(pooled[:, y, x].argmin()), y, x]
    assert k * k + 1 == cands.shape[0]
    return out[None]


@pytest.mark.parametrize("radius,box,keep,best", [(1, 1, 1.0, 1), (2, 3, 0.8, 2), (1, 3, 0.8, 5)])
def test_selection_matches_brute_force(radius, box, keep, best):
    ref, srcs, feats, coarse = _setup(7)  # a seed where every setting re-chooses pixels
    up = upsample_depth(coarse)
    span = torch.full_like(up, 1.0)
    got = select_depth_candidates(up, coarse, feats[:, 0], feats[:, 1:], ref, srcs, span,
                                  radius, box, keep, 0.5, best)
    want = _brute_force(up, coarse, feats, ref, srcs, span, radius, box, keep, 0.5, best)
    assert (got != up).any()  # something was re-chosen
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    # Module form, lazily given source views: the same.
    mod = DepthCandidateSelection(radius, box, keep, 0.5, best)
    again = mod(up, coarse, feats[:, 0], list(feats[0, 1:, None].unbind(0)), ref, srcs, span)
    torch.testing.assert_close(again, got, rtol=0, atol=0)


def test_same_level_pass_matches_brute_force():
    """Factor 1 (coarse = upsampled, as in the network's propagation passes)."""
    ref, srcs, feats, coarse = _setup(7)
    depth = upsample_depth(coarse)
    span = torch.full_like(depth, 1.0)
    got = select_depth_candidates(depth, depth, feats[:, 0], feats[:, 1:], ref, srcs, span)
    want = _brute_force(depth, depth, feats, ref, srcs, span, 2, 3, 0.8, 1.0, 2)
    assert (got != depth).any()
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def test_smooth_coarse_depth_is_left_alone():
    ref, srcs, feats, _ = _setup()
    coarse = 10 + 0.01 * torch.rand(1, 4, 6, dtype=torch.float64)
    up = upsample_depth(coarse)
    got = select_depth_candidates(up, coarse, feats[:, 0], feats[:, 1:], ref, srcs,
                                  torch.full_like(up, 1.0))
    assert got is up


def test_arguments_are_checked():
    ref, srcs, feats, coarse = _setup()
    up = upsample_depth(coarse)
    span = torch.ones_like(up)
    args = (up, coarse, feats[:, 0], feats[:, 1:], ref, srcs)
    with pytest.raises(ValueError, match="multiple"):
        select_depth_candidates(up[:, :, :-1], coarse, feats[:, 0], feats[:, 1:], ref, srcs,
                                span[:, :, :-1])
    with pytest.raises(ValueError, match="span"):
        select_depth_candidates(*args, span[:, :-1])
    with pytest.raises(ValueError, match="src_features"):
        select_depth_candidates(up, coarse, feats[:, 0], feats[:, 1:3], ref, srcs, span)
    for kw, match in (({"radius": 0}, "radius"), ({"box": 2}, "box"),
                      ({"keep_weight": 0.0}, "keep_weight"),
                      ({"discontinuity": -1.0}, "discontinuity"),
                      ({"best_views": 0}, "best_views")):
        with pytest.raises(ValueError, match=match):
            select_depth_candidates(*args, span, **kw)


def test_selection_mends_boundaries_of_a_held_out_scene():
    """The bundled network on a held-out synthetic scene (160x128, 5 views): the selection
    lowers the error at depth discontinuities and does not raise it on surfaces."""
    scene = make_scene(TEST_SEEDS[4], width=160, height=128, num_views=5, point_spacing=None)
    ids = [0, *[s for s, _ in scene.pairs[0]][:4]]
    args = (scene.images[ids][None], scene.intrinsics[ids][None].float(),
            scene.extrinsics[ids][None].float(), scene.depth_min[:1].float(),
            scene.depth_max[:1].float())
    gt = scene.depths[0]
    edges = depth_edge_mask(gt, band=2, jump=10.0)
    res = {}
    for mode in ("bicubic", "select"):
        net = CVPMVSNet.pretrained(upsampling=mode, levels=3)
        with torch.inference_mode():
            d = net(*args).depth[0]
        res[mode] = (depth_metrics(d, gt, mask=edges)["mae"],
                     depth_metrics(d, gt, mask=~edges)["mae"])
    assert res["select"][0] < 0.9 * res["bicubic"][0], res
    assert res["select"][1] < 1.05 * res["bicubic"][1], res


def test_batch_with_different_boundaries_matches_each_sample():
    """Two samples flag different numbers of pixels (the gathered rows are padded)."""
    cams = make_rig(7, 5, [(8, 12)] * 5, batch=2)
    if isinstance(cams, Camera):
        cams = [cams[:, i] for i in range(5)]
    ref, srcs = cams[0], Camera.stack(cams[1:], dim=1)
    g = torch.Generator().manual_seed(11)
    feats = torch.rand(2, 5, 4, 8, 12, generator=g, dtype=torch.float64)
    coarse = torch.full((2, 4, 6), 10.0, dtype=torch.float64)
    coarse[0, :, 3:] = 11.5  # a vertical step in sample 0
    coarse[1, 2:, :] = 12.0  # a horizontal step in sample 1 (more pixels flagged)
    coarse[1, 3:, 4:] = 9.0
    coarse += 0.05 * torch.rand(2, 4, 6, generator=g, dtype=torch.float64)
    up = upsample_depth(coarse)
    span = torch.full_like(up, 1.0)
    got = select_depth_candidates(up, coarse, feats[:, 0], feats[:, 1:], ref, srcs, span,
                                  2, 3, 1.0, 0.5, 2)
    for b in range(2):
        want = _brute_force(up[b:b + 1], coarse[b:b + 1], feats[b:b + 1], ref[b:b + 1],
                            srcs[b:b + 1], span[b:b + 1], 2, 3, 1.0, 0.5, 2)
        assert (want != up[b:b + 1]).any(), b
        torch.testing.assert_close(got[b:b + 1], want, rtol=0, atol=1e-12)


def test_chosen_depth_carries_its_gradient():
    ref, srcs, feats, coarse = _setup(7)
    coarse = coarse.clone().requires_grad_()
    up = upsample_depth(coarse)
    span = torch.full_like(up, 1.0)
    got = select_depth_candidates(up, coarse, feats[:, 0], feats[:, 1:], ref, srcs, span)
    up_d = up.detach()
    # truth: each output pixel's value is either its upsampled value (gradient of the bicubic
    # upsampling) or one coarse pixel's value (gradient 1 there)
    picked = got.detach() != up_d
    weights = torch.rand(got.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    (got * weights).sum().backward()
    expect = torch.autograd.grad((upsample_depth(coarse) * weights * ~picked).sum(), coarse)[0]
    g_c = coarse.grad.clone()
    for y, x in picked[0].nonzero().tolist():
        hits = (coarse[0].detach() == got[0, y, x].detach()).nonzero()
        assert len(hits) == 1  # random coarse values: the source pixel is unique
        expect[0, hits[0, 0], hits[0, 1]] += weights[0, y, x]
    torch.testing.assert_close(g_c, expect, rtol=1e-12, atol=1e-12)


def test_scoring_blocks_in_any_order_or_on_workers_give_the_same_choice(monkeypatch):
    """``run_blocks`` gets every block of gathered pixels of all source views in one call;
    blocks scored backwards, or on single-threaded workers, give the serial (brute-force)
    choice."""
    import cvptools.layers.candidates as cd
    from cvptools.engine.workers import SingleThreadWorkers, worker_support

    monkeypatch.setattr(cd, "SCORE_CHUNK_SAMPLES", 26 * 5)  # 5 pixels of 26 candidates a block
    ref, srcs, feats, coarse = _setup(7)
    up = upsample_depth(coarse)
    span = torch.full_like(up, 1.0)
    args = (up, coarse, feats[:, 0], feats[:, 1:], ref, srcs, span, 2, 3, 0.8, 0.5, 2)
    serial = select_depth_candidates(*args)
    calls = []

    def backwards(fn, starts):
        calls.append(list(starts))
        for p0 in reversed(starts):
            fn(p0)

    got = select_depth_candidates(*args, run_blocks=backwards)
    assert len(calls) == 1 and len(calls[0]) % 4 == 0 and len(calls[0]) > 8  # 4 views
    assert torch.equal(got, serial) and (got != up).any()
    torch.testing.assert_close(serial, _brute_force(up, coarse, feats, ref, srcs, span, 2, 3,
                                                    0.8, 0.5, 2), rtol=0, atol=1e-12)
    if worker_support()[0]:
        with SingleThreadWorkers(2) as workers:
            assert torch.equal(select_depth_candidates(*args, run_blocks=workers.map), serial)
