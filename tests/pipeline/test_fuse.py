"""Depth-map fusion: exact GT depths reproduce the GT surface; outliers are removed."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from cvptools.data.io import (
    read_cam_txt,
    read_image,
    read_pfm,
    write_cam_txt,
    write_image,
    write_pfm,
)
from cvptools.data.ply import read_ply
from cvptools.geometry.camera import Camera, scale_intrinsics
from cvptools.pipeline.evaluate import BoxMask, point_cloud_metrics
from cvptools.pipeline.fuse import (
    FuseSettings,
    FusionParams,
    consistency_check,
    fuse_depth_maps,
    fused_points_per_view,
    fusion_params,
)

QUIET = FuseSettings(progress=False)


def _gt(scene):
    gt = read_ply(scene / "points.ply")
    bounds = np.array(json.loads((scene / "scene.json").read_text())["bounds"])
    return gt, BoxMask(bounds)


def test_fusing_gt_depth_reproduces_the_surface(scene8, tmp_path, gt_fusion_input):
    src = gt_fusion_input(scene8, tmp_path / "in")
    res = fuse_depth_maps(src, tmp_path / "gt.ply", FusionParams(conf=0.5, min_views=2),
                          QUIET)
    cloud = read_ply(tmp_path / "gt.ply")
    assert len(cloud["xyz"]) == res.num_points > 0.7 * 8 * 160 * 128
    assert cloud["rgb"].shape == (res.num_points, 3) and cloud["normals"] is not None
    gt, box = _gt(scene8)
    x = cloud["xyz"][box.contains(cloud["xyz"])]
    # Distance to the surface: to the tangent plane of the nearest GT sample (GT normals).
    d, i = cKDTree(gt["xyz"]).query(x)
    to_surface = np.abs(((x - gt["xyz"][i]) * gt["normals"][i]).sum(1))
    assert to_surface.mean() < 0.1, to_surface.mean()
    assert np.percentile(to_surface, 99) < 1.0
    # Normals agree with the GT normals on most points (they are from depth gradients).
    n = cloud["normals"][box.contains(cloud["xyz"])]
    assert np.median((n * gt["normals"][i]).sum(1)) > 0.95
    # The DTU metric: point-to-point accuracy is bounded by the 0.5 mm GT sampling
    # (~0.19 mm for a random point in a 0.5 mm grid); completeness by the ~2 mm footprint
    # of a 160x128 pixel, so recall is checked at 2 mm. Surfaces seen by fewer than 3 of the
    # 8 views are rightly dropped (min_views=2), hence recall < 1.
    m = point_cloud_metrics(cloud["xyz"], gt["xyz"], box, threshold=2.0)
    assert m.accuracy < 0.3, m.accuracy
    assert m.precision > 0.99
    assert m.recall > 0.7, m.recall


def test_consistency_check_removes_a_corrupted_view(scene8, tmp_path, gt_fusion_input):
    rng = np.random.default_rng(0)
    bad = 3

    def corrupt(d):  # half the pixels get a depth drawn uniformly over the range
        d = d.copy()
        sel = (rng.random(d.shape) < 0.5) & (d > 0)
        d[sel] = rng.uniform(d[d > 0].min(), d.max(), size=sel.sum())
        return d

    src = gt_fusion_input(scene8, tmp_path / "in", corrupt={bad: corrupt})
    # Truth: the view's GT depth at the pixel each of its points back-projects from.
    gt_depth = torch.from_numpy(read_pfm(scene8 / "depths" / f"{bad:08d}.pfm"))
    cam = read_cam_txt(scene8 / "cams" / f"{bad:08d}_cam.txt")
    camera = Camera(torch.from_numpy(cam.intrinsics)[None], torch.from_numpy(cam.extrinsics)[None],
                    128, 160)

    def far_points(params):
        """Points of the view off the surface by > 1 mm and by > 1 % (the check's bound)."""
        res = fuse_depth_maps(src, tmp_path / "c.ply", params, QUIET)
        xyz = read_ply(tmp_path / "c.ply")["xyz"][fused_points_per_view(res)[bad]]
        pix, z = camera.project(torch.from_numpy(xyz)[None])
        u, v = pix[0].round().long().T
        err = (z[0] - gt_depth[v, u].double()).abs()
        return int((err > 1.0).sum()), int((err > 0.01 * z[0]).sum()), len(xyz)

    before, before_rel, n_before = far_points(FusionParams(conf=0.5, min_views=0))
    after, after_rel, n_after = far_points(FusionParams(conf=0.5, min_views=2))
    assert before > 0.4 * n_before  # about half the view's points are off the surface
    assert after < 0.05 * before, (before, after)  # survivors: mostly within the tolerance
    # A few survive next to silhouettes, where a wrong depth lands on a neighbouring surface
    # that the sources do see within one pixel of the ray.
    assert after_rel < 0.01 * before_rel, (before_rel, after_rel)
    assert n_after > 0.3 * n_before  # its correct half mostly survives


def test_consistency_check_on_a_plane():
    # Two cameras 100 mm apart looking at the plane z = 500 (world = reference frame).
    K = torch.tensor([[200.0, 0, 31.5], [0, 200.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    E0 = torch.eye(4, dtype=torch.float64)
    E1 = E0.clone()
    E1[0, 3] = -100.0
    ref = Camera(K[None], E0[None], 48, 64)
    src = Camera(K[None], E1[None], 48, 64)
    src_depth = torch.full((48, 64), 500.0, dtype=torch.float64)
    pix = torch.tensor([[40.0, 20.0], [40.0, 20.0], [40.0, 20.0], [2.0, 20.0]],
                       dtype=torch.float64)
    depth = torch.tensor([500.0, 502.0, 530.0, 500.0], dtype=torch.float64)
    ok, d2 = consistency_check(ref, pix, depth, src, src_depth, 1.0, 0.01)
    # 502 mm: 2 mm off -> ~0.32 px reprojection, 0.4 % depth: consistent.
    # 530 mm: ~4.5 px and 6 %: not. The last pixel projects outside the source image.
    assert ok.tolist() == [True, True, False, False]
    assert d2[0].item() == pytest.approx(500.0, abs=1e-9)
    assert d2[1].item() == pytest.approx(500.0, abs=1e-6)


def test_ply_is_binary_little_endian_and_complete(scene8, tmp_path, gt_fusion_input):
    src = gt_fusion_input(scene8, tmp_path / "in")
    res = fuse_depth_maps(src, tmp_path / "out" / "c.ply", fusion_params("synthetic"),
                          FuseSettings(normals=False, progress=False), view_ids=[0])
    raw = (tmp_path / "out" / "c.ply").read_bytes()
    header = raw[: raw.index(b"end_header\n") + 11].decode()
    assert "format binary_little_endian 1.0" in header
    assert f"element vertex {res.num_points:010d}" in header
    props = [ln.split()[-1] for ln in header.splitlines() if ln.startswith("property")]
    assert props == ["x", "y", "z", "red", "green", "blue"]
    assert len(raw) - len(header) == 15 * res.num_points
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["c.ply"]  # no temp left


def test_missing_depth_map_is_named(scene8, tmp_path, gt_fusion_input):
    src = gt_fusion_input(scene8, tmp_path / "in")
    (src / "confidence" / "00000002.pfm").unlink()
    with pytest.raises(FileNotFoundError, match="00000002.pfm.*resume"):
        fuse_depth_maps(src, tmp_path / "c.ply", settings=QUIET)
    assert not (tmp_path / "c.ply").exists()


def test_images_at_higher_resolution_than_depth_maps(scene8, tmp_path, gt_fusion_input):
    # Images (and the K in cams/) at twice the depth maps' size: fusion must bring K to the
    # depth grid with the half-pixel rule (a bare K / 2 would shift points by 0.25 px ~ 0.5 mm).
    src = gt_fusion_input(scene8, tmp_path / "in")
    for vid in range(8):
        name = f"{vid:08d}"
        img = read_image(src / "images" / f"{name}.png")
        write_image(src / "images" / f"{name}.png", img.repeat(2, 0).repeat(2, 1))
        cam = read_cam_txt(src / "cams" / f"{name}_cam.txt")
        K2 = scale_intrinsics(torch.from_numpy(cam.intrinsics), 2.0).numpy()
        write_cam_txt(src / "cams" / f"{name}_cam.txt", K2, cam.extrinsics, cam.depth_min,
                      cam.depth_interval, cam.num_depth, cam.depth_max)
    fuse_depth_maps(src, tmp_path / "h.ply", FusionParams(conf=0.5, min_views=0), QUIET,
                    view_ids=[0, 1])
    gt, box = _gt(scene8)
    xyz = read_ply(tmp_path / "h.ply")["xyz"]
    xyz = xyz[box.contains(xyz)]
    d, i = cKDTree(gt["xyz"]).query(xyz)
    to_surface = np.abs(((xyz - gt["xyz"][i]) * gt["normals"][i]).sum(1))
    assert np.median(to_surface) < 0.01, np.median(to_surface)


@pytest.mark.parametrize("call, argument", [
    (lambda: FusionParams(conf=1.5), "conf must be in [0, 1]"),
    (lambda: FusionParams(reproj_px=0), "reproj_px must be > 0"),
    (lambda: FusionParams(rel_depth=-1), "rel_depth must be > 0"),
    (lambda: FusionParams(rel_depth=float("inf")), "rel_depth must be > 0 and finite"),
    (lambda: FusionParams(reproj_px=float("inf")), "reproj_px must be > 0 and finite"),
    (lambda: FusionParams(min_views=-1), "min_views must be"),
    (lambda: FusionParams(num_src=1.5), "num_src must be"),
    (lambda: FusionParams(min_views=5, num_src=2), "min_views=5 exceeds num_src=2"),
    (lambda: fusion_params("nope"), "preset must be one of"),
    (lambda: FuseSettings(normals=1), "normals must be"),
    (lambda: FuseSettings(device="tpu:x"), "device must be"),
    (lambda: FuseSettings(dtype=torch.int64), "dtype must be"),
    (lambda: FuseSettings(cache_size=0), "cache_size must be an int >= 1"),
    (lambda: FuseSettings(chunk=2.0), "chunk must be an int >= 1"),
    (lambda: FuseSettings(progress=None), "progress must be"),
])
def test_fusion_errors_name_the_field_not_a_flag(call, argument):
    with pytest.raises(ValueError) as info:
        call()
    msg = str(info.value)
    assert msg.startswith(argument) and "--" not in msg, msg


def test_fuse_depth_maps_refuses_swapped_arguments(tmp_path):
    with pytest.raises(TypeError, match="settings must be a FuseSettings"):
        fuse_depth_maps(tmp_path, tmp_path / "c.ply", None, FusionParams())
    with pytest.raises(TypeError, match="params must be a FusionParams"):
        fuse_depth_maps(tmp_path, tmp_path / "c.ply", QUIET)
    assert FuseSettings(device="cpu").device == torch.device("cpu")


def _input_scene(root, views=2):
    """A scene folder as `cvptools synth` writes it, without any inference output."""
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    for v in range(views):
        write_image(root / "images" / f"{v:08d}.png", np.zeros((24, 32, 3)))
        write_cam_txt(root / "cams" / f"{v:08d}_cam.txt", K, np.eye(4), 400.0, 2.5)
    (root / "depths").mkdir()
    (root / "pair.txt").write_text(f"{views}\n0\n1 1 1.0\n1\n1 0 1.0\n")
    return root


def test_an_input_scene_is_named_as_such(tmp_path, capsys):
    from cvptools.cli import main

    scene = _input_scene(tmp_path / "scene_20000")
    with pytest.raises(FileNotFoundError) as err:
        fuse_depth_maps(scene, tmp_path / "c.ply", settings=QUIET)
    text = str(err.value)
    # What it expected, what is missing, what it found, and what to run instead.
    assert "expected depth_est/, confidence/, images/, cams/, pair.txt" in text
    assert "missing depth_est/, confidence/" in text
    assert "found cams/, depths/, images/, pair.txt" in text
    assert "input scene" in text and "cvptools infer" in text
    assert main(["fuse", str(scene), "--out", str(tmp_path / "c.ply")]) == 2
    assert "input scene" in capsys.readouterr().err
    assert not (tmp_path / "c.ply").exists()


def test_unfinished_inference_counts_the_views_found(tmp_path):
    scene = _input_scene(tmp_path / "out" / "s")
    for sub in ("depth_est", "confidence"):
        write_pfm(scene / sub / "00000000.pfm", np.ones((24, 32), np.float32))
    with pytest.raises(FileNotFoundError, match=r"00000001\.pfm: missing for view 1 .*holds 1 "
                                                r"of the 2 views.*resume"):
        fuse_depth_maps(scene, tmp_path / "c.ply", settings=QUIET)
