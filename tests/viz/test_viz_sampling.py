"""Search-range maps, hypotheses along a ray and planes versus resolution show the right data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cvptools.geometry import num_depth_planes
from cvptools.geometry.camera import Camera
from cvptools.models import CVPOutput
from cvptools.viz import (
    plot_depth_hypotheses,
    plot_sampling_vs_resolution,
    plot_search_range_map,
    sampling_table,
)


def _batched(cam: Camera) -> Camera:
    return Camera(cam.intrinsics[None], cam.extrinsics[None], cam.height, cam.width)


def _span_truth(rig, depth: np.ndarray, level: int, srcs=(1, 2), r: float = 2.0):
    """Per-pixel mean (over views) of the ±r px depth bounds, by bisection along each ray."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    K = rig.level_K(0, level)
    R, t = rig.E[0, :3, :3], rig.E[0, :3, 3]
    rays = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(H * W)]))
    rays = (R.T @ (rays / rays[2])).T  # world directions, camera-frame z = 1
    centre = -R.T @ t
    D = depth.ravel()
    lows, highs = [], []
    for s in srcs:
        Ks, Rs, ts = rig.level_K(s, level), rig.E[s, :3, :3], rig.E[s, :3, 3]

        def proj(d, Ks=Ks, Rs=Rs, ts=ts):
            X = centre + d[:, None] * rays
            ph = (X @ Rs.T + ts) @ Ks.T
            return ph[:, :2] / ph[:, 2:]

        x0 = proj(D)
        x1 = proj(D * (1 + 1e-6))
        e = (x1 - x0) / np.linalg.norm(x1 - x0, axis=1, keepdims=True)

        def bisect(target, a, b, proj=proj, x0=x0, e=e):
            def f(d):
                return ((proj(d) - x0) * e).sum(1) - target

            fa, fb = f(a), f(b)
            assert (np.sign(fa) != np.sign(fb)).all()
            for _ in range(90):
                m = 0.5 * (a + b)
                fm = f(m)
                same = np.sign(fm) == np.sign(fa)
                a, fa, b = np.where(same, m, a), np.where(same, fm, fa), np.where(same, b, m)
            return 0.5 * (a + b)

        lows.append(bisect(-r, 0.5 * D, D))
        highs.append(bisect(r, D, 2.0 * D))
    span = np.mean(highs, 0) - np.mean(lows, 0)
    return span.reshape(H, W)


def test_search_range_map_shows_the_independent_span(rig):
    v, u = np.mgrid[0:48, 0:64]
    depth = 600.0 + 0.5 * u + 0.3 * v  # a slanted plane: every 2x2 block is valid
    srcs = [rig.camera(1), rig.camera(2)]
    fig = plot_search_range_map(depth, rig.camera(0), srcs, pixel_radius=2.0,
                                num_hypotheses=8, levels=2)
    axes = np.array(fig.axes[:4]).reshape(2, 2)  # the colour bars come after
    level_depths = {0: depth, 1: depth.reshape(24, 2, 32, 2).mean((1, 3))}
    for row, level in enumerate((1, 0)):
        truth = _span_truth(rig, level_depths[level], level)
        span_img = axes[row, 0].images[0].get_array()
        assert not np.ma.getmaskarray(span_img).any()
        np.testing.assert_allclose(np.ma.getdata(span_img), truth, rtol=1e-5)
        spacing = axes[row, 1].images[0].get_array()
        np.testing.assert_allclose(np.ma.getdata(spacing), truth / 8, rtol=1e-5)
        assert axes[row, 0].images[0].colorbar.ax.get_ylabel() == "search span s_p [mm]"
        assert axes[row, 1].images[0].colorbar.ax.get_ylabel() == (
            "hypothesis spacing s_p/M [mm]")
        assert f"level {level}" in axes[row, 0].get_title()


def test_search_range_map_masks_invalid_depth(rig):
    depth = np.full((48, 64), 650.0)
    depth[:10, :10] = 0.0
    fig = plot_search_range_map(depth, rig.camera(0), rig.camera(1), levels=1)
    img = fig.axes[0].images[0].get_array()
    mask = np.ma.getmaskarray(img)
    assert mask[:10, :10].all() and not mask[10:, :].any() and not mask[:, 10:].any()


def test_sampling_vs_resolution_bars_are_num_depth_planes(rig):
    dmin, dmax = 450.0, 900.0
    fig = plot_sampling_vs_resolution(rig.camera(0), [rig.camera(1), rig.camera(2)], dmin,
                                      dmax, levels=3)
    ax, bx = fig.axes[:2]
    heights = [p.get_height() for p in bx.patches]
    lo = torch.tensor([dmin], dtype=torch.float64)
    hi = torch.tensor([dmax], dtype=torch.float64)
    want = [
        int(num_depth_planes(_batched(rig.camera(0, lv)),
                             [_batched(rig.camera(1, lv)), _batched(rig.camera(2, lv))], lo, hi)[0])
        for lv in range(3)
    ]
    assert heights == want
    # Halving the resolution roughly halves the planes needed for 0.5 px spacing.
    assert want[0] > want[1] > want[2]
    assert want[0] / want[1] == pytest.approx(2.0, rel=0.1)
    # The left curves: displacement of the coarsest plane spacing, source view 1.
    step = (dmax - dmin) / want[2]
    depths = np.linspace(dmin, dmax, 65)
    for level in range(3):
        (curve,) = [ln for ln in ax.get_lines() if ln.get_gid() == f"displacement_level{level}"]
        s = 0.5**level
        pix = s * (np.array([31.5, 23.5]) + 0.5) - 0.5
        a = rig.project(1, rig.ray_point(0, pix, depths - step / 2, level), level)
        b = rig.project(1, rig.ray_point(0, pix, depths + step / 2, level), level)
        np.testing.assert_allclose(curve.get_xdata(), depths)
        np.testing.assert_allclose(curve.get_ydata(), np.linalg.norm(b - a, axis=1), rtol=1e-9)


def test_sampling_table_intervals(rig):
    rows = sampling_table(rig.camera(0), rig.camera(1), 500.0, 800.0, levels=2)
    assert [(r["width"], r["height"]) for r in rows] == [(64, 48), (32, 24)]
    for r in rows:
        assert r["interval"] == pytest.approx(300.0 / r["planes"])


def _fake_output():
    """Two levels, 8x8 at level 0, 4 coarse planes and 4 residual hypotheses."""
    g = torch.Generator().manual_seed(0)
    planes = torch.tensor([[500.0, 550.0, 600.0, 650.0]])
    logits1 = torch.randn(1, 4, 4, 4, generator=g)
    depth1 = torch.full((1, 4, 4), 575.0)
    up = torch.full((1, 8, 8), 575.0) + torch.arange(8.0)[None, None]
    hyp0 = up[:, None] + torch.tensor([-2.0, -1.0, 0.0, 1.0])[None, :, None, None] * 5.0
    logits0 = torch.randn(1, 4, 8, 8, generator=g)
    depth0 = up + 1.0
    from cvptools.geometry import SearchRange

    rng = SearchRange(up - 9.0, up + 11.0, torch.ones(1, 8, 8, dtype=torch.bool))
    return CVPOutput(
        depth=depth0, confidence=torch.ones(1, 8, 8), depths=[depth0, depth1],
        confidences=[torch.ones(1, 8, 8), torch.ones(1, 4, 4)], hypotheses=[hyp0, planes],
        search_ranges=[rng, None], upsampled=[up, None], logits=[logits0, logits1],
    )


def test_depth_hypotheses_plot_shows_each_levels_hypotheses():
    out = _fake_output()
    gt = np.full((8, 8), 590.0)
    fig = plot_depth_hypotheses(out, (5, 3), gt_depth=gt)
    top = fig.axes[0]
    by_gid = {c.get_gid(): c for c in top.collections}
    coarse = by_gid["hypotheses_level1"]
    np.testing.assert_allclose(coarse.get_offsets()[:, 0], [500, 550, 600, 650])
    np.testing.assert_allclose(coarse.get_offsets()[:, 1], 1.0)
    np.testing.assert_allclose(coarse.get_array(),
                               torch.softmax(out.logits[1][0, :, 1, 2], 0).numpy(), rtol=1e-6)
    fine = by_gid["hypotheses_level0"]
    np.testing.assert_allclose(fine.get_offsets()[:, 0], out.hypotheses[0][0, :, 3, 5].numpy())
    np.testing.assert_allclose(fine.get_array(),
                               torch.softmax(out.logits[0][0, :, 3, 5], 0).numpy(), rtol=1e-6)
    est = [ln for ln in top.get_lines() if ln.get_gid() == "estimate_level0"][0]
    assert est.get_xdata()[0] == pytest.approx(float(out.depths[0][0, 3, 5]))
    assert "depth [mm]" in top.get_xlabel()
    # One zoom row per level, with the ground truth drawn.
    assert len([a for a in fig.axes if a.get_ylabel() == "P"]) == 2
    with pytest.raises(ValueError, match="outside"):
        plot_depth_hypotheses(out, (8, 0))
