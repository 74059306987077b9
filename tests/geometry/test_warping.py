"""Tests for cvptools.geometry.warping: plane-sweep homographies and differentiable warping."""

from __future__ import annotations

import math

import pytest
import torch

from cvptools._validation import check_same_device
from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import (
    plane_sweep_homographies,
    project_reference_rays,
    relative_projection,
    warp_to_reference,
)

DTYPES = [torch.float32, torch.float64]


def _texture(points: torch.Tensor) -> torch.Tensor:
    """Smooth 3-channel texture of world x, y (wavelengths >= ~70 px in the test images)."""
    x, y = points[..., 0], points[..., 1]
    L = 130.0
    return torch.stack(
        [
            0.5 + 0.25 * torch.sin(x / L + 0.3) * torch.cos(y / L - 0.2),
            0.5 + 0.3 * torch.sin((x + y) / (1.3 * L)),
            0.4 + 0.2 * torch.cos(x / (1.1 * L) - 0.5) + 0.001 * y,
        ],
        -1,
    )


def _bilinear(features: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """Independent bilinear sampling of ``(C, H, W)`` at ``(N, 2)`` inside pixels ``(u, v)``."""
    C, H, W = features.shape
    u, v = pix[:, 0], pix[:, 1]
    u0 = u.floor().clamp(0, W - 2).long()
    v0 = v.floor().clamp(0, H - 2).long()
    fu, fv = u - u0, v - v0
    f = features
    return (
        f[:, v0, u0] * (1 - fu) * (1 - fv)
        + f[:, v0, u0 + 1] * fu * (1 - fv)
        + f[:, v0 + 1, u0] * (1 - fu) * fv
        + f[:, v0 + 1, u0 + 1] * fu * fv
    )


# ---------------------------------------------------------------- homographies
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seed,views,skew", [(0, 2, 0.0), (1, 3, 0.0), (2, 5, 0.0), (3, 3, 2.0)])
def test_homographies_match_direct_projection(make_rig, dtype, seed, views, skew):
    cams, _ = make_rig(seed, views=views, batch=2, dtype=dtype, skew=skew)
    ref = cams.view(0)
    g = torch.Generator().manual_seed(seed)
    depths = (500 + 400 * torch.rand(2, 4, generator=g, dtype=torch.float64)).to(dtype)
    grid = ref.pixel_grid()
    grid_h = torch.cat([grid, torch.ones_like(grid[..., :1])], -1).double()  # (H, W, 3)
    tol = 1e-6 if dtype == torch.float64 else 5e-3
    for i in range(1, views):
        src = cams.view(i)
        Hm = plane_sweep_homographies(ref, src, depths)
        assert Hm.shape == (2, 4, 3, 3) and Hm.dtype == dtype
        mapped = torch.einsum("bmij,hwj->bmhwi", Hm.double(), grid_h)
        mapped = mapped[..., :2] / mapped[..., 2:]
        for m in range(4):
            plane = depths[:, m, None, None].expand(2, 48, 64)
            pts = ref.unproject(plane)
            truth, z = src.project(pts.flatten(1, 2))
            assert (z > 0).all()
            err = (mapped[:, m].flatten(1, 2) - truth.double()).abs().max().item()
            assert err < tol, (i, m, err)


@pytest.mark.parametrize("dtype", DTYPES)
def test_project_reference_rays_matches_camera_projection(make_rig, reference_projection,
                                                           dtype):
    cams, _ = make_rig(3, views=3, batch=2, dtype=dtype, skew=1.0)
    ref, src = cams.view(0), cams.view(2)
    g = torch.Generator().manual_seed(3)
    d = (500 + 400 * torch.rand(2, 3, 48, 64, generator=g, dtype=torch.float64)).to(dtype)
    pix, front = project_reference_rays(ref, src, d)
    assert pix.shape == (2, 3, 48, 64, 2) and front.all()
    tol = 1e-6 if dtype == torch.float64 else 5e-3
    for m in range(3):
        pts = ref.unproject(d[:, m]).flatten(1, 2)
        truth, _ = reference_projection(src, pts)
        assert (pix[:, m].flatten(1, 2).double() - truth).abs().max() < tol


def test_relative_projection_last_entry_is_source_depth(make_rig, reference_projection):
    cams, targets = make_rig(4, views=2, batch=2)
    ref, src = cams.view(0), cams.view(1)
    A, b = relative_projection(ref, src)
    depth = torch.full((2, 48, 64), 650.0, dtype=torch.float64)
    pts = ref.unproject(depth).flatten(1, 2)
    _, z_src = reference_projection(src, pts)
    grid = ref.pixel_grid().flatten(0, 1).double()
    p = torch.cat([grid, torch.ones_like(grid[:, :1])], -1)
    x = 650.0 * torch.einsum("bij,nj->bni", A, p) + b[:, None]
    torch.testing.assert_close(x[..., 2], z_src)


# ---------------------------------------------------------------- warping a rendered plane
def _check_reproduces(volume, valid, reference, min_valid=0.3, tol=1e-3):
    assert valid.float().mean() > min_valid
    rng = (reference.amax() - reference.amin()).item()
    err = (volume - reference).abs().permute(0, 2, 3, 1)[valid]  # (N, C)
    assert err.mean().item() < tol * rng, err.mean().item() / rng


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seed,tilt", [(5, (0.0, 0.0)), (6, (0.25, -0.15))])
def test_warp_at_true_depth_reproduces_reference(make_rig, plane_renderer, reference_projection,
                                                  dtype, seed, tilt):
    """A textured (possibly slanted) world plane ray-cast into two views, warped per pixel."""
    cams, targets = make_rig(seed, views=2, batch=2, dtype=torch.float64)
    normal = torch.tensor([tilt[0], tilt[1], 1.0], dtype=torch.float64).expand(2, 3)
    normal = normal / normal.norm(dim=-1, keepdim=True)
    offset = (normal * targets).sum(-1)
    ref, src = cams.view(0), cams.view(1)
    ref_img, ref_depth = plane_renderer(ref, normal, offset, _texture)
    src_img, _ = plane_renderer(src, normal, offset, _texture)
    assert (ref_depth > 0).all()
    # Two hypotheses, the true one second, so the hypothesis axis is exercised.
    hyp = torch.stack([ref_depth * 1.05, ref_depth], 1).to(dtype)
    volume, valid = warp_to_reference(src_img.to(dtype), ref.to(dtype), src.to(dtype), hyp)
    assert volume.shape == (2, 3, 2, 48, 64) and valid.shape == (2, 2, 48, 64)
    assert volume.dtype == dtype
    _check_reproduces(volume[:, :, 1].double(), valid[:, 1], ref_img,
                      tol=1e-3 if dtype == torch.float64 else 2e-3)
    # valid = in front of the source camera and inside its image (independent projection).
    pix, z = reference_projection(src, ref.unproject(ref_depth).flatten(1, 2))
    inside = (z > 0) & (pix[..., 0] >= 0) & (pix[..., 0] <= 63) & (pix[..., 1] >= 0) & (
        pix[..., 1] <= 47
    )
    # Ignore samples within rounding of an integer (they could sit exactly on the border).
    clear = ((pix - pix.round()).abs() > 1e-3).all(-1)
    assert ((valid[:, 1].flatten(1) == inside) | ~clear).all()
    assert (volume.permute(0, 2, 3, 4, 1)[~valid] == 0).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_warp_fronto_parallel_plane_with_plane_hypotheses(make_rig, plane_renderer, dtype):
    cams, targets = make_rig(7, views=3, batch=2, dtype=torch.float64)
    ref = cams.view(0)
    normal = ref.principal_axis  # the plane z_ref = d_plane
    d_plane = ((targets - ref.centers) * normal).sum(-1)  # (B,)
    offset = (normal * ref.centers).sum(-1) + d_plane
    ref_img, ref_depth = plane_renderer(ref, normal, offset, _texture)
    torch.testing.assert_close(ref_depth, d_plane[:, None, None].expand(2, 48, 64))
    planes = torch.stack([0.9 * d_plane, d_plane, 1.1 * d_plane], 1).to(dtype)
    for i in (1, 2):
        src = cams.view(i)
        src_img, _ = plane_renderer(src, normal, offset, _texture)
        volume, valid = warp_to_reference(src_img.to(dtype), ref.to(dtype), src.to(dtype),
                                          planes)
        _check_reproduces(volume[:, :, 1].double(), valid[:, 1], ref_img,
                          tol=1e-3 if dtype == torch.float64 else 2e-3)
        # The wrong planes do not reproduce it (the test can tell depths apart).
        wrong = (volume[:, :, 0].double() - ref_img).abs().permute(0, 2, 3, 1)[valid[:, 0]]
        assert wrong.mean() > 5e-3 * (ref_img.amax() - ref_img.amin())


@pytest.mark.parametrize("dtype", DTYPES)
def test_warp_matches_independent_bilinear_sampling(make_rig, reference_projection, dtype):
    cams, _ = make_rig(8, views=2, batch=2, dtype=dtype)
    ref, src = cams.view(0), cams.view(1)
    g = torch.Generator().manual_seed(8)
    feats = torch.rand(2, 4, 48, 64, generator=g, dtype=torch.float64).to(dtype)
    d = (550 + 300 * torch.rand(2, 2, 48, 64, generator=g, dtype=torch.float64)).to(dtype)
    volume, valid = warp_to_reference(feats, ref, src, d)
    assert valid.any()
    for b in range(2):
        for m in range(2):
            pix, _ = reference_projection(src, ref.unproject(d[:, m]).flatten(1, 2))
            ok = valid[b, m].flatten()
            truth = _bilinear(feats[b].double(), pix[b, ok])
            got = volume[b, :, m].flatten(1)[:, ok].double()
            torch.testing.assert_close(got, truth, rtol=0,
                                       atol=1e-9 if dtype == torch.float64 else 2e-4)


@pytest.mark.parametrize("dtype", DTYPES)
def test_plane_and_per_pixel_paths_agree(make_rig, dtype):
    cams, _ = make_rig(9, views=2, batch=2, dtype=dtype)
    ref, src = cams.view(0), cams.view(1)
    g = torch.Generator().manual_seed(9)
    feats = torch.rand(2, 3, 48, 64, generator=g, dtype=torch.float64).to(dtype)
    planes = (500 + 400 * torch.rand(2, 5, generator=g, dtype=torch.float64)).to(dtype)
    vol_p, valid_p = warp_to_reference(feats, ref, src, planes)
    per_pixel = planes[:, :, None, None].expand(2, 5, 48, 64).contiguous()
    vol_d, valid_d = warp_to_reference(feats, ref, src, per_pixel)
    assert torch.equal(valid_p, valid_d)
    torch.testing.assert_close(vol_p, vol_d, rtol=0, atol=1e-6)


def test_invalid_samples_are_zero_behind_and_outside(reference_projection):
    """Source camera 300 units in front of the reference: nearer planes are behind it."""
    dt = torch.float64
    K = torch.tensor([[[40.0, 0, 7.5], [0, 40.0, 5.5], [0, 0, 1]]], dtype=dt)
    E_src = torch.eye(4, dtype=dt)[None].clone()
    E_src[0, :3, 3] = torch.tensor([5.0, -3.0, -300.0], dtype=dt)
    ref = Camera(K, torch.eye(4, dtype=dt)[None], 12, 16)
    src = Camera(K, E_src, 12, 16)
    planes = torch.tensor([[100.0, 250.0, 299.5, 600.0, 1000.0, 5000.0]], dtype=dt)
    feats = 1 + torch.rand(1, 2, 12, 16, generator=torch.Generator().manual_seed(10), dtype=dt)
    volume, valid = warp_to_reference(feats, ref, src, planes)
    pix_all, front = project_reference_rays(ref, src, planes)
    for m, d in enumerate(planes[0].tolist()):
        pts = ref.unproject(torch.full((1, 12, 16), d, dtype=dt)).flatten(1, 2)
        pix, z = reference_projection(src, pts)
        behind = (z <= 0).view(12, 16)
        inside = ((pix[..., 0] >= 0) & (pix[..., 0] <= 15) & (pix[..., 1] >= 0)
                  & (pix[..., 1] <= 11)).view(12, 16) & ~behind
        assert torch.equal(front[0, m], ~behind)
        assert torch.equal(valid[0, m], inside)
        assert (volume[0, :, m][:, ~inside] == 0).all()
        assert (volume[0, :, m][:, inside] > 0.5).all()
        if d < 300:
            assert behind.all() and not valid[0, m].any()
    # There are both kinds of invalid sample and valid ones in this set-up.
    assert (~front).any() and (front & ~valid).any() and valid.any()


def test_ref_and_src_sizes_may_differ(make_rig, plane_renderer):
    """Warping a half-resolution source onto a full-resolution reference grid."""
    cams, targets = make_rig(11, views=2, batch=1)
    ref, src = cams.view(0), cams.view(1).resize(24, 32)
    normal = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    offset = (normal * targets).sum(-1)
    ref_img, ref_depth = plane_renderer(ref, normal, offset, _texture)
    src_img, _ = plane_renderer(src, normal, offset, _texture)
    volume, valid = warp_to_reference(src_img, ref, src, ref_depth[:, None])
    assert volume.shape == (1, 3, 1, 48, 64)
    _check_reproduces(volume[:, :, 0], valid[:, 0], ref_img, min_valid=0.2, tol=4e-3)


def test_gradcheck_features_and_depths():
    """Sub-pixel sampling away from integer coordinates (bilinear kinks), all inside."""
    dt = torch.float64
    K_ref = torch.tensor([[[20.0, 0, 3.0], [0, 20.0, 2.5], [0, 0, 1]]], dtype=dt)
    K_src = torch.tensor([[[20.0, 0, 4.3], [0, 20.0, 3.9], [0, 0, 1]]], dtype=dt)
    E_src = torch.eye(4, dtype=dt)[None].clone()
    E_src[0, :3, 3] = torch.tensor([-3.0, -2.0, 0.0], dtype=dt)
    ref = Camera(K_ref, torch.eye(4, dtype=dt)[None], 6, 7)
    src = Camera(K_src, E_src, 8, 9)
    g = torch.Generator().manual_seed(12)
    feats = torch.rand(1, 2, 8, 9, generator=g, dtype=dt, requires_grad=True)
    depths = (400 + 200 * torch.rand(1, 2, 6, 7, generator=g, dtype=dt)).requires_grad_()
    pix, _ = project_reference_rays(ref, src, depths.detach())
    frac = pix - pix.floor()
    assert ((frac > 0.05) & (frac < 0.95)).all()  # away from the kinks
    assert (pix[..., 0] < 8).all() and (pix[..., 1] < 7).all() and (pix > 0).all()

    def f(feat, d):
        return warp_to_reference(feat, ref, src, d)[0]

    assert torch.autograd.gradcheck(f, (feats, depths), eps=1e-6, atol=1e-7, rtol=1e-5)
    planes = torch.tensor([[450.0, 550.0]], dtype=dt, requires_grad=True)
    assert torch.autograd.gradcheck(f, (feats, planes), eps=1e-6, atol=1e-7, rtol=1e-5)
    assert warp_to_reference(feats, ref, src, depths)[1].all()


# ---------------------------------------------------------------- bad input
@pytest.fixture
def pair(make_rig):
    cams, _ = make_rig(13, views=2, batch=2, dtype=torch.float32, height=6, width=8)
    return cams.view(0), cams.view(1)


@pytest.mark.parametrize("bad", [0.0, -5.0, math.nan, math.inf])
def test_homographies_bad_depths(pair, bad):
    depths = torch.full((2, 3), 600.0)
    depths[1, 2] = bad
    with pytest.raises(ValueError, match="depths"):
        plane_sweep_homographies(*pair, depths)


def test_homographies_depths_shape_batch_device(pair):
    with pytest.raises(ValueError, match="depths"):
        plane_sweep_homographies(*pair, torch.full((2, 3, 1), 600.0))
    with pytest.raises(ValueError, match="depths"):
        plane_sweep_homographies(*pair, torch.full((3, 3), 600.0))
    with pytest.raises(ValueError, match="depths"):
        plane_sweep_homographies(*pair, torch.full((2, 3), 600.0, device="meta"))


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_warp_bad_hypotheses_values(pair, bad):
    feats = torch.rand(2, 3, 6, 8)
    hyp = torch.full((2, 2, 6, 8), 600.0)
    hyp[0, 1, 3, 4] = bad
    with pytest.raises(ValueError, match="depth_hypotheses"):
        warp_to_reference(feats, *pair, hyp)


@pytest.mark.parametrize("shape", [(2, 2, 6, 7), (2, 2, 5, 8), (2, 6, 8), (2,), (3, 2)])
def test_warp_bad_hypotheses_shape(pair, shape):
    with pytest.raises(ValueError, match="depth_hypotheses"):
        warp_to_reference(torch.rand(2, 3, 6, 8), *pair, torch.full(shape, 600.0))


def test_warp_hypotheses_on_other_device(pair):
    with pytest.raises(ValueError, match="depth_hypotheses"):
        warp_to_reference(torch.rand(2, 3, 6, 8), *pair, torch.empty(2, 2, device="meta"))


def test_warp_features_on_other_device(pair):
    with pytest.raises(ValueError, match="src_features"):
        warp_to_reference(torch.empty(2, 3, 6, 8, device="meta"), *pair,
                          torch.full((2, 2), 600.0))


@pytest.mark.parametrize("shape", [(2, 3, 6, 7), (2, 6, 8), (3, 3, 6, 8)])
def test_warp_bad_features_shape(pair, shape):
    with pytest.raises(ValueError, match="src_features"):
        warp_to_reference(torch.rand(shape), *pair, torch.full((2, 2), 600.0))


def test_warp_camera_batch_mismatch(pair, make_rig):
    ref, _ = pair
    other, _ = make_rig(14, views=2, batch=3, dtype=torch.float32, height=6, width=8)
    with pytest.raises(ValueError, match="src"):
        warp_to_reference(torch.rand(3, 3, 6, 8), ref, other.view(1), torch.full((3, 2), 600.0))


def test_warp_cameras_must_be_batched_cameras(pair, make_rig):
    ref, src = pair
    rig, _ = make_rig(15, views=2, batch=2, dtype=torch.float32, height=6, width=8)
    with pytest.raises(ValueError, match="ref"):
        warp_to_reference(torch.rand(2, 3, 6, 8), rig, src, torch.full((2, 2), 600.0))
    with pytest.raises(ValueError, match="Camera"):
        warp_to_reference(torch.rand(2, 3, 6, 8), ref, src.intrinsics, torch.full((2, 2), 600.0))


def test_camera_pair_device_check_names_the_camera(pair):
    """Cameras cannot be built on "meta" (their checks read values): test the shared check."""
    ref, _ = pair
    with pytest.raises(ValueError, match="src"):
        check_same_device(("ref", ref.intrinsics), ("src", torch.empty(2, 3, 3, device="meta")))
    check_same_device(("ref", ref.intrinsics), ("src", ref.extrinsics))  # same device: fine


# ---------------------------------------------------------------- kornia cameras
def test_kornia_cameras_give_identical_warps(make_rig):
    cams, _ = make_rig(31, views=2, batch=2, height=10, width=12)
    ref, src = cams.view(0), cams.view(1)
    g = torch.Generator().manual_seed(31)
    feats = torch.rand(2, 3, 10, 12, generator=g, dtype=torch.float64)
    for hyp in (torch.tensor([[500.0, 700.0], [600.0, 650.0]], dtype=torch.float64),
                500 + 300 * torch.rand(2, 3, 10, 12, generator=g, dtype=torch.float64)):
        ours = warp_to_reference(feats, ref, src, hyp)
        theirs = warp_to_reference(feats, ref.to_kornia(), src.to_kornia(), hyp)
        assert torch.equal(ours[0], theirs[0]) and torch.equal(ours[1], theirs[1])
        pix = project_reference_rays(ref.to_kornia(), src, hyp)
        assert torch.equal(pix[0], project_reference_rays(ref, src, hyp)[0])
    with pytest.raises(ValueError, match="^ref must be a cvptools.geometry.Camera or a kornia"):
        warp_to_reference(feats, "ref", src, hyp)
