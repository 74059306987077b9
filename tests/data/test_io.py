"""MVSNet file formats against hand-written files and round trips."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import torch

import cvptools._atomic as atomic_mod
from cvptools.data.io import (
    read_cam_txt,
    read_image,
    read_pair_txt,
    read_pfm,
    write_cam_txt,
    write_image,
    write_pair_txt,
    write_pfm,
)

# ---------------------------------------------------------------------------------- PFM


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
def test_pfm_round_trip(tmp_path, little_endian, shape):
    rng = np.random.default_rng(0)
    a = rng.normal(size=shape).astype(np.float32) * 1000
    a[0, 0] = np.nan
    a[1, 2] = np.inf
    a[-1, -1] = -np.inf
    p = tmp_path / "x.pfm"
    write_pfm(p, a, little_endian=little_endian)
    head = p.read_bytes()[:2]
    assert head == (b"PF" if len(shape) == 3 else b"Pf")
    b = read_pfm(p)
    assert b.dtype == np.float32 and b.shape == shape
    np.testing.assert_array_equal(b, a)  # NaN == NaN for assert_array_equal


def test_pfm_handwritten_big_endian_bottom_up(tmp_path):
    # 3 wide, 2 high, grey, big-endian (positive scale); first stored row is the BOTTOM row.
    bottom = [7.0, 8.0, 9.0]
    top = [1.0, 2.0, float("nan")]
    data = b"Pf\n3 2\n1.0\n" + struct.pack(">6f", *bottom, *top)
    p = tmp_path / "be.pfm"
    p.write_bytes(data)
    d = read_pfm(p)
    assert d.shape == (2, 3)
    np.testing.assert_array_equal(d[0, :2], [1.0, 2.0])
    assert np.isnan(d[0, 2])
    np.testing.assert_array_equal(d[1], bottom)
    assert d.dtype.byteorder in ("=", "<", "|")  # native order returned


def test_pfm_handwritten_little_endian_colour(tmp_path):
    # 1 wide, 2 high, colour, little-endian; header split oddly over whitespace.
    rows = [(0.5, 0.25, 0.125), (1.0, 2.0, 3.0)]  # stored bottom row first
    data = b"PF\n1\n2\n-1\n" + struct.pack("<6f", *rows[0], *rows[1])
    p = tmp_path / "le.pfm"
    p.write_bytes(data)
    d = read_pfm(p)
    assert d.shape == (2, 1, 3)
    np.testing.assert_array_equal(d[1, 0], rows[0])
    np.testing.assert_array_equal(d[0, 0], rows[1])


def test_pfm_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_pfm(tmp_path / "missing.pfm")
    p = tmp_path / "trunc.pfm"
    p.write_bytes(b"Pf\n4 4\n-1.0\n" + b"\0" * 20)
    with pytest.raises(ValueError, match=r"trunc\.pfm.*truncated"):
        read_pfm(p)
    p = tmp_path / "badmagic.pfm"
    p.write_bytes(b"P5\n4 4\n-1.0\n" + b"\0" * 64)
    with pytest.raises(ValueError, match=r"badmagic\.pfm.*magic"):
        read_pfm(p)
    p = tmp_path / "badsize.pfm"
    p.write_bytes(b"Pf\n4 x\n-1.0\n" + b"\0" * 64)
    with pytest.raises(ValueError, match=r"badsize\.pfm.*size"):
        read_pfm(p)
    p = tmp_path / "noscale.pfm"
    p.write_bytes(b"Pf\n4 4")
    with pytest.raises(ValueError, match=r"noscale\.pfm"):
        read_pfm(p)
    with pytest.raises(ValueError, match="shape"):
        write_pfm(tmp_path / "bad.pfm", np.zeros((2, 2, 2)))


def test_pfm_accepts_torch(tmp_path):
    t = torch.arange(6, dtype=torch.float64).view(2, 3)
    write_pfm(tmp_path / "t.pfm", t)
    np.testing.assert_array_equal(read_pfm(tmp_path / "t.pfm"), t.numpy())


# ---------------------------------------------------------------------------------- cam.txt
CAM_HEAD = """extrinsic
0.970263 0.00747983 0.241939 -191.02
-0.0147429 0.999493 0.0282234 3.28832
-0.241605 -0.030951 0.969881 22.5401
0.0 0.0 0.0 1.0

intrinsic
2892.33 0 823.206
0 2883.18 619.07
0 0 1

"""
E_TRUE = np.array([
    [0.970263, 0.00747983, 0.241939, -191.02],
    [-0.0147429, 0.999493, 0.0282234, 3.28832],
    [-0.241605, -0.030951, 0.969881, 22.5401],
    [0, 0, 0, 1],
])
K_TRUE = np.array([[2892.33, 0, 823.206], [0, 2883.18, 619.07], [0, 0, 1]])


def _cam(tmp_path, depth_line, name="cam.txt"):
    p = tmp_path / name
    p.write_text(CAM_HEAD + depth_line + "\n")
    return p


def test_cam_two_numbers_policies(tmp_path):
    p = _cam(tmp_path, "425.0 2.5")
    c = read_cam_txt(p)
    np.testing.assert_array_equal(c.extrinsics, E_TRUE)
    np.testing.assert_array_equal(c.intrinsics, K_TRUE)
    assert c.intrinsics.dtype == np.float64 and c.extrinsics.shape == (4, 4)
    assert (c.depth_min, c.depth_interval, c.num_depth) == (425.0, 2.5, None)
    assert c.depth_max == 425.0 + 192 * 2.5  # MVSNet practice: 905
    assert read_cam_txt(p, num_depth=256).depth_max == 425.0 + 256 * 2.5  # CVP loader: 1065
    assert read_cam_txt(p, depth_max_policy="interval").depth_max == 905.0
    assert read_cam_txt(p, depth_max_policy=935.0).depth_max == 935.0


def test_cam_three_and_four_numbers(tmp_path):
    c = read_cam_txt(_cam(tmp_path, "425 2.5 128"), num_depth=256)
    assert c.num_depth == 128 and c.depth_max == 425 + 128 * 2.5  # the file's count wins
    p = _cam(tmp_path, "425 2.5 128 1000", "four.txt")
    c = read_cam_txt(p)
    assert c.num_depth == 128 and c.depth_max == 1000.0  # auto: the file's depth_max
    assert read_cam_txt(p, depth_max_policy="interval").depth_max == 425 + 128 * 2.5
    assert read_cam_txt(p, depth_max_policy=700).depth_max == 700.0


def test_cam_round_trip_numpy_and_torch(tmp_path):
    rng = np.random.default_rng(1)
    K = np.array([[321.123456789, 0.0, 159.5], [0.0, 322.5, 127.25], [0.0, 0.0, 1.0]])
    E = np.eye(4)
    E[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    E[:3, 3] = rng.normal(size=3) * 100
    for k, (nd, dmax) in enumerate([(None, None), (96, None), (64, 987.654321)]):
        p = tmp_path / f"c{k}.txt"
        write_cam_txt(p, torch.from_numpy(K), E, 425.125, 2.5, num_depth=nd, depth_max=dmax)
        depth_fields = p.read_text().strip().splitlines()[-1].split()
        assert len(depth_fields) == 2 + (nd is not None) + (dmax is not None)
        c = read_cam_txt(p)
        np.testing.assert_array_equal(c.intrinsics, K)  # exact: repr round-trips float64
        np.testing.assert_array_equal(c.extrinsics, E)
        assert c.depth_min == 425.125 and c.depth_interval == 2.5 and c.num_depth == nd
        assert c.depth_max == (dmax if dmax is not None else 425.125 + (nd or 192) * 2.5)


def test_cam_errors_name_file_and_line(tmp_path):
    p = tmp_path / "short.txt"
    p.write_text("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match=r"short\.txt:\d+: missing intrinsic row 3"):
        read_cam_txt(p)
    p = tmp_path / "nodepth.txt"
    p.write_text(CAM_HEAD)
    with pytest.raises(ValueError, match=r"nodepth\.txt:\d+: missing the depth line"):
        read_cam_txt(p)
    p = tmp_path / "nan.txt"
    p.write_text(CAM_HEAD.replace("2883.18", "abc") + "425 2.5\n")
    with pytest.raises(ValueError, match=r"nan\.txt:9: 'abc' is not a number"):
        read_cam_txt(p)
    p = tmp_path / "cols.txt"
    p.write_text(CAM_HEAD.replace("3.28832", "") + "425 2.5\n")
    with pytest.raises(ValueError, match=r"cols\.txt:3: expected 4 numbers, found 3"):
        read_cam_txt(p)
    with pytest.raises(ValueError, match=r"bad1\.txt:12: .*swapped"):
        read_cam_txt(_cam(tmp_path, "935 2.5 192 425", "bad1.txt"))
    with pytest.raises(ValueError, match=r"bad2\.txt:12: .*interval must be > 0"):
        read_cam_txt(_cam(tmp_path, "425 -2.5", "bad2.txt"))
    with pytest.raises(ValueError, match=r"bad3\.txt.*finite"):
        read_cam_txt(_cam(tmp_path, "425 inf", "bad3.txt"))
    with pytest.raises(ValueError, match=r"bad4\.txt.*swapped"):
        read_cam_txt(_cam(tmp_path, "425 2.5", "bad4.txt"), depth_max_policy=400.0)
    p = tmp_path / "row.txt"
    p.write_text(CAM_HEAD.replace("0.0 0.0 0.0 1.0", "0.0 0.0 0.5 1.0") + "425 2.5\n")
    with pytest.raises(ValueError, match=r"row\.txt.*last row"):
        read_cam_txt(p)
    p = tmp_path / "zerofx.txt"
    p.write_text(CAM_HEAD.replace("2892.33 0 823.206", "0 0 823.206") + "425 2.5\n")
    with pytest.raises(ValueError, match=r"zerofx\.txt:8: intrinsic matrix: focal length fx"):
        read_cam_txt(p)
    with pytest.raises(FileNotFoundError):
        read_cam_txt(tmp_path / "nope.txt")


# ---------------------------------------------------------------------------------- pair.txt
PAIR = """3
0
2 1 10.5 2 3.25
1
2 0 10.5 2 1.0
2
1 0 3.25
"""


def test_pair_handwritten_and_round_trip(tmp_path):
    p = tmp_path / "pair.txt"
    p.write_text(PAIR)
    pairs = read_pair_txt(p)
    assert pairs == {0: [(1, 10.5), (2, 3.25)], 1: [(0, 10.5), (2, 1.0)], 2: [(0, 3.25)]}
    assert list(pairs) == [0, 1, 2]
    q = tmp_path / "out" / "pair2.txt"
    write_pair_txt(q, pairs)
    assert read_pair_txt(q) == pairs
    shuffled = {1: [(0, 0.1)], 0: [(1, 0.1)]}
    write_pair_txt(q, shuffled)
    assert list(read_pair_txt(q)) == [1, 0]  # order preserved


@pytest.mark.parametrize(
    "text, pattern",
    [
        (PAIR.replace("2 1 10.5 2 3.25", "2 1 10.5 5 3.25"), r":3: source id 5 .*absent"),
        ("2\n0\n1 2 1.0\n1\n1 0 1.0\n", r":3: source id 2 .*absent"),
        ("3\n0\n1 1 1.0\n1\n1 0 1.0\n", r":6: file ended after 2 of 3"),
        (PAIR.replace("2 0 10.5 2 1.0", "3 0 10.5 2 1.0"), r":5: source count 3"),
        (PAIR.replace("2 0 10.5 2 1.0", "2 0 x 2 1.0"), r":5: score 'x' is not a number"),
        (PAIR.replace("3\n", "three\n", 1), r":1: view count 'three'"),
        (PAIR.replace("\n1\n", "\n0\n", 1), r":4: reference id 0 listed twice"),
        (PAIR + "0\n0\n", r":8: unexpected content"),
        ("3\n0\n2 1 1 0 1\n1\n1 0 1\n2\n1 0 1\n", r":3: view 0 lists itself"),
    ],
)
def test_pair_errors_name_file_and_line(tmp_path, text, pattern):
    p = tmp_path / "pair.txt"
    p.write_text(text)
    with pytest.raises(ValueError, match=r"pair\.txt" + pattern):
        read_pair_txt(p)


def test_pair_num_views(tmp_path):
    p = tmp_path / "pair.txt"
    p.write_text(PAIR)
    assert read_pair_txt(p, num_views=5) == read_pair_txt(p)
    with pytest.raises(ValueError, match=r"pair\.txt:1: lists 3 views but only 2 exist"):
        read_pair_txt(p, num_views=2)


# ---------------------------------------------------------------------------------- images
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # imageio probing plugins on junk
def test_image_round_trip_and_channels(tmp_path):
    import imageio.v3 as iio

    rng = np.random.default_rng(2)
    u8 = rng.integers(0, 256, size=(6, 5, 3), dtype=np.uint8)
    write_image(tmp_path / "a.png", u8)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), u8 / np.float32(255))
    f = u8.astype(np.float32) / 255
    write_image(tmp_path / "b.png", torch.from_numpy(f))
    np.testing.assert_array_equal(iio.imread(tmp_path / "b.png"), u8)
    grey = rng.integers(0, 256, size=(4, 3), dtype=np.uint8)
    iio.imwrite(tmp_path / "g.png", grey)
    g = read_image(tmp_path / "g.png")
    assert g.shape == (4, 3, 3) and g.dtype == np.float32
    np.testing.assert_array_equal(g[..., 1], grey / np.float32(255))
    rgba = np.concatenate([u8, np.full((6, 5, 1), 7, np.uint8)], axis=2)
    iio.imwrite(tmp_path / "r.png", rgba)
    np.testing.assert_array_equal(read_image(tmp_path / "r.png"), u8 / np.float32(255))
    write_image(tmp_path / "c.jpg", np.full((8, 8, 3), 0.5))
    assert np.abs(read_image(tmp_path / "c.jpg") - 128 / 255).max() < 2 / 255
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match=r"junk\.png"):
        read_image(tmp_path / "junk.png")
    with pytest.raises(FileNotFoundError):
        read_image(tmp_path / "none.png")


# ---------------------------------------------------------------------------------- atomicity
@pytest.mark.parametrize(
    "write",
    [
        lambda p: write_pfm(p / "d.pfm", np.zeros((4, 4))),
        lambda p: write_cam_txt(p / "c.txt", np.eye(3), np.eye(4), 1.0, 0.1),
        lambda p: write_pair_txt(p / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]}),
        lambda p: write_image(p / "i.png", np.zeros((4, 4, 3))),
    ],
)
def test_failed_write_leaves_nothing(tmp_path, monkeypatch, write):
    def boom(*args, **kwargs):
        raise OSError("disk full (simulated)")

    # Fail at the final rename, after the temporary file was fully written.
    monkeypatch.setattr(atomic_mod.os, "replace", boom)
    with pytest.raises(OSError, match="simulated"):
        write(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_failed_image_encode_leaves_nothing(tmp_path, monkeypatch):
    import imageio.v3 as iio

    def half_write(path, *args, **kwargs):
        open(path, "wb").write(b"\x89PNG partial")
        raise RuntimeError("encoder crashed (simulated)")

    monkeypatch.setattr(iio, "imwrite", half_write)
    with pytest.raises(RuntimeError, match="simulated"):
        write_image(tmp_path / "i.png", np.zeros((4, 4, 3)))
    assert list(tmp_path.iterdir()) == []


def test_failed_overwrite_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "pair.txt"
    write_pair_txt(p, {0: [(1, 1.0)], 1: [(0, 1.0)]})
    before = p.read_bytes()
    monkeypatch.setattr(atomic_mod.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("x")))
    with pytest.raises(OSError):
        write_pair_txt(p, {0: [(1, 2.0)], 1: [(0, 2.0)]})
    assert p.read_bytes() == before
    assert [q.name for q in tmp_path.iterdir()] == ["pair.txt"]


# ---------------------------------------------------------------------------------- cameras
def _broken_head(kind: str) -> str:
    """CAM_HEAD with one defect the reader must refuse."""
    E, K = E_TRUE.copy(), K_TRUE.copy()
    if kind == "zero_rotation":
        E[:3, :3] = 0
    elif kind == "scaled_rotation":
        E[:3, :3] *= 2
    elif kind == "reflection":
        E[:3, 2] *= -1
    elif kind == "shear":
        E[0, 1] += 0.05
    elif kind == "negative_fx":
        K[0, 0] *= -1
    elif kind == "negative_fy":
        K[1, 1] *= -1
    elif kind == "singular_k":
        K[0, 1], K[1, 0] = K[0, 0], K[1, 1]  # rows (fx, fx, .) and (fy, fy, .): det 0
    elif kind == "nan_translation":
        E[1, 3] = np.nan
    elif kind == "k_last_row":
        K[2, 0] = 0.01
    rows = lambda m: "\n".join(" ".join(repr(float(v)) for v in r) for r in m)  # noqa: E731
    return f"extrinsic\n{rows(E)}\n\nintrinsic\n{rows(K)}\n\n"


BROKEN = {
    "zero_rotation": r":2: extrinsic matrix: rotation block .*not orthonormal",
    "scaled_rotation": r":2: extrinsic matrix: rotation block .*not orthonormal",
    "shear": r":2: extrinsic matrix: rotation block .*not orthonormal",
    "reflection": r":2: extrinsic matrix: rotation block .*det -1.*reflection",
    "negative_fx": r":8: intrinsic matrix: focal length fx = K\[0, 0\] = -2892.33 must be > 0",
    "negative_fy": r":8: intrinsic matrix: focal length fy = K\[1, 1\] = -2883.18 must be > 0",
    "singular_k": r":8: intrinsic matrix: singular",
    "nan_translation": r":2: extrinsic matrix: non-finite",
    "k_last_row": r":8: intrinsic matrix: last row must be \(0, 0, 1\)",
}


@pytest.mark.parametrize("kind", sorted(BROKEN))
def test_cam_broken_camera_is_refused_naming_file_and_line(tmp_path, kind):
    p = tmp_path / "cam.txt"
    p.write_text(_broken_head(kind) + "425 2.5\n")
    with pytest.raises(ValueError, match=r"cam\.txt" + BROKEN[kind]):
        read_cam_txt(p)


@pytest.mark.parametrize("kind", sorted(BROKEN))
def test_write_cam_refuses_broken_camera_before_writing(tmp_path, kind):
    text = _broken_head(kind)
    lines = text.split("\n")
    E = np.array([[float(v) for v in r.split()] for r in lines[1:5]])
    K = np.array([[float(v) for v in r.split()] for r in lines[7:10]])
    with pytest.raises(ValueError, match=BROKEN[kind].split(": ", 1)[1].replace(" matrix", "s")):
        write_cam_txt(tmp_path / "c.txt", K, E, 425.0, 2.5)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError):  # torch float32 too
        write_cam_txt(tmp_path / "c.txt", torch.from_numpy(K).float(),
                      torch.from_numpy(E).float(), 425.0, 2.5)
    assert list(tmp_path.iterdir()) == []


def test_cam_rotation_tolerance_accepts_printed_and_float32_matrices(tmp_path):
    rng = np.random.default_rng(3)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    E = np.eye(4)
    E[:3, :3] = np.round(R, 4)  # 4 printed digits: |R R^T - I| ~ 1e-4
    E[:3, 3] = [1.0, -2.0, 300.0]
    write_cam_txt(tmp_path / "a.txt", K_TRUE, E, 1.0, 0.5)
    np.testing.assert_array_equal(read_cam_txt(tmp_path / "a.txt").extrinsics, E)
    write_cam_txt(tmp_path / "b.txt", torch.from_numpy(K_TRUE).float(),
                  torch.from_numpy(E).float(), 1.0, 0.5)
    read_cam_txt(tmp_path / "b.txt")
    E[:3, :3] = R * 1.01  # 2% off: refused
    with pytest.raises(ValueError, match="orthonormal"):
        write_cam_txt(tmp_path / "c.txt", K_TRUE, E, 1.0, 0.5)


def test_cam_num_depth_is_bounded(tmp_path):
    with pytest.raises(ValueError, match=r"huge\.txt:12: num_depth must be an integer in "
                                         r"\[1, 1000000\], got 1e\+12"):
        read_cam_txt(_cam(tmp_path, "425 2.5 1e12", "huge.txt"))
    assert read_cam_txt(_cam(tmp_path, "425 2.5 1000000", "max.txt")).num_depth == 1_000_000
    with pytest.raises(ValueError, match=r"num_depth must be an integer in \[1, 1000000\]"):
        read_cam_txt(_cam(tmp_path, "425 2.5"), num_depth=10**7)
    with pytest.raises(ValueError, match="num_depth"):
        write_cam_txt(tmp_path / "w.txt", K_TRUE, E_TRUE, 425.0, 2.5, num_depth=2_000_000)
    with pytest.raises(ValueError, match="exceeds 1000000"):
        write_cam_txt(tmp_path / "w.txt", K_TRUE, E_TRUE, 1.0, 1e-9, depth_max=10.0)
    with pytest.raises(ValueError, match="pass depth_max"):
        write_cam_txt(tmp_path / "w.txt", K_TRUE, E_TRUE, 1.0, 1e307)  # 192 planes: inf
    assert not (tmp_path / "w.txt").exists()


# ---------------------------------------------------------------------------------- scores
@pytest.mark.parametrize("score", ["nan", "inf", "-inf", "-1.5", "-0.001"])
def test_pair_bad_score_names_file_and_line(tmp_path, score):
    p = tmp_path / "pair.txt"
    p.write_text(PAIR.replace("2 0 10.5 2 1.0", f"2 0 10.5 2 {score}"))
    with pytest.raises(ValueError, match=rf"pair\.txt:5: score {score} of source 2 of view 1 "
                                         "must be finite and >= 0"):
        read_pair_txt(p)


def test_pair_zero_score_and_long_ids(tmp_path):
    p = tmp_path / "pair.txt"
    p.write_text(PAIR.replace("2 0 10.5 2 1.0", "2 0 10.5 2 0"))
    assert read_pair_txt(p)[1] == [(0, 10.5), (2, 0.0)]
    p.write_text(PAIR.replace("\n1\n", "\n" + "1" * 5000 + "\n", 1))
    with pytest.raises(ValueError, match=r"pair\.txt:4: reference id 1111.*digits"):
        read_pair_txt(p)
    with pytest.raises(ValueError, match="finite and >= 0"):
        write_pair_txt(tmp_path / "w.txt", {0: [(1, -1.0)], 1: [(0, 1.0)]})
    assert not (tmp_path / "w.txt").exists()


# ---------------------------------------------------------------------------------- sizes
def test_size_messages_are_width_x_height(tmp_path):
    p = tmp_path / "t.pfm"
    p.write_bytes(b"Pf\n640 480\n-1\n" + b"\0" * 16)
    with pytest.raises(ValueError, match=r"t\.pfm: truncated .* 640x480 \(width x height\)"):
        read_pfm(p)
    p.write_bytes(b"Pf\n640 0\n-1\n" + b"\0" * 16)
    with pytest.raises(ValueError, match=r"t\.pfm: .*size 640x0 \(width x height\)"):
        read_pfm(p)
    p.write_bytes(b"Pf\n6_4 2\n-1\n" + b"\0" * 64)  # int() would accept the underscore
    with pytest.raises(ValueError, match=r"t\.pfm: .*not two integers"):
        read_pfm(p)


def _png_header(width: int, height: int) -> bytes:
    """A PNG signature, an IHDR chunk (8-bit RGB) and IEND: a header without pixel data."""
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")
def test_image_huge_header_refused_before_decoding(tmp_path):
    import tracemalloc

    p = tmp_path / "huge.png"
    p.write_bytes(_png_header(12000, 10000))  # 120 M px, Pillow only warns at this size
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"huge\.png: image header announces 12000x10000 "
                                             r"\(width x height\)"):
            read_image(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20


@pytest.mark.timeout(30)
def test_long_malformed_numbers_are_refused_quickly(tmp_path):
    import time

    junk = "1" * 100_000 + "x"  # a backtracking number pattern takes minutes on this
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"long\.txt:12: '1111.* is not a number"):
        read_cam_txt(_cam(tmp_path, f"425 {junk}", "long.txt"))
    p = tmp_path / "pair.txt"
    p.write_text(PAIR.replace("2 0 10.5 2 1.0", f"2 0 10.5 2 {junk}"))
    with pytest.raises(ValueError, match=r"pair\.txt:5: score '1111.*' is not a number"):
        read_pair_txt(p)
    assert time.perf_counter() - t0 < 2.0


def test_read_pfm_header_matches_the_written_file(tmp_path):
    from cvptools.data.io import read_pfm_header

    p = tmp_path / "d.pfm"
    write_pfm(p, np.zeros((5, 7), np.float32))
    head = read_pfm_header(p)
    assert (head.channels, head.width, head.height) == (1, 7, 5) and head.scale < 0
    assert p.stat().st_size - head.offset == 5 * 7 * 4
    p.write_bytes(b"Pf\n7 x\n-1\n")
    with pytest.raises(ValueError, match=str(p)):
        read_pfm_header(p)
