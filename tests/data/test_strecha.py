"""The Strecha ``.camera`` reader, the rig depth-range rule and the Strecha importer.

Truths: hand-written camera files of an analytic rig (cameras on a circle aimed at the
origin, so every principal ray passes through it and the target projects to the principal
point), the half-pixel resizing rule written out, and the real fountain-P11 files where present
(its ``images/K.txt`` holds the same ``K`` as the camera files).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from fuzzing import apply_edits, check_read, edits
from hypothesis import HealthCheck, given, settings

from cvptools.data.calibrated import principal_ray_depths, rig_depth_ranges
from cvptools.data.io import read_cam_txt, read_pair_txt, write_image
from cvptools.data.strecha import read_strecha_camera, read_strecha_views, strecha_to_mvsnet

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "fountain-P11"
K0 = np.array([[50.0, 0.0, 19.5], [0.0, 52.0, 15.5], [0.0, 0.0, 1.0]])
RADIUS = 8.0


def aimed_rotation(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation (columns = camera x, y, z axes) of a camera at ``center``
    looking at ``target`` with world -z shown downwards."""
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(np.array([0.0, 0.0, -1.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)


def camera_text(K, R, C, w=40, h=32, dist=(0, 0, 0)) -> str:
    rows = [*K, dist, *R, C]
    return "".join(" ".join(repr(float(x)) for x in r) + " \n" for r in rows) + f"{w} {h}\n"


def ring(n: int = 4, step: float = 20.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(R, C)`` of ``n`` cameras on a circle of radius 8 about the z axis, aimed at 0."""
    out = []
    for k in range(n):
        a = math.radians(step * k)
        C = RADIUS * np.array([math.cos(a), math.sin(a), 0.0])
        out.append((aimed_rotation(C, np.zeros(3)), C))
    return out


def write_set(root: Path, cams, size=(32, 40)) -> Path:
    rng = np.random.default_rng(0)
    for k, (R, C) in enumerate(cams):
        name = f"{k:04d}.jpg"
        write_image(root / "images" / name, rng.random((*size, 3)))
        p = root / "gt_dense_cameras" / f"{name}.camera"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(camera_text(K0, R, C, size[1], size[0]))
    return root


# ---------------------------------------------------------------------------------- reader
def test_reader_gives_the_projection_k_rt_x_minus_c(tmp_path):
    C = np.array([3.0, -2.0, 1.0])
    target = np.array([0.5, 1.0, -0.5])
    R = aimed_rotation(C, target)
    p = tmp_path / "a.jpg.camera"
    p.write_text(camera_text(K0, R, C))
    cam = read_strecha_camera(p)
    assert (cam.width, cam.height) == (40, 32)
    np.testing.assert_allclose(cam.center, C)
    E = cam.extrinsics

    def project(X):
        x = K0 @ (E[:3, :3] @ X + E[:3, 3])
        return x[:2] / x[2], x[2]

    # the aimed-at point lies on the principal ray: principal point, depth = distance
    uv, z = project(target)
    np.testing.assert_allclose(uv, [19.5, 15.5], atol=1e-12)
    assert z == pytest.approx(np.linalg.norm(target - C))
    # a step delta along the camera's x axis (column 0 of R) at depth d: fx * delta / d px
    uv, _ = project(target + 0.25 * R[:, 0])
    assert uv[0] - 19.5 == pytest.approx(50.0 * 0.25 / np.linalg.norm(target - C))
    assert uv[1] == pytest.approx(15.5)


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace("50.0", "-50.0", 1), r"a\.camera:1: intrinsic .*fx"),
    (lambda t: "\n".join(t.splitlines()[:5]), r"a\.camera:6: missing row 6 of 9"),
    (lambda t: t.replace("40 32", "40.5 32"), r"a\.camera:9: image size"),
    (lambda t: t.replace("40 32", "40 0"), r"a\.camera:9: image size"),
    (lambda t: t.replace("19.5", "nan", 1), r"a\.camera:1: 'nan' is not a decimal"),
    (lambda t: t + "1 2 3\n", r"a\.camera:10: unexpected content"),
])
def test_reader_errors_name_the_file_and_line(tmp_path, edit, match):
    R, C = ring(1)[0]
    p = tmp_path / "a.camera"
    p.write_text(edit(camera_text(K0, R, C)))
    with pytest.raises(ValueError, match=match):
        read_strecha_camera(p)


def test_reader_refuses_a_rotation_that_is_not_one(tmp_path):
    R, C = ring(1)[0]
    p = tmp_path / "a.camera"
    p.write_text(camera_text(K0, 1.1 * R, C))
    with pytest.raises(ValueError, match=r"a\.camera:5: rotation R .*orthonormal"):
        read_strecha_camera(p)
    p.write_text(camera_text(K0, R * np.array([1.0, 1.0, -1.0]), C))  # a reflection
    with pytest.raises(ValueError, match=r"a\.camera:5: rotation R .*det"):
        read_strecha_camera(p)
    with pytest.raises(FileNotFoundError, match="nothing.camera"):
        read_strecha_camera(tmp_path / "nothing.camera")


# ---------------------------------------------------------------------------------- depth
def test_principal_rays_of_an_aimed_ring_meet_at_the_centre():
    cams = ring(5, step=25.0)
    C = np.stack([c for _, c in cams])
    axes = np.stack([R[:, 2] for R, _ in cams])
    t = principal_ray_depths(C, axes)
    off = ~np.eye(5, dtype=bool)
    np.testing.assert_allclose(t[off], RADIUS, rtol=1e-12)
    assert np.isnan(np.diag(t)).all()
    ranges, dist = rig_depth_ranges(C, axes, ratio=2.0)
    np.testing.assert_allclose(dist, RADIUS)
    np.testing.assert_allclose(ranges, [[RADIUS / 2, RADIUS * 2]] * 5)


def test_rig_rule_skips_near_parallel_pairs_and_refuses_a_parallel_rig():
    C = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    axes = np.array([[0.0, 0, 1], [0.0, 0, 1], [0.0, 0, 1]])
    assert np.isnan(principal_ray_depths(C, axes)).all()
    with pytest.raises(ValueError, match="view 0: no other camera's principal ray"):
        rig_depth_ranges(C, axes)
    # two cameras whose rays meet behind one of them give no distance either
    axes = np.array([[0.0, 0, 1], [math.sin(0.3), 0, -math.cos(0.3)], [0.0, 0, 1]])
    assert np.isnan(principal_ray_depths(C, axes)[0, 1])


# ---------------------------------------------------------------------------------- import
def test_import_writes_rig_depth_ranges_and_baseline_pairs(tmp_path):
    cams = ring(4)
    # a fifth camera at camera 0's centre, turned a little: no baseline to camera 0
    R0, C0 = cams[0]
    a = math.radians(3.0)
    twist = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    cams.append((R0 @ twist, C0.copy()))
    src = write_set(tmp_path / "set", cams)
    scene = strecha_to_mvsnet(src, tmp_path / "out", num_src=3)
    assert scene.num_views == 5
    pairs = read_pair_txt(tmp_path / "out" / "pair.txt")
    assert 4 not in [s for s, _ in pairs[0]] and 0 not in [s for s, _ in pairs[4]]
    # the neighbours 20 degrees away (camera 4 sits at camera 0's centre) before camera 3
    assert set([s for s, _ in pairs[1]][:2]) <= {0, 2, 4}
    for v in range(4):
        cam = read_cam_txt(tmp_path / "out" / "cams" / f"{v:08d}_cam.txt")
        assert cam.depth_min == pytest.approx(RADIUS / 2)
        assert cam.depth_max == pytest.approx(RADIUS * 2)
        assert cam.num_depth == 192
    names = (tmp_path / "out" / "image_names.txt").read_text().split()
    assert names[:4] == ["0", "0000.jpg", "1", "0001.jpg"]
    assert (tmp_path / "out" / "images" / "00000000.jpg").read_bytes() == (
        src / "images" / "0000.jpg").read_bytes()


def test_downscaled_intrinsics_project_a_world_point_to_the_scaled_pixel(tmp_path):
    src = write_set(tmp_path / "set", ring(3))
    strecha_to_mvsnet(src, tmp_path / "out", size=(16, 20))
    full = read_strecha_camera(src / "gt_dense_cameras" / "0001.jpg.camera")
    small = read_cam_txt(tmp_path / "out" / "cams" / "00000001_cam.txt")
    X = np.array([0.7, -0.4, 0.3])
    E = full.extrinsics

    def pix(K):
        x = K @ (E[:3, :3] @ X + E[:3, 3])
        return x[:2] / x[2]

    u, v = pix(full.intrinsics)
    # the image shrinks by 0.5: pixel centre c maps to 0.5 (c + 0.5) - 0.5
    np.testing.assert_allclose(pix(small.intrinsics), [0.5 * (u + 0.5) - 0.5,
                                                       0.5 * (v + 0.5) - 0.5], atol=1e-12)
    np.testing.assert_allclose(small.extrinsics, E)
    from cvptools.data.scene import image_file_size

    assert image_file_size(tmp_path / "out" / "images" / "00000001.png") == (16, 20)
    strecha_to_mvsnet(src, tmp_path / "out2", max_size=20)
    assert image_file_size(tmp_path / "out2" / "images" / "00000000.png") == (16, 20)


def test_import_refuses_bad_sets_naming_the_file(tmp_path):
    src = write_set(tmp_path / "a", ring(3))
    (src / "images" / "0002.jpg").unlink()
    with pytest.raises(FileNotFoundError, match=r"0002\.jpg\.camera: its image 0002\.jpg"):
        strecha_to_mvsnet(src, tmp_path / "o1")
    src = write_set(tmp_path / "b", ring(3))  # cameras say 40x32
    write_image(src / "images" / "0000.jpg", np.zeros((30, 40, 3)))
    with pytest.raises(ValueError, match=r"0000\.jpg: image is 40x30 but .* says 40x32"):
        strecha_to_mvsnet(src, tmp_path / "o2")
    src = write_set(tmp_path / "c", ring(3))
    p = src / "gt_dense_cameras" / "0001.jpg.camera"
    R, C = ring(3)[1]
    p.write_text(camera_text(K0, R, C, dist=(0.1, 0, 0)))
    with pytest.raises(ValueError, match=r"0001\.jpg\.camera:4: radial distortion"):
        strecha_to_mvsnet(src, tmp_path / "o3")
    with pytest.raises(ValueError, match="size=.* and max_size=.*: give one"):
        strecha_to_mvsnet(write_set(tmp_path / "d", ring(3)), tmp_path / "o4", size=(16, 20),
                          max_size=20)
    with pytest.raises(FileNotFoundError, match=r"no \*\.camera file"):
        strecha_to_mvsnet(tmp_path / "a" / "images", tmp_path / "o5")
    with pytest.raises(ValueError, match="depth_range"):
        strecha_to_mvsnet(write_set(tmp_path / "e", ring(3)), tmp_path / "o6",
                          depth_range=(5.0, 1.0))


# ---------------------------------------------------------------------------------- real set
@pytest.mark.skipif(not REAL.is_dir(), reason=f"fountain-P11 not present at {REAL}")
def test_real_fountain_cameras():
    views = read_strecha_views(REAL)
    assert len(views) == 11 and all((v.width, v.height) == (3072, 2048) for v in views)
    K = np.loadtxt(REAL / "images" / "K.txt")
    for v in views:
        np.testing.assert_allclose(v.intrinsics, K, atol=1e-9)
    C = np.stack([v.center for v in views])
    axes = np.stack([v.principal_axis for v in views])
    ranges, dist = rig_depth_ranges(C, axes)
    # the photographer walked an arc ~8-11 m from the fountain, 1.4-2.1 m between shots
    assert (dist > 7).all() and (dist < 12).all()
    steps = np.linalg.norm(np.diff(C, axis=0), axis=1)
    assert (steps > 1.3).all() and (steps < 2.1).all()


# ---------------------------------------------------------------------------------- fuzzing
FUZZ = settings(max_examples=150, deadline=2000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(changes=edits(6, ("set", "cut", "ins")))
def test_fuzz_camera_reader_raises_only_documented_errors(tmp_path, changes):
    R, C = ring(1)[0]
    data = apply_edits(camera_text(K0, R, C).encode(), changes)
    p = tmp_path / "fuzz.jpg.camera"
    p.write_bytes(data)
    check_read(read_strecha_camera, p, len(data))
