"""Self-supervised losses against exact synthetic truth (cvptools.training.selfsup)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from cvptools.geometry.camera import Camera
from cvptools.training.datasets import PlaneSceneDataset
from cvptools.training.selfsup import (
    PhotometricLoss,
    SelfSupWeights,
    photometric_error_map,
    photometric_loss,
    pseudo_label_loss,
    selfsup_loss,
    smoothness_loss,
    ssim_dissimilarity,
)


def shifted_scene(H=32, W=40, disparities=(2, -4), Z=200.0, dtype=torch.float64, seed=0):
    """A fronto-parallel textured plane at depth ``Z`` seen by a reference camera and sources
    translated along x so that its disparity is an integer number of pixels: each source image
    is the texture shifted by whole pixels, so warping at the true depth reads pixel centres
    exactly (no interpolation) and no lighting differs between the views."""
    g = torch.Generator().manual_seed(seed)
    M = max(abs(k) for k in disparities) + 1
    T = F.interpolate(torch.rand(1, 3, H // 2, (W + 2 * M) // 2, generator=g, dtype=dtype),
                      size=(H, W + 2 * M), mode="bicubic", align_corners=False).clamp(0, 1)[0]
    f = 40.0
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]], dtype=dtype)
    images, exts = [T[:, :, M:M + W]], [torch.eye(4, dtype=dtype)]
    for k in disparities:
        E = torch.eye(4, dtype=dtype)
        E[0, 3] = -k * Z / f  # camera centre at x = k Z / f: the plane shifts by k px
        exts.append(E)
        images.append(T[:, :, M + k:M + k + W])
    V = len(images)
    cams = Camera(K.expand(1, V, 3, 3), torch.stack(exts)[None], H, W)
    return torch.stack(images)[None], cams, Z


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("occlusion", ["min", "mean"])
def test_photometric_zero_at_true_depth(dtype, occlusion):
    images, cams, Z = shifted_scene(dtype=dtype)
    depth = torch.full((1, 32, 40), Z, dtype=dtype)
    err, defined = photometric_error_map(depth, images, cams, occlusion=occlusion)
    assert defined.float().mean() > 0.8
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert float(err.abs().max()) < tol
    assert float(photometric_loss(depth, images, cams, occlusion=occlusion)) < tol


def test_photometric_grows_with_depth_offset():
    images, cams, Z = shifted_scene()
    offsets = [0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0]
    for sign in (1, -1):
        losses = [float(photometric_loss(torch.full((1, 32, 40), Z + sign * o,
                                                    dtype=torch.float64), images, cams))
                  for o in offsets]
        assert all(b > a for a, b in zip(losses, losses[1:])), losses


def test_photometric_grows_on_textured_plane():
    """Exact ray-cast plane scene (its sinusoid textures alias a little at 64x80, so the loss
    at the GT depth is not 0): the loss grows with a relative depth offset."""
    s = PlaneSceneDataset(1, 64, 80, 3)[0]
    cams = Camera(s["intrinsics"][None].double(), s["extrinsics"][None].double(), 64, 80)
    images = s["images"][None].double()
    gt = s["depth"][None].double()
    losses = [float(photometric_loss(gt * (1 + r), images, cams))
              for r in (0.0, 0.01, 0.02, 0.04, 0.08)]
    assert all(b > a for a, b in zip(losses, losses[1:])), losses
    assert losses[0] < 0.7 * losses[-1]


def test_min_over_sources_ignores_an_occluded_view():
    images, cams, Z = shifted_scene(disparities=(2, -2, 4))
    images = images.clone()
    images[0, 3, :, :, :20] = 0.5  # source 3's left half shows something else (an occluder)
    depth = torch.full((1, 32, 40), Z, dtype=torch.float64)
    assert float(photometric_loss(depth, images, cams, occlusion="min")) < 1e-12
    assert float(photometric_loss(depth, images, cams, occlusion="mean")) > 1e-3
    module = PhotometricLoss(occlusion="min")
    assert float(module(depth, images, cams)) < 1e-12


def test_photometric_mask_and_errors():
    images, cams, Z = shifted_scene()
    depth = torch.full((1, 32, 40), Z, dtype=torch.float64)
    mask = torch.zeros(1, 32, 40, dtype=torch.bool)
    mask[:, 8:20, 10:30] = True
    depth_bad = torch.where(mask, depth, torch.zeros_like(depth))  # invalid depth outside
    err, defined = photometric_error_map(depth_bad, images, cams, mask=mask)
    assert bool((defined <= mask).all()) and float(err.abs().max()) < 1e-12
    with pytest.raises(ValueError, match="occlusion"):
        photometric_loss(depth, images, cams, occlusion="median")
    with pytest.raises(ValueError, match="depth"):
        photometric_loss(depth[:, :10], images, cams)


def test_ssim_identical_and_different():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 12, 14, generator=g, dtype=torch.float64)
    assert float(ssim_dissimilarity(x, x).abs().max()) < 1e-12
    assert float(ssim_dissimilarity(x, 1 - x).mean()) > 0.3


def test_smoothness_zero_for_planes_positive_for_noise():
    v, u = torch.meshgrid(torch.arange(16.0), torch.arange(20.0), indexing="ij")
    plane = (500 + 3 * u + 2 * v)[None].double()
    img = torch.full((1, 3, 16, 20), 0.5, dtype=torch.float64)
    assert float(smoothness_loss(plane, img, order=2)) < 1e-12
    assert float(smoothness_loss(torch.full_like(plane, 600.0), img, order=1)) == 0.0
    assert float(smoothness_loss(plane, img, order=1)) > 0
    noisy = plane + torch.randn(plane.shape, generator=torch.Generator().manual_seed(0),
                                dtype=torch.float64)
    flat = float(smoothness_loss(noisy, img))
    assert flat > 1e-4
    edges = 0.5 * ((u + v) % 2).expand(1, 3, 16, 20).double()  # edges everywhere: exp(-5)
    assert float(smoothness_loss(noisy, edges)) < 0.1 * flat
    # invariant to the scene unit
    assert abs(float(smoothness_loss(noisy * 1000, img)) - flat) < 1e-9


def test_pseudo_label_loss_by_hand():
    d = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    t = torch.tensor([[[1.5, 2.0], [0.0, 1.0]]])
    m = torch.tensor([[[True, True], [False, True]]])
    assert float(pseudo_label_loss(d, t, m)) == pytest.approx((0.5 + 0 + 3.0) / 3)
    assert float(pseudo_label_loss(d, t, m, torch.tensor([2.0]))) == pytest.approx(3.5 / 6)
    assert float(pseudo_label_loss(d, t, torch.zeros_like(m))) == 0.0


def test_selfsup_loss_zero_at_every_level():
    """Even disparities stay whole pixels at the half-resolution level (2x2 averaging and
    the half-pixel camera rule), so both levels' photometric terms vanish at the truth."""
    images, cams, Z = shifted_scene(disparities=(2, -4))
    depths = [torch.full((1, 32 >> lv, 40 >> lv), Z, dtype=torch.float64) for lv in range(2)]
    w = SelfSupWeights(smoothness=0.0)
    loss, terms = selfsup_loss(depths, images, cams.intrinsics, cams.extrinsics, w)
    assert float(loss) < 1e-12 and terms["photometric"] < 1e-12
    off = [d + 4.0 for d in depths]
    loss_off, _ = selfsup_loss(off, images, cams.intrinsics, cams.extrinsics, w,
                               pseudo_depth=depths[0], pseudo_mask=torch.ones(1, 32, 40,
                                                                              dtype=torch.bool))
    assert float(loss_off) > 0.05 * 4.0 * 0.99  # the pseudo term alone: 4 scene units


def test_gradcheck_losses():
    images, cams, Z = shifted_scene(H=8, W=10, disparities=(1, -1))
    g = torch.Generator().manual_seed(3)
    depth = (Z + 3 * torch.rand(1, 8, 10, generator=g, dtype=torch.float64)).requires_grad_()
    for occlusion in ("min", "mean"):
        assert torch.autograd.gradcheck(
            lambda d, o=occlusion: photometric_loss(d, images, cams, occlusion=o), (depth,),
            eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(
        lambda d: smoothness_loss(d, images[:, 0], order=2), (depth,), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(
        lambda d: smoothness_loss(d, images[:, 0], order=1), (depth,), eps=1e-6, atol=1e-6)
    x = torch.rand(1, 3, 6, 7, generator=g, dtype=torch.float64).requires_grad_()
    y = torch.rand(1, 3, 6, 7, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: ssim_dissimilarity(a, y), (x,), eps=1e-6,
                                    atol=1e-6)
    target = (Z + 10 * torch.rand(1, 8, 10, generator=g, dtype=torch.float64))
    mask = torch.rand(1, 8, 10, generator=g) > 0.3
    assert torch.autograd.gradcheck(lambda d: pseudo_label_loss(d, target, mask), (depth,),
                                    eps=1e-6, atol=1e-6)
