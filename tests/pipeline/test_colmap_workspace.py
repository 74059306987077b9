"""COLMAP dense workspaces from depth maps, and COLMAP depth maps back.

Truths: a synthetic scene's exact GT depths and cameras (written as the "estimates"), an
analytic plane, COLMAP's projection and fusion back-projection written out by hand from its
documented camera model, and, where the ``colmap`` binary is installed, COLMAP's own
``stereo_fusion`` checked against the scene's GT points.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from cvptools.data.colmap import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    read_colmap_model,
    write_colmap_model,
)
from cvptools.data.colmap_dense import read_colmap_array, write_colmap_array
from cvptools.data.io import (
    read_cam_txt,
    read_image,
    read_pfm,
    write_cam_txt,
    write_image,
    write_pair_txt,
    write_pfm,
)
from cvptools.data.ply import read_ply
from cvptools.geometry.camera import Camera, look_at
from cvptools.pipeline.colmap_workspace import (
    PIXEL_CONVENTIONS,
    colmap_workspace_depth_path,
    read_colmap_depth_maps,
    write_colmap_workspace,
)


def _quat_to_R(q) -> np.ndarray:
    """Rotation of a unit Hamilton quaternion ``(w, x, y, z)`` (COLMAP's ``qvec``)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _colmap_KRt(model, image_id: int):
    """``K, R, t`` of an image of a COLMAP model, straight from the stored parameters."""
    im = model.images[image_id]
    cam = model.cameras[im.camera_id]
    assert cam.model == "PINHOLE"
    fx, fy, cx, cy = cam.params
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return K, _quat_to_R(im.qvec), np.asarray(im.tvec, dtype=np.float64)


def _gt_result(scene: Path, out: Path) -> Path:
    """A scene's exact GT depths as an inference output (confidence 1)."""
    for sub in ("images", "cams"):
        shutil.copytree(scene / sub, out / sub)
    shutil.copy(scene / "pair.txt", out / "pair.txt")
    for p in sorted((scene / "depths").glob("*.pfm")):
        d = read_pfm(p)
        write_pfm(out / "depth_est" / p.name, d)
        write_pfm(out / "confidence" / p.name, np.ones_like(d))
    return out


@pytest.fixture(scope="module")
def gt_result(scene3, tmp_path_factory) -> Path:
    """The 3-view scene's exact GT depths as an inference output (confidence 1)."""
    return _gt_result(scene3, tmp_path_factory.mktemp("gt3") / "res")


@pytest.fixture(scope="module")
def workspaces(gt_result, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ws")
    return {c: write_colmap_workspace(gt_result, root / c, pixel_convention=c).root
            for c in PIXEL_CONVENTIONS}


# ---------------------------------------------------------------------------------- layout
def test_layout_and_cfg_files(workspaces, scene3):
    ws = workspaces["dense"]
    names = [f"{v:08d}.png" for v in range(3)]
    assert sorted(p.name for p in (ws / "images").iterdir()) == names
    assert sorted(p.name for p in (ws / "sparse").iterdir()) == [
        "cameras.bin", "images.bin", "points3D.bin"]
    for kind in ("depth", "normal"):
        assert sorted(p.name for p in (ws / "stereo" / f"{kind}_maps").iterdir()) == sorted(
            f"{n}.{t}.bin" for n in names for t in ("geometric", "photometric"))
    assert (ws / "stereo" / "consistency_graphs").is_dir()
    assert (ws / "stereo" / "fusion.cfg").read_text() == "".join(n + "\n" for n in names)
    from cvptools.data.io import read_pair_txt

    pairs = read_pair_txt(scene3 / "pair.txt")
    lines = (ws / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert lines[0::2] == names
    assert lines[1::2] == [", ".join(f"{s:08d}.png" for s, _ in pairs[v]) for v in range(3)]
    # The images are the result's images, unchanged (same size as the depth maps).
    for v in range(3):
        np.testing.assert_array_equal(read_image(ws / "images" / names[v]),
                                      read_image(scene3 / "images" / names[v]))


def test_depth_and_cameras_read_back_exactly(workspaces, scene3):
    for conv, ws in workspaces.items():
        maps = read_colmap_depth_maps(ws, pixel_convention=conv)
        assert list(maps) == [f"{v:08d}.png" for v in range(3)]
        for v in range(3):
            m = maps[f"{v:08d}.png"]
            gt = read_pfm(scene3 / "depths" / f"{v:08d}.pfm")
            assert m.view_id == v
            np.testing.assert_array_equal(m.depth, np.where(gt > 0, gt, 0))
            cam = read_cam_txt(scene3 / "cams" / f"{v:08d}_cam.txt")
            np.testing.assert_allclose(m.camera.intrinsics[0].numpy(), cam.intrinsics,
                                       rtol=0, atol=1e-12)
            np.testing.assert_allclose(m.camera.extrinsics[0].numpy(), cam.extrinsics,
                                       rtol=0, atol=1e-9)
            assert (m.camera.height, m.camera.width) == gt.shape
        # Both depth kinds hold the same map.
        photo = read_colmap_depth_maps(ws, "photometric", pixel_convention=conv)
        for name, m in photo.items():
            np.testing.assert_array_equal(m.depth, maps[name].depth)


@pytest.mark.parametrize("conv", sorted(PIXEL_CONVENTIONS))
def test_world_points_project_to_the_same_pixel(workspaces, scene3, conv):
    model = read_colmap_model(workspaces[conv] / "sparse")
    X = read_ply(scene3 / "points.ply")["xyz"][::50]
    for v in range(3):
        K, R, t = _colmap_KRt(model, v + 1)
        x = (X @ R.T + t) @ K.T
        x = x[:, :2] / x[:, 2:]
        cam = read_cam_txt(scene3 / "cams" / f"{v:08d}_cam.txt")
        u = (X @ cam.extrinsics[:3, :3].T + cam.extrinsics[:3, 3]) @ cam.intrinsics.T
        u = u[:, :2] / u[:, 2:]
        # COLMAP's pixel coordinates = cvptools' + the convention's offset (0 for dense).
        np.testing.assert_allclose(x, u + PIXEL_CONVENTIONS[conv], rtol=0, atol=1e-8)


def test_colmap_fusion_backprojection_is_cvptools_geometry(workspaces, scene3):
    """COLMAP's fusion puts pixel (col, row) at depth d at inv(P) (col d, row d, d, 1): with
    the dense convention that is exactly cvptools' back-projection, with the sparse one it is
    half a pixel off."""
    v = 1
    gt = torch.from_numpy(read_pfm(scene3 / "depths" / f"{v:08d}.pfm")).double()
    cam = read_cam_txt(scene3 / "cams" / f"{v:08d}_cam.txt")
    camera = Camera(torch.from_numpy(cam.intrinsics)[None],
                    torch.from_numpy(cam.extrinsics)[None], *gt.shape)
    X_cv = camera.unproject(gt[None])[0].numpy()  # (H, W, 3)
    rows, cols = np.nonzero(gt.numpy() > 0)
    d = gt.numpy()[rows, cols]
    err = {}
    for conv, ws in workspaces.items():
        K, R, t = _colmap_KRt(read_colmap_model(ws / "sparse"), v + 1)
        P = np.eye(4)
        P[:3] = K @ np.concatenate([R, t[:, None]], 1)
        h = np.stack([cols * d, rows * d, d, np.ones_like(d)], 1)
        X_colmap = (h @ np.linalg.inv(P).T)[:, :3]
        err[conv] = np.linalg.norm(X_colmap - X_cv[rows, cols], axis=1) / d
    assert err["dense"].max() < 1e-9
    # Half a pixel diagonally: 0.5 * sqrt(2) / f of the depth (f ~ 289 px here).
    f = cam.intrinsics[0, 0]
    np.testing.assert_allclose(err["sparse"], 0.5 * np.sqrt(2) / f, rtol=0.02)


def test_sparse_model_tracks_are_consistent(workspaces, scene3):
    for conv, ws in workspaces.items():
        model = read_colmap_model(ws / "sparse")
        assert sorted(model.images) == [1, 2, 3] and sorted(model.cameras) == [1, 2, 3]
        for c in model.cameras.values():
            assert (c.model, c.width, c.height) == ("PINHOLE", 160, 128)
        assert len(model.points3D) > 500
        shared = np.zeros((4, 4), dtype=int)
        for pid, p in model.points3D.items():
            assert len(p.image_ids) >= 2
            for iid, idx in zip(p.image_ids, p.point2D_idxs):
                im = model.images[int(iid)]
                assert im.point3D_ids[idx] == pid
                K, R, t = _colmap_KRt(model, int(iid))
                x = K @ (R @ p.xyz + t)
                np.testing.assert_allclose(im.xys[idx], x[:2] / x[2], atol=1e-6)
            for a in p.image_ids:
                for b in p.image_ids:
                    shared[a, b] += a != b
        # Every keypoint belongs to a point, and every pair of this rig's views overlaps.
        for im in model.images.values():
            assert (im.point3D_ids > 0).all()
        assert (shared[1:, 1:] + np.eye(3, dtype=int) > 0).all()
        # Points lie on the GT surface: their depth in view 0 matches the GT depth map.
        gt0 = read_pfm(scene3 / "depths" / "00000000.pfm")
        K, R, t = _colmap_KRt(model, 1)
        checked = 0
        for pid in list(model.points3D)[:200]:
            p = model.points3D[pid]
            if 1 in p.image_ids.tolist():
                idx = p.point2D_idxs[p.image_ids.tolist().index(1)]
                u, v = model.images[1].xys[idx] - PIXEL_CONVENTIONS[conv]
                if abs(u - round(u)) < 1e-9 and abs(v - round(v)) < 1e-9:  # a grid pixel
                    z = (R @ p.xyz + t)[2]
                    assert abs(z - gt0[int(round(v)), int(round(u))]) < 1e-3
                    checked += 1
        assert checked > 100


def test_normals_face_the_camera(workspaces, scene3):
    ws = workspaces["dense"]
    for v in range(3):
        n = read_colmap_array(colmap_workspace_depth_path(ws, f"{v:08d}.png", kind="normal"))
        d = read_pfm(scene3 / "depths" / f"{v:08d}.pfm")
        cam = read_cam_txt(scene3 / "cams" / f"{v:08d}_cam.txt")
        H, W = d.shape
        uu, vv = np.meshgrid(np.arange(W), np.arange(H))
        rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(cam.intrinsics).T
        valid = d > 0
        np.testing.assert_allclose(np.linalg.norm(n[valid], axis=-1), 1.0, atol=1e-5)
        assert ((n * rays).sum(-1)[valid] < 0).all()
        assert (n[~valid] == 0).all()


# ---------------------------------------------------------------------------------- plane
#: The analytic plane: unit normal and offset, n . X = c (scene units).
PLANE_N = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
PLANE_C = 0.4


def plane_result(root: Path, size=(40, 48), confidence=None, hole=True) -> Path:
    """A 3-view inference output of the plane ``PLANE_N . X = PLANE_C``, depths analytic.

    View 0 has a hole (depth 0) at rows 10..15, columns 20..27 and a NaN at (2, 3).
    """
    H, W = size
    K = np.array([[60.0, 0, 21.3], [0, 61.0, 18.7], [0, 0, 1]])
    rng = np.random.default_rng(1)
    centers = [(0.0, -3.0, 8.0), (1.5, -3.0, 8.0), (-1.5, -2.5, 8.5)]
    for v, c in enumerate(centers):
        E = look_at(torch.tensor(c, dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
                    torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)).numpy()
        R, t = E[:3, :3], E[:3, 3]
        C = -R.T @ t
        uu, vv = np.meshgrid(np.arange(W), np.arange(H))
        rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T  # z = 1
        rw = rays @ R  # world directions R^T r
        depth = (PLANE_C - PLANE_N @ C) / (rw @ PLANE_N)
        if v == 0 and hole:
            depth[10:16, 20:28] = 0.0
            depth[2, 3] = np.nan
        write_pfm(root / "depth_est" / f"{v:08d}.pfm", depth.astype(np.float32))
        conf = np.ones((H, W), np.float32) if confidence is None else confidence[v]
        write_pfm(root / "confidence" / f"{v:08d}.pfm", conf)
        write_image(root / "images" / f"{v:08d}.png", rng.random((H, W, 3)))
        write_cam_txt(root / "cams" / f"{v:08d}_cam.txt", K, E, 5.0, 0.05, 192)
    write_pair_txt(root / "pair.txt", {0: [(1, 2.0), (2, 1.0)], 1: [(0, 2.0), (2, 1.0)],
                                       2: [(0, 1.0), (1, 1.0)]})
    return root


def test_plane_normals_are_analytic(tmp_path):
    res = plane_result(tmp_path / "res")
    ws = write_colmap_workspace(res, tmp_path / "ws").root
    cam = read_cam_txt(res / "cams" / "00000000_cam.txt")
    R = cam.extrinsics[:3, :3]
    n = read_colmap_array(ws / "stereo" / "normal_maps" / "00000000.png.geometric.bin")
    d = read_colmap_array(ws / "stereo" / "depth_maps" / "00000000.png.geometric.bin")
    assert n.shape == (40, 48, 3) and d.shape == (40, 48)
    valid = d > 0
    assert valid.sum() == 40 * 48 - 6 * 8 - 1 and d[2, 3] == 0 and (d[10:16, 20:28] == 0).all()
    # Expected: the plane's normal in the camera frame, turned towards the camera.
    n_cam = R @ PLANE_N
    C = -R.T @ cam.extrinsics[:3, 3]
    if PLANE_N @ C - PLANE_C < 0:
        n_cam = -n_cam
    pad = np.pad(valid, 1, constant_values=True)
    whole = valid & pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    np.testing.assert_allclose(n[whole], np.broadcast_to(n_cam, n[whole].shape), atol=2e-4)
    # Pixels next to a missing one face the camera; missing ones are 0.
    uu, vv = np.meshgrid(np.arange(48), np.arange(40))
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(cam.intrinsics).T
    facing = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    edge = valid & ~whole
    assert edge.sum() == 2 * (6 + 8) + 4  # around the 6x8 hole and the NaN pixel
    np.testing.assert_allclose(n[edge], facing[edge], atol=1e-6)
    assert (n[~valid] == 0).all()
    # Every written normal points towards the camera.
    assert ((n * rays).sum(-1)[valid] < 0).all()


def test_confidence_threshold_and_invalid_depths(tmp_path):
    conf = [np.ones((40, 48), np.float32) for _ in range(3)]
    conf[0][:5, :] = 0.3
    conf[0][5, 0] = np.nan
    res = plane_result(tmp_path / "res", confidence=conf)
    dmap = read_pfm(res / "depth_est" / "00000000.pfm")
    for threshold, cut in ((0.5, True), (0.3, False), (0.0, False)):
        ws = write_colmap_workspace(res, tmp_path / f"ws{threshold}",
                                    min_confidence=threshold).root
        d = read_colmap_depth_maps(ws)["00000000.png"].depth
        assert (d[:5] > 0).sum() == (0 if cut else 5 * 48 - 1)  # (2, 3) is NaN
        assert d[5, 0] == 0  # NaN confidence
        assert d[2, 3] == 0 and (d[10:16, 20:28] == 0).all()  # NaN and missing depth
        keep = np.isfinite(dmap) & (dmap > 0) & np.isfinite(conf[0]) & (conf[0] >= threshold)
        np.testing.assert_array_equal(d, np.where(keep, dmap, 0))


def test_image_larger_than_depth_map(tmp_path):
    """An image twice the depth map's size: the workspace holds it at the depth's size, with
    the intrinsics rescaled by the half-pixel rule (fx / 2, (cx + 0.5) / 2 - 0.5)."""
    res = plane_result(tmp_path / "res", hole=False)
    K = np.array([[120.0, 0, 43.1], [0, 122.0, 37.9], [0, 0, 1]])
    for v in range(3):
        cam = read_cam_txt(res / "cams" / f"{v:08d}_cam.txt")
        write_cam_txt(res / "cams" / f"{v:08d}_cam.txt", K, cam.extrinsics, 5.0, 0.05, 192)
        write_image(res / "images" / f"{v:08d}.png", np.full((80, 96, 3), 0.5))
    ws = write_colmap_workspace(res, tmp_path / "ws").root
    assert read_image(ws / "images" / "00000000.png").shape == (40, 48, 3)
    c = read_colmap_model(ws / "sparse").cameras[1]
    assert (c.width, c.height) == (48, 40)
    np.testing.assert_allclose(c.params, [60.0, 61.0, 21.3, 18.7], atol=1e-12)


def test_overwrite(tmp_path):
    res = plane_result(tmp_path / "res")
    ws = tmp_path / "ws"
    write_colmap_workspace(res, ws)
    stale = ws / "stereo" / "depth_maps" / "00000009.png.geometric.bin"
    write_colmap_array(stale, np.ones((2, 2)))
    (ws / "images" / "00000009.png").write_bytes(b"")
    with pytest.raises(ValueError, match="not empty; pass overwrite=True"):
        write_colmap_workspace(res, ws)
    write_colmap_workspace(res, ws, overwrite=True)
    assert not stale.exists() and not (ws / "images" / "00000009.png").exists()
    assert len(read_colmap_depth_maps(ws)) == 3


@pytest.mark.parametrize("kwargs, match", [
    ({"min_confidence": 1.5}, "min_confidence must be"),
    ({"min_confidence": float("nan")}, "min_confidence must be"),
    ({"num_src": 0}, "num_src must be an int >= 1"),
    ({"sparse_points": 2.5}, "sparse_points must be an int >= 1"),
    ({"pixel_convention": "corner"}, "pixel_convention must be one of"),
])
def test_bad_arguments(tmp_path, kwargs, match):
    res = plane_result(tmp_path / "res")
    with pytest.raises(ValueError, match=match):
        write_colmap_workspace(res, tmp_path / "ws", **kwargs)
    assert not (tmp_path / "ws").exists()


def test_bad_inputs_name_the_file(tmp_path):
    res = plane_result(tmp_path / "res")
    (res / "confidence" / "00000001.pfm").unlink()
    with pytest.raises(FileNotFoundError, match="00000001.pfm"):
        write_colmap_workspace(res, tmp_path / "ws")
    res = plane_result(tmp_path / "res2")
    write_pfm(res / "confidence" / "00000002.pfm", np.ones((4, 4), np.float32))
    with pytest.raises(ValueError, match="view 2: confidence is"):
        write_colmap_workspace(res, tmp_path / "ws2")
    res = plane_result(tmp_path / "res3")
    cam = read_cam_txt(res / "cams" / "00000000_cam.txt")
    K = cam.intrinsics.copy()
    K[0, 1] = 0.5
    write_cam_txt(res / "cams" / "00000000_cam.txt", K, cam.extrinsics, 5.0, 0.05, 192)
    with pytest.raises(ValueError, match="00000000_cam.txt: K has skew"):
        write_colmap_workspace(res, tmp_path / "ws3")
    with pytest.raises(FileNotFoundError):
        write_colmap_workspace(tmp_path / "nothing", tmp_path / "ws4")


# ---------------------------------------------------------------------------------- reading
def _hand_workspace(root: Path) -> Path:
    """A COLMAP-made-like workspace: an 80x64 image whose depth map is 40x32 (COLMAP's
    max_image_size), a second image without depth map."""
    cams = {1: ColmapCamera(1, "PINHOLE", 80, 64, np.array([100.0, 110.0, 40.0, 32.0])),
            2: ColmapCamera(2, "SIMPLE_PINHOLE", 80, 64, np.array([90.0, 41.0, 30.0]))}
    images = {5: ColmapImage(5, np.array([1.0, 0, 0, 0]), np.array([0.0, 0, 2]), 1, "a.jpg"),
              6: ColmapImage(6, np.array([1.0, 0, 0, 0]), np.array([1.0, 0, 2]), 2,
                             "00000003.png")}
    write_colmap_model(root / "sparse", ColmapModel(cams, images, {}))
    d = np.full((32, 40), 3.0)
    d[0, 0], d[0, 1] = -1.0, 0.0
    write_colmap_array(root / "stereo" / "depth_maps" / "a.jpg.geometric.bin", d)
    write_colmap_array(root / "stereo" / "depth_maps" / "00000003.png.photometric.bin",
                       np.ones((64, 80)))
    return root


@pytest.mark.parametrize("conv", sorted(PIXEL_CONVENTIONS))
def test_read_colmap_made_workspace(tmp_path, conv):
    ws = _hand_workspace(tmp_path / "ws")
    maps = read_colmap_depth_maps(ws, pixel_convention=conv)
    assert list(maps) == ["a.jpg"]
    m = maps["a.jpg"]
    assert m.view_id is None and m.depth.shape == (32, 40)
    assert m.depth[0, 0] == 0 and m.depth[0, 1] == 0 and m.depth[1, 1] == 3.0
    o = PIXEL_CONVENTIONS[conv]
    # COLMAP scales fx, cx (fy, cy) by the width (height) ratio: 0.5 here.
    np.testing.assert_allclose(m.camera.intrinsics[0].numpy(),
                               [[50.0, 0, 20.0 - o], [0, 55.0, 16.0 - o], [0, 0, 1]])
    assert (m.camera.height, m.camera.width) == (32, 40)
    photo = read_colmap_depth_maps(ws, "photometric", pixel_convention=conv)
    assert list(photo) == ["00000003.png"] and photo["00000003.png"].view_id == 3
    np.testing.assert_allclose(photo["00000003.png"].camera.intrinsics[0].numpy(),
                               [[90.0, 0, 41.0 - o], [0, 90.0, 30.0 - o], [0, 0, 1]])
    np.testing.assert_allclose(photo["00000003.png"].camera.extrinsics[0, :3, 3].numpy(),
                               [1.0, 0, 2])


def test_read_refuses(tmp_path):
    ws = _hand_workspace(tmp_path / "ws")
    with pytest.raises(ValueError, match="input_type must be one of"):
        read_colmap_depth_maps(ws, "fused")
    with pytest.raises(ValueError, match="pixel_convention must be one of"):
        read_colmap_depth_maps(ws, pixel_convention="x")
    write_colmap_array(ws / "stereo" / "depth_maps" / "a.jpg.geometric.bin",
                       np.ones((32, 40, 3)))
    with pytest.raises(ValueError, match="a.jpg.geometric.bin: expected a depth map"):
        read_colmap_depth_maps(ws)
    (ws / "stereo" / "depth_maps" / "a.jpg.geometric.bin").unlink()
    with pytest.raises(FileNotFoundError, match="no geometric depth map"):
        read_colmap_depth_maps(ws)
    with pytest.raises(FileNotFoundError, match="COLMAP"):
        read_colmap_depth_maps(tmp_path / "empty")


def test_depth_metrics_on_read_back_maps(workspaces, scene3):
    """The read-back maps plug into the depth metrics: exact GT gives zero error."""
    from cvptools.pipeline.evaluate import depth_metrics

    for name, m in read_colmap_depth_maps(workspaces["dense"]).items():
        gt = read_pfm(scene3 / "depths" / name.replace(".png", ".pfm"))
        r = depth_metrics(m.depth, gt)
        assert r["mae"] == 0.0 and r["coverage"] == 1.0


# ---------------------------------------------------------------------------------- COLMAP
@pytest.mark.slow
@pytest.mark.skipif(shutil.which("colmap") is None,
                    reason="the colmap binary is not on PATH (e.g. apt-get install colmap)")
def test_colmap_stereo_fusion_matches_gt(scene8, tmp_path):
    """COLMAP's own fusion of a written workspace (GT depths of an 8-view synthetic scene)
    lands on the GT surface; the sparse convention lands half a pixel off."""
    res = _gt_result(scene8, tmp_path / "res")
    bounds = np.array(json.loads((scene8 / "scene.json").read_text())["bounds"])
    from scipy.spatial import cKDTree

    tree = cKDTree(read_ply(scene8 / "points.ply")["xyz"])
    median = {}
    for conv in PIXEL_CONVENTIONS:
        ws = write_colmap_workspace(res, tmp_path / conv, pixel_convention=conv).root
        ply = ws / "fused.ply"
        run = subprocess.run(
            ["colmap", "stereo_fusion", "--workspace_path", str(ws), "--workspace_format",
             "COLMAP", "--input_type", "geometric", "--output_path", str(ply),
             "--StereoFusion.num_threads", "1"],
            capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
        X = read_ply(ply)["xyz"]
        inside = ((X >= bounds[0]) & (X <= bounds[1])).all(1)
        assert inside.sum() > 1000
        dist, _ = tree.query(X[inside])
        median[conv] = float(np.median(dist))
        if conv == "dense":
            # GT points lie on a 0.5 mm grid: a point on the surface is within ~0.35 mm of
            # one; COLMAP takes the median of the pixels' points (float32).
            assert np.percentile(dist, 99) < 0.45, np.percentile(dist, [50, 90, 99])
    assert median["sparse"] > median["dense"] + 0.25, median
