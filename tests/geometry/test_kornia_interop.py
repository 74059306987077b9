"""cvptools geometry and kornia: conversions both ways, and every hand-written per-forward
function pinned to kornia's result on the same inputs.

kornia's projection ignores the skew ``K[0, 1]``, so the comparisons with kornia's projection
use zero-skew cameras; the skew itself is covered by the closed-form tests in the other files.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kornia.geometry.camera import PinholeCamera, project_points
from kornia.geometry.conversions import normalize_pixel_coordinates
from kornia.geometry.depth import DepthWarper, depth_to_3d_v2, warp_frame_depth
from kornia.geometry.epipolar import (
    compute_correspond_epilines,
    depth_from_point,
    projection_from_KRt,
    relative_camera_motion,
    triangulate_points,
)
from kornia.geometry.linalg import transform_points

from cvptools.geometry import (
    Camera,
    as_camera,
    depth_at_source_pixel,
    depth_interval_for_pixel_shift,
    epipolar_geometry,
    epipolar_lines,
    fundamental_matrix,
    grid_rays,
    num_depth_planes,
    plane_sweep_homographies,
    project_reference_rays,
    ray_map,
    reference_rays,
    relative_projection,
    residual_search_range,
    warp_to_reference,
)
from cvptools.geometry.warping import project_rays

DT = torch.float64


def _pair(make_rig, seed=0, batch=2, height=12, width=16, skew=0.0):
    cams, _ = make_rig(seed, views=2, batch=batch, height=height, width=width, skew=skew)
    return cams.view(0), cams.view(1)


def _projection(cam: Camera) -> torch.Tensor:
    return projection_from_KRt(cam.intrinsics, cam.rotation, cam.translation.unsqueeze(-1))


# ---------------------------------------------------------------- conversions
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_is_exact(make_rig, seed):
    cams, _ = make_rig(seed, views=1, batch=3, skew=1.5)
    cam = cams.view(0)
    k = cam.to_kornia()
    assert isinstance(k, PinholeCamera)
    assert k.intrinsics.shape == (3, 4, 4) and k.extrinsics.shape == (3, 4, 4)
    assert torch.equal(k.height, torch.full((3,), 48.0, dtype=DT))
    assert torch.equal(k.width, torch.full((3,), 64.0, dtype=DT))
    assert torch.equal(k.camera_matrix, cam.intrinsics)
    assert torch.equal(k.intrinsics[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=DT).expand(3, 4))
    back = Camera.from_kornia(k)
    assert torch.equal(back.intrinsics, cam.intrinsics)
    assert torch.equal(back.extrinsics, cam.extrinsics)
    assert back.image_size == cam.image_size
    # kornia -> cvptools -> kornia
    k2 = Camera.from_kornia(k).to_kornia()
    for a, b in ((k.intrinsics, k2.intrinsics), (k.extrinsics, k2.extrinsics),
                 (k.height, k2.height), (k.width, k2.width)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("factor", [0.5, 0.25, 2.0])
def test_round_trip_after_scale_and_crop(make_rig, factor):
    cams, _ = make_rig(3, views=1, batch=2, height=48, width=64)
    cam = cams.view(0)
    for derived in (cam.scale(factor), cam.crop(4, 6, 20, 30), cam.scale(factor).crop(1, 2, 8, 9)):
        back = Camera.from_kornia(derived.to_kornia())
        assert torch.equal(back.intrinsics, derived.intrinsics)
        assert torch.equal(back.extrinsics, derived.extrinsics)
        assert back.image_size == derived.image_size


@pytest.mark.parametrize("factor", [0.5, 0.25, 2.0])
def test_kornia_scale_differs_by_the_half_pixel_term(make_rig, factor):
    """kornia issue 4263: PinholeCamera.scale gives cx' = s cx, Camera.scale s (cx + .5) - .5."""
    cams, _ = make_rig(4, views=1, batch=2, height=48, width=64)
    k = cams.view(0).to_kornia()
    ours = Camera.from_kornia(k).scale(factor)
    theirs = Camera.from_kornia(k.scale(torch.tensor(factor, dtype=DT)))
    assert theirs.image_size == ours.image_size
    Ko, Kt = ours.intrinsics, theirs.intrinsics
    torch.testing.assert_close(Kt[:, 0, 0], Ko[:, 0, 0], rtol=0, atol=1e-12)
    torch.testing.assert_close(Kt[:, 1, 1], Ko[:, 1, 1], rtol=0, atol=1e-12)
    shift = torch.full((2,), (factor - 1) / 2, dtype=DT)
    torch.testing.assert_close(Ko[:, 0, 2] - Kt[:, 0, 2], shift, rtol=0, atol=1e-12)
    torch.testing.assert_close(Ko[:, 1, 2] - Kt[:, 1, 2], shift, rtol=0, atol=1e-12)


def test_to_kornia_flattens_other_batch_shapes(make_rig):
    cams, _ = make_rig(5, views=3, batch=2)
    k = cams.to_kornia()
    assert k.batch_size == 6
    assert torch.equal(k.extrinsics, cams.extrinsics.reshape(6, 4, 4))
    assert Camera.from_kornia(cams[0, 1].to_kornia()).batch_shape == (1,)


def test_from_kornia_and_as_camera_errors(make_rig):
    cam = _pair(make_rig)[0]
    k = cam.to_kornia()
    with pytest.raises(ValueError, match="height"):
        Camera.from_kornia(PinholeCamera(k.intrinsics, k.extrinsics,
                                         torch.tensor([12.0, 13.0], dtype=DT), k.width))
    with pytest.raises(ValueError, match="width"):
        Camera.from_kornia(PinholeCamera(k.intrinsics, k.extrinsics, k.height,
                                         torch.tensor([7.5, 7.5], dtype=DT)))
    with pytest.raises(ValueError, match="PinholeCamera"):
        Camera.from_kornia(cam)
    assert as_camera(cam, "ref") is cam
    with pytest.raises(ValueError, match="^ref must be"):
        as_camera(cam.intrinsics, "ref")
    with pytest.raises(ValueError, match="^src: camera.height"):
        as_camera(PinholeCamera(k.intrinsics, k.extrinsics,
                                torch.tensor([1.0, 2.0], dtype=DT), k.width), "src")
    feats = torch.zeros(2, 1, 12, 16, dtype=DT)
    with pytest.raises(ValueError, match="^src must be"):
        warp_to_reference(feats, k, "camera", torch.ones(2, 1, dtype=DT))
    with pytest.raises(ValueError, match=r"srcs\[1\]"):
        residual_search_range(torch.ones(2, 12, 16, dtype=DT), k, [k, 3])


# ---------------------------------------------------------------- projection
@pytest.mark.parametrize("seed", [0, 1])
def test_project_unproject_match_kornia(make_rig, seed):
    cams, targets = make_rig(seed, views=1, batch=2)
    cam = cams.view(0)
    k = cam.to_kornia()
    g = torch.Generator().manual_seed(seed)
    X = targets[:, None] + 100 * torch.randn(2, 50, 3, generator=g, dtype=DT)
    pix, z = cam.project(X)
    torch.testing.assert_close(pix, k.project(X), rtol=0, atol=1e-10)
    pc = cam.world_to_camera(X)
    torch.testing.assert_close(pix, project_points(pc, cam.intrinsics[:, None]), rtol=0,
                               atol=1e-10)
    depth = 400 + 300 * torch.rand(2, cam.height, cam.width, generator=g, dtype=DT)
    world = cam.unproject(depth)
    grid = cam.pixel_grid().expand(2, -1, -1, -1).reshape(2, -1, 2)
    torch.testing.assert_close(world.reshape(2, -1, 3),
                               k.unproject(grid, depth.reshape(2, -1, 1)), rtol=0, atol=1e-9)
    cam_frame = depth_to_3d_v2(depth, cam.intrinsics)
    torch.testing.assert_close(cam.world_to_camera(world.reshape(2, -1, 3)),
                               cam_frame.reshape(2, -1, 3), rtol=0, atol=1e-9)


# ---------------------------------------------------------------- warping
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_relative_projection_is_kornia_projection_from_KRt(make_rig, seed):
    ref, src = _pair(make_rig, seed, skew=1.0)
    A, b = relative_projection(ref, src)
    R, t = relative_camera_motion(ref.rotation, ref.translation[..., None],
                                  src.rotation, src.translation[..., None])
    P = projection_from_KRt(src.intrinsics, R, t)
    torch.testing.assert_close(A, P[..., :3] @ torch.linalg.inv(ref.intrinsics), rtol=1e-13,
                               atol=1e-12)
    torch.testing.assert_close(b, P[..., 3], rtol=1e-13, atol=1e-9)
    A_k, b_k = relative_projection(ref.to_kornia(), src.to_kornia())
    assert torch.equal(A_k, A) and torch.equal(b_k, b)


@pytest.mark.parametrize("seed", [0, 3])
def test_reference_rays_and_project_rays_match_kornia(make_rig, seed):
    ref, src = _pair(make_rig, seed)
    kref, ksrc = ref.to_kornia(), src.to_kornia()
    g = torch.Generator().manual_seed(seed)
    depth = 450 + 300 * torch.rand(2, 3, ref.height, ref.width, generator=g, dtype=DT)
    rays, b = reference_rays(kref, ksrc)
    pix, front = project_rays(depth, rays, b)
    grid = ref.pixel_grid().reshape(1, -1, 2).expand(2, -1, -1)
    for m in range(3):
        world = kref.unproject(grid, depth[:, m].reshape(2, -1, 1))
        expected = ksrc.project(world).reshape(2, ref.height, ref.width, 2)
        torch.testing.assert_close(pix[:, m], expected, rtol=0, atol=1e-10)
        rays_n, b_n = reference_rays(ref, src, normalized=True)
        g_n, _ = project_rays(depth[:, m:m + 1], rays_n, b_n)
        torch.testing.assert_close(
            g_n[:, 0], normalize_pixel_coordinates(expected, src.height, src.width),
            rtol=0, atol=1e-12)
    assert front.all()


@pytest.mark.parametrize("normalized", [False, True])
def test_grid_rays_of_row_blocks_are_the_rows_of_reference_rays(make_rig, normalized):
    """:func:`ray_map` and :func:`grid_rays` of a block of rows give those rows of
    :func:`reference_rays` (which the test above pins to kornia); the map is
    :func:`relative_projection` and, normalised, ``pixel_to_grid`` of the source."""
    ref, src = _pair(make_rig, 1)
    rays, b = reference_rays(ref, src, normalized=normalized)
    A, b_map, to_grid = ray_map(ref.to_kornia(), src.to_kornia(), normalized=normalized)
    A0, b0 = relative_projection(ref, src)
    assert torch.equal(A, A0) and torch.equal(b_map, b)
    if normalized:
        sx, sy = 2 / (src.width - 1), 2 / (src.height - 1)
        N = torch.tensor([[sx, 0, -1], [0, sy, -1], [0, 0, 1]], dtype=DT)
        torch.testing.assert_close(to_grid, N, rtol=1e-15, atol=0)
        torch.testing.assert_close(b, b0 @ N.T, rtol=1e-14, atol=1e-12)
    else:
        assert to_grid is None and torch.equal(b, b0)
    u, v = ref.pixel_axes()
    for r0, r1 in [(0, ref.height), (0, 1), (3, 7), (ref.height - 2, ref.height)]:
        got = grid_rays(A, u, v[r0:r1], to_grid)
        assert got.shape == (2, r1 - r0, ref.width, 3)
        torch.testing.assert_close(got, rays[:, r0:r1], rtol=1e-14, atol=1e-14)
    # A ray is A (u, v, 1), then mapped: at one pixel, by hand.
    p = A @ torch.tensor([u[5], v[2], 1.0], dtype=DT)
    want = p if to_grid is None else p @ to_grid.T
    torch.testing.assert_close(grid_rays(A, u, v, to_grid)[:, 2, 5], want, rtol=1e-14,
                               atol=1e-14)


def _old_plane_sweep(ref: Camera, src: Camera, depths: torch.Tensor) -> torch.Tensor:
    """The previous hand-written formula: A + b e_3^T K_r^-1 / d."""
    R_rel = src.rotation @ ref.rotation.transpose(-1, -2)
    t_rel = src.translation - (R_rel @ ref.translation.unsqueeze(-1)).squeeze(-1)
    A = src.intrinsics @ R_rel @ torch.linalg.inv(ref.intrinsics)
    b = (src.intrinsics @ t_rel.unsqueeze(-1)).squeeze(-1)
    K_inv_row = torch.linalg.inv(ref.intrinsics)[:, 2, :]
    outer = b.unsqueeze(-1) * K_inv_row.unsqueeze(-2)
    return A.unsqueeze(1) + outer.unsqueeze(1) / depths[..., None, None]


@pytest.mark.parametrize("seed,skew", [(0, 0.0), (1, 2.0), (2, 0.0)])
def test_plane_sweep_homographies_old_formula_and_kornia_transform(make_rig, seed, skew):
    ref, src = _pair(make_rig, seed, skew=skew)
    depths = torch.tensor([[450.0, 600.0, 900.0], [500.0, 700.0, 800.0]], dtype=DT)
    H = plane_sweep_homographies(ref.to_kornia(), src.to_kornia(), depths)
    H_old = _old_plane_sweep(ref, src, depths)
    torch.testing.assert_close(H / H[..., 2:, 2:], H_old / H_old[..., 2:, 2:], rtol=1e-12,
                               atol=1e-12)
    pix, _ = project_reference_rays(ref, src, depths)
    grid = ref.pixel_grid().reshape(1, 1, -1, 2).expand(2, 3, -1, -1)
    mapped = transform_points(H.reshape(-1, 3, 3), grid.reshape(6, -1, 2))
    torch.testing.assert_close(mapped.reshape(pix.shape), pix, rtol=0, atol=1e-9)


def test_plane_sweep_homographies_rectified_closed_form(make_rectified):
    f, base = 100.0, 20.0
    ref, src = make_rectified(f, base, 10, 14, batch=1)
    depths = torch.tensor([[200.0, 400.0, 1000.0]], dtype=DT)
    H = plane_sweep_homographies(ref.to_kornia(), src.to_kornia(), depths)
    for m, d in enumerate(depths[0].tolist()):
        expected = torch.tensor([[1.0, 0, -f * base / d], [0, 1, 0], [0, 0, 1]], dtype=DT)
        torch.testing.assert_close(H[0, m], expected, rtol=0, atol=1e-12)


def _feature_map(src: Camera, channels: int = 3, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    B = src.batch_shape[0]
    return torch.rand(B, channels, src.height, src.width, generator=g, dtype=DT)


@pytest.mark.parametrize("seed", [0, 1])
def test_warp_planes_match_kornia_depth_warper(make_rig, seed):
    ref, src = _pair(make_rig, seed, height=24, width=32)
    kref, ksrc = ref.to_kornia(), src.to_kornia()
    feats = _feature_map(src, seed=seed)
    planes = torch.tensor([[500.0, 700.0], [600.0, 800.0]], dtype=DT)
    vol, valid = warp_to_reference(feats, kref, ksrc, planes)
    assert valid.float().mean() > 0.5
    # DepthWarper: depth in its "source" frame (our reference), image in its "destination"
    # frame (our source view).
    warper = DepthWarper(ksrc, src.height, src.width, align_corners=True)
    warper.compute_projection_matrix(kref)
    for m in range(2):
        depth = planes[:, m, None, None, None].expand(2, 1, ref.height, ref.width)
        expected = warper(depth, feats)
        mask = valid[:, m].unsqueeze(1).expand_as(expected)
        torch.testing.assert_close(vol[:, :, m][mask], expected[mask], rtol=0, atol=1e-10)


def test_warp_matches_kornia_warp_frame_depth_at_true_depth(make_rig):
    """warp_frame_depth takes one K for both frames (kornia issue 642): equal intrinsics."""
    cams, _ = make_rig(7, views=2, batch=2, height=20, width=28)
    K = cams.intrinsics[:, :1].expand(-1, 2, -1, -1)
    cams = Camera(K, cams.extrinsics, 20, 28)
    ref, src = cams.view(0), cams.view(1)
    feats = _feature_map(src, seed=3)
    g = torch.Generator().manual_seed(7)
    depth = 550 + 200 * torch.rand(2, 1, 20, 28, generator=g, dtype=DT)
    vol, valid = warp_to_reference(feats, ref.to_kornia(), src.to_kornia(), depth)
    src_trans_ref = src.extrinsics @ ref.camera_to_world
    expected = warp_frame_depth(feats, depth, src_trans_ref, ref.intrinsics)
    mask = valid.expand_as(expected)
    assert mask.float().mean() > 0.2
    torch.testing.assert_close(vol[:, :, 0][mask], expected[mask], rtol=0, atol=1e-10)


def test_gradcheck_warp_with_kornia_cameras():
    dt = DT
    K_ref = torch.tensor([[[20.0, 0, 3.0, 0], [0, 20.0, 2.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]],
                         dtype=dt)
    K_src = torch.tensor([[[20.0, 0, 4.3, 0], [0, 20.0, 3.9, 0], [0, 0, 1, 0], [0, 0, 0, 1]]],
                         dtype=dt)
    E_src = torch.eye(4, dtype=dt)[None].clone()
    E_src[0, :3, 3] = torch.tensor([-3.0, -2.0, 0.0], dtype=dt)
    one = torch.ones(1, dtype=dt)
    ref = PinholeCamera(K_ref, torch.eye(4, dtype=dt)[None], 6 * one, 7 * one)
    src = PinholeCamera(K_src, E_src, 8 * one, 9 * one)
    g = torch.Generator().manual_seed(12)
    feats = torch.rand(1, 2, 8, 9, generator=g, dtype=dt, requires_grad=True)
    depths = (400 + 200 * torch.rand(1, 2, 6, 7, generator=g, dtype=dt)).requires_grad_()
    assert warp_to_reference(feats, ref, src, depths)[1].all()

    def f(feat, d, t):
        E = torch.cat([torch.cat([torch.eye(3, dtype=dt), t[:, None]], 1),
                       torch.tensor([[0.0, 0, 0, 1]], dtype=dt)])[None]
        return warp_to_reference(feat, ref, PinholeCamera(K_src, E, 8 * one, 9 * one), d)[0]

    t0 = E_src[0, :3, 3].clone().requires_grad_()
    assert torch.autograd.gradcheck(f, (feats, depths, t0), eps=1e-6, atol=1e-7, rtol=1e-5)


# ---------------------------------------------------------------- epipolar
@pytest.mark.parametrize("seed,skew", [(0, 0.0), (2, 1.5)])
def test_fundamental_matrix_closed_form(make_rig, seed, skew):
    ref, src = _pair(make_rig, seed, skew=skew)
    F = fundamental_matrix(ref.to_kornia(), src)
    R, t = relative_camera_motion(ref.rotation, ref.translation[..., None],
                                  src.rotation, src.translation[..., None])
    t = t[..., 0]
    tx = torch.zeros(2, 3, 3, dtype=DT)
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx = tx - tx.transpose(1, 2)
    F_closed = torch.linalg.inv(src.intrinsics).transpose(1, 2) @ tx @ R @ torch.linalg.inv(
        ref.intrinsics)

    def unit(M):
        M = M / M.flatten(1).norm(dim=1)[:, None, None]
        return M * torch.sign(M[:, 2:, 2:])

    torch.testing.assert_close(unit(F), unit(F_closed), rtol=0, atol=1e-10)


def test_epipolar_lines_rectified_are_rows(make_rectified):
    ref, src = make_rectified(100.0, 20.0, 10, 14, batch=1)
    p = torch.tensor([[[3.0, 2.0], [7.5, 6.25]]], dtype=DT)
    lines = epipolar_lines(p, ref, src.to_kornia())
    lines = lines * torch.sign(lines[..., 1:2])
    expected = torch.tensor([[[0.0, 1.0, -2.0], [0.0, 1.0, -6.25]]], dtype=DT)
    torch.testing.assert_close(lines, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 4])
def test_epipolar_geometry_matches_kornia(make_rig, seed):
    ref, src = _pair(make_rig, seed)
    kref, ksrc = ref.to_kornia(), src.to_kornia()
    g = torch.Generator().manual_seed(seed)
    depth = 450 + 300 * torch.rand(2, ref.height, ref.width, generator=g, dtype=DT)
    geo = epipolar_geometry(depth, kref, ksrc)
    assert geo.valid.all()
    grid = ref.pixel_grid().reshape(1, -1, 2).expand(2, -1, -1)
    proj = ksrc.project(kref.unproject(grid, depth.reshape(2, -1, 1)))
    torch.testing.assert_close(geo.pixels.reshape(2, -1, 2), proj, rtol=0, atol=1e-10)
    lines = compute_correspond_epilines(grid, fundamental_matrix(ref, src))
    e = geo.direction.reshape(2, -1, 2)
    # On the line, perpendicular to its normal, and towards the projection of a larger depth.
    torch.testing.assert_close((lines[..., :2] * proj).sum(-1) + lines[..., 2],
                               torch.zeros(2, grid.shape[1], dtype=DT), rtol=0, atol=1e-8)
    torch.testing.assert_close((lines[..., :2] * e).sum(-1),
                               torch.zeros(2, grid.shape[1], dtype=DT), rtol=0, atol=1e-10)
    far = ksrc.project(kref.unproject(grid, 1.01 * depth.reshape(2, -1, 1)))
    assert bool((((far - proj) * e).sum(-1) > 0).all())


@pytest.mark.parametrize("seed", [0, 2])
@pytest.mark.parametrize("radius", [2.0, 0.5])
def test_residual_range_matches_kornia_triangulation(make_rig, seed, radius):
    """±r px along kornia's epiline, DLT-triangulated with the reference pixel (kornia)."""
    ref, src = _pair(make_rig, seed)
    kref, ksrc = ref.to_kornia(), src.to_kornia()
    g = torch.Generator().manual_seed(seed)
    depth = 450 + 300 * torch.rand(2, ref.height, ref.width, generator=g, dtype=DT)
    rng = residual_search_range(depth, kref, [ksrc], pixel_radius=radius)
    geo = epipolar_geometry(depth, ref, src)
    assert rng.valid.all()
    grid = ref.pixel_grid().reshape(1, -1, 2).expand(2, -1, -1)
    proj = ksrc.project(kref.unproject(grid, depth.reshape(2, -1, 1)))
    lines = compute_correspond_epilines(grid, fundamental_matrix(ref, src))
    tangent = torch.stack([lines[..., 1], -lines[..., 0]], -1)
    tangent = tangent * torch.sign((tangent * geo.direction.reshape(2, -1, 2)).sum(-1, True))
    P_ref, P_src = _projection(ref), _projection(src)
    for shift, ours in ((-radius, rng.lower), (radius, rng.upper)):
        X = triangulate_points(P_ref, P_src, grid, proj + shift * tangent)
        d = depth_from_point(ref.rotation, ref.translation[..., None], X)
        torch.testing.assert_close(ours.reshape(2, -1), d, rtol=1e-8, atol=0)
        d_geo, ok = depth_at_source_pixel(geo, shift)
        assert ok.all()
        torch.testing.assert_close(d_geo.reshape(2, -1), d, rtol=1e-8, atol=0)


def test_residual_range_rectified_closed_form(make_rectified):
    f, base, r = 100.0, 20.0, 2.0
    ref, src = make_rectified(f, base, 8, 10, batch=1)
    depth = torch.full((1, 8, 10), 500.0, dtype=DT)
    rng = residual_search_range(depth, ref.to_kornia(), src.to_kornia(), pixel_radius=r)
    disparity = f * base / 500.0
    torch.testing.assert_close(rng.lower, torch.full_like(depth, f * base / (disparity + r)),
                               rtol=1e-12, atol=0)
    torch.testing.assert_close(rng.upper, torch.full_like(depth, f * base / (disparity - r)),
                               rtol=1e-12, atol=0)


def test_gradcheck_residual_range_with_kornia_cameras(make_rig):
    cams, _ = make_rig(9, views=3, batch=1, height=3, width=4)
    kref = cams.view(0).to_kornia()
    K_src = cams.view(1).to_kornia().intrinsics.clone().requires_grad_()
    E_src = cams.view(1).extrinsics
    k2 = cams.view(2).to_kornia()
    g = torch.Generator().manual_seed(9)
    depth = (500 + 200 * torch.rand(1, 3, 4, generator=g, dtype=DT)).requires_grad_()

    def f(d, K):
        src = PinholeCamera(K, E_src, kref.height, kref.width)
        rng = residual_search_range(d, kref, [src, k2], pixel_radius=2.0)
        return rng.lower, rng.upper

    assert residual_search_range(depth, kref, [k2]).valid.all()
    # Depths ~500: eps = 1e-5 keeps the finite differences' rounding (~1e-13 / eps) small.
    assert torch.autograd.gradcheck(f, (depth, K_src), eps=1e-5, atol=1e-6, rtol=1e-5)


# ---------------------------------------------------------------- sampling
def test_pixel_interval_matches_kornia_subpixel_step(make_rectified):
    """Rectified stereo: half a pixel in inverse depth is kornia's 0.5 / (f b) everywhere."""
    f, base = 120.0, 15.0
    ref, src = make_rectified(f, base, 9, 11, batch=1)
    kref, ksrc = ref.to_kornia(), src.to_kornia()
    warper = DepthWarper(ksrc, 9, 11)
    warper.compute_projection_matrix(kref)
    step = warper.compute_subpixel_step()
    depth = torch.full((1, 9, 11), 300.0, dtype=DT)
    rng = residual_search_range(depth, kref, ksrc, pixel_radius=0.5)
    inv_step = (1 / rng.lower - 1 / rng.upper) / 2
    torch.testing.assert_close(inv_step, torch.full_like(depth, float(step)), rtol=1e-12, atol=0)
    torch.testing.assert_close(depth_interval_for_pixel_shift(depth, kref, ksrc),
                               depth_interval_for_pixel_shift(depth, ref, src), rtol=0, atol=0)


def test_num_depth_planes_accepts_kornia_cameras(make_rig):
    cams, _ = make_rig(6, views=3, batch=2)
    ref, srcs = cams.view(0), cams[:, 1:]
    dmin = torch.full((2,), 450.0, dtype=DT)
    dmax = torch.full((2,), 900.0, dtype=DT)
    ours = num_depth_planes(ref, srcs, dmin, dmax)
    theirs = num_depth_planes(ref.to_kornia(), [cams.view(1).to_kornia(), cams.view(2)],
                              dmin, dmax)
    assert torch.equal(ours, theirs)


# ---------------------------------------------------------------- COLMAP rotations
def _old_qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_colmap_rotations_are_kornia_and_match_the_closed_form():
    from cvptools.data.colmap import qvec_to_rotmat, rotmat_to_qvec

    rng = np.random.default_rng(0)
    qs = rng.normal(size=(200, 4))
    qs[:5] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0.1, -1, 0.2, 0.0]]
    for q in qs:
        R = qvec_to_rotmat(q)
        np.testing.assert_allclose(R, _old_qvec_to_rotmat(q), rtol=0, atol=1e-14)
        q2 = rotmat_to_qvec(R)
        assert q2[0] >= 0 and abs(np.linalg.norm(q2) - 1) < 1e-14
        qn = q / np.linalg.norm(q)
        np.testing.assert_allclose(q2, qn * np.sign(qn[0]) if qn[0] else q2, atol=1e-12)
        np.testing.assert_allclose(_old_qvec_to_rotmat(q2), R, rtol=0, atol=1e-13)


# ---------------------------------------------------------------- plots
def test_epipolar_search_plot_with_kornia_cameras(make_rig):
    from cvptools.viz import epipolar_search

    cams, _ = make_rig(8, views=2, batch=1)
    ref, src = cams.view(0), cams.view(1)
    pixels = np.array([[20.0, 30.0], [5.5, 7.25]])
    ours = epipolar_search(pixels, 660.0, ref, src, num_hypotheses=4)
    theirs = epipolar_search(pixels, 660.0, ref.to_kornia(), src.to_kornia(), num_hypotheses=4)
    for a, b in zip(ours, theirs):
        np.testing.assert_array_equal(a, b)
    # The projection lies on kornia's epipolar line, whose direction is the search direction.
    a, b, c = ours.line.T
    np.testing.assert_allclose(a * ours.projection[:, 0] + b * ours.projection[:, 1] + c, 0,
                               atol=1e-8)
    np.testing.assert_allclose(a * ours.direction[:, 0] + b * ours.direction[:, 1], 0,
                               atol=1e-10)
