"""Tests for cvptools.geometry.epipolar: epipolar directions and the residual search range.

The closed-form ray intersection of the package is checked against a brute-force bisection
along the reference ray that only uses explicit pinhole projections (conftest
``bisect_bounds``).
"""

from __future__ import annotations

import math

import pytest
import torch

from cvptools.geometry.camera import Camera
from cvptools.geometry.epipolar import (
    depth_at_source_pixel,
    epipolar_geometry,
    residual_search_range,
)

DTYPES = [torch.float32, torch.float64]


def _random_depth(seed, shape, lo=550.0, hi=850.0):
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)


# ---------------------------------------------------------------- brute force
@pytest.mark.parametrize("seed,radius", [(0, 2.0), (1, 2.0), (2, 0.5), (3, 15.0)])
def test_search_range_matches_bisection(make_rig, bisect_bounds, seed, radius):
    cams, _ = make_rig(seed, views=2, batch=2, height=12, width=16)
    ref, src = cams.view(0), cams.view(1)
    depth = _random_depth(seed, (2, 12, 16))
    lo_bf, hi_bf = bisect_bounds(ref, src, depth, radius)
    rng = residual_search_range(depth, ref, src, pixel_radius=radius)
    ok_bf = torch.isfinite(lo_bf) & torch.isfinite(hi_bf)
    assert ok_bf.float().mean() > 0.5
    assert torch.equal(rng.valid, ok_bf)
    torch.testing.assert_close(rng.lower[ok_bf], lo_bf[ok_bf], rtol=1e-4, atol=0)
    torch.testing.assert_close(rng.upper[ok_bf], hi_bf[ok_bf], rtol=1e-4, atol=0)
    assert (rng.lower < depth)[ok_bf].all() and (rng.upper > depth)[ok_bf].all()
    assert torch.equal(rng.lower[~ok_bf], depth[~ok_bf])


def test_search_range_forward_motion_vs_bisection(bisect_bounds):
    """Source 300 units ahead of the reference on its axis: epipole and vanishing point both
    near the image centre, reference centre behind the source camera. Near the centre the far
    shift passes both, onto the mirrored image of points behind the source camera (a depth > 0
    that must not count as a bound)."""
    dt = torch.float64
    K = torch.tensor([[[60.0, 0, 7.5], [0, 60.0, 5.5], [0, 0, 1]]], dtype=dt)
    E_src = torch.eye(4, dtype=dt)[None].clone()
    E_src[0, :3, 3] = torch.tensor([0.5, -0.3, -300.0], dtype=dt)
    ref, src = Camera(K, torch.eye(4, dtype=dt)[None], 12, 16), Camera(K, E_src, 12, 16)
    depth = _random_depth(12, (1, 12, 16), lo=500.0, hi=900.0)
    lo_bf, hi_bf = bisect_bounds(ref, src, depth, 3.0)
    rng = residual_search_range(depth, ref, src, pixel_radius=3.0)
    assert torch.isfinite(lo_bf).all()  # the near side always has a bound here
    ok = torch.isfinite(hi_bf)
    assert ok.any() and (~ok).any()
    assert torch.equal(rng.valid, ok)
    torch.testing.assert_close(rng.lower[ok], lo_bf[ok], rtol=1e-4, atol=0)
    torch.testing.assert_close(rng.upper[ok], hi_bf[ok], rtol=1e-4, atol=0)


@pytest.mark.parametrize("reduction", ["mean", "min", "max"])
def test_search_range_reduction_over_views(make_rig, bisect_bounds, reduction):
    """Three source views, one of them close to the reference (some unbounded pixels)."""
    cams, _ = make_rig(4, views=4, batch=2, height=10, width=12, spread_deg=25)
    ref = cams.view(0)
    depth = _random_depth(4, (2, 10, 12))
    radius = 12.0
    per_view = [
        bisect_bounds(ref, cams.view(i), depth, radius)
        for i in (1, 2, 3)
    ]
    lo = torch.stack([p[0] for p in per_view])
    hi = torch.stack([p[1] for p in per_view])
    ok = torch.isfinite(lo) & torch.isfinite(hi)
    # Expected by the documented rule, pixel by pixel.
    exp_lo, exp_hi = depth.clone(), depth.clone()
    for b, y, x in torch.cartesian_prod(torch.arange(2), torch.arange(10), torch.arange(12)):
        views = [i for i in range(3) if ok[i, b, y, x]]
        if not views:
            continue
        if reduction == "mean":
            exp_lo[b, y, x] = sum(lo[i, b, y, x] for i in views) / len(views)
            exp_hi[b, y, x] = sum(hi[i, b, y, x] for i in views) / len(views)
        else:
            spans = {i: float(hi[i, b, y, x] - lo[i, b, y, x]) for i in views}
            pick = (min if reduction == "min" else max)(spans, key=spans.get)
            exp_lo[b, y, x], exp_hi[b, y, x] = lo[pick, b, y, x], hi[pick, b, y, x]
    for srcs in (Camera.stack([cams.view(i) for i in (1, 2, 3)], dim=1),
                 [cams.view(i) for i in (1, 2, 3)]):
        rng = residual_search_range(depth, ref, srcs, pixel_radius=radius, reduction=reduction)
        assert torch.equal(rng.valid, ok.any(0))
        torch.testing.assert_close(rng.lower, exp_lo, rtol=1e-4, atol=0)
        torch.testing.assert_close(rng.upper, exp_hi, rtol=1e-4, atol=0)
        torch.testing.assert_close(rng.span, exp_hi - exp_lo, rtol=1e-3, atol=1e-6)


def test_reduction_cases_are_exercised(make_rig, bisect_bounds):
    """The set-up above has pixels that only some views bound (else the test proves less)."""
    cams, _ = make_rig(4, views=4, batch=2, height=10, width=12, spread_deg=25)
    depth = _random_depth(4, (2, 10, 12))
    oks = []
    for i in (1, 2, 3):
        lo, hi = bisect_bounds(cams.view(0), cams.view(i), depth, 12.0)
        oks.append(torch.isfinite(lo) & torch.isfinite(hi))
    count = torch.stack(oks).sum(0)
    assert (count == 3).any() and ((count > 0) & (count < 3)).any()


# ---------------------------------------------------------------- rectified stereo
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("radius", [2.0, 0.5])
def test_rectified_bounds(make_rectified, dtype, radius):
    f, b = 100.0, 10.0
    ref, src = make_rectified(f, b, 12, 16, dtype=dtype, batch=2)
    disparity = _random_depth(5, (2, 12, 16), lo=0.2, hi=5.0)
    # Keep disparities 25% away from the radius: the far bound fb / (fb / d - r) is
    # ill-conditioned there (float32 cancellation), not what this test is about.
    disparity = torch.where((disparity - radius).abs() < 0.25 * radius,
                            disparity + 0.5 * radius, disparity)
    depth = (f * b / disparity).to(dtype)
    rng = residual_search_range(depth, ref, src, pixel_radius=radius)
    d = depth.double()
    fb = f * b
    bounded = fb / d > radius
    assert bounded.any() and (~bounded).any()
    assert torch.equal(rng.valid, bounded)
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(rng.lower.double(), torch.where(bounded, fb / (fb / d + radius), d),
                               rtol=tol, atol=0)
    torch.testing.assert_close(rng.upper.double(), torch.where(bounded, fb / (fb / d - radius), d),
                               rtol=tol, atol=0)


# ---------------------------------------------------------------- epipolar_geometry
@pytest.mark.parametrize("dtype", DTYPES)
def test_epipolar_direction_is_the_unit_tangent(make_rig, ray_projector, dtype):
    cams, _ = make_rig(6, views=3, batch=2, height=12, width=16, dtype=dtype, skew=1.0)
    ref = cams.view(0)
    depth = _random_depth(6, (2, 12, 16))
    for i in (1, 2):
        src = cams.view(i)
        geo = epipolar_geometry(depth.to(dtype), ref, src)
        assert geo.valid.all()
        ray = ray_projector(ref.to(torch.float64), src.to(torch.float64))
        delta = 1e-4 * depth
        q, _ = ray(torch.stack([depth, depth + delta]))
        tol = 1e-9 if dtype == torch.float64 else 2e-3
        torch.testing.assert_close(geo.pixels.double(), q[0], rtol=0, atol=tol * 10)
        e = geo.direction.double()
        torch.testing.assert_close(e.norm(dim=-1), torch.ones_like(depth), rtol=0, atol=tol)
        fd = q[1] - q[0]
        fd = fd / fd.norm(dim=-1, keepdim=True)
        cos = (fd * e).sum(-1)  # positive: points towards increasing depth
        assert (cos > 1 - (1e-7 if dtype == torch.float64 else 1e-4)).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_depth_at_source_pixel_lands_at_the_shift(make_rig, ray_projector, dtype):
    cams, _ = make_rig(7, views=2, batch=2, height=12, width=16, dtype=dtype)
    ref, src = cams.view(0), cams.view(1)
    depth = _random_depth(7, (2, 12, 16))
    geo = epipolar_geometry(depth.to(dtype), ref, src)
    d0, ok0 = depth_at_source_pixel(geo, 0.0)
    assert ok0.all()
    torch.testing.assert_close(d0.double(), depth, rtol=1e-5 if dtype == torch.float32 else 1e-12,
                               atol=0)
    shift = (torch.rand(2, 12, 16, generator=torch.Generator().manual_seed(7),
                        dtype=torch.float64) * 6 - 3).to(dtype)
    d, ok = depth_at_source_pixel(geo, shift)
    assert ok.all()
    ray = ray_projector(ref.to(torch.float64), src.to(torch.float64))
    q, _ = ray(torch.stack([depth, d.double()]))
    moved = ((q[1] - q[0]) * geo.direction.double()).sum(-1)
    torch.testing.assert_close(moved, shift.double(), rtol=0,
                               atol=1e-7 if dtype == torch.float64 else 5e-3)
    assert ((d.double() > depth) == (shift > 0)).all()


def test_invalid_depth_pixels_keep_their_depth(make_rig):
    cams, _ = make_rig(8, views=2, batch=1, height=6, width=8)
    depth = torch.full((1, 6, 8), 700.0, dtype=torch.float64)
    depth[0, 0, 0] = 0.0
    depth[0, 1, 1] = -5.0
    depth[0, 2, 2] = math.nan
    depth[0, 3, 3] = math.inf
    geo = epipolar_geometry(depth, cams.view(0), cams.view(1))
    bad = ~torch.isfinite(depth) | (depth <= 0)
    assert torch.equal(geo.valid, ~bad)
    rng = residual_search_range(depth, cams.view(0), cams.view(1))
    assert torch.equal(rng.valid, ~bad)
    assert rng.lower[0, 0, 0] == 0 and rng.upper[0, 0, 0] == 0
    assert rng.lower[0, 1, 1] == -5 and rng.span[0, 1, 1] == 0
    assert (rng.span[~bad] > 0).all()


def test_no_baseline_gives_no_range(make_rig):
    cams, _ = make_rig(9, views=1, batch=1, height=6, width=8)
    depth = torch.full((1, 6, 8), 700.0, dtype=torch.float64)
    rng = residual_search_range(depth, cams.view(0), cams.view(0))
    assert not rng.valid.any()
    assert torch.equal(rng.lower, depth) and torch.equal(rng.upper, depth)


def test_search_range_is_differentiable_wrt_depth(make_rectified):
    ref, src = make_rectified(100.0, 10.0, 4, 5)
    depth = torch.full((1, 4, 5), 300.0, dtype=torch.float64, requires_grad=True)
    rng = residual_search_range(depth, ref, src, pixel_radius=2.0)
    rng.span.sum().backward()
    # span = fb/(fb/d - r) - fb/(fb/d + r); d span / d d at d = 300, fb = 1000, r = 2.
    fb, d, r = 1000.0, 300.0, 2.0
    deriv = fb**2 / d**2 * (1 / (fb / d - r) ** 2 - 1 / (fb / d + r) ** 2)
    torch.testing.assert_close(depth.grad, torch.full_like(depth, deriv))


# ---------------------------------------------------------------- bad input
@pytest.fixture
def pair(make_rig):
    cams, _ = make_rig(10, views=3, batch=2, height=6, width=8)
    return cams.view(0), cams


@pytest.mark.parametrize("radius", [0.0, -1.0, math.nan, math.inf])
def test_bad_pixel_radius(pair, radius):
    ref, cams = pair
    with pytest.raises(ValueError, match="pixel_radius"):
        residual_search_range(torch.full((2, 6, 8), 700.0, dtype=torch.float64), ref,
                              cams.view(1), pixel_radius=radius)


def test_bad_reduction(pair):
    ref, cams = pair
    with pytest.raises(ValueError, match="reduction"):
        residual_search_range(torch.full((2, 6, 8), 700.0, dtype=torch.float64), ref,
                              cams.view(1), reduction="median")


@pytest.mark.parametrize("shape", [(2, 6, 7), (2, 1, 6, 8), (6, 8), (3, 6, 8)])
def test_bad_depth_shape(pair, shape):
    ref, cams = pair
    with pytest.raises(ValueError, match="depth"):
        residual_search_range(torch.full(shape, 700.0, dtype=torch.float64), ref, cams.view(1))
    with pytest.raises(ValueError, match="depth"):
        epipolar_geometry(torch.full(shape, 700.0, dtype=torch.float64), ref, cams.view(1))


def test_depth_on_other_device(pair):
    ref, cams = pair
    with pytest.raises(ValueError, match="depth"):
        residual_search_range(torch.empty(2, 6, 8, device="meta"), ref, cams.view(1))


def test_depth_not_float(pair):
    ref, cams = pair
    with pytest.raises(ValueError, match="depth"):
        residual_search_range(torch.ones(2, 6, 8, dtype=torch.int64), ref, cams.view(1))


def test_ref_must_be_batched_camera(pair):
    ref, cams = pair
    depth = torch.full((2, 6, 8), 700.0, dtype=torch.float64)
    with pytest.raises(ValueError, match="ref"):
        residual_search_range(depth, cams, cams.view(1))
    with pytest.raises(ValueError, match="ref"):
        residual_search_range(depth, ref[0], cams.view(1))
    with pytest.raises(ValueError, match="ref"):
        epipolar_geometry(depth, ref.intrinsics, cams.view(1))


def test_bad_srcs(pair, make_rig):
    ref, cams = pair
    depth = torch.full((2, 6, 8), 700.0, dtype=torch.float64)
    with pytest.raises(ValueError, match="srcs"):
        residual_search_range(depth, ref, [])
    other, _ = make_rig(11, views=2, batch=3, height=6, width=8)
    with pytest.raises(ValueError, match="src"):
        residual_search_range(depth, ref, other.view(1))
    with pytest.raises(ValueError, match="srcs"):
        residual_search_range(depth, ref, Camera.stack([cams, cams], dim=0))


# ---------------------------------------------------------------- kornia cameras
@pytest.mark.parametrize("reduction", ["mean", "min", "max"])
def test_kornia_cameras_give_identical_ranges(make_rig, reduction):
    cams, _ = make_rig(21, views=3, batch=2, height=12, width=16)
    ref, srcs = cams.view(0), cams[:, 1:]
    depth = _random_depth(21, (2, 12, 16)).to(torch.float64)
    ours = residual_search_range(depth, ref, srcs, reduction=reduction)
    theirs = residual_search_range(
        depth, ref.to_kornia(), [cams.view(1).to_kornia(), cams.view(2).to_kornia()],
        reduction=reduction,
    )
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)
    geo = epipolar_geometry(depth, ref.to_kornia(), cams.view(1).to_kornia())
    for a, b in zip(geo, epipolar_geometry(depth, ref, cams.view(1))):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="^ref must be"):
        epipolar_geometry(depth, ref.intrinsics, cams.view(1))


def test_residual_search_range_needs_a_source_view():
    K = torch.eye(3).expand(1, 1, 3, 3)
    E = torch.eye(4).expand(1, 1, 4, 4)
    cams = Camera(K, E, 4, 6)
    with pytest.raises(ValueError, match="at least one source"):
        residual_search_range(torch.ones(1, 4, 6), cams.view(0), cams[:, :0])
