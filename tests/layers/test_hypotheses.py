"""Plane and residual hypotheses, the residual search range and depth upsampling."""

from __future__ import annotations

import math

import pytest
import torch

from cvptools.geometry.camera import Camera
from cvptools.layers import (
    ResidualHypotheses,
    plane_hypotheses,
    residual_hypotheses,
    upsample_depth,
)


def test_plane_hypotheses_by_hand():
    got = plane_hypotheses(
        torch.tensor([2.0, 10.0], dtype=torch.float64),
        torch.tensor([4.0, 30.0], dtype=torch.float64),
        4,
    )
    want = torch.tensor([[2.0, 2.5, 3.0, 3.5], [10.0, 15.0, 20.0, 25.0]], dtype=torch.float64)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def test_plane_hypotheses_loop():
    dmin = torch.tensor([425.0, 1.5], dtype=torch.float64)
    dmax = torch.tensor([905.0, 2.0], dtype=torch.float64)
    M = 48
    got = plane_hypotheses(dmin, dmax, M)
    for b in range(2):
        for m in range(M):
            want = float(dmin[b]) + m * (float(dmax[b]) - float(dmin[b])) / M
            assert abs(float(got[b, m]) - want) < 1e-6


def test_residual_hypotheses_loop():
    g = torch.Generator().manual_seed(0)
    depth = 5 + torch.rand(2, 3, 4, generator=g, dtype=torch.float64)
    span = torch.rand(2, 3, 4, generator=g, dtype=torch.float64)
    M = 8
    got = residual_hypotheses(depth, span, M)
    assert got.shape == (2, M, 3, 4)
    for k, m in enumerate(range(-M // 2, M // 2)):
        torch.testing.assert_close(got[:, k], depth + m * span / M, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="even"):
        residual_hypotheses(depth, span, 7)


def _rectified(f, baseline, H, W, B=1):
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    K = K.expand(B, 3, 3).clone()
    E_src = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    E_src[:, 0, 3] = -baseline  # source centre at (baseline, 0, 0)
    ref = Camera(K, torch.eye(4, dtype=torch.float64).expand(B, 4, 4).clone(), H, W)
    srcs = Camera(K[:, None], E_src[:, None], H, W)
    return ref, srcs


def test_residual_hypotheses_module_rectified_closed_form():
    """Rectified stereo: +-r px of disparity bound the depth by fb / (fb/d +- r)."""
    f, bl, r, M = 50.0, 2.0, 2.0, 8
    ref, srcs = _rectified(f, bl, 6, 8)
    g = torch.Generator().manual_seed(1)
    depth = 8 + 4 * torch.rand(1, 6, 8, generator=g, dtype=torch.float64)
    hyp, rng = ResidualHypotheses(M, r)(depth, ref, srcs)
    disp = f * bl / depth
    lower, upper = f * bl / (disp + r), f * bl / (disp - r)
    torch.testing.assert_close(rng.lower, lower, rtol=1e-9, atol=0)
    torch.testing.assert_close(rng.upper, upper, rtol=1e-9, atol=0)
    assert bool(rng.valid.all())
    for k, m in enumerate(range(-M // 2, M // 2)):
        torch.testing.assert_close(hyp[:, k], depth + m * (upper - lower) / M, rtol=1e-9, atol=0)


def test_residual_hypotheses_stay_positive_for_an_unbounded_far_side():
    """Disparity just above r px: the far bound runs to ~20x the depth.

    The span is capped at the depth so the lowest hypothesis is >= d/2 (uncapped, d - s/2
    would be negative and the warp would refuse it).
    """
    f, bl, r, M = 50.0, 2.0, 2.0, 8
    ref, srcs = _rectified(f, bl, 4, 4)
    depth = torch.full((1, 4, 4), f * bl / 2.1, dtype=torch.float64)  # disparity 2.1 px
    depth[0, :2] = 10.0  # ordinary pixels: untouched by the cap
    hyp, rng = ResidualHypotheses(M, r)(depth, ref, srcs)
    assert float(hyp.min()) > 0
    far = depth[0, 2:]
    torch.testing.assert_close(rng.span[0, 2:], far, rtol=1e-12, atol=0)
    torch.testing.assert_close(hyp[0, 0, 2:], far / 2, rtol=1e-12, atol=0)
    disp = f * bl / 10.0
    span = f * bl / (disp - r) - f * bl / (disp + r)
    torch.testing.assert_close(
        rng.span[0, :2], torch.full((2, 4), span, dtype=torch.float64), rtol=1e-9, atol=0
    )


def test_residual_hypotheses_validation():
    with pytest.raises(ValueError, match="num_hypotheses"):
        ResidualHypotheses(7)
    with pytest.raises(ValueError, match="num_hypotheses"):
        ResidualHypotheses(0)


def _cubic(x, a=-0.75):
    x = abs(x)
    if x <= 1:
        return (a + 2) * x**3 - (a + 3) * x**2 + 1
    if x < 2:
        return a * x**3 - 5 * a * x**2 + 8 * a * x - 4 * a
    return 0.0


def _naive_bicubic_x2(img):
    """Keys bicubic (a = -0.75), half-pixel mapping, replicated border: explicit loops."""
    H, W = img.shape
    out = torch.zeros(2 * H, 2 * W, dtype=torch.float64)
    for i in range(2 * H):
        y = (i + 0.5) / 2 - 0.5
        y0 = math.floor(y)
        for j in range(2 * W):
            x = (j + 0.5) / 2 - 0.5
            x0 = math.floor(x)
            acc = 0.0
            for dy in range(-1, 3):
                wy = _cubic(y - (y0 + dy))
                yy = min(max(y0 + dy, 0), H - 1)
                for dx in range(-1, 3):
                    xx = min(max(x0 + dx, 0), W - 1)
                    acc += wy * _cubic(x - (x0 + dx)) * float(img[yy, xx])
            out[i, j] = acc
    return out


def test_upsample_depth_is_half_pixel_bicubic_clamped_to_the_input_range():
    g = torch.Generator().manual_seed(4)
    smooth = 10 + torch.rand(1, 5, 6, generator=g, dtype=torch.float64)
    want = _naive_bicubic_x2(smooth[0])
    want = want.clamp(float(smooth.min()), float(smooth.max()))
    up = upsample_depth(smooth)
    assert up.shape == (1, 10, 12)
    torch.testing.assert_close(up[0], want, rtol=0, atol=1e-6)
    # A depth step: bicubic rings, the clamp keeps the result in the coarse range.
    u = torch.arange(8, dtype=torch.float64).expand(6, 8)
    step = torch.where(u < 4, 10.0, 20.0)[None]
    up = upsample_depth(step)
    assert float(_naive_bicubic_x2(step[0]).max()) > 20.0  # unclamped bicubic overshoots
    assert float(up.min()) == 10.0 and float(up.max()) == 20.0
    torch.testing.assert_close(upsample_depth(torch.full((2, 3, 4), 7.0)),
                               torch.full((2, 6, 8), 7.0))
