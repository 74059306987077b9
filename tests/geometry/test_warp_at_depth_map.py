"""Tests for cvptools.geometry.warping.warp_at_depth_map: warping at a depth map with holes.

Truth: a source camera translated along x from the reference (same intrinsics, no rotation)
moves a reference pixel ``(u, v)`` at depth ``d`` to ``(u + f t_x / d, v)``; an image linear in
``u`` and ``v`` is read exactly by bilinear sampling, so the warped value is
``a (u + f t_x / d) + b v + c`` wherever the point lands inside the source image.
"""

from __future__ import annotations

import pytest
import torch

from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import warp_at_depth_map

H, W = 12, 16
F_PX, TX = 20.0, 0.5
A, B, C = 0.01, 0.02, 0.3


def _rig() -> tuple[Camera, Camera]:
    K = torch.tensor([[F_PX, 0.0, 7.5], [0.0, F_PX, 5.5], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)[None]
    E_src = torch.eye(4, dtype=torch.float64)[None].clone()
    E_src[0, 0, 3] = TX
    return Camera(K, torch.eye(4, dtype=torch.float64)[None], H, W), Camera(K, E_src, H, W)


def _linear_image() -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    return (A * u + B * v + C)[None, None]  # (1, 1, H, W)


def _expected(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    us = u + F_PX * TX / depth[0]
    inside = (us >= 0) & (us <= W - 1)
    value = torch.where(inside, A * us + B * v + C, torch.zeros_like(us))
    return value[None, None], inside[None]


def test_own_depths_inside_the_mask_and_fill_elsewhere():
    ref, src = _rig()
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    depth = (2.0 + 0.05 * u + 0.02 * v)[None].clone()
    mask = torch.ones(1, H, W, dtype=torch.bool)
    mask[0, 3:6, 4:9] = False
    depth[0, 3, 4:9] = float("nan")  # holes may hold anything
    depth[0, 4, 4:9] = 0.0
    depth[0, 5, 4:9] = -3.0
    warped, valid = warp_at_depth_map(_linear_image(), ref, src, depth, mask, fill=4.0)
    used = torch.where(mask, depth, torch.full_like(depth, 4.0))
    value, inside = _expected(used)
    assert warped.shape == (1, 1, H, W) and valid.shape == (1, H, W)
    assert torch.equal(valid, inside)
    torch.testing.assert_close(warped, value, rtol=0, atol=1e-12)
    # inside the hole the warp is that of the fill depth: shift f t_x / 4 = 2.5 px
    torch.testing.assert_close(warped[0, 0, 4, 4], torch.tensor(A * 6.5 + B * 4 + C,
                                                                 dtype=torch.float64))


def test_without_mask_every_depth_is_used_and_must_be_positive():
    ref, src = _rig()
    depth = torch.full((1, H, W), 2.4, dtype=torch.float64)
    warped, valid = warp_at_depth_map(_linear_image(), ref, src, depth)
    value, inside = _expected(depth)
    assert torch.equal(valid, inside) and int(inside.sum()) == H * (W - 5)  # 4.17 px shift
    torch.testing.assert_close(warped, value, rtol=0, atol=1e-12)
    depth[0, 0, 0] = 0.0
    with pytest.raises(ValueError, match="depth_hypotheses"):
        warp_at_depth_map(_linear_image(), ref, src, depth)


def test_gradient_flows_to_own_depths_and_a_tensor_fill():
    ref, src = _rig()
    depth = torch.full((1, H, W), 3.0, dtype=torch.float64)
    depth[0, :, :3] = float("nan")
    mask = torch.isfinite(depth)
    depth.requires_grad_(True)
    fill = torch.tensor(4.8, dtype=torch.float64, requires_grad=True)
    warped, valid = warp_at_depth_map(_linear_image(), ref, src, depth, mask, fill)
    warped.sum().backward()
    g = depth.grad[0]
    assert torch.isfinite(g).all() and (g[:, :3] == 0).all()
    # d/dd of A (u + f t_x / d) = -A f t_x / d^2 at the valid pixels
    ok = valid[0] & mask[0]
    torch.testing.assert_close(g[ok], torch.full_like(g[ok], -A * F_PX * TX / 9.0))
    torch.testing.assert_close(fill.grad, torch.tensor(-A * F_PX * TX / 4.8**2 * float(
        (valid[0] & ~mask[0]).sum()), dtype=torch.float64))


def test_gradcheck_float64():
    ref, src = _rig()
    g = torch.Generator().manual_seed(0)
    small = (Camera(ref.intrinsics, ref.extrinsics, 4, 5), Camera(src.intrinsics,
                                                                   src.extrinsics, H, W))
    depth = 3.0 + 0.1 * torch.rand(1, 4, 5, generator=g, dtype=torch.float64)
    depth.requires_grad_(True)
    mask = torch.ones(1, 4, 5, dtype=torch.bool)
    mask[0, 1, 2] = False
    img = torch.rand(1, 2, H, W, generator=g, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda d, x: warp_at_depth_map(x, small[0], small[1], d, mask, 3.3)[0], (depth, img))


def test_bad_arguments_name_them():
    ref, src = _rig()
    depth = torch.full((1, H, W), 2.0, dtype=torch.float64)
    with pytest.raises(ValueError, match="depth"):
        warp_at_depth_map(_linear_image(), ref, src, depth[0])
    with pytest.raises(ValueError, match="mask"):
        warp_at_depth_map(_linear_image(), ref, src, depth, torch.ones(1, H, W - 1,
                                                                       dtype=torch.bool))
    with pytest.raises(ValueError, match="mask must be a bool"):
        warp_at_depth_map(_linear_image(), ref, src, depth, torch.ones(1, H, W))
