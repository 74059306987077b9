"""COLMAP models (hand-written bytes/text, round trips) and the conversion to MVSNet layout."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest

from cvptools.data.colmap import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    ColmapPoint3D,
    colmap_to_mvsnet,
    qvec_to_rotmat,
    read_colmap_model,
    rotmat_to_qvec,
    write_colmap_model,
)
from cvptools.data.io import read_pair_txt, write_image
from cvptools.data.scene import MVSScene

H, W = 32, 40


def look_at(center):
    c = np.asarray(center, dtype=np.float64)
    z = -c / np.linalg.norm(c)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, np.cross(z, x), z])
    E[:3, 3] = -E[:3, :3] @ c
    return E


# Azimuths (degrees) of the rig around the origin at radius 10; view 0 is the reference of the
# ranking test. Expected order for it by the piecewise Gaussian (theta0 = 5, sigma 1 / 10):
# 5 deg (g = 1, all points), -5 deg (g = 1, 80 % of the points), 15 deg (0.61), 30 deg (0.044),
# 2 deg (0.011).
AZIMUTHS = [0.0, 30.0, 2.0, 5.0, 15.0, -5.0]
EXPECTED_ORDER_0 = [3, 5, 4, 1, 2]


def make_model(seed=0, camera_model="PINHOLE"):
    """A COLMAP model of a known rig; returns (model, true K list, true E list, points)."""
    rng = np.random.default_rng(seed)
    n_pts = 60
    X = rng.uniform(-0.4, 0.4, size=(n_pts, 3))
    cams, images, Ks, Es = {}, {}, [], []
    for k, az in enumerate(AZIMUTHS):
        a = np.radians(az)
        E = look_at((10 * np.sin(a), 0.0, -10 * np.cos(a)))
        K = np.array([[50.0 + k, 0.0, 19.3 + 0.1 * k], [0.0, 51.0 + k, 15.6], [0.0, 0.0, 1.0]])
        cid = 10 + k
        if camera_model == "PINHOLE" and k % 2:
            params = [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5]  # COLMAP principal point: +0.5
            K[1, 1] = K[0, 0]
            cams[cid] = ColmapCamera(cid, "SIMPLE_PINHOLE", W, H, np.array(params))
        elif camera_model == "PINHOLE":
            params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
            cams[cid] = ColmapCamera(cid, "PINHOLE", W, H, np.array(params))
        else:
            params = [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5, 0.01]
            cams[cid] = ColmapCamera(cid, camera_model, W, H, np.array(params))
        Ks.append(K)
        Es.append(E)
        # image ids in reverse of the name order, to check the renumbering
        iid = 100 - k
        images[iid] = ColmapImage(iid, rotmat_to_qvec(E[:3, :3]), E[:3, 3].copy(), cid,
                                  f"img_{k:02d}.png")
    tracks = {k: [] for k in range(len(AZIMUTHS))}
    points = {}
    for p in range(n_pts):
        views = [k for k in range(len(AZIMUTHS)) if not (k == 5 and p % 5 == 0)]  # 80 %
        pid = 1000 + p
        idx = []
        for k in views:
            idx.append(len(tracks[k]))
            tracks[k].append(pid)
        points[pid] = ColmapPoint3D(pid, X[p], np.array([p % 256, 7, 9], np.uint8), 0.5,
                                    np.array([100 - k for k in views]), np.array(idx))
    for k in range(len(AZIMUTHS)):
        im = images[100 - k]
        pids = np.array(tracks[k], dtype=np.int64)
        Xp = X[pids - 1000]
        pc = Xp @ Es[k][:3, :3].T + Es[k][:3, 3]
        uv = pc @ Ks[k].T
        im.xys = uv[:, :2] / uv[:, 2:] + 0.5  # COLMAP pixel convention
        im.point3D_ids = pids
    return ColmapModel(cams, images, points), Ks, Es, X


def write_images(folder):
    for k in range(len(AZIMUTHS)):
        write_image(folder / f"img_{k:02d}.png", np.full((H, W, 3), k / 10))


def models_equal(a: ColmapModel, b: ColmapModel):
    assert a.cameras.keys() == b.cameras.keys()
    for k, c in a.cameras.items():
        d = b.cameras[k]
        assert (c.model, c.width, c.height) == (d.model, d.width, d.height)
        np.testing.assert_array_equal(c.params, d.params)
    assert a.images.keys() == b.images.keys()
    for k, im in a.images.items():
        jm = b.images[k]
        assert (im.name, im.camera_id) == (jm.name, jm.camera_id)
        np.testing.assert_array_equal(im.qvec, jm.qvec)
        np.testing.assert_array_equal(im.tvec, jm.tvec)
        np.testing.assert_array_equal(im.xys, jm.xys)
        np.testing.assert_array_equal(im.point3D_ids, jm.point3D_ids)
    assert a.points3D.keys() == b.points3D.keys()
    for k, p in a.points3D.items():
        q = b.points3D[k]
        np.testing.assert_array_equal(p.xyz, q.xyz)
        np.testing.assert_array_equal(p.rgb, q.rgb)
        np.testing.assert_array_equal(p.image_ids, q.image_ids)
        np.testing.assert_array_equal(p.point2D_idxs, q.point2D_idxs)
        assert p.error == q.error


# ---------------------------------------------------------------------------------- formats
def test_quaternions():
    rng = np.random.default_rng(3)
    for _ in range(20):
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R *= np.sign(np.linalg.det(R))
        np.testing.assert_allclose(qvec_to_rotmat(rotmat_to_qvec(R)), R, atol=1e-12)
    # 90 deg about z: q = (cos 45, 0, 0, sin 45)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(rotmat_to_qvec(Rz), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    np.testing.assert_allclose(qvec_to_rotmat([1, 0, 0, 1]), Rz, atol=1e-15)


def test_handwritten_binary(tmp_path):
    # cameras.bin: 1 PINHOLE camera (model id 1), width 40, height 32.
    (tmp_path / "cameras.bin").write_bytes(
        struct.pack("<Q", 1) + struct.pack("<iiQQ", 3, 1, 40, 32)
        + struct.pack("<4d", 50.0, 51.0, 20.5, 16.25))
    # images.bin: image 7 with 2 keypoints, the second unmatched (-1).
    (tmp_path / "images.bin").write_bytes(
        struct.pack("<Q", 1) + struct.pack("<i7di", 7, 1.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 3)
        + b"a b.jpg\0" + struct.pack("<Q", 2)
        + struct.pack("<ddq", 1.5, 2.5, 42) + struct.pack("<ddq", 3.0, 4.0, -1))
    # points3D.bin: point 42 seen by image 7 keypoint 0.
    (tmp_path / "points3D.bin").write_bytes(
        struct.pack("<Q", 1) + struct.pack("<Q3d3BdQ", 42, 0.1, 0.2, 3.0, 10, 20, 30, 0.75, 1)
        + struct.pack("<ii", 7, 0))
    m = read_colmap_model(tmp_path)
    c = m.cameras[3]
    assert (c.model, c.width, c.height) == ("PINHOLE", 40, 32)
    np.testing.assert_array_equal(c.params, [50.0, 51.0, 20.5, 16.25])
    np.testing.assert_array_equal(c.intrinsics(), [[50, 0, 20.0], [0, 51, 15.75], [0, 0, 1]])
    im = m.images[7]
    assert im.name == "a b.jpg" and im.camera_id == 3
    np.testing.assert_array_equal(im.tvec, [1, 2, 3])
    np.testing.assert_array_equal(im.xys, [[1.5, 2.5], [3.0, 4.0]])
    np.testing.assert_array_equal(im.point3D_ids, [42, -1])
    p = m.points3D[42]
    np.testing.assert_array_equal(p.xyz, [0.1, 0.2, 3.0])
    np.testing.assert_array_equal(p.rgb, [10, 20, 30])
    assert p.error == 0.75 and p.image_ids.tolist() == [7] and p.point2D_idxs.tolist() == [0]
    # the writer produces the same bytes
    out = tmp_path / "w"
    write_colmap_model(out, m, binary=True)
    for n in ("cameras", "images", "points3D"):
        assert (out / f"{n}.bin").read_bytes() == (tmp_path / f"{n}.bin").read_bytes(), n
    (tmp_path / "points3D.bin").write_bytes((tmp_path / "points3D.bin").read_bytes()[:-3])
    with pytest.raises(ValueError, match=r"points3D\.bin: truncated"):
        read_colmap_model(tmp_path)


def test_handwritten_text(tmp_path):
    (tmp_path / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "# Number of cameras: 2\n"
        "1 SIMPLE_PINHOLE 40 32 50 20.5 16\n"
        "2 PINHOLE 40 32 50 52 20 16\n")
    (tmp_path / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        "1 1 0 0 0 0 0 5 1 a.png\n"
        "10.5 12.5 3 11 11 -1\n"
        "2 0.7071067811865476 0 0.7071067811865476 0 1 0 5 2 b.png\n"
        "\n")
    (tmp_path / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "3 0 0 1 255 0 0 0.1 1 0\n")
    m = read_colmap_model(tmp_path)
    np.testing.assert_array_equal(m.cameras[1].intrinsics(), [[50, 0, 20], [0, 50, 15.5],
                                                              [0, 0, 1]])
    assert m.images[1].point3D_ids.tolist() == [3, -1] and m.images[2].xys.shape == (0, 2)
    np.testing.assert_allclose(m.images[2].rotation, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],
                               atol=1e-15)
    assert m.points3D[3].image_ids.tolist() == [1]
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 40 32 50 52 20\n")
    with pytest.raises(ValueError, match=r"cameras\.txt:1: PINHOLE needs 4 parameters"):
        read_colmap_model(tmp_path)


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip(tmp_path, binary):
    model, *_ = make_model()
    write_colmap_model(tmp_path, model, binary=binary)
    models_equal(read_colmap_model(tmp_path), model)
    # COLMAP's sparse/ folder holding 0/ is accepted
    write_colmap_model(tmp_path / "sparse" / "0", model, binary=binary)
    models_equal(read_colmap_model(tmp_path / "sparse"), model)


@pytest.mark.parametrize("binary", [True, False])
def test_image_of_a_camera_the_model_lacks_is_refused_naming_both_files(tmp_path, binary):
    model, *_ = make_model()
    first = min(model.images)
    model.images[first].camera_id = max(model.cameras) + 7
    write_colmap_model(tmp_path, model, binary=binary)
    ext = "bin" if binary else "txt"
    with pytest.raises(ValueError, match=rf"images\.{ext}: image {first} .* uses camera "
                                         rf"{max(model.cameras) + 7}, which .*cameras\.{ext}"):
        read_colmap_model(tmp_path)


def test_missing_model(tmp_path):
    with pytest.raises(FileNotFoundError, match="no COLMAP model"):
        read_colmap_model(tmp_path)
    (tmp_path / "cameras.bin").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="incomplete"):
        read_colmap_model(tmp_path)


# ---------------------------------------------------------------------------------- conversion
def brute_force_scores(X, centers, tracks, theta0=5.0, s1=1.0, s2=10.0):
    V = len(centers)
    S = np.zeros((V, V))
    for p, views in enumerate(tracks):
        for i in views:
            for j in views:
                if i == j:
                    continue
                a, b = centers[i] - X[p], centers[j] - X[p]
                th = np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
                s = s1 if th <= theta0 else s2
                S[i, j] += np.exp(-((th - theta0) ** 2) / (2 * s * s))
    return S


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_to_mvsnet(tmp_path, binary):
    model, Ks, Es, X = make_model()
    write_colmap_model(tmp_path / "sparse", model, binary=binary)
    write_images(tmp_path / "imgs")
    scene = colmap_to_mvsnet(tmp_path / "sparse", tmp_path / "imgs", tmp_path / "out",
                             num_src=4)
    assert isinstance(scene, MVSScene) and scene.num_views == len(AZIMUTHS)
    for k in range(len(AZIMUTHS)):  # names sorted: view k is img_k
        cam = scene.cam_file(k)
        np.testing.assert_allclose(cam.intrinsics, Ks[k], atol=1e-6, rtol=0)
        np.testing.assert_allclose(cam.extrinsics, Es[k], atol=1e-6, rtol=0)
        # the cvptools K maps a point to COLMAP's keypoint minus 0.5 (pixel-centre conventions)
        im = model.images[100 - k]
        pc = X[im.point3D_ids - 1000] @ cam.extrinsics[:3, :3].T + cam.extrinsics[:3, 3]
        uv = pc @ cam.intrinsics.T
        np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], im.xys - 0.5, atol=1e-6)
        # depth range: 1 / 99 percentiles of the observed points' depths, relaxed by 10 %
        lo, hi = np.percentile(pc[:, 2], [1, 99])
        assert cam.depth_min == pytest.approx(0.9 * lo) and cam.depth_max == pytest.approx(
            1.1 * hi)
        assert cam.num_depth == 192
        assert (tmp_path / "out" / "images" / f"{k:08d}.png").read_bytes() == (
            tmp_path / "imgs" / f"img_{k:02d}.png").read_bytes()
    pairs = read_pair_txt(tmp_path / "out" / "pair.txt")
    assert [s for s, _ in pairs[0]] == EXPECTED_ORDER_0[:4]
    centers = np.stack([-E[:3, :3].T @ E[:3, 3] for E in Es])
    tracks = [[k for k in range(len(AZIMUTHS)) if not (k == 5 and p % 5 == 0)]
              for p in range(len(X))]
    S = brute_force_scores(X, centers, tracks)
    for ref, srcs in pairs.items():
        order = [j for j in np.argsort(-S[ref], kind="stable") if j != ref][:4]
        assert [s for s, _ in srcs] == order
        for s, score in srcs:
            assert score == pytest.approx(S[ref, s], rel=1e-9)
    names = (tmp_path / "out" / "image_names.txt").read_text().split("\n")
    assert names[0] == "0 img_00.png"
    # a second run needs overwrite; with it, symlinks replace the copies
    with pytest.raises(ValueError, match="overwrite"):
        colmap_to_mvsnet(tmp_path / "sparse", tmp_path / "imgs", tmp_path / "out")
    colmap_to_mvsnet(tmp_path / "sparse", tmp_path / "imgs", tmp_path / "out", link="symlink",
                     overwrite=True)
    link = tmp_path / "out" / "images" / "00000002.png"
    assert link.is_symlink() and link.resolve() == (tmp_path / "imgs" / "img_02.png").resolve()


def test_distortion_refused(tmp_path):
    model, *_ = make_model(camera_model="SIMPLE_RADIAL")
    write_colmap_model(tmp_path / "sparse", model, binary=True)
    write_images(tmp_path / "imgs")
    with pytest.raises(ValueError, match=r"SIMPLE_RADIAL.*distortion.*image_undistorter"):
        colmap_to_mvsnet(tmp_path / "sparse", tmp_path / "imgs", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_wrong_image_size_refused(tmp_path):
    model, *_ = make_model()
    write_colmap_model(tmp_path / "sparse", model, binary=False)
    write_images(tmp_path / "imgs")
    write_image(tmp_path / "imgs" / "img_03.png", np.zeros((H // 2, W // 2, 3)))
    with pytest.raises(ValueError, match=r"img_03\.png: image is 20x16 but its COLMAP camera"):
        colmap_to_mvsnet(tmp_path / "sparse", tmp_path / "imgs", tmp_path / "out")
    (tmp_path / "imgs" / "img_03.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"img_03\.png"):
        colmap_to_mvsnet(tmp_path / "sparse", tmp_path / "imgs", tmp_path / "out")


def test_cli(tmp_path):
    model, *_ = make_model()
    write_colmap_model(tmp_path / "sparse", model, binary=True)
    write_images(tmp_path / "imgs")
    out = tmp_path / "scene"
    r = subprocess.run(
        [sys.executable, "-m", "cvptools", "colmap2mvs", str(tmp_path / "sparse"),
         str(tmp_path / "imgs"), str(out), "--num-src", "3", "--quiet"],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "wrote 6 views" in r.stdout
    assert all(len(v) == 3 for v in read_pair_txt(out / "pair.txt").values())
    assert MVSScene(out).num_views == 6
    r = subprocess.run(
        [sys.executable, "-m", "cvptools", "colmap2mvs", str(tmp_path / "nope"),
         str(tmp_path / "imgs"), str(tmp_path / "x")],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "nope" in lines[0] and lines[0].startswith("cvptools colmap2mvs")


# ---------------------------------------------------------------------------------- bad input
def _text_model(folder, points="3 0 0 1 255 0 0 0.1 1 0\n"):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text("1 PINHOLE 40 32 50 52 20 16\n")
    (folder / "images.txt").write_text("1 1 0 0 0 0 0 5 1 a.png\n10.5 12.5 3\n")
    (folder / "points3D.txt").write_text("# points\n" + points)
    return folder


@pytest.mark.parametrize("line,needle", [
    ("3 0 0 1 300 0 0 0.1 1 0", "colour 300 out of range"),
    ("3 0 0 1 -1 0 0 0.1 1 0", "colour -1 out of range"),
    ("3 0 0 1 1 2 3 0.1 9223372036854775808 0", "track entry 9223372036854775808 out of range"),
    ("3 0 0 1 1 2 3 0.1 1 -5", "track entry -5 out of range"),
    ("-3 0 0 1 1 2 3 0.1 1 0", "point id -3 out of range"),
    ("3 0 0 1 1 2 3 0.1 1 0\n3 0 0 2 1 2 3 0.1 1 0", "point 3 appears twice"),
])
def test_text_values_out_of_range_name_file_and_line(tmp_path, line, needle):
    folder = _text_model(tmp_path / "m", line + "\n")
    with pytest.raises(ValueError) as info:
        read_colmap_model(folder)
    msg = str(info.value)
    assert "points3D.txt:" in msg and needle in msg, msg


def test_binary_count_beyond_the_file_names_the_byte(tmp_path):
    model, *_ = make_model()
    write_colmap_model(tmp_path, model, binary=True)
    data = bytearray((tmp_path / "points3D.bin").read_bytes())
    data[:8] = struct.pack("<Q", 2**64 - 1)
    (tmp_path / "points3D.bin").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"points3D\.bin: truncated .* points announced.* at "
                                         r"byte 0"):
        read_colmap_model(tmp_path)


def _convert_broken(tmp_path, change, **kwargs):
    """Convert ``make_model()`` after ``change(model)``; returns the ValueError's message."""
    model, *_ = make_model()
    change(model)
    write_colmap_model(tmp_path / "sparse", model, binary=False)
    write_images(tmp_path / "imgs")
    (tmp_path / "secret.png").write_bytes((tmp_path / "imgs" / "img_00.png").read_bytes())
    with pytest.raises(ValueError) as info:
        colmap_to_mvsnet(tmp_path / "sparse", tmp_path / "imgs", tmp_path / "out", **kwargs)
    assert not (tmp_path / "out").exists(), sorted((tmp_path / "out").rglob("*"))
    return str(info.value)


def _set(attr_path, value):
    def change(model):
        kind, key, name = attr_path
        obj = getattr(model, kind)[key]
        arr = np.array(getattr(obj, name), dtype=np.float64)
        arr[0] = value
        setattr(obj, name, arr)
    return change


BAD_CONVERSIONS = {
    "num_depth_0": (lambda m: None, {"num_depth": 0}, "num_depth must be an int >= 1"),
    "relax_nan": (lambda m: None, {"relax": float("nan")}, "relax must be in [0, 1)"),
    "num_src_0": (lambda m: None, {"num_src": 0}, "num_src must be an int >= 1"),
    "fx_zero": (_set(("cameras", 10, "params"), 0.0), {}, "camera 10: focal lengths fx=0"),
    "fx_negative": (_set(("cameras", 10, "params"), -50.0), {}, "fx=-50"),
    "f_nan": (_set(("cameras", 11, "params"), np.nan), {}, "camera 11: parameters"),
    "tvec_nan": (_set(("images", 100, "tvec"), np.nan), {}, "image img_00.png: tvec"),
    "qvec_zero": (lambda m: setattr(m.images[100], "qvec", np.zeros(4)), {},
                  "image img_00.png: qvec"),
    "parent_name": (lambda m: setattr(m.images[100], "name", "../secret.png"), {},
                    "'../secret.png' points outside the image folder"),
    "absolute_name": (lambda m: None, {}, "points outside the image folder"),
    "duplicate_name": (lambda m: setattr(m.images[99], "name", "./img_00.png"), {},
                       "name the same file"),
}


@pytest.mark.parametrize("case", sorted(BAD_CONVERSIONS))
def test_conversion_validates_everything_before_writing(tmp_path, case):
    change, kwargs, needle = BAD_CONVERSIONS[case]
    if case == "absolute_name":
        def change(m):
            m.images[100].name = str(tmp_path / "secret.png")
    msg = _convert_broken(tmp_path, change, **kwargs)
    assert needle in msg, msg
