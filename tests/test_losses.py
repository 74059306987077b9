"""Ground-truth depth pyramid and the multi-level L1 loss on hand-computed examples."""

from __future__ import annotations

import math

import pytest
import torch

from cvptools.losses import DEPTH_EDGE_TOLERANCE, depth_pyramid, multilevel_depth_loss

NAN, INF = float("nan"), float("inf")

# 4x8 GT: six kinds of 2x2 block (level-1 pixel in brackets):
#   [0,0] flat 10           -> 10, valid
#   [0,1] 20 / 20.1         -> 20.05 (spread 0.1 <= 1% of 20.05), valid
#   [0,2] 30 / 31           -> spread 1 > 0.31: a depth edge, invalid
#   [0,3] 40 with one 0     -> invalid
#   [1,0] 50 with a NaN     -> invalid
#   [1,1] 60 with one inf   -> invalid
#   [1,2] 70 with -70       -> invalid (negative = invalid)
#   [1,3] 80 / 80.4 / 80.8  -> mean 80.3 (spread 0.8 <= 0.803), valid
GT = torch.tensor(
    [
        [10, 10, 20, 20.1, 30, 31, 40, 40],
        [10, 10, 20, 20.1, 30, 30, 0, 40],
        [50, NAN, 60, 60, 70, 70, 80, 80.4],
        [50, 50, INF, 60, -70, 70, 80.4, 80.8],
    ],
    dtype=torch.float64,
)[None]


def test_level0_masks_invalid_depths():
    (d0, v0), = depth_pyramid(GT, None, 1)
    want_valid = torch.isfinite(GT) & (GT > 0)
    assert torch.equal(v0, want_valid)
    assert float(d0[~want_valid].abs().max()) == 0.0
    torch.testing.assert_close(d0[want_valid], GT[want_valid])


def test_blocks_by_hand():
    (_, _), (d1, v1), (d2, v2) = depth_pyramid(GT, None, 3)
    want_valid = torch.tensor([[[True, True, False, False], [False, False, False, True]]])
    assert torch.equal(v1, want_valid)
    want = torch.tensor([[[10.0, 20.05, 0, 0], [0, 0, 0, (80 + 80.4 + 80.4 + 80.8) / 4]]],
                        dtype=torch.float64)
    torch.testing.assert_close(d1, want, rtol=0, atol=1e-12)
    # Level 2: both 2x2 blocks of level 1 hold invalid pixels.
    assert d2.shape == (1, 1, 2) and not bool(v2.any()) and float(d2.abs().max()) == 0.0


def test_edge_tolerance_boundary():
    tol = DEPTH_EDGE_TOLERANCE
    inside = torch.tensor([[[100.0, 100.0], [100.0, 100.0 + 0.99 * tol * 100]]])
    outside = torch.tensor([[[100.0, 100.0], [100.0, 100.0 + 1.1 * tol * 100]]])
    assert bool(depth_pyramid(inside, None, 2)[1][1].all())
    assert not bool(depth_pyramid(outside, None, 2)[1][1].any())


def test_mask_is_combined_with_the_depth_test():
    mask = torch.ones_like(GT)  # float 0/1 mask (what the training loop passes)
    mask[0, 0, 0] = 0  # knocks out block [0,0]
    (d0, v0), (d1, v1) = depth_pyramid(GT, mask, 2)
    assert not bool(v0[0, 0, 0]) and float(d0[0, 0, 0]) == 0.0
    assert not bool(v1[0, 0, 0]) and bool(v1[0, 0, 1])
    with pytest.raises(ValueError, match="mask"):
        depth_pyramid(GT, mask[..., :4], 2)
    with pytest.raises(ValueError, match="depth"):
        depth_pyramid(GT[0], None, 2)


def test_bool_mask_as_documented():
    mask = torch.ones_like(GT, dtype=torch.bool)
    mask[0, 0, 0] = False
    (_, v0), (_, v1) = depth_pyramid(GT, mask, 2)
    assert not bool(v0[0, 0, 0]) and not bool(v1[0, 0, 0]) and bool(v1[0, 0, 1])
    est = [torch.where(v0, GT, 0.0) + 1.0]
    loss = multilevel_depth_loss(est, GT, mask)
    assert math.isclose(float(loss), 1.0, rel_tol=1e-12)


def test_multilevel_loss_by_hand():
    (gt0, v0), (gt1, v1) = depth_pyramid(GT, None, 2)
    # Level 0: error 1 on valid pixels, nonsense on invalid ones (must be ignored).
    est0 = torch.where(v0, gt0 + 1.0, torch.full_like(gt0, 1e6)).requires_grad_(True)
    # Level 1: errors 2, 4 and 6 on its three valid pixels -> mean 4.
    est1 = gt1.clone()
    est1[0, 0, 0] -= 2
    est1[0, 0, 1] += 4
    est1[0, 1, 3] -= 6
    est1[0, 1, 0] = -1e6  # invalid pixel
    est1.requires_grad_(True)
    loss = multilevel_depth_loss([est0, est1], GT)
    assert math.isclose(float(loss.detach()), 1.0 + 4.0, rel_tol=1e-12)
    loss.backward()
    n0 = int(v0.sum())
    torch.testing.assert_close(est0.grad, torch.where(v0, 1.0 / n0, 0.0).double())
    assert float(est1.grad[0, 1, 0]) == 0.0
    torch.testing.assert_close(est1.grad[0, 0, :2], torch.tensor([-1 / 3, 1 / 3]).double())


def test_loss_with_no_valid_pixels_and_errors():
    gt = torch.zeros(1, 4, 4)
    est = [torch.ones(1, 4, 4), torch.ones(1, 2, 2)]
    assert float(multilevel_depth_loss(est, gt)) == 0.0
    mask = torch.zeros(1, 4, 4)
    assert float(multilevel_depth_loss(est, torch.ones(1, 4, 4) * 5, mask)) == 0.0
    with pytest.raises(ValueError, match=r"depths\[1\]"):
        multilevel_depth_loss([torch.ones(1, 4, 4), torch.ones(1, 4, 4)], gt)
    with pytest.raises(ValueError, match="depths"):
        multilevel_depth_loss([], gt)
