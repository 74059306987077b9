"""PLY point clouds: round trip, hand-written ascii / big-endian files, errors."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import torch

from cvptools.data.ply import PlyWriter, read_ply, read_ply_points, write_ply, write_ply_points


def test_round_trip_binary(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(257, 3)).astype(np.float32) * 100
    nrm = rng.normal(size=(257, 3)).astype(np.float32)
    cols = rng.integers(0, 256, size=(257, 3)).astype(np.uint8)
    path = tmp_path / "a.ply"
    write_ply_points(path, torch.from_numpy(pts), cols, nrm)
    p, c, n = read_ply_points(path)
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(c, cols)
    np.testing.assert_array_equal(n, nrm)
    # The header is the documented one: x y z, nx ny nz float, red green blue uchar.
    head = path.read_bytes().split(b"end_header\n")[0].decode()
    assert "format binary_little_endian 1.0" in head
    # The count has a fixed width (the streaming writer patches it when it closes).
    assert "element vertex 0000000257" in head
    props = [ln.split()[1:] for ln in head.splitlines() if ln.startswith("property")]
    assert props == [["float", "x"], ["float", "y"], ["float", "z"], ["float", "nx"],
                     ["float", "ny"], ["float", "nz"], ["uchar", "red"], ["uchar", "green"],
                     ["uchar", "blue"]]
    # Packed records: 6 float32 + 3 uchar = 27 bytes per vertex.
    assert len(path.read_bytes()) == len(head) + len("end_header\n") + 257 * (6 * 4 + 3)


def test_points_only_and_float_colors(tmp_path):
    pts = np.array([[0, 1, 2], [3, 4, 5]], dtype=np.float64)
    write_ply_points(tmp_path / "p.ply", pts)
    p, c, n = read_ply_points(tmp_path / "p.ply")
    np.testing.assert_array_equal(p, pts.astype(np.float32))
    assert c is None and n is None
    write_ply_points(tmp_path / "c.ply", pts, colors=np.array([[0.0, 0.5, 1.0], [2.0, -1, 0.2]]))
    _, c, _ = read_ply_points(tmp_path / "c.ply")
    np.testing.assert_array_equal(c, [[0, 128, 255], [255, 0, 51]])


def test_reads_hand_written_ascii_and_big_endian(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\ncomment hand made\nelement vertex 2\nproperty double x\n"
        "property double y\nproperty double z\nproperty uchar red\nproperty uchar green\n"
        "property uchar blue\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n1.5 2 3 10 20 30\n-1 0 7.25 0 0 255\n3 0 1 1\n")
    p, c, n = read_ply_points(tmp_path / "a.ply")
    np.testing.assert_array_equal(p, [[1.5, 2, 3], [-1, 0, 7.25]])
    np.testing.assert_array_equal(c, [[10, 20, 30], [0, 0, 255]])
    assert n is None
    header = (b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty float x\n"
              b"property float y\nproperty float z\nproperty int quality\nend_header\n")
    body = struct.pack(">fffi", 1.0, 2.0, 3.0, 7) + struct.pack(">fffi", -4.0, 5.5, 6.0, 8)
    (tmp_path / "b.ply").write_bytes(header + body)
    p, c, n = read_ply_points(tmp_path / "b.ply")
    np.testing.assert_array_equal(p, [[1, 2, 3], [-4, 5.5, 6]])
    assert c is None


def test_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_ply_points(tmp_path / "missing.ply")
    (tmp_path / "x.ply").write_bytes(b"not a ply")
    with pytest.raises(ValueError, match="not a PLY"):
        read_ply_points(tmp_path / "x.ply")
    (tmp_path / "t.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
                                     b"property float x\nproperty float y\nproperty float z\n"
                                     b"end_header\n" + b"\0" * 20)
    with pytest.raises(ValueError, match="truncated"):
        read_ply_points(tmp_path / "t.ply")
    (tmp_path / "f.ply").write_bytes(b"ply\nformat ascii 1.0\nelement face 1\nend_header\n")
    with pytest.raises(ValueError, match="first element"):
        read_ply_points(tmp_path / "f.ply")
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        write_ply_points(tmp_path / "w.ply", np.zeros((3, 2)))
    with pytest.raises(ValueError, match="colors has"):
        write_ply_points(tmp_path / "w.ply", np.zeros((3, 3)), colors=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        write_ply_points(tmp_path / "w.ply", np.full((1, 3), np.nan))
    assert not (tmp_path / "w.ply").exists()


HEAD = "ply\nformat {fmt} 1.0\nelement vertex {n}\n{props}end_header\n"
XYZ = "property float x\nproperty float y\nproperty float z\n"


def _ply(tmp_path, name, data, n=1, props=XYZ, fmt="ascii") -> object:
    path = tmp_path / name
    head = HEAD.format(fmt=fmt, n=n, props=props).encode()
    path.write_bytes(head + (data.encode() if isinstance(data, str) else data))
    return path


# Broken files and the message each must give (file named in every one).
BROKEN = {
    "truncated_header": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nprop",
                         "truncated PLY header"),
    "nameless_property": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float\n"
                          b"end_header\n0\n", "malformed property line"),
    "no_type_property": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty\n"
                         b"end_header\n0\n", "malformed property line"),
    "huge_count": (HEAD.format(fmt="binary_little_endian", n=10**12, props=XYZ).encode()
                   + b"\0" * 24, "10000000000 vertices announced"[:10]),
    "huge_ascii_count": (HEAD.format(fmt="ascii", n=10**12, props=XYZ).encode() + b"0 0 0\n",
                         "truncated PLY"),
    "negative_count": (HEAD.format(fmt="ascii", n=-3, props=XYZ).encode() + b"0 0 0\n",
                       "malformed element line"),
    "bad_ascii_value": (HEAD.format(fmt="ascii", n=2, props=XYZ).encode()
                        + b"0.0 0.0 0.0\n1 zwei 3\n", ":9: property 'y': 'zwei' is not a number"),
    "short_ascii_row": (HEAD.format(fmt="ascii", n=2, props=XYZ).encode()
                        + b"0.0 0.0 0.0\n1.00 2.00\n",
                        ":9: vertex row has 2 values"),
    "duplicate_property": (HEAD.format(fmt="ascii", n=1, props=XYZ + "property float x\n")
                           .encode() + b"0 0 0 0\n", "vertex property 'x' declared twice"),
    "uchar_out_of_range": (HEAD.format(fmt="ascii", n=1, props=XYZ + "property uchar red\n"
                           "property uchar green\nproperty uchar blue\n").encode()
                           + b"0 0 0 300 0 0\n", "'300' is out of range"),
    "no_format": (b"ply\nelement vertex 0\nproperty float x\nproperty float y\n"
                  b"property float z\nend_header\n", "no format line"),
    "unknown_format": (b"ply\nformat binary_middle_endian 1.0\nend_header\n",
                       "unsupported PLY format line"),
    "non_ascii_header": ("ply\nformat ascii 1.0\ncomment \u00e9\nend_header\n".encode(),
                         "not ASCII"),
    "missing_z": (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                  b"property float y\nend_header\n", "'z' missing"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_files_raise_value_errors_naming_the_file(tmp_path, case):
    data, needle = BROKEN[case]
    path = tmp_path / f"{case}.ply"
    path.write_bytes(data)
    for reader in (read_ply, read_ply_points):
        with pytest.raises(ValueError) as info:
            reader(path)
        msg = str(info.value)
        assert str(path) in msg and needle in msg, msg


def test_float_colours_read_back_as_floats(tmp_path):
    path = _ply(tmp_path, "f.ply", "1 2 3 0.5 0.25 1.0\n", props=XYZ + "property float red\n"
                "property float green\nproperty float blue\n")
    cloud = read_ply(path)
    assert cloud["rgb"].dtype.kind == "f"
    np.testing.assert_array_equal(cloud["rgb"], [[0.5, 0.25, 1.0]])
    _, c, _ = read_ply_points(path)
    np.testing.assert_array_equal(c, [[0.5, 0.25, 1.0]])


def test_streaming_writer_round_trip_and_failure_leaves_nothing(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(10, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(10, 3)).astype(np.uint8)
    with PlyWriter(tmp_path / "s.ply", normals=False, colors=True) as w:
        w.write(xyz[:4], rgb[:4])
        w.write(xyz[4:], rgb[4:])
    cloud = read_ply(tmp_path / "s.ply")
    np.testing.assert_array_equal(cloud["xyz"], xyz.astype(np.float64))
    np.testing.assert_array_equal(cloud["rgb"], rgb)
    with pytest.raises(RuntimeError), PlyWriter(tmp_path / "t.ply") as w:
        w.write(xyz)
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.ply"]
    with pytest.raises(ValueError, match="colors has 2 rows"):
        write_ply(tmp_path / "u.ply", xyz, rgb[:2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.ply"]


def test_folder_instead_of_file(tmp_path):
    with pytest.raises(IsADirectoryError, match="is a folder"):
        write_ply(tmp_path, np.zeros((1, 3)))
    with pytest.raises(IsADirectoryError, match="is a folder"):
        read_ply(tmp_path)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("ctype", ["float", "double"])
def test_binary_float_colours_read_back_as_floats(tmp_path, fmt, ctype):
    # Hand-packed records: x y z float, then float/double colours 0.5 0.25 1.0.
    e = "<" if fmt == "binary_little_endian" else ">"
    c = "f" if ctype == "float" else "d"
    header = (f"ply\nformat {fmt} 1.0\nelement vertex 2\n{XYZ}property {ctype} red\n"
              f"property {ctype} green\nproperty {ctype} blue\nend_header\n").encode()
    rows = [(1.0, 2.0, 3.0, 0.5, 0.25, 1.0), (4.0, 5.0, 6.0, 0.0, 1.0, 0.125)]
    body = b"".join(struct.pack(f"{e}3f3{c}", *r) for r in rows)
    path = tmp_path / "f.ply"
    path.write_bytes(header + body)
    cloud = read_ply(path)
    assert cloud["rgb"].dtype == np.dtype(c).newbyteorder("=")
    np.testing.assert_array_equal(cloud["rgb"], [r[3:] for r in rows])
    np.testing.assert_array_equal(cloud["xyz"], [r[:3] for r in rows])


def test_float_colours_written_as_documented_bytes(tmp_path):
    # The writer stores floats in [0, 1] as uchar round(255 c): 0.5 -> 128, 0.25 -> 64.
    write_ply(tmp_path / "c.ply", np.zeros((1, 3)), np.array([[0.5, 0.25, 1.0]]))
    rgb = read_ply(tmp_path / "c.ply")["rgb"]
    assert rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, [[128, 64, 255]])
    np.testing.assert_allclose(rgb / 255.0, [[0.5, 0.25, 1.0]], atol=0.5 / 255)


# --------------------------------------------------------------------------- plyfile
# An independent implementation of the format, when installed: files it writes read back
# the same here, and files written here read the same there.
@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_reads_what_plyfile_writes(tmp_path, text, byte_order):
    plyfile = pytest.importorskip("plyfile", reason="plyfile is not installed")
    rng = np.random.default_rng(3)
    n = 50
    v = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"),
                           ("nz", "f4"), ("red", "f4"), ("green", "f4"), ("blue", "f4"),
                           ("quality", "f8"), ("flags", "i2")])
    for k in ("x", "y", "z", "nx", "ny", "nz"):
        v[k] = rng.normal(size=n) * 100
    for k in ("red", "green", "blue"):
        v[k] = rng.choice([0.0, 0.25, 0.5, 1.0], size=n)
    v["quality"] = rng.normal(size=n)
    v["flags"] = rng.integers(-1000, 1000, size=n)
    face = np.zeros(2, dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = [[0, 1, 2], [2, 3, 4]]
    path = tmp_path / "p.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex"),
                     plyfile.PlyElement.describe(face, "face")],
                    text=text, byte_order=byte_order).write(str(path))
    cloud = read_ply(path)
    np.testing.assert_array_equal(cloud["xyz"], np.stack([v["x"], v["y"], v["z"]], 1))
    np.testing.assert_array_equal(cloud["rgb"], np.stack([v["red"], v["green"], v["blue"]], 1))
    assert cloud["rgb"].dtype.kind == "f"  # 0.5, 0.25, 1.0 stay floats, not [0 0 1]
    np.testing.assert_array_equal(cloud["normals"], np.stack([v["nx"], v["ny"], v["nz"]], 1))
    np.testing.assert_array_equal(cloud["properties"]["quality"], v["quality"])
    np.testing.assert_array_equal(cloud["properties"]["flags"], v["flags"])


def test_plyfile_reads_what_the_streaming_writer_writes(tmp_path):
    plyfile = pytest.importorskip("plyfile", reason="plyfile is not installed")
    rng = np.random.default_rng(4)
    xyz = rng.normal(size=(30, 3)).astype(np.float32)
    nrm = rng.normal(size=(30, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(30, 3), dtype=np.uint8)
    with PlyWriter(tmp_path / "w.ply", comment="two chunks") as w:
        w.write(xyz[:11], rgb[:11], nrm[:11])
        w.write(xyz[11:], rgb[11:], nrm[11:])
    v = plyfile.PlyData.read(str(tmp_path / "w.ply"))["vertex"].data
    assert len(v) == 30
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), xyz)
    np.testing.assert_array_equal(np.stack([v["nx"], v["ny"], v["nz"]], 1), nrm)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), rgb)
