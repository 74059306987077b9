"""Tests for cvptools.geometry.sampling: the 0.5 px depth-sampling principle and pyramid plans."""

from __future__ import annotations

import math

import pytest
import torch

from cvptools.geometry.camera import Camera
from cvptools.geometry.sampling import (
    depth_interval_for_pixel_shift,
    epipolar_segment_length,
    num_depth_planes,
    plan_pyramid,
    pyramid_sizes,
)

DTYPES = [torch.float32, torch.float64]


def _stereo(focal, baselines, height, width, dtype=torch.float64, batch=2):
    """A reference at the origin and one source per ``(bx, by)`` baseline (rectified pairs).

    A horizontal baseline ``bx`` moves a pixel by ``f bx / d`` along x, a vertical one along y.
    """
    K = torch.tensor(
        [[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]],
        dtype=dtype,
    ).expand(batch, 3, 3)
    ref = Camera(K, torch.eye(4, dtype=dtype).expand(batch, 4, 4), height, width)
    srcs = []
    for bx, by in baselines:
        E = torch.eye(4, dtype=dtype).repeat(batch, 1, 1)
        E[:, 0, 3], E[:, 1, 3] = -bx, -by
        srcs.append(Camera(K, E, height, width))
    return ref, srcs


# ---------------------------------------------------------------- depth interval
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("pixels", [0.5, 1.0])
def test_depth_interval_rectified(make_rectified, dtype, pixels):
    f, b = 150.0, 8.0
    fb = f * b
    ref, src = make_rectified(f, b, 12, 16, dtype=dtype, batch=2)
    g = torch.Generator().manual_seed(0)
    disparity = 0.2 + 4 * torch.rand(2, 12, 16, generator=g, dtype=torch.float64)
    disparity = torch.where((disparity - pixels).abs() < 0.25 * pixels,
                            disparity + 0.5 * pixels, disparity)
    depth = fb / disparity
    out = depth_interval_for_pixel_shift(depth.to(dtype), ref, src, pixels=pixels)
    assert out.shape == (2, 12, 16) and out.dtype == dtype
    defined = disparity > pixels
    assert defined.any() and (~defined).any()
    expected = (fb / (fb / depth - pixels) - fb / (fb / depth + pixels)) / 2
    assert torch.isnan(out[~defined]).all()
    torch.testing.assert_close(out[defined].double(), expected[defined],
                               rtol=1e-10 if dtype == torch.float64 else 1e-4, atol=0)
    # Small-shift limit: p d^2 / (f b).
    small = defined & (disparity > 20 * pixels)
    if small.any():
        torch.testing.assert_close(out[small].double(), pixels * depth[small] ** 2 / fb,
                                   rtol=1e-2, atol=0)


def test_depth_interval_random_rig_vs_bisection(make_rig, bisect_bounds):
    cams, _ = make_rig(1, views=2, batch=2, height=10, width=12)
    ref, src = cams.view(0), cams.view(1)
    g = torch.Generator().manual_seed(1)
    depth = 550 + 300 * torch.rand(2, 10, 12, generator=g, dtype=torch.float64)
    lo, hi = bisect_bounds(ref, src, depth, 0.5)
    out = depth_interval_for_pixel_shift(depth, ref, src)  # default 0.5 px
    torch.testing.assert_close(out, (hi - lo) / 2, rtol=1e-4, atol=0)


# ---------------------------------------------------------------- segment length / planes
@pytest.mark.parametrize("dtype", DTYPES)
def test_epipolar_segment_length_rectified(dtype):
    f = 200.0
    ref, (src,) = _stereo(f, [(12.0, 0.0)], 48, 64, dtype=dtype)
    dmin = torch.tensor([425.0, 300.0], dtype=dtype)
    dmax = torch.tensor([905.0, 1000.0], dtype=dtype)
    length = epipolar_segment_length(ref, src, dmin, dmax)
    expected = f * 12.0 * (1 / dmin.double() - 1 / dmax.double())
    torch.testing.assert_close(length.double(), expected,
                               rtol=1e-10 if dtype == torch.float64 else 1e-5, atol=0)


def test_epipolar_segment_length_only_counts_inside_pixels(make_rig, ray_projector):
    """Verging views: lengths differ per pixel; the mean is over inside pixels on the grid."""
    cams, _ = make_rig(2, views=2, batch=2, height=48, width=64, spread_deg=30)
    ref, src = cams.view(0), cams.view(1)
    dmin = torch.tensor([450.0, 500.0], dtype=torch.float64)
    dmax = torch.tensor([1200.0, 1000.0], dtype=torch.float64)
    for stride in (1, 4):
        d = torch.stack([dmin, (dmin + dmax) / 2, dmax])[:, :, None, None].expand(3, 2, 48, 64)
        q, z = ray_projector(ref, src)(d)
        q, z = q[:, :, ::stride, ::stride], z[:, :, ::stride, ::stride]
        seg = (q[2] - q[0]).norm(dim=-1)
        mid = q[1]
        inside = ((mid[..., 0] >= 0) & (mid[..., 0] <= 63) & (mid[..., 1] >= 0)
                  & (mid[..., 1] <= 47) & (z > 0).all(0))
        assert inside.any() and (~inside).any()
        expected = torch.stack([seg[b][inside[b]].mean() for b in range(2)])
        torch.testing.assert_close(epipolar_segment_length(ref, src, dmin, dmax, stride=stride),
                                   expected, rtol=1e-9, atol=0)


def test_epipolar_segment_length_falls_back_to_all_pixels():
    """No mid-depth projection inside the source image: every pixel counts."""
    f, b = 100.0, 60.0  # disparity at the mid depth ~ 9-13 px > the 8 px image width
    ref, (src,) = _stereo(f, [(b, 0.0)], 6, 8, batch=1)
    dmin, dmax = torch.tensor([400.0], dtype=torch.float64), torch.tensor([600.0],
                                                                          dtype=torch.float64)
    length = epipolar_segment_length(ref, src, dmin, dmax, stride=1)
    torch.testing.assert_close(length, f * b * (1 / dmin - 1 / dmax))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("pixel_interval", [0.5, 1.0, 0.3])
def test_num_depth_planes_rectified(dtype, pixel_interval):
    f = 200.0
    baselines = [(12.0, 0.0), (7.0, 0.0), (0.0, 9.5)]
    ref, srcs = _stereo(f, baselines, 48, 64, dtype=dtype)
    dmin = torch.tensor([400.0, 290.0], dtype=dtype)
    dmax = torch.tensor([900.0, 950.0], dtype=dtype)
    per_view = torch.stack(
        [f * math.hypot(bx, by) * (1 / dmin.double() - 1 / dmax.double()) for bx, by in baselines]
    )  # (3, B) segment lengths in px
    combined = {"mean": per_view.mean(0), "min": per_view.amin(0), "max": per_view.amax(0)}
    for reduction, length in combined.items():
        ratio = length / pixel_interval
        frac = ratio - ratio.floor()
        assert ((frac > 0.05) & (frac < 0.95)).all()  # not at a rounding edge
        expected = torch.ceil(ratio).long()
        for views in (srcs, Camera.stack(srcs, dim=1)):
            got = num_depth_planes(ref, views, dmin, dmax, pixel_interval=pixel_interval,
                                   reduction=reduction)
            assert got.dtype == torch.int64
            assert torch.equal(got, expected), (reduction, got, expected)
    one = num_depth_planes(ref, srcs[0], dmin, dmax, pixel_interval=pixel_interval)
    assert torch.equal(one, torch.ceil(per_view[0] / pixel_interval).long())


def test_num_depth_planes_half_pixel_spacing_is_real():
    """Planes from num_depth_planes, equally spaced in depth, move the projection <= ~0.5 px
    on average (checked by projecting the planes)."""
    f, b = 200.0, 12.0
    ref, (src,) = _stereo(f, [(b, 0.0)], 48, 64, batch=1)
    dmin, dmax = torch.tensor([425.0], dtype=torch.float64), torch.tensor([905.0],
                                                                          dtype=torch.float64)
    n = int(num_depth_planes(ref, src, dmin, dmax))
    planes = torch.linspace(425.0, 905.0, n + 1, dtype=torch.float64)
    disparity = f * b / planes
    assert disparity.diff().abs().mean() <= 0.5


def test_num_depth_planes_at_least_one():
    ref, (src,) = _stereo(100.0, [(1e-3, 0.0)], 6, 8, batch=1)
    got = num_depth_planes(ref, src, torch.tensor([500.0], dtype=torch.float64),
                           torch.tensor([501.0], dtype=torch.float64))
    assert got.tolist() == [1]


# ---------------------------------------------------------------- pyramid
@pytest.mark.parametrize(
    "width,height,levels",
    [(160, 128, 2), (640, 480, 4), (800, 576, 4), (1600, 1184, 5), (1600, 1200, 5),
     (80, 64, 1), (320, 256, 3)],
)
def test_plan_pyramid_paper_sizes(width, height, levels):
    assert plan_pyramid(height, width) == levels
    sizes = pyramid_sizes(height, width, levels)
    assert len(sizes) == levels and sizes[0] == (height, width)
    h, w = sizes[-1]
    assert 0.5 < w / 80 < 1.5 and 0.5 < h / 64 < 1.5


def test_pyramid_sizes_values():
    assert pyramid_sizes(128, 160, 2) == [(128, 160), (64, 80)]
    assert pyramid_sizes(480, 640, 4) == [(480, 640), (240, 320), (120, 160), (60, 80)]
    assert pyramid_sizes(1184, 1600, 5)[-1] == (74, 100)
    assert pyramid_sizes(7, 9, 1) == [(7, 9)]


@pytest.mark.parametrize("height,width,levels", [(1200, 1600, 6), (75, 100, 3), (128, 161, 2)])
def test_pyramid_sizes_not_divisible(height, width, levels):
    with pytest.raises(ValueError, match="divisible"):
        pyramid_sizes(height, width, levels)


def test_pyramid_sizes_bad_levels():
    with pytest.raises(ValueError, match="levels"):
        pyramid_sizes(128, 160, 0)


@pytest.mark.parametrize("height,width,name", [(0, 160, "height"), (128, -1, "width"),
                                               (128.0, 160, "height"), (128, "160", "width")])
def test_plan_pyramid_bad_size(height, width, name):
    with pytest.raises(ValueError, match=name):
        plan_pyramid(height, width)


def test_plan_pyramid_bad_coarsest():
    with pytest.raises(ValueError, match="coarsest"):
        plan_pyramid(480, 640, coarsest=(0, 64))


# ---------------------------------------------------------------- bad input
@pytest.fixture
def stereo():
    ref, srcs = _stereo(200.0, [(12.0, 0.0), (0.0, 8.0)], 6, 8, dtype=torch.float64)
    return ref, srcs


def _range(dmin=(425.0, 425.0), dmax=(905.0, 905.0)):
    return (torch.tensor(dmin, dtype=torch.float64), torch.tensor(dmax, dtype=torch.float64))


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_num_depth_planes_bad_depth_min(stereo, bad):
    dmin, dmax = _range(dmin=(425.0, bad))
    with pytest.raises(ValueError, match="depth_min"):
        num_depth_planes(stereo[0], stereo[1], dmin, dmax)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_num_depth_planes_bad_depth_max(stereo, bad):
    dmin, dmax = _range(dmax=(bad, 905.0))
    with pytest.raises(ValueError, match="depth_max"):
        num_depth_planes(stereo[0], stereo[1], dmin, dmax)


def test_num_depth_planes_swapped_range(stereo):
    dmin, dmax = _range()
    with pytest.raises(ValueError, match="depth_max"):
        num_depth_planes(stereo[0], stereo[1], dmax, dmin)


@pytest.mark.parametrize("shape", [(3,), (2, 1), ()])
def test_num_depth_planes_range_shape(stereo, shape):
    dmin = torch.full(shape, 425.0, dtype=torch.float64)
    with pytest.raises(ValueError, match="depth_min"):
        num_depth_planes(stereo[0], stereo[1], dmin, _range()[1])


def test_num_depth_planes_range_device(stereo):
    dmin = torch.empty(2, dtype=torch.float64, device="meta")
    with pytest.raises(ValueError, match="depth_min"):
        num_depth_planes(stereo[0], stereo[1], dmin, _range()[1])


@pytest.mark.parametrize("bad", [0.0, -0.5, math.nan, math.inf])
def test_num_depth_planes_bad_pixel_interval(stereo, bad):
    with pytest.raises(ValueError, match="pixel_interval"):
        num_depth_planes(stereo[0], stereo[1], *_range(), pixel_interval=bad)


def test_num_depth_planes_bad_reduction(stereo):
    with pytest.raises(ValueError, match="reduction"):
        num_depth_planes(stereo[0], stereo[1], *_range(), reduction="median")


def test_num_depth_planes_ref_not_batched(stereo):
    with pytest.raises(ValueError, match="ref"):
        num_depth_planes(stereo[0][0], stereo[1], *_range())


def test_num_depth_planes_src_batch_mismatch(stereo):
    ref, _ = _stereo(200.0, [], 6, 8, batch=3)
    with pytest.raises(ValueError, match="src"):
        num_depth_planes(ref, stereo[1], torch.full((3,), 425.0, dtype=torch.float64),
                         torch.full((3,), 905.0, dtype=torch.float64))


def test_epipolar_segment_length_bad_input(stereo):
    ref, srcs = stereo
    dmin, dmax = _range()
    with pytest.raises(ValueError, match="depth_min"):
        epipolar_segment_length(ref, srcs[0], -dmin, dmax)
    with pytest.raises(ValueError, match="depth_max"):
        epipolar_segment_length(ref, srcs[0], dmin, dmax[:1])
    with pytest.raises(ValueError, match="stride"):
        epipolar_segment_length(ref, srcs[0], dmin, dmax, stride=0)


@pytest.mark.parametrize("bad", [0.0, -0.5, math.nan, math.inf])
def test_depth_interval_bad_pixels(stereo, bad):
    depth = torch.full((2, 6, 8), 600.0, dtype=torch.float64)
    with pytest.raises(ValueError, match="pixels"):
        depth_interval_for_pixel_shift(depth, stereo[0], stereo[1][0], pixels=bad)


def test_depth_interval_bad_depth(stereo):
    with pytest.raises(ValueError, match="depth"):
        depth_interval_for_pixel_shift(torch.full((2, 6, 7), 600.0, dtype=torch.float64),
                                       stereo[0], stereo[1][0])
