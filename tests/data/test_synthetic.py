"""Synthetic scenes: determinism, exact depth, photo-consistency, GT cloud, files and CLI.

Truths used: closed-form ray/plane and ray/sphere depths, brute-force sampling along rays for
the relief and boxes, the reference view re-synthesised from a source view through the GT
depth (Camera.unproject/project + grid_sample), and files read back with the io readers.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cvptools.data import _raycast as rc
from cvptools.data import synthetic as syn
from cvptools.data.io import read_cam_txt, read_image, read_pair_txt, read_pfm
from cvptools.data.ply import read_ply_points
from cvptools.data.synthetic import (
    DEMO_SEED,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    SyntheticScene,
    make_dataset,
    make_scene,
    write_scene,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """These small renders gain nothing from intra-op threads, and on a shared, busy machine
    OpenMP spin-waiting makes them many times slower; restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def small_scene() -> SyntheticScene:
    """80x64, 5 views, 1 mm GT spacing: the shared fixture of the cheap checks."""
    return make_scene(11, width=80, height=64, num_views=5, point_spacing=1.0)


@pytest.fixture(scope="module")
def lit_scene() -> SyntheticScene:
    """160x128, 5 views, one light for every view: for photo-consistency."""
    return make_scene(12, width=160, height=128, num_views=5, light_variation=False,
                      point_spacing=None)


# ------------------------------------------------------------------------------ seeds
def test_split_seed_ranges_are_disjoint():
    ranges = [set(TRAIN_SEEDS), set(VAL_SEEDS), set(TEST_SEEDS)]
    for i in range(3):
        for j in range(i + 1, 3):
            assert not ranges[i] & ranges[j]
    assert all(DEMO_SEED not in r for r in ranges)


def test_same_seed_is_identical_and_other_seed_differs(small_scene):
    again = make_scene(11, width=80, height=64, num_views=5, point_spacing=1.0)
    for name in ("images", "depths", "masks", "intrinsics", "extrinsics", "depth_min",
                 "depth_max", "points", "point_colors", "point_normals", "bounds"):
        assert torch.equal(getattr(small_scene, name), getattr(again, name)), name
    assert small_scene.pairs == again.pairs
    other = make_scene(12, width=80, height=64, num_views=5, point_spacing=None)
    assert (other.images - small_scene.images).abs().mean() > 0.02
    assert not torch.equal(other.depths, small_scene.depths)
    # Default rig seed = seed, so the cameras differ too ...
    assert not torch.equal(other.extrinsics, small_scene.extrinsics)
    # ... but a shared rig seed shares the cameras and still varies the content.
    a = make_scene(1, width=40, height=32, num_views=3, rig_seed=5, point_spacing=None)
    b = make_scene(2, width=40, height=32, num_views=3, rig_seed=5, point_spacing=None)
    assert torch.equal(a.extrinsics, b.extrinsics) and torch.equal(a.intrinsics, b.intrinsics)
    assert not torch.equal(a.depths, b.depths)


def test_fields_shapes_ranges_and_rig(small_scene):
    s = small_scene
    V, H, W = 5, 64, 80
    assert s.images.shape == (V, 3, H, W) and s.images.dtype == torch.float32
    assert s.depths.shape == (V, H, W) and s.depths.dtype == torch.float32
    assert s.masks.dtype == torch.bool and torch.equal(s.masks, s.depths > 0)
    assert float(s.images.min()) >= 0 and float(s.images.max()) <= 1
    assert s.masks.float().mean() > 0.9  # ground and backdrop: most pixels have depth
    # Depths lie inside each view's range, which is tight (DTU-like 400-1000 mm).
    for v in range(V):
        d = s.depths[v][s.masks[v]].double()
        assert s.depth_min[v] < d.min() and d.max() < s.depth_max[v]
        assert d.min() - s.depth_min[v] < 60 and s.depth_max[v] - d.max() < 60
    assert 380 < float(s.depth_min.min()) and float(s.depth_max.max()) < 1000
    # DTU-like focal (2892 px at 1600 px width), principal point near the centre.
    K = s.intrinsics
    assert torch.allclose(K[:, 0, 0], torch.full((V,), 2892.0 * W / 1600).double(), rtol=0.02)
    assert ((K[:, 0, 2] - (W - 1) / 2).abs() <= 0.011 * W).all()
    assert ((K[:, 1, 2] - (H - 1) / 2).abs() <= 0.011 * H).all()
    # Cameras 500-750 mm from the cluster, each looking at it.
    cams = s.cameras(torch.float64)
    dist = cams.centers.norm(dim=1)
    assert ((dist > 500) & (dist < 760)).all()
    _, z = cams.project(torch.zeros(V, 1, 3, dtype=torch.float64))
    assert (z > 450).all()
    # Pairs: every view, 4 = V - 1 distinct sources, best first.
    assert sorted(s.pairs) == list(range(V))
    for ref, srcs in s.pairs.items():
        ids = [i for i, _ in srcs]
        assert len(ids) == V - 1 and ref not in ids and len(set(ids)) == len(ids)
        scores = [sc for _, sc in srcs]
        assert scores == sorted(scores, reverse=True) and scores[0] > 0


def test_pairs_prefer_small_baselines():
    """On the 49-view rig the best source of a view is a neighbour 4-16 degrees away."""
    world = syn._build_world(3, textures=False)
    K, E = syn._build_rig(3, 49, 40, 32)
    depths, _ = rc.render_depth(world.prims, K, E, 32, 40, dtype=torch.float32)
    pairs = syn._pairs(K, E, depths, stride=2)
    C = -(E[:, :3, :3].transpose(1, 2) @ E[:, :3, 3:])[..., 0]
    target = torch.tensor([0.0, 0.0, 35.0], dtype=torch.float64)
    for ref in (0, 24, 48):
        assert len(pairs[ref]) == 10
        a, b = C[ref] - target, C[pairs[ref][0][0]] - target
        ang = math.degrees(math.acos(float(a @ b / (a.norm() * b.norm()))))
        assert 4 < ang < 16
    # The score is MVSNet's: 1 at 5 degrees, Gaussian sigma 1 below, sigma 10 above.
    th = torch.tensor([0.0, 4.0, 5.0, 15.0, 30.0], dtype=torch.float64)
    np.testing.assert_allclose(syn.pair_score(th).numpy(),
                               np.exp(-np.array([25 / 2, 1 / 2, 0, 100 / 200, 625 / 200])))


# ----------------------------------------------------------------------------- exact depth
def _pixel_rays(K: np.ndarray, E: np.ndarray, H: int, W: int):
    """Numpy float64 pixel-centre rays (independent of the caster's own ray code)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    x = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))  # z = 1
    R, t = E[:3, :3], E[:3, 3]
    return -R.T @ t, (R.T @ x).T  # origin (3,), directions (N, 3) with camera z = 1


def test_plane_depth_equals_closed_form(small_scene):
    """Every pixel of a lone tilted plane, and the scene's flat ground pixels."""
    s = small_scene
    K, E = s.intrinsics[2].numpy(), s.extrinsics[2].numpy()
    H, W = s.height, s.width
    n = np.array([0.2, -0.3, 1.0])
    n /= np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    origin = np.array([5.0, -7.0, 20.0])
    plane = rc.Plane(torch.tensor(origin), torch.tensor(e1), torch.tensor(e2), torch.tensor(n),
                     torch.zeros(0, 4, dtype=torch.float64),
                     (-math.inf, math.inf, -math.inf, math.inf), texture=0)
    depth, pid = rc.render_depth([plane], torch.tensor(K), torch.tensor(E), H, W)
    C, d = _pixel_rays(K, E, H, W)
    truth = ((origin - C) @ n) / (d @ n)  # camera z = 1: ray parameter = depth
    assert (pid == 0).all()
    np.testing.assert_allclose(depth.numpy().ravel(), truth, rtol=1e-12, atol=1e-9)

    # In the scene: ground pixels outside the relief's rectangle are the plane z = 0.
    world = syn._build_world(s.seed, textures=False)
    _, pids = rc.render_depth(world.prims, s.intrinsics, s.extrinsics, H, W)
    lo, hi = world.prims[0]._box
    for v in range(s.num_views):
        Kv, Ev = s.intrinsics[v].numpy(), s.extrinsics[v].numpy()
        C, d = _pixel_rays(Kv, Ev, H, W)
        t = -C[2] / d[:, 2]
        hit = C + t[:, None] * d
        pidv = pids[v]
        flat = (pidv.numpy().ravel() == 0) & ~(
            (hit[:, 0] >= float(lo[0])) & (hit[:, 0] <= float(hi[0]))
            & (hit[:, 1] >= float(lo[1])) & (hit[:, 1] <= float(hi[1])))
        assert flat.sum() > 20
        np.testing.assert_allclose(s.depths[v].numpy().ravel()[flat], t[flat], rtol=2e-7)


def test_sphere_and_box_depths():
    K = torch.tensor([[200.0, 0, 39.5], [0, 200.0, 31.5], [0, 0, 1]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64)
    H, W = 64, 80
    center, r = np.array([3.0, -2.0, 600.0]), 40.0
    sphere = rc.Sphere(torch.tensor(center), r, torch.eye(3, dtype=torch.float64), texture=0)
    depth, pid = rc.render_depth([sphere], K, E, H, W)
    C, d = _pixel_rays(K.numpy(), E.numpy(), H, W)
    # |C + t d - c|^2 = r^2, nearer root, by the textbook quadratic formula.
    a = (d * d).sum(1)
    b = 2 * (d * (C - center)).sum(1)
    c = ((C - center) ** 2).sum() - r * r
    disc = b * b - 4 * a * c
    hit = disc >= 0
    truth = (-b - np.sqrt(np.where(hit, disc, 0))) / (2 * a)
    assert hit.sum() > 300 and np.array_equal(pid.numpy().ravel() == 0, hit)
    np.testing.assert_allclose(depth.numpy().ravel()[hit], truth[hit], rtol=1e-9)

    # Rotated box: the hit lies on the surface, and denser samples before it are outside.
    R = torch.tensor(syn._rot_axis(np.array([1.0, 2.0, 0.5]), 0.7))
    half = torch.tensor([30.0, 20.0, 25.0], dtype=torch.float64)
    box = rc.Box(torch.tensor([0.0, 5.0, 550.0], dtype=torch.float64), R, half, texture=0)
    depth, pid = rc.render_depth([box], K, E, H, W)
    m = pid.numpy().ravel() == 0
    assert m.sum() > 200
    t = depth.numpy().ravel()[m]
    q = ((C + t[:, None] * d[m]) - box.center.numpy()) @ R.numpy().T
    np.testing.assert_allclose(np.abs(q / half.numpy()).max(1), 1.0, atol=1e-9)
    fr = np.linspace(0.0, 1.0, 400, endpoint=False)[None, :, None]
    pts = C + (t[:, None, None] * fr) * d[m][:, None, :]
    ql = (pts - box.center.numpy()) @ R.numpy().T
    assert (np.abs(ql / half.numpy()).max(-1) > 1.0).all()


def test_relief_hits_are_exact_and_first():
    """Height-field hits satisfy z = h(s, t) to ~1e-9 mm and no earlier crossing exists."""
    bumps = torch.tensor([[0.0, 0.0, 60.0, 30.0], [50.0, -20.0, 40.0, -12.0],
                          [-40.0, 30.0, 35.0, 22.0]], dtype=torch.float64)
    ground = rc.Plane(torch.zeros(3, dtype=torch.float64), torch.tensor([1.0, 0, 0]).double(),
                      torch.tensor([0, 1.0, 0]).double(), torch.tensor([0, 0, 1.0]).double(),
                      bumps, (-math.inf, math.inf, -math.inf, math.inf), texture=0)
    K, E = syn._build_rig(0, 3, 80, 64)
    depth, pid = rc.render_depth([ground], K[1], E[1], 64, 80)
    C, d = _pixel_rays(K[1].numpy(), E[1].numpy(), 64, 80)
    t = depth.numpy().ravel()
    assert (t > 0).all()
    p = torch.tensor(C + t[:, None] * d)
    h = ground.height(p[:, 0], p[:, 1])
    resid = (p[:, 2] - h).abs()
    inside = (h.abs() > 0.5)  # pixels on the bumps
    assert inside.sum() > 300
    assert float(resid.max()) < 1e-8
    # Brute force: f = z - h sampled every 0.05 mm before the hit never changes sign.
    sub = np.nonzero(inside.numpy())[0][::7]
    for i in sub:
        ts = np.arange(max(t[i] - 300.0, 1.0), t[i] - 1e-3, 0.05)
        q = torch.tensor(C[None] + ts[:, None] * d[i][None])
        f = (q[:, 2] - ground.height(q[:, 0], q[:, 1])).numpy()
        assert (f > 0).all()


def test_chunked_render_equals_single_chunk():
    """Row bands (tiny chunks) and multi-view batches give the same maps as one chunk."""
    world = syn._build_world(4)
    K, E = syn._build_rig(4, 3, 64, 48)
    lights = [[syn._lights(4, 1, True)[0]]] * 3
    ref = rc.render_views(world.prims, world.textures, K, E, 48, 64, lights,
                          chunk_rays=1 << 20)
    for chunk in (1 << 10,):
        out = rc.render_views(world.prims, world.textures, K, E, 48, 64, lights,
                              chunk_rays=chunk)
        # Rays are built per batch (one shared origin or one per ray): equal to rounding.
        assert torch.allclose(out[1], ref[1], rtol=1e-12, atol=0)
        assert (out[2] != ref[2]).float().mean() < 1e-3
        assert (out[0] - ref[0]).abs().mean() < 1e-4


@pytest.mark.slow
def test_render_1600x1184():
    world = syn._build_world(4, textures=False)
    K, E = syn._build_rig(4, 1, 1600, 1184)
    depth, _ = rc.render_depth(world.prims, K[0], E[0], 1184, 1600, dtype=torch.float32)
    assert depth.shape == (1184, 1600)
    assert (depth > 0).float().mean() > 0.9
    assert 400 < float(depth[depth > 0].min()) and float(depth.max()) < 1000


# ---------------------------------------------------------------------- photo-consistency
def _warp(scene: SyntheticScene, ref: int, src: int):
    """Source image resampled at the reference pixels through the reference GT depth, and
    the co-visible, unoccluded, away-from-depth-edges mask."""
    cams = scene.cameras(torch.float64)
    H, W = scene.height, scene.width
    d0 = scene.depths[ref].double()
    X = cams.view(ref).unproject(torch.where(d0 > 0, d0, 1.0)).reshape(-1, 3)
    pix, z = cams.view(src).project(X)
    u, v = pix[:, 0], pix[:, 1]
    grid = torch.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], -1).view(1, H, W, 2)
    warped = F.grid_sample(scene.images[src][None].double(), grid, mode="bilinear",
                           padding_mode="zeros", align_corners=True)[0]
    # Occlusion: the source sees the point only if its own depth there agrees.
    ds = F.grid_sample(scene.depths[src][None, None].double(), grid, mode="nearest",
                       align_corners=True)[0, 0].reshape(-1)
    ok = (d0.reshape(-1) > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    ok &= (ds - z).abs() < 0.005 * z
    # Away from depth discontinuities in the reference (bilinear mixes there).
    inv = torch.where(d0 > 0, 1 / d0, 0.0)[None, None]
    lap = (F.avg_pool2d(F.pad(inv, (1, 1, 1, 1), mode="replicate"), 3, 1) - inv).abs()[0, 0]
    ok &= (lap < 0.002 * inv[0, 0]).reshape(-1)
    return warped, ok.view(H, W)


def test_photo_consistency_with_one_light(lit_scene):
    """With one light for all views, every source warped through GT depth reproduces the
    reference on co-visible Lambertian pixels: median |error| < 0.01, 90th pct < 0.04."""
    s = lit_scene
    for src, _ in s.pairs[0]:
        warped, ok = _warp(s, 0, src)
        assert ok.float().mean() > 0.5
        err = (warped - s.images[0].double()).abs().mean(0)[ok]
        assert float(err.median()) < 0.01  # measured 0.004-0.006
        assert float(torch.quantile(err.float(), 0.9)) < 0.04  # measured 0.015-0.02
    src = s.pairs[0][0][0]
    warped, ok = _warp(s, 0, src)
    # The same through the package's own warp, when it is available.
    try:
        from cvptools.geometry import warp_to_reference
    except ImportError:
        return
    cams = s.cameras(torch.float64)
    d0 = s.depths[0].double()
    vol, valid = warp_to_reference(s.images[src][None].double(), cams[0:1], cams[src:src + 1],
                                   torch.where(d0 > 0, d0, 1.0)[None, None])
    assert torch.allclose(vol[0, :, 0][:, ok], warped[:, ok], atol=1e-6)
    assert bool(valid[0, 0][ok].all())


def test_light_variation_changes_shading_only():
    lit_scene = make_scene(13, width=40, height=32, num_views=5, light_variation=False,
                           point_spacing=None)
    varied = make_scene(13, width=40, height=32, num_views=5, light_variation=True,
                        point_spacing=None)
    assert torch.equal(varied.depths, lit_scene.depths)
    assert len({lt.direction for lt in varied.lights}) == 5
    assert len({lt.direction for lt in lit_scene.lights}) == 1
    diff = (varied.images - lit_scene.images).abs().mean(dim=(1, 2, 3))
    assert (diff > 1e-3).all() and diff.max() > 0.01
    # Ambient light: no surface pixel is black under any light.
    for s in (varied, lit_scene):
        assert float(s.images.amax(1)[s.masks].min()) > 0.01


def test_supersampling_matches_full_render():
    """Adaptive anti-aliasing is close to every-pixel 2x2 supersampling, which equals the
    2x render averaged in 2x2 blocks (half-pixel intrinsics rule)."""
    world = syn._build_world(5)
    K, E = syn._build_rig(5, 2, 80, 64)
    lights = [[syn._lights(5, 1, False)[0]]] * 2
    full, d, _ = rc.render_views(world.prims, world.textures, K, E, 64, 80, lights,
                                 supersample=2, adaptive=False, sky=world.sky)
    adap, d2, _ = rc.render_views(world.prims, world.textures, K, E, 64, 80, lights,
                                  supersample=2, adaptive=True, sky=world.sky)
    big, _, _ = rc.render_views(world.prims, world.textures, syn.scale_intrinsics(K, 2), E,
                                128, 160, lights, supersample=1, sky=world.sky,
                                depth_dtype=torch.float32)
    pooled = F.avg_pool2d(big[:, 0], 2)
    assert torch.allclose(full[:, 0], pooled, atol=1e-5)
    assert torch.equal(d, d2)
    err = (full - adap).abs()
    assert float(err.mean()) < 0.01 and float(err.median()) < 0.01


# ------------------------------------------------------------------------------ GT points
def test_gt_points_lie_on_visible_surfaces(small_scene):
    s = small_scene
    pts = s.points.double()
    assert pts.shape[0] > 5000 and s.point_colors.shape == pts.shape
    assert ((pts >= s.bounds[0] - 1e-4) & (pts <= s.bounds[1] + 1e-4)).all()
    assert torch.allclose(s.point_normals.norm(dim=1), torch.ones(len(pts)), atol=1e-5)
    # Each point is seen by some view: its depth matches that view's GT depth at the nearest
    # pixel (within the depth change across half a pixel of a slanted surface).
    cams = s.cameras(torch.float64)
    matched = torch.zeros(len(pts), dtype=torch.bool)
    for v in range(s.num_views):
        pix, z = cams.view(v).project(pts)
        ui, vi = pix[:, 0].round(), pix[:, 1].round()
        inside = (ui >= 0) & (ui < s.width) & (vi >= 0) & (vi < s.height)
        ui, vi = ui.clamp(0, s.width - 1).long(), vi.clamp(0, s.height - 1).long()
        dv = s.depths[v][vi, ui].double()
        matched |= inside & ((dv - z).abs() < 0.02 * z)
    assert matched.float().mean() > 0.97
    # Conversely, every GT pixel inside the bounds has a GT point nearby (the cloud is
    # complete on visible surfaces): nearest distance vs the 1 mm grid spacing.
    from scipy.spatial import cKDTree

    tree = cKDTree(pts.numpy())
    for v in range(s.num_views):
        X = cams.view(v).unproject(s.depths[v].double()).reshape(-1, 3)
        m = s.masks[v].reshape(-1) & ((X >= s.bounds[0]) & (X <= s.bounds[1])).all(1)
        dist, _ = tree.query(X[m].numpy())
        assert np.median(dist) < 0.6 and np.quantile(dist, 0.95) < 1.5


# ---------------------------------------------------------------------------------- files
def test_write_scene_reads_back(small_scene, tmp_path):
    s = small_scene
    root = write_scene(tmp_path / "scene", s)
    V = s.num_views
    pairs = read_pair_txt(root / "pair.txt")
    assert pairs == {r: [(i, pytest.approx(sc)) for i, sc in srcs] for r, srcs in s.pairs.items()}
    for v in range(V):
        cam = read_cam_txt(root / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_array_equal(cam.intrinsics, s.intrinsics[v].numpy())
        np.testing.assert_array_equal(cam.extrinsics, s.extrinsics[v].numpy())
        assert cam.num_depth == 192
        assert cam.depth_min == float(s.depth_min[v]) and cam.depth_max == float(s.depth_max[v])
        assert cam.depth_interval == pytest.approx(float(s.depth_max[v] - s.depth_min[v]) / 192)
        # The interval convention agrees: min + 192 * interval = max.
        c2 = read_cam_txt(root / "cams" / f"{v:08d}_cam.txt", depth_max_policy="interval")
        assert c2.depth_max == pytest.approx(cam.depth_max, rel=1e-12)
        np.testing.assert_array_equal(read_pfm(root / "depths" / f"{v:08d}.pfm"),
                                      s.depths[v].numpy())
        img = read_image(root / "images" / f"{v:08d}.png")
        assert np.abs(img - s.images[v].permute(1, 2, 0).numpy()).max() <= 0.5 / 255 + 1e-6
        mask = read_image(root / "masks" / f"{v:08d}.png")[..., 0] > 0.5
        np.testing.assert_array_equal(mask, s.masks[v].numpy())
    pts, cols, nrm = read_ply_points(root / "points.ply")
    np.testing.assert_array_equal(pts, s.points.numpy())
    np.testing.assert_array_equal(nrm, s.point_normals.numpy())
    np.testing.assert_array_equal(
        cols, np.round(s.point_colors.numpy().astype(np.float64) * 255).astype(np.uint8))
    meta = json.loads((root / "scene.json").read_text())
    assert meta["seed"] == s.seed and meta["num_points"] == len(pts)
    assert np.allclose(meta["bounds"], s.bounds.numpy())
    # No temporary files left behind by the atomic writers.
    assert not [p for p in root.rglob("*") if ".tmp-" in p.name]


def test_write_scene_from_seed(tmp_path):
    root = write_scene(tmp_path / "s", 7, width=40, height=32, num_views=2, point_spacing=3.0)
    assert sorted(p.name for p in (root / "images").iterdir()) == ["00000000.png", "00000001.png"]
    with pytest.raises(ValueError, match="need a seed"):
        write_scene(tmp_path / "t", make_scene(7, 20, 16, 2, point_spacing=None), width=3)


def test_make_dataset_dtu_layout(tmp_path):
    seeds = make_dataset(tmp_path, 2, "val", width=40, height=32, num_views=3, image_scale=2,
                         num_lights=2, seed_offset=5)
    assert seeds == [VAL_SEEDS[5], VAL_SEEDS[6]]
    cams = [read_cam_txt(tmp_path / "Cameras" / "train" / f"{v:08d}_cam.txt") for v in range(3)]
    K, E = syn._build_rig(syn.DTU_RIG_SEED, 3, 40, 32)
    for v, cam in enumerate(cams):
        np.testing.assert_array_equal(cam.intrinsics, K[v].numpy())
        np.testing.assert_array_equal(cam.extrinsics, E[v].numpy())
    assert sorted(read_pair_txt(tmp_path / "Cameras" / "pair.txt")) == [0, 1, 2]
    assert (tmp_path / "val.txt").read_text().split() == [f"scan{s + 1}" for s in seeds]
    for seed in seeds:
        world = syn._build_world(seed, textures=False)
        for v in range(3):
            depth = read_pfm(tmp_path / "Depths" / f"scan{seed + 1}_train" /
                             f"depth_map_{v:04d}.pfm")
            truth, _ = rc.render_depth(world.prims, K[v], E[v], 32, 40)
            np.testing.assert_array_equal(depth, truth.float().numpy())
            d = depth[depth > 0]
            assert cams[v].depth_min < d.min() and d.max() < cams[v].depth_max
            for light in range(2):
                img = read_image(tmp_path / "Rectified" / f"scan{seed + 1}_train" /
                                 f"rect_{v + 1:03d}_{light}_r5000.png")
                assert img.shape == (64, 80, 3)
    with pytest.raises(ValueError, match="seed range"):
        make_dataset(tmp_path, 2, "val", seed_offset=len(VAL_SEEDS) - 1)
    with pytest.raises(ValueError, match="split"):
        make_dataset(tmp_path, 1, "demo")


def test_bad_arguments():
    with pytest.raises(ValueError, match="width"):
        make_scene(0, width=0)
    with pytest.raises(ValueError, match="point_spacing"):
        make_scene(0, 20, 16, 2, point_spacing=-1.0)
    with pytest.raises(ValueError, match="supersample"):
        make_scene(0, 20, 16, 2, supersample=0)


# ------------------------------------------------------------------------------------ CLI
def _cli(*args: str, timeout: float = 120.0):
    # One intra-op thread, like the in-process tests (see _one_thread).
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "cvptools", "synth", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.slow
def test_cli_two_scenes_under_a_minute(tmp_path):
    t0 = time.perf_counter()
    res = _cli(str(tmp_path), "--scenes", "2", "--size", "160x128", "--seed", "20000")
    elapsed = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr
    assert elapsed < 60.0
    for seed in (20000, 20001):
        root = tmp_path / f"scene_{seed:05d}"
        assert len(list((root / "images").glob("*.png"))) == 49
        assert len(list((root / "cams").glob("*_cam.txt"))) == 49
        assert (root / "pair.txt").is_file() and (root / "points.ply").is_file()
        assert read_pfm(root / "depths" / "00000000.pfm").shape == (128, 160)


def test_cli_small_and_bad_size(tmp_path):
    res = _cli(str(tmp_path), "--scenes", "1", "--size", "40x32", "--views", "3", "--seed", "9",
               "--point-spacing", "2")
    assert res.returncode == 0, res.stderr
    assert read_image(tmp_path / "scene_00009" / "images" / "00000002.png").shape == (32, 40, 3)
    res = _cli(str(tmp_path / "bad"), "--size", "160x")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--size" in lines[0], res.stderr
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("bad", ["160", "axb", "0x128", "160x-2", "16.5x12"])
def test_cli_bad_size_in_process(bad, tmp_path, capsys):
    from cvptools.cli import main

    assert main(["synth", str(tmp_path), "--size", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--size" in err[0]


def test_cli_dtu_layout_in_process(tmp_path, capsys):
    from cvptools.cli import main

    rc_ = main(["synth", str(tmp_path), "--layout", "dtu", "--scenes", "1", "--size", "40x32",
                "--views", "2", "--image-scale", "1", "--lights", "1", "--split", "val",
                "--seed", str(VAL_SEEDS[3])])
    assert rc_ == 0
    scan = tmp_path / "Rectified" / f"scan{VAL_SEEDS[3] + 1}_train"
    assert read_image(scan / "rect_002_0_r5000.png").shape == (32, 40, 3)
    assert (tmp_path / "Cameras" / "train" / "00000001_cam.txt").is_file()
    assert main(["synth", str(tmp_path), "--layout", "dtu", "--split", "val",
                 "--seed", "5"]) == 2
    assert "seed range" in capsys.readouterr().err
