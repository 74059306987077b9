"""Property-based fuzzing of the PLY reader and the COLMAP text and binary readers.

Whatever the bytes, a reader returns or raises ``ValueError`` / ``OSError`` whose message names
the file; it never hangs (hypothesis' deadline) and never allocates much more than the file
can hold (tracemalloc's peak, numpy's buffers included).
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from fuzzing import BUDGET, apply_edits, check_read  # noqa: E402
from fuzzing import edits as byte_edits  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cvptools.data.colmap import (  # noqa: E402
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    ColmapPoint3D,
    read_colmap_model,
    write_colmap_model,
)
from cvptools.data.ply import read_ply, write_ply  # noqa: E402

FUZZ = settings(max_examples=120, deadline=3000, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
#: Peak allocation allowed while reading a file of ``n`` bytes.


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# ---------------------------------------------------------------------------------- PLY
TYPES = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8",
         "uint8", "float32", "float64", "int64", "quad", ""]
NAMES = ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha", "", "x y"]
COUNTS = st.one_of(st.integers(-5, 40), st.sampled_from([10**12, 2**63, 2**64 + 1, -2**63]),
                   st.text("0123456789-+e. x", max_size=6))


@st.composite
def ply_files(draw) -> bytes:
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian",
                                "binary", "", "ascii 2.0"]))
    lines = ["ply"] if draw(st.integers(0, 9)) else [draw(st.sampled_from(["", "PLY", "ply x"]))]
    if draw(st.integers(0, 9)):
        lines.append(f"format {fmt} 1.0")
    for _ in range(draw(st.integers(0, 2))):
        lines.append(f"element {draw(st.sampled_from(['vertex', 'face', '']))} "
                     f"{draw(COUNTS)}")
        for _ in range(draw(st.integers(0, 5))):
            if draw(st.integers(0, 6)) == 0:
                lines.append(f"property list {draw(st.sampled_from(TYPES))} "
                             f"{draw(st.sampled_from(TYPES))} vertex_indices")
            else:
                lines.append(f"property {draw(st.sampled_from(TYPES))} "
                             f"{draw(st.sampled_from(NAMES))}".rstrip())
    if draw(st.integers(0, 8)) == 0:
        lines.append(draw(st.text(max_size=20)))
    if draw(st.integers(0, 9)):
        lines.append("end_header")
    head = "\n".join(lines).encode("utf-8", "replace") + b"\n"
    if fmt == "ascii":
        rows = draw(st.lists(st.lists(st.sampled_from(
            ["0", "1.5", "-2", "255", "256", "-1", "nan", "inf", "1e400", "zwei", "0x10"]),
            max_size=8), max_size=12))
        body = "\n".join(" ".join(r) for r in rows).encode()
    else:
        body = draw(st.binary(max_size=400))
    if draw(st.integers(0, 4)) == 0:  # cut anywhere
        data = head + body
        return data[:draw(st.integers(0, len(data)))]
    return head + body


@FUZZ
@given(data=ply_files())
def test_ply_reader_on_generated_files(work, data):
    path = work / "g.ply"
    path.write_bytes(data)
    check_read(read_ply, path, len(data))


@pytest.fixture(scope="module")
def valid_plys(work) -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for k, (rgb, nrm) in enumerate([(True, True), (False, False), (True, False)]):
        p = work / f"valid{k}.ply"
        xyz = rng.normal(size=(9, 3))
        write_ply(p, xyz, rng.integers(0, 256, (9, 3)).astype(np.uint8) if rgb else None,
                  rng.normal(size=(9, 3)) if nrm else None)
        out.append(p.read_bytes())
    out.append(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
               b"property float z\nproperty float red\nproperty float green\n"
               b"property float blue\nelement face 1\nproperty list uchar int vertex_indices\n"
               b"end_header\n1 2 3 0.5 0.25 1\n4 5 6 0 0 0\n3 0 1 1\n")
    return out


@FUZZ
@given(which=st.integers(0, 3), edits=byte_edits(4))
def test_ply_reader_on_mutated_files(work, valid_plys, which, edits):
    data = apply_edits(valid_plys[which], edits)
    path = work / "m.ply"
    path.write_bytes(data)
    check_read(read_ply, path, len(data))


# ---------------------------------------------------------------------------------- COLMAP
NUMS = st.sampled_from(["0", "1", "-1", "255", "256", "300", "-300", "2", "1.5", "nan", "inf",
                        "-inf", "1e400", "4294967296", "9223372036854775807",
                        "9223372036854775808", "18446744073709551616", "x", "0x1f", "1_0",
                        "-0", "+3", "  "])
MODELS = st.sampled_from(["PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "pinhole", "FOO", ""])


def _line(draw, n):
    return " ".join(draw(st.lists(NUMS, min_size=0, max_size=n)))


@st.composite
def text_models(draw) -> tuple[str, str, str]:
    cams = []
    for _ in range(draw(st.integers(0, 3))):
        cams.append(f"{draw(NUMS)} {draw(MODELS)} {draw(NUMS)} {draw(NUMS)} {_line(draw, 6)}")
    images = []
    for _ in range(draw(st.integers(0, 3))):
        images.append(f"{_line(draw, 9)} {draw(st.sampled_from(['a.png', 'b c.jpg', '']))}")
        images.append(_line(draw, 9))
    points = []
    for _ in range(draw(st.integers(0, 3))):
        points.append(_line(draw, 12))
    if draw(st.booleans()):
        points.append("# comment")
    return "\n".join(cams) + "\n", "\n".join(images) + "\n", "\n".join(points) + "\n"


@FUZZ
@given(files=text_models())
def test_colmap_text_readers(work, files):
    folder = work / "txt"
    folder.mkdir(exist_ok=True)
    for name, text in zip(("cameras", "images", "points3D"), files):
        (folder / f"{name}.txt").write_text(text)
    size = sum(len(t) for t in files)
    tracemalloc.start()
    try:
        read_colmap_model(folder)
    except (ValueError, OSError) as exc:
        assert str(folder) in str(exc), repr(exc)
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < BUDGET + 200 * size


@pytest.fixture(scope="module")
def valid_binary(work) -> dict[str, bytes]:
    cams = {3: ColmapCamera(3, "PINHOLE", 40, 32, np.array([50.0, 51.0, 20.5, 16.0]))}
    images = {7: ColmapImage(7, np.array([1.0, 0, 0, 0]), np.array([0.0, 0, 5]), 3, "a.png",
                             np.array([[1.5, 2.5], [3.0, 4.0]]), np.array([42, -1]))}
    points = {42: ColmapPoint3D(42, np.array([0.1, 0.2, 3.0]), np.array([1, 2, 3], np.uint8),
                                0.5, np.array([7]), np.array([0]))}
    folder = work / "bin_valid"
    write_colmap_model(folder, ColmapModel(cams, images, points), binary=True)
    return {n: (folder / f"{n}.bin").read_bytes() for n in ("cameras", "images", "points3D")}


@FUZZ
@given(which=st.sampled_from(["cameras", "images", "points3D"]),
       edits=byte_edits(4, ("set", "cut", "ins", "count")),
       big=st.sampled_from([0, 1, 2**31, 2**32, 2**63, 2**64 - 1]))
def test_colmap_binary_readers(work, valid_binary, which, edits, big):
    folder = work / "bin"
    folder.mkdir(exist_ok=True)
    files = dict(valid_binary)
    files[which] = apply_edits(files[which], edits, big)
    for name, raw in files.items():
        (folder / f"{name}.bin").write_bytes(raw)
    size = sum(len(b) for b in files.values())
    tracemalloc.start()
    try:
        read_colmap_model(folder)
    except (ValueError, OSError) as exc:
        assert str(folder) in str(exc), repr(exc)
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < BUDGET + 200 * size
