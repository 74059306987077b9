"""select_depth_candidates scoring every pixel (the exported graph's form) against the
gathered path (itself pinned to a brute-force loop in test_candidates.py)."""

from __future__ import annotations

import pytest
import torch
from naive_reference import make_rig

from cvptools.geometry.camera import Camera
from cvptools.layers import select_depth_candidates, upsample_depth


def _setup(seed: int, views: int = 4, batch: int = 1):
    cams = make_rig(seed, views, [(16, 20)] * views, batch=batch)
    if isinstance(cams, Camera):
        cams = [cams[:, i] for i in range(views)]
    ref, srcs = cams[0], Camera.stack(cams[1:], dim=1)
    g = torch.Generator().manual_seed(seed)
    feats = torch.rand(batch, views, 4, 16, 20, generator=g, dtype=torch.float64)
    coarse = torch.full((batch, 8, 10), 10.0, dtype=torch.float64)
    coarse[:, :, 5:] = 11.5  # a depth step between coarse columns 4 and 5
    coarse[:, 5:, :3] = 9.0
    coarse += 0.05 * torch.rand(batch, 8, 10, generator=g, dtype=torch.float64)
    return ref, srcs, feats, coarse


@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("kw", [{}, {"box": 1}, {"radius": 1, "box": 5, "best_views": 3},
                                {"keep_weight": 1.0}, {"best_views": 1}])
def test_every_pixel_scoring_chooses_what_gathering_does(seed, kw):
    ref, srcs, feats, coarse = _setup(seed)
    up = upsample_depth(coarse)
    span = torch.full_like(up, 0.3)
    args = (up, coarse, feats[:, 0], feats[:, 1:], ref, srcs, span)
    gathered = select_depth_candidates(*args, score_all=False, **kw)
    every = select_depth_candidates(*args, score_all=True, **kw)
    assert torch.equal(gathered, every)
    if kw == {"keep_weight": 1.0}:
        assert (gathered != up).any()  # the case does exercise a choice


def test_every_pixel_same_level_pass_and_batches():
    ref, srcs, feats, coarse = _setup(5, views=4, batch=2)
    up = upsample_depth(coarse)
    span = torch.full_like(up, 0.3)
    for low in (coarse, up):  # factor 2 and a same-level propagation pass (factor 1)
        args = (up, low, feats[:, 0], feats[:, 1:], ref, srcs, span)
        assert torch.equal(select_depth_candidates(*args, score_all=False),
                           select_depth_candidates(*args, score_all=True))


def test_every_pixel_keeps_smooth_depth_and_carries_the_gradient():
    ref, srcs, feats, coarse = _setup(7)
    smooth = torch.full_like(coarse, 10.0)
    up = upsample_depth(smooth)
    span = torch.full_like(up, 0.3)
    out = select_depth_candidates(up, smooth, feats[:, 0], feats[:, 1:], ref, srcs, span,
                                  score_all=True)
    assert torch.equal(out, up)
    c = coarse.clone().requires_grad_(True)
    g_every, g_gathered = (
        torch.autograd.grad(select_depth_candidates(
            upsample_depth(c), c, feats[:, 0], feats[:, 1:], ref, srcs, span,
            keep_weight=1.0, score_all=s).sum(), c)[0]
        for s in (True, False))
    assert torch.equal(g_every, g_gathered)
