"""Tests for cvptools.geometry.camera: the half-pixel resize rule, projection, camera algebra."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.epipolar import scale_intrinsics as kornia_scale_intrinsics

from cvptools.geometry.camera import DEPTH_EPS, Camera, crop_intrinsics, scale_intrinsics

DTYPES = [torch.float32, torch.float64]
# Pixel tolerance of a projection computed in each dtype (coordinates ~ 100 px).
PIX_TOL = {torch.float32: 2e-3, torch.float64: 1e-9}


def _random_K(g: torch.Generator, n: int, dtype: torch.dtype) -> torch.Tensor:
    r = torch.rand(n, 5, generator=g, dtype=torch.float64)
    K = torch.zeros(n, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = 80 + 120 * r[:, 0]
    K[:, 1, 1] = 80 + 120 * r[:, 1]
    K[:, 0, 1] = 4 * r[:, 2] - 2  # skew
    K[:, 0, 2] = 30 + 4 * r[:, 3]
    K[:, 1, 2] = 22 + 4 * r[:, 4]
    K[:, 2, 2] = 1
    return K.to(dtype)


# ---------------------------------------------------------------- scale_intrinsics formula
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("factor", [0.5, 0.25, 2.0, 1 / 3, (0.5, 0.25), (2.0, 1 / 3)])
def test_scale_intrinsics_formula(dtype, factor):
    K = _random_K(torch.Generator().manual_seed(0), 4, dtype)
    sx, sy = (factor, factor) if isinstance(factor, float) else factor
    out = scale_intrinsics(K, factor)
    Kd = K.double()
    expected = torch.zeros_like(Kd)
    expected[:, 0, 0] = sx * Kd[:, 0, 0]
    expected[:, 0, 1] = sx * Kd[:, 0, 1]
    expected[:, 1, 1] = sy * Kd[:, 1, 1]
    expected[:, 0, 2] = sx * (Kd[:, 0, 2] + 0.5) - 0.5
    expected[:, 1, 2] = sy * (Kd[:, 1, 2] + 0.5) - 0.5
    expected[:, 2, 2] = 1
    assert out.dtype == dtype and out.shape == K.shape
    torch.testing.assert_close(out.double(), expected, rtol=0, atol=1e-4 if dtype == torch.float32
                               else 1e-12)
    # The rule itself: every projected coordinate c becomes s (c + 0.5) - 0.5.
    pts = torch.rand(4, 10, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    pts = pts * torch.tensor([200.0, 200.0, 400.0], dtype=torch.float64) + torch.tensor(
        [-100.0, -100.0, 500.0], dtype=torch.float64
    )

    def proj(KK):
        ph = pts @ KK.double().transpose(-1, -2)
        return ph[..., :2] / ph[..., 2:]

    s = torch.tensor([sx, sy], dtype=torch.float64)
    torch.testing.assert_close(proj(out), s * (proj(K) + 0.5) - 0.5, rtol=0,
                               atol=PIX_TOL[dtype])


def test_scale_intrinsics_keeps_input_and_handles_batches():
    K = _random_K(torch.Generator().manual_seed(2), 6, torch.float64).view(2, 3, 3, 3)
    before = K.clone()
    out = scale_intrinsics(K, 0.5)
    assert torch.equal(K, before)  # not modified in place
    assert out.shape == (2, 3, 3, 3)
    torch.testing.assert_close(out[1, 2], scale_intrinsics(K[1, 2], 0.5))


def test_scale_intrinsics_docstring_example():
    K = torch.tensor([[100.0, 0, 79.5], [0, 100.0, 63.5], [0, 0, 1]])
    torch.testing.assert_close(
        scale_intrinsics(K, 0.5)[:2], torch.tensor([[50.0, 0.0, 39.5], [0.0, 50.0, 31.5]])
    )


def test_crop_intrinsics_formula():
    K = _random_K(torch.Generator().manual_seed(3), 2, torch.float64)
    out = crop_intrinsics(K, top=5, left=7)
    expected = K.clone()
    expected[:, 0, 2] -= 7
    expected[:, 1, 2] -= 5
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- Camera.scale vs image content
def _gaussian(height: int, width: int, u0: float, v0: float, sigma: float) -> torch.Tensor:
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    return torch.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma**2))


def _centroid(img: torch.Tensor) -> torch.Tensor:
    """Sub-pixel intensity centroid ``(u, v)`` of an ``(H, W)`` image (pixel centres integers)."""
    H, W = img.shape
    v, u = torch.meshgrid(
        torch.arange(H, dtype=img.dtype), torch.arange(W, dtype=img.dtype), indexing="ij"
    )
    return torch.stack([(u * img).sum(), (v * img).sum()]) / img.sum()


def _fine_scene(make_rig, reference_projection, dtype):
    """A camera at 96x120, a 3D point near the image centre and its blob image (float64)."""
    cams, targets = make_rig(11, views=1, batch=1, dtype=dtype, height=96, width=120)
    cam = cams.view(0)
    point = targets[0] + torch.tensor([7.0, -5.0, 3.0], dtype=dtype)
    uv, _ = reference_projection(cam, point.view(1, 1, 3))
    u0, v0 = uv[0, 0].tolist()
    assert 25 < u0 < 95 and 25 < v0 < 71  # the blob is far from the border
    return cam, point, _gaussian(96, 120, u0, v0, sigma=4.0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kx,ky", [(2, 2), (3, 3), (2, 3)])
def test_scale_follows_average_pooled_content(make_rig, reference_projection, dtype, kx, ky):
    cam, point, img = _fine_scene(make_rig, reference_projection, dtype)
    small = F.avg_pool2d(img[None, None], (ky, kx))[0, 0]
    factor = 1 / kx if kx == ky else (1 / kx, 1 / ky)
    scaled = cam.scale(factor)
    assert scaled.image_size == tuple(small.shape)
    pix, _ = scaled.project(point.view(1, 1, 3))
    err = (pix[0, 0].double() - _centroid(small)).abs().max().item()
    assert err < 0.01


@pytest.mark.parametrize("dtype", DTYPES)
def test_scale_follows_bilinear_half_resize(make_rig, reference_projection, dtype):
    cam, point, img = _fine_scene(make_rig, reference_projection, dtype)
    small = F.interpolate(
        img[None, None], scale_factor=0.5, mode="bilinear", align_corners=False, antialias=False
    )[0, 0]
    pix, _ = cam.scale(0.5).project(point.view(1, 1, 3))
    assert (pix[0, 0].double() - _centroid(small)).abs().max().item() < 0.01
    # resize() to the same size is the same camera.
    pix2, _ = cam.resize(48, 60).project(point.view(1, 1, 3))
    torch.testing.assert_close(pix2, pix)


def test_kornia_bare_scale_is_off_by_a_quarter_pixel(make_rig, reference_projection):
    """kornia's cx' = s cx (issue 4263) misplaces content by (1 - s) / 2 = 0.25 px at s = 0.5."""
    cam, point, img = _fine_scene(make_rig, reference_projection, torch.float64)
    truth = _centroid(F.avg_pool2d(img[None, None], 2)[0, 0])
    E = cam.extrinsics
    K4 = torch.eye(4, dtype=E.dtype).expand(1, 4, 4).clone()
    K4[:, :3, :3] = cam.intrinsics
    size = torch.tensor([float(cam.height)], dtype=E.dtype), torch.tensor(
        [float(cam.width)], dtype=E.dtype
    )
    pinhole = PinholeCamera(K4, E, *size).scale(torch.tensor([0.5], dtype=E.dtype))
    for K_bare in (pinhole.intrinsics[:, :3, :3], kornia_scale_intrinsics(cam.intrinsics, 0.5)):
        pix, _ = Camera(K_bare, E, 48, 60).project(point.view(1, 1, 3))
        offset = pix[0, 0] - truth
        torch.testing.assert_close(offset, torch.tensor([0.25, 0.25], dtype=E.dtype), rtol=0,
                                   atol=0.01)
    pix, _ = cam.scale(0.5).project(point.view(1, 1, 3))
    assert (pix[0, 0] - truth).abs().max() < 0.01


def test_resize_per_axis_rule(make_rig):
    cams, targets = make_rig(4, views=2, batch=2)
    pts = targets[:, None, None, :] + torch.randn(
        2, 2, 5, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64
    ) * 30
    pix, _ = cams.project(pts)
    for h, w in [(24, 32), (96, 128), (30, 50), (48, 64)]:
        r = cams.resize(h, w)
        assert r.image_size == (h, w) and r.batch_shape == cams.batch_shape
        s = torch.tensor([w / 64, h / 48], dtype=torch.float64)
        torch.testing.assert_close(r.project(pts)[0], s * (pix + 0.5) - 0.5, rtol=0, atol=1e-9)
    # Up then down again is the identity.
    back = cams.resize(96, 128).scale(0.5)
    torch.testing.assert_close(back.intrinsics, cams.intrinsics, rtol=0, atol=1e-12)
    assert back.image_size == (48, 64)


def test_scale_image_size_rounds():
    cam = Camera(torch.eye(3)[None] * torch.tensor([100.0, 100.0, 1.0]).view(3, 1),
                 torch.eye(4)[None], 47, 63)
    # The documented size rule round(H s), round(W s) (Python rounding: 23.5 -> 24, 31.5 -> 32).
    assert cam.scale(0.5).image_size == (24, 32)
    assert cam.scale((0.5, 0.25)).image_size == (12, 32)


# ---------------------------------------------------------------- projection
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("skew", [0.0, 3.0])
def test_project_matches_pinhole_formula(make_rig, reference_projection, dtype, skew):
    cams, targets = make_rig(5, views=3, batch=2, dtype=dtype, skew=skew)
    g = torch.Generator().manual_seed(5)
    pts = targets[:, None, None, :] + 60 * torch.randn(2, 3, 7, 3, generator=g).to(dtype)
    pix, depth = cams.project(pts)
    assert pix.shape == (2, 3, 7, 2) and depth.shape == (2, 3, 7)
    assert pix.dtype == dtype
    for i in range(3):
        ref_pix, ref_z = reference_projection(cams.view(i), pts[:, i])
        tol = PIX_TOL[dtype]
        torch.testing.assert_close(pix[:, i].double(), ref_pix, rtol=0, atol=tol)
        torch.testing.assert_close(depth[:, i].double(), ref_z, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("skew", [0.0, 3.0])
def test_unproject_solves_pinhole_equation(make_rig, reference_rays, dtype, skew):
    cams, _ = make_rig(6, views=2, batch=2, dtype=dtype, skew=skew)
    g = torch.Generator().manual_seed(6)
    depth = (500 + 400 * torch.rand(2, 2, 48, 64, generator=g)).to(dtype)
    pts = cams.unproject(depth)
    assert pts.shape == (2, 2, 48, 64, 3) and pts.dtype == dtype
    for i in range(2):
        centers, rays = reference_rays(cams.view(i))
        truth = centers[:, None, None, :] + depth[:, i, ..., None].double() * rays
        # float32: world coordinates ~ 1e3 carry ~1e-4 rounding each step.
        tol = 1e-9 if dtype == torch.float64 else 2e-3
        torch.testing.assert_close(pts[:, i].double(), truth, rtol=1e-5, atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_unproject_project_round_trip(make_rig, dtype):
    cams, _ = make_rig(7, views=4, batch=2, dtype=dtype, skew=1.5)
    g = torch.Generator().manual_seed(7)
    depth = (500 + 400 * torch.rand(2, 4, 48, 64, generator=g)).to(dtype)
    pts = cams.unproject(depth)
    pix, z = cams.project(pts.flatten(-3, -2))
    grid = cams.pixel_grid().flatten(0, 1).expand_as(pix)
    torch.testing.assert_close(pix, grid, rtol=0, atol=PIX_TOL[dtype] * 2)
    torch.testing.assert_close(z, depth.flatten(-2), rtol=1e-5, atol=0)


def test_pixel_grid_integer_centres(make_rig):
    cams, _ = make_rig(8, views=1, height=5, width=7)
    grid = cams.pixel_grid()
    assert grid.shape == (5, 7, 2)
    assert grid[0, 0].tolist() == [0, 0] and grid[4, 6].tolist() == [6, 4]
    assert grid[2, 3].tolist() == [3, 2]  # (u, v) order


def test_pixel_axes_are_the_grid_along_each_axis(make_rig):
    cams, _ = make_rig(8, views=1, height=5, width=7)
    u, v = cams.pixel_axes()
    assert u.tolist() == list(range(7)) and v.tolist() == list(range(5))
    grid = cams.pixel_grid()
    assert torch.equal(grid[..., 0], u.expand(5, 7))
    assert torch.equal(grid[..., 1], v[:, None].expand(5, 7))
    assert u.dtype == grid.dtype and u.device == grid.device


@pytest.mark.parametrize("dtype", DTYPES)
def test_centers_are_where_the_camera_is(make_rig, dtype):
    cams, _ = make_rig(9, views=3, batch=2, dtype=dtype)
    C = cams.centers
    assert C.shape == (2, 3, 3)
    # Explicit C = -R^T t and the defining property R C + t = 0.
    R, t = cams.extrinsics[..., :3, :3].double(), cams.extrinsics[..., :3, 3].double()
    torch.testing.assert_close(C.double(), -(R.transpose(-1, -2) @ t[..., None])[..., 0],
                               rtol=0, atol=1e-9 if dtype == torch.float64 else 1e-3)
    in_cam = (R @ C.double()[..., None])[..., 0] + t
    assert in_cam.abs().max() < (1e-9 if dtype == torch.float64 else 1e-3)
    pix, z = cams.project(C.unsqueeze(-2))
    assert torch.isnan(pix).all()
    assert z.abs().max() < (1e-9 if dtype == torch.float64 else 1e-3)
    # Distance from the target is in the rig's 500..900 range (look-at construction).
    assert ((C.norm(dim=-1) > 450) & (C.norm(dim=-1) < 950)).all()
    torch.testing.assert_close(cams.camera_to_world[..., :3, 3], C)


def test_principal_axis_and_rotation(make_rig):
    cams, targets = make_rig(10, views=3)
    axis = cams.principal_axis
    to_target = targets[:, None, :] - cams.centers
    torch.testing.assert_close(axis, to_target / to_target.norm(dim=-1, keepdim=True))
    R = cams.rotation
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=R.dtype).expand_as(R))
    torch.testing.assert_close(cams.translation, cams.extrinsics[..., :3, 3])


def test_project_behind_camera_is_nan():
    K = torch.tensor([[[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]], dtype=torch.float64)
    cam = Camera(K, torch.eye(4, dtype=torch.float64)[None], 48, 64)
    z = torch.tensor([500.0, 1.0, DEPTH_EPS * 2, DEPTH_EPS / 2, 0.0, -1e-3, -500.0],
                     dtype=torch.float64)
    pts = torch.stack([torch.full_like(z, 10.0), torch.full_like(z, -5.0), z], -1)[None]
    pix, depth = cam.project(pts)
    front = z > DEPTH_EPS
    assert torch.isfinite(pix[0, front]).all() and torch.isnan(pix[0, ~front]).all()
    torch.testing.assert_close(depth[0], z)
    torch.testing.assert_close(pix[0, 0], torch.tensor([31.5 + 2.0, 23.5 - 1.0],
                                                       dtype=torch.float64))
    # Mirrored points must not come back as plausible pixels.
    assert torch.isnan(pix[0, -1]).all()


# ---------------------------------------------------------------- view / stack / crop / to
def test_view_stack_index(make_rig):
    cams, _ = make_rig(12, views=4, batch=3)
    assert cams.batch_shape == (3, 4)
    views = [cams.view(i) for i in range(4)]
    for i, v in enumerate(views):
        assert v.batch_shape == (3,)
        assert torch.equal(v.intrinsics, cams.intrinsics[:, i])
        assert torch.equal(v.extrinsics, cams.extrinsics[:, i])
    assert torch.equal(cams.view(-1).extrinsics, cams.extrinsics[:, 3])
    for dim in (1, -1):
        back = Camera.stack(views, dim=dim)
        assert back.batch_shape == (3, 4)
        assert torch.equal(back.intrinsics, cams.intrinsics)
        assert torch.equal(back.extrinsics, cams.extrinsics)
    first = Camera.stack(views, dim=0)
    assert first.batch_shape == (4, 3)
    assert torch.equal(first.extrinsics, cams.extrinsics.transpose(0, 1))
    sub = cams[1]
    assert sub.batch_shape == (4,) and torch.equal(sub.intrinsics, cams.intrinsics[1])
    assert cams[:, 2].batch_shape == (3,)
    assert sub.view(0).batch_shape == ()


def test_unbatched_camera_project_unproject(make_rig, reference_projection):
    cams, targets = make_rig(13, views=2)
    single = cams[0].view(1)  # a camera with no batch dimension
    assert single.batch_shape == ()
    pts = targets[0] + torch.tensor([[10.0, 0, 0], [0, -20.0, 5.0]], dtype=torch.float64)
    pix, z = single.project(pts)
    ref_pix, ref_z = reference_projection(cams.view(1), pts[None])
    torch.testing.assert_close(pix, ref_pix[0])
    torch.testing.assert_close(z, ref_z[0])
    depth = torch.full((48, 64), 700.0, dtype=torch.float64)
    torch.testing.assert_close(single.unproject(depth), cams.view(1).unproject(depth[None])[0])


def test_crop(make_rig):
    cams, targets = make_rig(14, views=2, batch=2)
    top, left, h, w = 5, 9, 30, 40
    cropped = cams.crop(top, left, h, w)
    assert cropped.image_size == (h, w)
    depth = 600 + 100 * torch.rand(2, 2, 48, 64, generator=torch.Generator().manual_seed(14),
                                   dtype=torch.float64)
    full = cams.unproject(depth)
    part = cropped.unproject(depth[..., top:top + h, left:left + w])
    torch.testing.assert_close(part, full[..., top:top + h, left:left + w, :])
    pts = targets[:, None, None, :].expand(2, 2, 1, 3)
    shift = torch.tensor([left, top], dtype=torch.float64)
    torch.testing.assert_close(cropped.project(pts)[0], cams.project(pts)[0] - shift)
    with pytest.raises(ValueError, match="crop"):
        cams.crop(20, 30, 30, 40)
    with pytest.raises(ValueError, match="crop"):
        cams.crop(-1, 0, 10, 10)


def test_to_casts(make_rig):
    cams, _ = make_rig(15, views=2, dtype=torch.float64)
    c32 = cams.to(torch.float32)
    assert c32.dtype == torch.float32 and c32.intrinsics.dtype == torch.float32
    assert c32.device == cams.device and c32.image_size == cams.image_size
    torch.testing.assert_close(c32.intrinsics.double(), cams.intrinsics, rtol=1e-6, atol=1e-5)
    assert "batch_shape=(1, 2)" in repr(cams)


# ---------------------------------------------------------------- bad input
def _K():
    return torch.tensor([[[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]])


def test_bad_intrinsics_shape():
    with pytest.raises(ValueError, match="intrinsics"):
        Camera(torch.eye(4)[None], torch.eye(4)[None], 48, 64)


def test_bad_extrinsics_shape():
    with pytest.raises(ValueError, match="extrinsics"):
        Camera(_K(), torch.eye(3)[None], 48, 64)


def test_batch_mismatch():
    with pytest.raises(ValueError, match="batch shape"):
        Camera(_K().expand(2, 3, 3), torch.eye(4)[None], 48, 64)


def test_device_mismatch():
    with pytest.raises(ValueError, match="intrinsics"):
        Camera(_K().to("meta"), torch.eye(4)[None], 48, 64)


def test_dtype_mismatch():
    with pytest.raises(ValueError, match="dtype"):
        Camera(_K().double(), torch.eye(4)[None], 48, 64)


def test_non_finite_intrinsics():
    K = _K()
    K[0, 0, 2] = math.nan
    with pytest.raises(ValueError, match="intrinsics"):
        Camera(K, torch.eye(4)[None], 48, 64)


def test_non_finite_extrinsics():
    E = torch.eye(4)[None].clone()
    E[0, 0, 3] = math.inf
    with pytest.raises(ValueError, match="extrinsics"):
        Camera(_K(), E, 48, 64)


@pytest.mark.parametrize("fix", ["zero_fx", "rank1"])
def test_singular_intrinsics(fix):
    K = _K().clone()
    if fix == "zero_fx":
        K[0, 0, 0] = 0
    else:
        K[0, 1] = K[0, 0] * 0.5
    with pytest.raises(ValueError, match="intrinsics"):
        Camera(K, torch.eye(4)[None], 48, 64)


def test_non_positive_size():
    with pytest.raises(ValueError, match="height"):
        Camera(_K(), torch.eye(4)[None], 0, 64)


def test_non_tensor_intrinsics():
    with pytest.raises(ValueError, match="intrinsics"):
        Camera(_K().tolist(), torch.eye(4)[None], 48, 64)


@pytest.mark.parametrize("factor", [0.0, -0.5, math.nan, math.inf, (0.5, 0.0), (0.5, 0.5, 0.5)])
def test_bad_scale_factor(factor):
    with pytest.raises(ValueError, match="factor"):
        scale_intrinsics(_K(), factor)
    with pytest.raises(ValueError, match="factor"):
        Camera(_K(), torch.eye(4)[None], 48, 64).scale(factor)


def test_scale_intrinsics_bad_shape():
    with pytest.raises(ValueError, match="intrinsics"):
        scale_intrinsics(torch.eye(4), 0.5)


def test_unproject_bad_depth_shape():
    cam = Camera(_K(), torch.eye(4)[None], 48, 64)
    with pytest.raises(ValueError, match="depth"):
        cam.unproject(torch.ones(1, 47, 64))
    with pytest.raises(ValueError, match="depth"):
        cam.unproject(torch.ones(2, 48, 64))


def test_project_bad_points_shape():
    cam = Camera(_K(), torch.eye(4)[None], 48, 64)
    with pytest.raises(ValueError, match="points_world"):
        cam.project(torch.ones(1, 5, 2))
    with pytest.raises(ValueError, match="points_world"):
        cam.project(torch.ones(1, 5, 3, dtype=torch.int64))


def test_view_errors(make_rig):
    cams, _ = make_rig(16, views=2)
    with pytest.raises(ValueError, match="index"):
        cams.view(2)
    with pytest.raises(ValueError, match="batch dimension"):
        cams[0].view(0).view(0)


def test_stack_errors(make_rig):
    cams, _ = make_rig(17, views=2)
    with pytest.raises(ValueError, match="cameras"):
        Camera.stack([])
    with pytest.raises(ValueError, match="image sizes"):
        Camera.stack([cams.view(0), cams.view(1).scale(0.5)])


def test_look_at_puts_the_target_on_the_axis_and_down_at_plus_y():
    from cvptools.geometry import look_at

    c = torch.tensor([3.0, -2.0, -7.0], dtype=torch.float64)
    t = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    down = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    E = look_at(c, t, down)
    R = E[:3, :3]
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64))
    assert torch.det(R) > 0
    torch.testing.assert_close(R @ c + E[:3, 3], torch.zeros(3, dtype=torch.float64))
    cam_t = R @ t + E[:3, 3]  # target on +z at its distance
    torch.testing.assert_close(cam_t, torch.tensor([0.0, 0.0, float((t - c).norm())],
                                                   dtype=torch.float64))
    assert float((R @ down)[1]) > 0 and abs(float((R @ down)[0])) < 1e-12


# ---------------------------------------------------------------- kornia interop
def test_from_kornia_from_parameters_camera():
    """A camera built with kornia's own constructor converts to the same K, pose and size."""
    dt = torch.float64
    k = PinholeCamera.from_parameters(
        fx=100.0, fy=110.0, cx=31.5, cy=23.5, height=48, width=64, tx=1.0, ty=2.0, tz=3.0,
        batch_size=2, device="cpu", dtype=dt,
    )
    cam = Camera.from_kornia(k)
    assert cam.batch_shape == (2,) and cam.image_size == (48, 64)
    K = torch.tensor([[100.0, 0, 31.5], [0, 110.0, 23.5], [0, 0, 1]], dtype=dt)
    assert torch.equal(cam.intrinsics, K.expand(2, 3, 3))
    assert torch.equal(cam.translation, torch.tensor([1.0, 2.0, 3.0], dtype=dt).expand(2, 3))
    assert torch.equal(cam.to_kornia().intrinsics, k.intrinsics)
