"""Geometric consistency and photometric error of depth maps (cvptools.pipeline.consistency).

Truths: an analytic scene (a tilted textured plane, its exact depth in every camera and an
image whose colour is a smooth function of the surface point, so the same point has the same
colour in every view) with the views a pixel should agree with counted by brute force
(projection inside the source image); and a synthetic scene rendered with one light for all
views, whose exact depth maps are the estimate.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cvptools.geometry.camera import Camera
from cvptools.pipeline.consistency import (
    consistency_mask,
    consistent_view_count,
    photometric_error,
    scene_consistency,
    view_consistency,
)
from cvptools.pipeline.fuse import DepthMapSet

H, W = 48, 64
K = torch.tensor([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
NORMAL = torch.tensor([0.15, -0.1, 1.0], dtype=torch.float64)
NORMAL = NORMAL / NORMAL.norm()
OFFSET = 10.0  # the plane n . X = 10


def rig(n: int = 4) -> Camera:
    """``n`` cameras around the origin, 0.6 apart, turned slightly, looking along +z."""
    Es = []
    for k in range(n):
        a = 2 * math.pi * k / n
        C = torch.tensor([0.6 * math.cos(a), 0.6 * math.sin(a), 0.0], dtype=torch.float64)
        b = 0.03 * (k - n / 2)
        R = torch.tensor([[math.cos(b), 0, -math.sin(b)], [0, 1, 0], [math.sin(b), 0,
                                                                        math.cos(b)]],
                         dtype=torch.float64)
        E = torch.eye(4, dtype=torch.float64)
        E[:3, :3] = R
        E[:3, 3] = -R @ C
        Es.append(E)
    return Camera(K.expand(n, 3, 3), torch.stack(Es), H, W)


def plane_depth(cam: Camera) -> torch.Tensor:
    """Exact depth ``(H, W)`` of the plane in a ``(1,)`` camera: the ray ``K^-1 p`` (z = 1)
    meets ``n . X = c`` at ``d = (c - n . C) / (n . R^T K^-1 p)``."""
    grid = torch.cat([cam.pixel_grid(), torch.ones(H, W, 1, dtype=torch.float64)], -1)
    rays = grid @ torch.linalg.inv(cam.intrinsics[0]).T  # camera frame, z = 1
    world_dir = rays @ cam.rotation[0]  # R^T r
    C = cam.centers[0]
    return (OFFSET - NORMAL @ C) / (world_dir @ NORMAL)


def texture(cam: Camera, depth: torch.Tensor) -> torch.Tensor:
    """``(3, H, W)`` colours of the surface points: smooth, lighting-free."""
    X = cam.unproject(depth[None])[0]
    x, y = X[..., 0], X[..., 1]
    return torch.stack([0.5 + 0.3 * torch.sin(1.7 * x) * torch.cos(1.3 * y),
                        0.5 + 0.3 * torch.cos(2.1 * x + 0.5 * y),
                        0.5 + 0.2 * torch.sin(1.1 * y - 0.8 * x)])


def expected_count(ref: Camera, depth: torch.Tensor, srcs: list[Camera]) -> torch.Tensor:
    """Brute force: the sources into whose image each reference pixel's point projects."""
    X = ref.unproject(depth[None])[0].reshape(-1, 3)
    count = torch.zeros(H * W, dtype=torch.int64)
    for s in srcs:
        pix, z = s.project(X[None])
        u, v = pix[0, :, 0], pix[0, :, 1]
        count += ((z[0] > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)).long()
    return count.reshape(H, W)


def test_exact_depth_of_a_plane_agrees_where_the_views_overlap():
    cams = rig(4)
    views = [cams[k:k + 1] for k in range(4)]
    depths = [plane_depth(c) for c in views]
    srcs = [(views[k], depths[k]) for k in (1, 2, 3)]
    count = consistent_view_count(views[0], depths[0], srcs)
    truth = expected_count(views[0], depths[0], [views[k] for k in (1, 2, 3)])
    # equal up to pixels whose projection grazes a source's border
    assert (count == truth).double().mean() > 0.995
    share = consistency_mask(views[0], depths[0], srcs, min_views=2).double().mean()
    assert float(share) == pytest.approx(float((truth >= 2).double().mean()), abs=0.005)
    assert float(share) > 0.9  # most of the plane is seen by >= 2 sources
    # a 3 % error of the reference depth: no source agrees any more
    bad = consistent_view_count(views[0], depths[0] * 1.03, srcs)
    assert int(bad.max()) == 0
    # invalid depths count nothing
    holes = depths[0].clone()
    holes[:10] = 0.0
    holes[10:12] = float("nan")
    assert int(consistent_view_count(views[0], holes, srcs)[:12].max()) == 0


def test_photometric_error_is_near_zero_at_the_exact_depth_and_grows_off_it():
    cams = rig(3)
    views = [cams[k:k + 1] for k in range(3)]
    depths = [plane_depth(c) for c in views]
    images = [texture(c, d)[None] for c, d in zip(views, depths)]
    err, ok = photometric_error(images[0], views[0], depths[0][None], images[1:], views[1:])
    assert float(ok.double().mean()) > 0.9
    exact = float(err[ok].mean())
    assert exact < 2e-3  # bilinear interpolation of a smooth texture only
    err_off, ok_off = photometric_error(images[0], views[0], 1.05 * depths[0][None],
                                        images[1:], views[1:])
    assert float(err_off[ok_off].mean()) > 5 * exact
    # "min" never exceeds "mean"; pixels without a valid depth are not valid
    err_min, ok_min = photometric_error(images[0], views[0], depths[0][None], images[1:],
                                        views[1:], reduce="min")
    assert torch.equal(ok_min, ok) and bool((err_min <= err + 1e-12).all())
    d = depths[0][None].clone()
    d[:, :5] = 0.0
    _, ok_holes = photometric_error(images[0], views[0], d, images[1:], views[1:])
    assert not ok_holes[:, :5].any()


def test_photometric_error_is_differentiable_in_depth():
    cams = rig(2)
    views = [cams[0:1], cams[1:2]]
    depths = [plane_depth(c) for c in views]
    images = [texture(c, d)[None] for c, d in zip(views, depths)]
    d = (1.02 * depths[0][None]).requires_grad_(True)
    err, ok = photometric_error(images[0], views[0], d, images[1:], views[1:])
    err[ok].mean().backward()
    g = d.grad[ok]
    assert bool(torch.isfinite(d.grad).all()) and float(g.abs().max()) > 0


def test_bad_arguments_are_named():
    cams = rig(2)
    views = [cams[0:1], cams[1:2]]
    depth = plane_depth(views[0])
    with pytest.raises(ValueError, match="reduce"):
        photometric_error(torch.zeros(1, 3, H, W, dtype=torch.float64), views[0],
                          depth[None], [torch.zeros(1, 3, H, W, dtype=torch.float64)],
                          views[1:], reduce="median")
    with pytest.raises(ValueError, match="ref must be a cvptools.geometry.Camera"):
        consistent_view_count(cams, depth, [(views[1], depth)])
    with pytest.raises(ValueError, match=r"sources\[0\] camera is 64x48 but its depth map"):
        consistent_view_count(views[0], depth, [(views[1], depth[:10])])
    with pytest.raises(ValueError, match="min_views"):
        consistency_mask(views[0], depth, [(views[1], depth)], min_views=0)


# ------------------------------------------------------------------------------ a scene
@pytest.fixture(scope="module")
def lit_scene(tmp_path_factory) -> Path:
    """A 4-view 96x80 synthetic scene, one light for every view (lighting-free colours)."""
    from cvptools.data.synthetic import make_scene, write_scene

    root = tmp_path_factory.mktemp("lit") / "scene"
    write_scene(root, make_scene(20005, 96, 80, 4, supersample=1, light_variation=False,
                                 point_spacing=None))
    return root


def halves(d: np.ndarray) -> np.ndarray:
    """Confidence 0.3 on the left half of a depth map, 0.9 on the right."""
    conf = np.full_like(d, 0.9)
    conf[:, : d.shape[1] // 2] = 0.3
    return conf


def test_scene_consistency_of_exact_depths(lit_scene, tmp_path, gt_fusion_input):
    # the scene's exact depths as an inference output
    report = scene_consistency(gt_fusion_input(lit_scene, tmp_path / "gt", confidence=halves),
                               (0.0, 0.5), num_src=3, min_views=2)
    r0, r5 = report.rows
    assert r0["kept"] > 0.99 and r5["kept"] == pytest.approx(0.5, abs=0.01)
    # at 96x80 the pixels next to depth edges, on grazing surfaces and seen by < 2 sources
    # fail (no bilinear sample across a 1 % depth jump): most of the rest agree
    assert r0["consistent"] > 0.6
    assert r0["consistent_pixels"] == sum(v["consistent_pixels"] for v in
                                          report.per_view.values())
    # one light: the warped sources match the reference where they see the same point
    maps = DepthMapSet(tmp_path / "gt")
    vc = view_consistency(maps, 1, num_src=3, reduce="min")
    seen = (vc.count >= 2) & vc.error_valid
    assert float(vc.error[seen].mean()) < 0.012

    bad = scene_consistency(gt_fusion_input(lit_scene, tmp_path / "bad",
                                            corrupt={1: lambda d: d * 1.04}, confidence=halves),
                            (0.0,), num_src=3)
    # view 1 is wrong by 4 %: it agrees with nobody, the others lose it as a source
    assert bad.per_view[1]["consistent"] < 0.02
    assert bad.per_view[1]["photometric"] > 1.5 * report.per_view[1]["photometric"]
    assert bad.rows[0]["consistent"] < r0["consistent"] - 0.15
