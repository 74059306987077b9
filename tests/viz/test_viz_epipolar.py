"""plot_epipolar_search draws the ±r px segment, projection and epipolar line where they are."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cvptools.geometry.camera import Camera
from cvptools.viz import clip_line, epipolar_search, plot_epipolar_search
from cvptools.viz.epipolar import plot_epipolar_search_pyramid


def _lines(ax, gid):
    return [ln for ln in ax.get_lines() if ln.get_gid() == gid]


def _truth(rig, pixel, depth, r, level=0, src=1):
    """Projection, ±r end points (finite-difference direction) and their depths."""
    X = rig.ray_point(0, pixel, depth, level)
    x0 = rig.project(src, X, level)[0]
    eps = 1e-4 * depth
    x1 = rig.project(src, rig.ray_point(0, pixel, depth + eps, level), level)[0]
    e = (x1 - x0) / np.linalg.norm(x1 - x0)

    def along(d):  # signed distance along e of the projection of depth d, minus the target
        pts = np.stack([rig.project(src, rig.ray_point(0, pixel, di, level), level)[0]
                        for di in np.atleast_1d(d)])
        return (pts - x0) @ e

    lo = _solve(lambda d: along(d) + r, depth * 0.3, depth)
    hi = _solve(lambda d: along(d) - r, depth, depth * 3.0)
    return x0, e, np.stack([x0 - r * e, x0 + r * e]), lo, hi


def _solve(f, a, b, iters=100):
    fa = f(a)[0]
    for _ in range(iters):
        m = 0.5 * (a + b)
        fm = f(m)[0]
        if np.sign(fm) == np.sign(fa):
            a, fa = m, fm
        else:
            b = m
    return 0.5 * (a + b)


@pytest.mark.parametrize("radius", [2.0, 0.5])
def test_segment_end_points_are_projection_plus_minus_r(rig, radius):
    ref_img = np.random.default_rng(0).random((48, 64, 3))
    src_img = np.random.default_rng(1).random((48, 64, 3))
    pixel, depth = (20.0, 30.0), 660.0
    fig = plot_epipolar_search(ref_img, src_img, pixel, depth, rig.camera(0), rig.camera(1),
                               pixel_radius=radius, num_hypotheses=8)
    ax_ref, ax_src = fig.axes[:2]
    x0, e, seg, lo, hi = _truth(rig, pixel, depth, radius)
    (segment,) = _lines(ax_src, "search_segment")
    np.testing.assert_allclose(segment.get_xydata(), seg, atol=1e-6)
    (proj,) = _lines(ax_src, "projection")
    np.testing.assert_allclose(proj.get_xydata()[0], x0, atol=1e-6)
    (marker,) = _lines(ax_ref, "reference_pixel")
    np.testing.assert_allclose(marker.get_xydata()[0], pixel)
    # The segment is ±r px long along the line.
    assert np.linalg.norm(seg[1] - seg[0]) == pytest.approx(2 * radius)
    # The depths that bound the range project onto the segment's ends.
    res = epipolar_search(pixel, depth, rig.camera(0), rig.camera(1), radius)
    assert res.lower[0] == pytest.approx(lo, rel=1e-7)
    assert res.upper[0] == pytest.approx(hi, rel=1e-7)
    assert f"[{lo:.1f}, {hi:.1f}]" in ax_src.get_title()
    # Hypotheses d + m span / 8 project where the pinhole model puts them.
    (hyp,) = _lines(ax_src, "hypotheses")
    depths = depth + np.arange(-4, 4) * (hi - lo) / 8
    want = rig.project(1, rig.ray_point(0, pixel, depths))
    np.testing.assert_allclose(hyp.get_xydata(), want, atol=1e-6)


def test_epipolar_line_passes_through_projection_and_epipole(rig):
    img = np.zeros((48, 64, 3))
    fig = plot_epipolar_search(img, img, (40, 12), 700.0, rig.camera(0), rig.camera(1))
    ax_src = fig.axes[1]
    (line,) = _lines(ax_src, "epipolar_line")
    ends = line.get_xydata()
    x0, *_ = _truth(rig, (40, 12), 700.0, 2.0)
    centre_ref = -rig.E[0, :3, :3].T @ rig.E[0, :3, 3]
    epipole = rig.project(1, centre_ref[None])[0]

    def cross(a, b, c):
        u, w = b - a, c - a
        return (u[0] * w[1] - u[1] * w[0]) / (np.linalg.norm(u) * np.linalg.norm(w))

    assert abs(cross(ends[0], ends[1], x0)) < 1e-9
    assert abs(cross(ends[0], ends[1], epipole)) < 1e-9
    # Clipped to the image rectangle [-0.5, W - 0.5] x [-0.5, H - 0.5].
    for p in ends:
        on_edge = np.isclose(p[0], [-0.5, 63.5]).any() or np.isclose(p[1], [-0.5, 47.5]).any()
        assert on_edge, p


def test_many_pixels_one_segment_each(rig):
    img = torch.rand(3, 48, 64)
    pixels = np.array([[10.0, 10.0], [32.0, 24.0], [50.0, 40.0]])
    depth_map = torch.full((48, 64), 640.0, dtype=torch.float64)
    depth_map[24, 32] = 700.0
    fig = plot_epipolar_search(img, img, pixels, depth_map, rig.camera(0), rig.camera(2))
    segs = _lines(fig.axes[1], "search_segment")
    assert len(segs) == 3
    for p, seg, d in zip(pixels, segs, (640.0, 700.0, 640.0)):
        _, _, want, _, _ = _truth(rig, p, d, 2.0, src=2)
        np.testing.assert_allclose(seg.get_xydata(), want, atol=1e-6)


def test_pyramid_rows_use_the_half_pixel_rule(rig):
    img = np.random.default_rng(2).random((48, 64, 3))
    pixel, depth = (21.0, 17.0), 650.0
    fig = plot_epipolar_search_pyramid(img, img, pixel, depth, rig.camera(0), rig.camera(1),
                                       levels=3)
    # Row 0 shows level 2 (coarsest), row 2 level 0.
    for row, level in enumerate((2, 1, 0)):
        ax_ref, ax_src = fig.axes[2 * row: 2 * row + 2]
        p_l = tuple(0.5**level * (np.array(pixel) + 0.5) - 0.5)
        (marker,) = _lines(ax_ref, "reference_pixel")
        np.testing.assert_allclose(marker.get_xydata()[0], p_l)
        _, _, want, _, _ = _truth(rig, p_l, depth, 2.0, level=level)
        (seg,) = _lines(ax_src, "search_segment")
        np.testing.assert_allclose(seg.get_xydata(), want, atol=1e-6)
        assert ax_src.images[0].get_array().shape[:2] == (48 >> level, 64 >> level)
        assert f"level {level}" in ax_ref.get_title()


def test_coarser_levels_span_more_depth(rig):
    spans = []
    for level in range(3):
        s = 0.5**level
        p = tuple(s * (np.array([30.0, 20.0]) + 0.5) - 0.5)
        res = epipolar_search(p, 660.0, rig.camera(0, level), rig.camera(1, level))
        spans.append(res.span[0])
    assert spans[0] < spans[1] < spans[2]
    assert spans[1] / spans[0] == pytest.approx(2.0, rel=0.05)


def test_clip_line_and_input_errors(rig):
    seg = clip_line(np.array([10.0, 5.0]), np.array([1.0, 0.0]), 20, 30)
    np.testing.assert_allclose(seg, [[-0.5, 5.0], [29.5, 5.0]])
    assert clip_line(np.array([10.0, 40.0]), np.array([1.0, 0.0]), 20, 30) is None
    img = np.zeros((48, 64, 3))
    with pytest.raises(ValueError, match="src_image"):
        plot_epipolar_search(img, np.zeros((10, 10, 3)), (1, 1), 600.0, rig.camera(0),
                             rig.camera(1))
    with pytest.raises(ValueError, match="pixels"):
        epipolar_search([[1, 2, 3]], 600.0, rig.camera(0), rig.camera(1))
    with pytest.raises(ValueError, match="depth"):
        epipolar_search([[1, 2], [3, 4]], [600.0], rig.camera(0), rig.camera(1))


def test_float32_and_batched_cameras_give_the_same_plot(rig):
    img = torch.rand(3, 48, 64)
    ref64, src64 = rig.camera(0), rig.camera(1)
    ref32 = ref64.to(torch.float32)
    src32 = Camera.stack([src64.to(torch.float32)], 0)  # batch shape (1,)
    fig64 = plot_epipolar_search(img, img, (12.0, 30.0), 700.0, ref64, src64)
    fig32 = plot_epipolar_search(img, img, (12.0, 30.0), torch.tensor([700.0]), ref32, src32)
    (a,) = _lines(fig64.axes[1], "search_segment")
    (b,) = _lines(fig32.axes[1], "search_segment")
    np.testing.assert_allclose(a.get_xydata(), b.get_xydata(), atol=1e-3)
