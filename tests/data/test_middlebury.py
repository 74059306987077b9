"""The Middlebury ``*_par.txt`` and bounding-box readers, the box depth rule and the importer.

Truths: hand-written par files of an analytic rig (cameras on a circle aimed at the origin:
the target projects to the principal point, a step along the camera's x axis moves the pixel
by ``fx * step / depth``), brute-force depths of a dense grid in the box, the half-pixel
resizing rule written out, and the real temple / dino files where present (their rings hold
one pair of photographs from the same centre: templeSR0001 and templeSR0011).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from fuzzing import apply_edits, check_read, edits
from hypothesis import HealthCheck, given, settings

from cvptools.data.calibrated import box_depth_ranges, select_source_views, visible_views
from cvptools.data.io import read_cam_txt, read_pair_txt, write_image
from cvptools.data.middlebury import (
    middlebury_to_mvsnet,
    read_middlebury_bbox,
    read_middlebury_par,
    read_middlebury_views,
)

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
K0 = np.array([[60.0, 0.0, 19.5], [0.0, 61.0, 15.5], [0.0, 0.0, 1.0]])
BOX = np.array([[-0.1, -0.08, -0.05], [0.12, 0.1, 0.06]])
README = """Some data set

The (tight) bounding box for the model is
(-0.1 -0.08 -0.05)
(0.12 0.1 0.06)
"""


def aimed(center: np.ndarray, target=None, roll: float = 0.0) -> np.ndarray:
    """World-to-camera ``(4, 4)`` of a camera at ``center`` looking at ``target`` (default the
    origin), turned by ``roll`` radians about its optical axis."""
    target = np.zeros(3) if target is None else target
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(np.array([0.0, 0.0, -1.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ center
    return E


def ring(n: int = 4, step: float = 25.0, radius: float = 0.6) -> list[np.ndarray]:
    return [aimed(radius * np.array([math.cos(math.radians(step * k)),
                                     math.sin(math.radians(step * k)), 0.2]))
            for k in range(n)]


def par_line(name: str, E: np.ndarray, K=K0) -> str:
    nums = [*K.ravel(), *E[:3, :3].ravel(), *E[:3, 3]]
    return name + " " + " ".join(repr(float(x)) for x in nums)


def write_set(root: Path, Es, size=(32, 40), readme=README) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    lines = [str(len(Es))]
    for k, E in enumerate(Es):
        name = f"setSR{k + 1:04d}.png"
        write_image(root / name, rng.random((*size, 3)))
        lines.append(par_line(name, E))
    (root / "setSR_par.txt").write_text("\n".join(lines) + "\n")
    if readme is not None:
        (root / "README.txt").write_text(readme)
    return root


# ---------------------------------------------------------------------------------- readers
def test_par_reader_gives_x_equals_k_r_x_plus_t(tmp_path):
    C = np.array([0.5, -0.3, 0.2])
    target = np.array([0.02, 0.01, -0.03])
    root = write_set(tmp_path, [aimed(C, target)])
    (cam,) = read_middlebury_par(root / "setSR_par.txt")
    assert cam.name == "setSR0001.png" and cam.line == 2

    def project(X):
        x = cam.intrinsics @ (cam.extrinsics[:3, :3] @ X + cam.extrinsics[:3, 3])
        return x[:2] / x[2]

    d = np.linalg.norm(target - C)
    np.testing.assert_allclose(project(target), [19.5, 15.5], atol=1e-12)
    x_axis = cam.extrinsics[0, :3]
    np.testing.assert_allclose(project(target + 0.01 * x_axis),
                               [19.5 + 60.0 * 0.01 / d, 15.5], atol=1e-12)


@pytest.mark.parametrize("edit, err, match", [
    (lambda t: t.replace("2\n", "3\n", 1), ValueError, r"_par\.txt:4: the first line "
                                                        r"announces 3 images, the file has 2"),
    (lambda t: t.replace("60.0", "-60.0", 1), ValueError, r"_par\.txt:2: K.*fx"),
    (lambda t: t.replace(" 1.0 ", " inf ", 1), ValueError, r"_par\.txt:2: 'inf' is not"),
    (lambda t: t.replace("setSR0002.png", "../setSR0002.png"), ValueError,
     r"_par\.txt:3: image name '\.\./setSR0002\.png'"),
    (lambda t: t.replace("setSR0002.png", "setSR0001.png"), ValueError,
     r"_par\.txt:3: image 'setSR0001\.png' already on line 2"),
    (lambda t: t.replace("setSR0002.png", "missing.png"), FileNotFoundError,
     r"_par\.txt:3: image .*missing\.png not found"),
    (lambda t: t.rsplit(" ", 1)[0], ValueError, r"_par\.txt:3: expected 21 numbers, found 20"),
])
def test_par_reader_errors_name_the_file_and_line(tmp_path, edit, err, match):
    root = write_set(tmp_path, ring(2))
    p = root / "setSR_par.txt"
    p.write_text(edit(p.read_text()).rstrip("\n"))
    with pytest.raises(err, match=match):
        read_middlebury_par(p)


def test_par_reader_refuses_a_scaled_rotation(tmp_path):
    E = ring(1)[0].copy()
    E[:3, :3] *= 1.01
    root = write_set(tmp_path, [E])
    with pytest.raises(ValueError, match=r"_par\.txt:2: rotation R.*orthonormal"):
        read_middlebury_par(root / "setSR_par.txt")


def test_bbox_reader(tmp_path):
    p = tmp_path / "README.txt"
    p.write_text(README.replace("(0.12 0.1 0.06)", "(0.12, 0.1, 0.06)"))
    np.testing.assert_allclose(read_middlebury_bbox(p), BOX)
    p.write_text(README.replace("(0.12 0.1 0.06)", "(-0.12 0.1 0.06)"))  # corners mixed
    np.testing.assert_allclose(read_middlebury_bbox(p),
                               [[-0.12, -0.08, -0.05], [-0.1, 0.1, 0.06]])
    p.write_text(README.replace("(0.12 0.1 0.06)", "(0.12 0.1)"))
    with pytest.raises(ValueError, match=r"README\.txt:5: expected 3 numbers"):
        read_middlebury_bbox(p)
    p.write_text(README.replace("(0.12 0.1 0.06)\n", ""))
    with pytest.raises(ValueError, match=r"README\.txt:3: expected two corners"):
        read_middlebury_bbox(p)
    p.write_text("no box here\n")
    with pytest.raises(ValueError, match=r"README\.txt:1: no line mentions"):
        read_middlebury_bbox(p)


# ---------------------------------------------------------------------------------- depth
def test_box_depth_range_equals_brute_force_over_the_box():
    Es = np.stack(ring(5, step=40.0))
    margin = 0.05
    ranges = box_depth_ranges(BOX, Es, margin)
    g = [np.linspace(BOX[0, k], BOX[1, k], 21) for k in range(3)]
    X = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)  # corners included
    for v, E in enumerate(Es):
        z = X @ E[2, :3] + E[2, 3]
        span = z.max() - z.min()
        np.testing.assert_allclose(ranges[v], [z.min() - margin * span,
                                               z.max() + margin * span], rtol=1e-12)
    rng = np.random.default_rng(0)
    P = BOX[0] + rng.random((2000, 3)) * (BOX[1] - BOX[0])
    z = np.einsum("vj,nj->vn", Es[:, 2, :3], P) + Es[:, 2, 3][:, None]
    assert ((z >= ranges[:, :1]) & (z <= ranges[:, 1:])).all()


def test_box_behind_a_camera_is_refused():
    E = aimed(np.array([0.0, 0.0, 0.02]), target=np.array([1.0, 0.0, 0.02]))  # inside the box
    with pytest.raises(ValueError, match="cam0: the box reaches depth"):
        box_depth_ranges(BOX, E[None], names=["cam0"])


# ---------------------------------------------------------------------------------- pairs
def test_zero_baseline_pairs_are_refused():
    Es = ring(4)
    # view 4: view 0's centre, upside down (the gantry's second visit of a viewpoint)
    C0 = -Es[0][:3, :3].T @ Es[0][:3, 3]
    Es.append(aimed(C0, roll=math.pi))
    Es = np.stack(Es)
    K = np.stack([K0] * len(Es))
    centers = np.stack([-E[:3, :3].T @ E[:3, 3] for E in Es])
    grid = np.stack(np.meshgrid(*[np.linspace(BOX[0, k], BOX[1, k], 3) for k in range(3)],
                                indexing="ij"), -1).reshape(-1, 3)
    tracks = visible_views(grid, K, Es, [(32, 40)] * len(Es))
    dist = np.full(len(Es), 0.63)
    pairs = select_source_views(centers, grid, tracks, dist, num_src=4, min_baseline=0.02)
    assert 4 not in [s for s, _ in pairs[0]] and 0 not in [s for s, _ in pairs[4]]
    loose = select_source_views(centers, grid, tracks, dist, num_src=4, min_baseline=0.0)
    assert 4 in [s for s, _ in loose[0]]  # a score > 0: only the baseline rule drops it
    with pytest.raises(ValueError, match="view 0: no source view"):  # two photos, one centre
        select_source_views(centers[[0, 4]], grid, [np.array([0, 1])] * len(grid), dist[:2])


def test_visible_views_is_the_projection_inside_the_image():
    E = aimed(np.array([0.0, -1.0, 0.0]))
    X = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, -2.0, 0.0]])  # centre, aside, behind
    # 0.4 m aside at 1 m depth: 60 * 0.4 = 24 px from the centre, inside a 40 px-wide image
    # only when the principal point is left of 16: use two principal points
    K_left = K0.copy()
    K_left[0, 2] = 5.0
    tracks = visible_views(X, np.stack([K0, K_left]), np.stack([E, E]), [(32, 40)] * 2)
    assert [t.tolist() for t in tracks] == [[0, 1], [1], []]


# ---------------------------------------------------------------------------------- import
def test_import_end_to_end_with_downscaling(tmp_path):
    Es = ring(4)
    C0 = -Es[0][:3, :3].T @ Es[0][:3, 3]
    Es.append(aimed(C0, roll=math.pi))
    src = write_set(tmp_path / "set", Es)
    scene = middlebury_to_mvsnet(src, tmp_path / "out", size=(16, 20), num_src=3)
    assert scene.num_views == 5 and scene.image_size() == (16, 20)
    pairs = read_pair_txt(tmp_path / "out" / "pair.txt")
    assert 4 not in [s for s, _ in pairs[0]]
    ranges = box_depth_ranges(BOX, np.stack(Es), 0.05)
    X = np.array([0.03, -0.02, 0.01])
    for v in range(5):
        cam = read_cam_txt(tmp_path / "out" / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_allclose([cam.depth_min, cam.depth_max], ranges[v], rtol=1e-12)
        x_full = K0 @ (Es[v][:3, :3] @ X + Es[v][:3, 3])
        x_small = cam.intrinsics @ (cam.extrinsics[:3, :3] @ X + cam.extrinsics[:3, 3])
        uv = x_full[:2] / x_full[2]
        np.testing.assert_allclose(x_small[:2] / x_small[2], 0.5 * (uv + 0.5) - 0.5,
                                   atol=1e-12)
    # the par file itself is accepted as SRC, and an explicit box replaces the README's
    (src / "README.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"README\.txt"):
        middlebury_to_mvsnet(src, tmp_path / "o2")
    middlebury_to_mvsnet(src / "setSR_par.txt", tmp_path / "o2", bbox=BOX * 2)
    cam = read_cam_txt(tmp_path / "o2" / "cams" / "00000000_cam.txt")
    np.testing.assert_allclose([cam.depth_min, cam.depth_max],
                               box_depth_ranges(BOX * 2, np.stack(Es))[0])
    with pytest.raises(ValueError, match="exists and is not empty"):
        middlebury_to_mvsnet(src, tmp_path / "o2", bbox=BOX)


# ---------------------------------------------------------------------------------- real sets
@pytest.mark.parametrize("folder", ["templeSparseRing", "dinoSparseRing"])
def test_real_middlebury_sets(folder):
    root = REAL / folder
    if not root.is_dir():
        pytest.skip(f"{folder} not present at {root}")
    views = read_middlebury_views(root)
    assert len(views) == 16 and all((v.height, v.width) == (480, 640) for v in views)
    box = read_middlebury_bbox(root / "README.txt")
    E = np.stack([v.extrinsics for v in views])
    K = np.stack([v.intrinsics for v in views])
    centre = box.mean(0)
    # the object is photographed: its box centre projects into every image
    assert all(len(t) == 16 for t in visible_views(centre[None], K, E, [(480, 640)] * 16))
    ranges = box_depth_ranges(box, E)
    assert ((ranges[:, 0] > 0.4) & (ranges[:, 1] < 0.8)).all()  # about 0.6 m away
    if folder == "templeSparseRing":
        C = np.stack([v.center for v in views])
        assert np.linalg.norm(C[0] - C[10]) < 1e-6  # templeSR0001 and templeSR0011
        centers = np.stack([v.center for v in views])
        grid = box[0] + np.stack(np.meshgrid(*[np.linspace(0, 1, 3)] * 3, indexing="ij"),
                                 -1).reshape(-1, 3) * (box[1] - box[0])
        dist = E[:, 2, :3] @ centre + E[:, 2, 3]
        pairs = select_source_views(centers, grid, visible_views(grid, K, E, [(480, 640)] * 16),
                                    dist, num_src=15)
        assert 10 not in [s for s, _ in pairs[0]] and 0 not in [s for s, _ in pairs[10]]


# ---------------------------------------------------------------------------------- fuzzing
FUZZ = settings(max_examples=120, deadline=3000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def valid_par(tmp_path_factory) -> tuple[Path, bytes]:
    root = write_set(tmp_path_factory.mktemp("par"), ring(2))
    return root, (root / "setSR_par.txt").read_bytes()


@FUZZ
@given(changes=edits(6, ("set", "cut", "ins")))
def test_fuzz_par_reader_raises_only_documented_errors(valid_par, changes):
    root, data = valid_par
    data = apply_edits(data, changes)
    p = root / "fuzz_par.txt"
    p.write_bytes(data)
    check_read(read_middlebury_par, p, len(data))


@FUZZ
@given(changes=edits(6, ("set", "cut", "ins")))
def test_fuzz_bbox_reader_raises_only_documented_errors(tmp_path, changes):
    data = apply_edits(README.encode(), changes)
    p = tmp_path / "README.txt"
    p.write_bytes(data)
    check_read(read_middlebury_bbox, p, len(data))
