"""MVSScene against a tiny hand-built scene: dots rendered at known 3D points' projections."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from cvptools.data.io import write_cam_txt, write_image, write_pair_txt, write_pfm
from cvptools.data.scene import MVSScene, build_sample

H, W = 48, 64
SIGMA = 1.6  # dot radius (px, original resolution)


def look_at(center, target=(0.0, 0.0, 0.0)):
    """World-to-camera 4x4 of a camera at ``center`` looking at ``target`` (OpenCV axes)."""
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, y, z])
    E[:3, 3] = -E[:3, :3] @ c
    return E


def project(K, E, X):
    pc = X @ E[:3, :3].T + E[:3, 3]
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:], pc[:, 2]


def render_dots(K, E, X, h=H, w=W, sigma=SIGMA):
    """Float image with a Gaussian dot at each projection (pixel centres at integers)."""
    uv, _ = project(K, E, X)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w))
    for u, v in uv:
        img += np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma**2))
    return np.repeat(np.clip(img, 0, 1)[..., None], 3, axis=2)


def make_rig(num_views=4, seed=0):
    """Cameras on an arc at radius 10 around the origin and 4 points well apart in every view."""
    rng = np.random.default_rng(seed)
    K = np.array([[120.0, 0.0, 31.7], [0.0, 121.0, 23.2], [0.0, 0.0, 1.0]])
    angles = np.radians(np.linspace(-12, 12, num_views))
    Es = [look_at((10 * np.sin(a), 0.4 * k - 0.6, -10 * np.cos(a)))
          for k, a in enumerate(angles)]
    for _ in range(1000):
        X = rng.uniform(-2.0, 2.0, size=(4, 3)) * [1.0, 0.6, 1.0]
        ok = True
        for E in Es:
            uv, _ = project(K, E, X)
            d = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + np.eye(4) * 1e9
            margin = np.minimum.reduce([uv[:, 0], W - 1 - uv[:, 0], uv[:, 1], H - 1 - uv[:, 1]])
            ok &= d.min() > 16 and margin.min() > 4 * SIGMA
        if ok:
            return K, Es, X
    raise AssertionError("could not place the dots")


def write_scene(root, num_views=4, depth=True, seed=0, ext=".png", sizes=None):
    """An MVSNet-layout scene in ``root``; returns (K list, E list, X)."""
    K, Es, X = make_rig(num_views, seed)
    Ks = []
    for v, E in enumerate(Es):
        h, w = (H, W) if sizes is None else sizes[v]
        Kv = K.copy()
        if (h, w) != (H, W):  # same camera, image of another size (half-pixel rule)
            sx, sy = w / W, h / H
            Kv[0] *= sx
            Kv[1] *= sy
            Kv[0, 2] += 0.5 * (sx - 1)
            Kv[1, 2] += 0.5 * (sy - 1)
        Ks.append(Kv)
        write_image(root / "images" / f"{v:08d}{ext}", render_dots(Kv, E, X, h, w))
        write_cam_txt(root / "cams" / f"{v:08d}_cam.txt", Kv, E, 8.0, 0.05)
        if depth:
            vv, uu = np.mgrid[0:h, 0:w]
            d = 9.0 + 0.01 * uu + 0.1 * vv  # distinct values to check the resampling
            d[0, 0] = 0.0  # invalid
            d[1, 1] = np.nan  # invalid
            write_pfm(root / "depths" / f"{v:08d}.pfm", d.astype(np.float32))
    pairs = {v: [(u, 1.0 / (1 + abs(u - v))) for u in sorted(range(num_views),
                                                             key=lambda u: abs(u - v)) if u != v]
             for v in range(num_views)}
    write_pair_txt(root / "pair.txt", pairs)
    return Ks, Es, X


def dot_centroids(img, uv, radius=4.0, iterations=3):
    """Intensity-weighted centroid of each dot in ``img (3, H, W)`` near each ``uv``.

    A disc of ``radius`` px is re-centred on the estimate a few times, so the result does not
    lean towards the starting guess ``uv``.
    """
    g = img.mean(0).numpy().astype(np.float64)
    vv, uu = np.mgrid[0:g.shape[0], 0:g.shape[1]]
    out = []
    for u, v in uv:
        cu, cv = float(np.round(u)), float(np.round(v))
        for _ in range(iterations):
            w = g * (((uu - cu) ** 2 + (vv - cv) ** 2) <= radius**2)
            cu, cv = (w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()
        out.append([cu, cv])
    return np.array(out)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    truth = write_scene(root)
    return root, truth


def test_open_and_metadata(scene_dir):
    root, (Ks, Es, X) = scene_dir
    s = MVSScene(root)
    assert s.view_ids == [0, 1, 2, 3] and s.num_views == 4 and len(s) == 4
    assert s.image_size() == (H, W)
    assert s.depth_range(1) == (8.0, 8.0 + 192 * 0.05)
    assert MVSScene(root, num_depth=100).depth_range(1) == (8.0, 13.0)
    assert s.source_views(0, 2) == [1, 2]
    assert s.source_views(0, 5) == [1, 2, 3, 1, 2]  # repeated best-first
    with pytest.raises(ValueError, match="3 source views, 5 requested"):
        s.source_views(0, 5, repeat=False)
    cam = s.load_camera(2)
    assert cam.intrinsics.dtype == torch.float32 and cam.image_size == (H, W)
    assert cam.batch_shape == ()
    np.testing.assert_allclose(cam.extrinsics.numpy(), Es[2], atol=1e-6)
    img = s.load_image(0)
    assert img.shape == (3, H, W) and img.dtype == torch.float32
    assert 0 <= float(img.min()) and float(img.max()) <= 1
    d = s.load_depth(3)
    assert d.shape == (H, W) and float(d[5, 7]) == pytest.approx(9.0 + 0.07 + 0.5)
    with pytest.raises(ValueError, match="view_id 9"):
        s.load_image(9)


@pytest.mark.parametrize("size", [None, 0.5, 0.75, (36, 40)])
@pytest.mark.parametrize("crop", [None, (3, 5, 20, 24)])
def test_sample_projects_points_onto_dots(scene_dir, size, crop):
    root, (Ks, Es, X) = scene_dir
    s = MVSScene(root)
    item = s.sample(1, 2, size=size, crop=crop)
    V = 3
    th, tw = {None: (H, W), 0.5: (24, 32), 0.75: (36, 48), (36, 40): (36, 40)}[size]
    if crop is not None:
        th, tw = crop[2], crop[3]
    assert item["images"].shape == (V, 3, th, tw) and item["images"].dtype == torch.float32
    assert item["intrinsics"].shape == (V, 3, 3) and item["intrinsics"].dtype == torch.float32
    assert item["extrinsics"].shape == (V, 4, 4)
    assert item["view_ids"].tolist() == [1, 0, 2] and item["view_ids"].dtype == torch.int64
    assert item["depth_min"].shape == () and float(item["depth_min"]) == 8.0
    assert float(item["depth_max"]) == pytest.approx(8.0 + 192 * 0.05)
    assert item["depth"].shape == (th, tw) and item["mask"].dtype == torch.bool
    assert item["scene"] == root.name
    for k in range(V):
        K = item["intrinsics"][k].double().numpy()
        E = item["extrinsics"][k].double().numpy()
        uv, _ = project(K, E, X)
        inside = ((uv[:, 0] > 4) & (uv[:, 0] < tw - 5) & (uv[:, 1] > 4) & (uv[:, 1] < th - 5))
        if crop is None:
            assert inside.sum() >= 3
        if not inside.any():
            continue
        c = dot_centroids(item["images"][k], uv[inside])
        err = np.abs(c - uv[inside]).max()
        assert err < 0.03, (k, err)
        if size == 0.5 and crop is None:
            # The naive rescale cx' = s cx (kornia's) is off by (s - 1) / 2 = -0.25 px: the
            # test can tell the two apart.
            Kn = Ks[item["view_ids"][k]].copy()
            Kn[:2] *= 0.5
            uvn, _ = project(Kn, E, X[inside])
            assert np.abs(dot_centroids(item["images"][k], uvn) - uvn).max() > 0.15


def test_sample_depth_nearest_and_mask(scene_dir):
    root, _ = scene_dir
    s = MVSScene(root)
    full = s.load_depth(1).numpy()
    item = s.sample(1, 1)
    assert not item["mask"][0, 0] and not item["mask"][1, 1] and item["mask"][5, 5]
    item = s.sample(1, 1, size=(36, 40))
    d = item["depth"].numpy()
    # nearest-exact with the half-pixel mapping: source index floor((i + 0.5) * in / out)
    ii = np.floor((np.arange(36) + 0.5) * H / 36).astype(int)
    jj = np.floor((np.arange(40) + 0.5) * W / 40).astype(int)
    np.testing.assert_array_equal(d, full[np.ix_(ii, jj)])
    expect_mask = np.isfinite(d) & (d > 0)
    np.testing.assert_array_equal(item["mask"].numpy(), expect_mask)
    item = s.sample(1, 1, crop=(2, 3, 10, 12))
    np.testing.assert_array_equal(item["depth"].numpy(), full[2:12, 3:15])
    item = s.sample(1, 1, depth_range=(7.5, 12.5))
    assert (float(item["depth_min"]), float(item["depth_max"])) == (7.5, 12.5)


def test_scene_without_depth_and_mixed_sizes(tmp_path):
    write_scene(tmp_path, num_views=3, depth=False, sizes=[(H, W), (H // 2, W // 2), (H, W)])
    s = MVSScene(tmp_path)
    assert s.load_depth(0) is None
    with pytest.raises(ValueError, match="differ in size"):
        s.image_size()
    assert s.image_size(1) == (H // 2, W // 2)
    item = s.sample(0, 2)  # the half-size source view is resized to the reference's size
    assert "depth" not in item and "mask" not in item
    assert item["images"].shape == (3, 3, H, W)
    K, Es, X = make_rig(3)
    uv, _ = project(item["intrinsics"][1].double().numpy(), Es[1], X)
    # The upsampled dot is twice as wide: a wider disc, more re-centring.
    c = dot_centroids(item["images"][1], uv, radius=7.0, iterations=10)
    assert np.abs(c - uv).max() < 0.05


def test_jpeg_scene(tmp_path):
    write_scene(tmp_path, num_views=2, depth=False, ext=".jpg")
    s = MVSScene(tmp_path)
    assert s.view(0).image_path.name == "00000000.jpg"
    item = s.sample(0, 1, size=0.5)
    K, Es, X = make_rig(2)
    uv, _ = project(item["intrinsics"][0].double().numpy(), Es[0], X)
    assert np.abs(dot_centroids(item["images"][0], uv) - uv).max() < 0.1  # JPEG artefacts


@pytest.mark.filterwarnings("ignore:.*not listed in pair.txt")
def test_validation_errors(tmp_path):
    write_scene(tmp_path, num_views=3, depth=False)
    (tmp_path / "cams" / "00000002_cam.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"00000002_cam\.txt"):
        MVSScene(tmp_path)
    write_scene(tmp_path, num_views=3, depth=False)
    (tmp_path / "images" / "00000001.png").unlink()
    with pytest.raises(ValueError, match=r"pair\.txt:\d+: names view 1 .* no image"):
        MVSScene(tmp_path)
    write_scene(tmp_path, num_views=3, depth=False)
    write_pair_txt(tmp_path / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s = MVSScene(tmp_path)
    assert s.view_ids == [0, 1] and any("not listed in pair.txt" in str(x.message) for x in w)
    (tmp_path / "cams" / "00000000_cam.txt").write_text("extrinsic\n1 0 0\n")
    with pytest.raises(ValueError, match=r"00000000_cam\.txt:2: expected 4 numbers"):
        MVSScene(tmp_path)
    with pytest.raises(FileNotFoundError, match="scene folder not found"):
        MVSScene(tmp_path / "nothing")


def test_build_sample_checks():
    img = np.zeros((8, 8, 3), np.float32)
    K, E = np.eye(3), np.eye(4)
    with pytest.raises(ValueError, match="depth range"):
        build_sample([img], [K], [E], 5.0, 4.0, [0])
    with pytest.raises(ValueError, match="crop"):
        build_sample([img], [K], [E], 1.0, 4.0, [0], crop=(4, 4, 8, 8))
    with pytest.raises(ValueError, match="one entry per view"):
        build_sample([img, img], [K], [E], 1.0, 4.0, [0])
