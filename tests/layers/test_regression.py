"""Soft-argmax depth and window confidence against per-pixel loops in float64."""

from __future__ import annotations

import math

import pytest
import torch

from cvptools.layers import DepthRegression, soft_argmax_depth, window_confidence


def _naive_softmax_depth(logits, hyp):
    B, M, H, W = logits.shape
    depth = torch.zeros(B, H, W, dtype=torch.float64)
    prob = torch.zeros(B, M, H, W, dtype=torch.float64)
    for b in range(B):
        for y in range(H):
            for x in range(W):
                ls = [float(logits[b, m, y, x]) for m in range(M)]
                top = max(ls)
                es = [math.exp(v - top) for v in ls]
                s = sum(es)
                for m in range(M):
                    d = float(hyp[b, m]) if hyp.dim() == 2 else float(hyp[b, m, y, x])
                    prob[b, m, y, x] = es[m] / s
                    depth[b, y, x] += es[m] / s * d
    return depth, prob


def _naive_window(prob, window=4):
    """Brute force: the 4 hypotheses floor(k)-1 .. floor(k)+2, shifted inside 0 .. M-1."""
    B, M, H, W = prob.shape
    out = torch.zeros(B, H, W, dtype=torch.float64)
    for b in range(B):
        for y in range(H):
            for x in range(W):
                k = sum(m * float(prob[b, m, y, x]) for m in range(M))
                lo = math.floor(k) - (window // 2 - 1)
                lo = min(max(lo, 0), M - window)
                out[b, y, x] = sum(float(prob[b, m, y, x]) for m in range(lo, lo + window))
    return out


@pytest.mark.parametrize("per_pixel", [False, True])
def test_soft_argmax_matches_loops(per_pixel):
    g = torch.Generator().manual_seed(0)
    B, M, H, W = 2, 8, 3, 4
    logits = 3 * torch.randn(B, M, H, W, generator=g, dtype=torch.float64)
    if per_pixel:
        hyp = 5 + torch.rand(B, M, H, W, generator=g, dtype=torch.float64).cumsum(1)
    else:
        hyp = torch.tensor([[1.0 + m for m in range(M)], [10.0 + 2 * m for m in range(M)]],
                           dtype=torch.float64)
    depth, conf, prob = soft_argmax_depth(logits, hyp)
    want_d, want_p = _naive_softmax_depth(logits, hyp)
    torch.testing.assert_close(depth, want_d, rtol=0, atol=1e-6)
    torch.testing.assert_close(prob, want_p, rtol=0, atol=1e-6)
    torch.testing.assert_close(conf, _naive_window(want_p), rtol=0, atol=1e-6)
    mod = DepthRegression()(logits, hyp)
    for a, b in zip(mod, (depth, conf, prob)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_residual_form_equals_upsampled_plus_expected_residual():
    g = torch.Generator().manual_seed(1)
    B, M, H, W = 1, 8, 4, 5
    up = 100 + torch.rand(B, H, W, generator=g, dtype=torch.float64)
    step = 0.1 + torch.rand(B, H, W, generator=g, dtype=torch.float64)
    r = torch.arange(-M // 2, M // 2, dtype=torch.float64)[None, :, None, None] * step[:, None]
    logits = torch.randn(B, M, H, W, generator=g, dtype=torch.float64)
    depth, _, prob = soft_argmax_depth(logits, up[:, None] + r)
    torch.testing.assert_close(depth, up + (r * prob).sum(1), rtol=0, atol=1e-9)


def test_window_confidence_edges_and_peaks():
    M = 8
    # One-hot at every index: the window always contains the peak.
    for j in range(M):
        p = torch.zeros(1, M, 1, 1, dtype=torch.float64)
        p[0, j] = 1
        assert float(window_confidence(p)) == 1.0
    # Mass split between the two ends: k = 3.5, window 2..5 holds none of it.
    p = torch.zeros(1, M, 1, 1, dtype=torch.float64)
    p[0, 0] = p[0, M - 1] = 0.5
    assert float(window_confidence(p)) == 0.0
    # Random distributions against brute force, incl. windows shifted at both ends.
    g = torch.Generator().manual_seed(3)
    logits = 4 * torch.randn(2, M, 5, 6, generator=g, dtype=torch.float64)
    logits[:, 0] += 8  # pile mass at the first hypotheses for some pixels ...
    logits[1, -1] += 16  # ... and at the last for others
    prob = torch.softmax(logits, 1)
    torch.testing.assert_close(window_confidence(prob), _naive_window(prob), rtol=0, atol=1e-6)
    # A window as large as M covers everything.
    torch.testing.assert_close(
        window_confidence(prob, window=M), torch.ones(2, 5, 6, dtype=torch.float64)
    )


def test_bf16_logits_regress_in_float32():
    logits = torch.randn(1, 4, 2, 2).to(torch.bfloat16)
    depth, conf, prob = soft_argmax_depth(logits, torch.tensor([[1.0, 2.0, 3.0, 4.0]]))
    assert depth.dtype == conf.dtype == prob.dtype == torch.float32


def test_bad_shapes_name_the_argument():
    logits = torch.randn(1, 4, 2, 3)
    with pytest.raises(ValueError, match="hypotheses"):
        soft_argmax_depth(logits, torch.ones(1, 5))
    with pytest.raises(ValueError, match="hypotheses"):
        soft_argmax_depth(logits, torch.ones(1, 4, 2, 2))
    with pytest.raises(ValueError, match="logits"):
        soft_argmax_depth(logits[0], torch.ones(1, 4))
    with pytest.raises(ValueError, match="probability"):
        window_confidence(torch.ones(4, 2, 3))
