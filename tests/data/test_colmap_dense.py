"""COLMAP's dense array format (``stereo/depth_maps/*.bin``, ``normal_maps``): exact bytes,
round trips, refused inputs and a fuzzed reader."""

from __future__ import annotations

import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch

from cvptools.data import read_colmap_array, write_colmap_array

hypothesis = pytest.importorskip("hypothesis")
from fuzzing import apply_edits, check_read  # noqa: E402
from fuzzing import edits as byte_edits  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FUZZ = settings(max_examples=150, deadline=2000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


# ---------------------------------------------------------------------------------- layout
def _hand_written() -> tuple[np.ndarray, bytes]:
    """An array and its file, written out by hand."""
    # 3 wide, 2 high, 2 channels: the value at column x, row y, channel c is 100c + 10y + x.
    arr = np.array([[[100 * c + 10 * y + x for c in range(2)] for x in range(3)]
                    for y in range(2)], dtype=np.float32)
    # Written out by hand: header, then x fastest, then y, then c (column-major (W, H, C)).
    order = [0, 1, 2, 10, 11, 12, 100, 101, 102, 110, 111, 112]
    expected = b"3&2&2&" + struct.pack("<12f", *order)
    return arr, expected


def test_hand_written_layout_is_column_major():
    arr, expected = _hand_written()
    # Column-major (W, H, C) = numpy's Fortran order of the transposed array.
    assert np.asfortranarray(arr.transpose(1, 0, 2)).tobytes(order="F") == expected[6:]


def test_writer_bytes(tmp_path):
    arr, expected = _hand_written()
    write_colmap_array(tmp_path / "a.bin", arr)
    assert (tmp_path / "a.bin").read_bytes() == expected


def test_reader_of_hand_written_file(tmp_path):
    arr, expected = _hand_written()
    (tmp_path / "a.bin").write_bytes(expected)
    got = read_colmap_array(tmp_path / "a.bin")
    assert got.shape == (2, 3, 2) and got.dtype == np.float32
    np.testing.assert_array_equal(got, arr)
    assert got[1, 2, 1] == 112.0  # row 1, column 2, channel 1


def test_single_channel_is_2d_and_rows_top_down(tmp_path):
    # 2 wide, 3 high: the file lists row 0 first.
    (tmp_path / "d.bin").write_bytes(b"2&3&1&" + struct.pack("<6f", 1, 2, 3, 4, 5, 6))
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "d.bin"),
                                  [[1, 2], [3, 4], [5, 6]])


@pytest.mark.parametrize("shape", [(5, 7), (7, 5), (1, 9), (4, 6, 3), (3, 2, 5), (2, 3, 1)])
def test_round_trip(tmp_path, shape):
    rng = np.random.default_rng(sum(shape))
    arr = rng.normal(size=shape).astype(np.float32)
    write_colmap_array(tmp_path / "x.bin", arr)
    got = read_colmap_array(tmp_path / "x.bin")
    want = arr[..., 0] if arr.ndim == 3 and arr.shape[2] == 1 else arr
    assert got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    h, w = shape[:2]
    c = shape[2] if len(shape) == 3 else 1
    assert (tmp_path / "x.bin").read_bytes().startswith(f"{w}&{h}&{c}&".encode())


def test_torch_input_and_float64_rounding(tmp_path):
    t = torch.tensor([[0.1, 2.0], [3.5, 1e-3]], dtype=torch.float64)
    write_colmap_array(tmp_path / "t.bin", t)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "t.bin"),
                                  t.numpy().astype(np.float32))


def test_reader_skips_blanks_like_colmap(tmp_path):
    # COLMAP parses the header with C++ streams, which skip whitespace before a number.
    (tmp_path / "b.bin").write_bytes(b" 1& 1&\n1&" + struct.pack("<f", 7.0))
    assert read_colmap_array(tmp_path / "b.bin").tolist() == [[7.0]]


# ---------------------------------------------------------------------------------- refused
@pytest.mark.parametrize("data, match", [
    (b"", "width"),
    (b"3&2", "followed by '&'"),
    (b"3&2&", "channels"),
    (b"3x2x1x" + bytes(24), "followed by '&'"),
    (b"0&2&1&", "width 0 must be >= 1"),
    (b"2&-1&1&" + bytes(8), "height"),
    (b"a&2&1&", "width"),
    (b"2&2&1&" + bytes(15), "truncated"),
    (b"2&2&1&" + bytes(17), "1 unexpected bytes"),
    (b"1" * 40 + b"&1&1&", "width"),
])
def test_reader_refuses(tmp_path, data, match):
    p = tmp_path / "bad.geometric.bin"
    p.write_bytes(data)
    with pytest.raises(ValueError, match=match) as info:
        read_colmap_array(p)
    assert str(p) in str(info.value)


def test_huge_header_is_refused_without_allocating(tmp_path):
    p = tmp_path / "huge.bin"
    p.write_bytes(b"100000&100000&3&" + bytes(64))  # announces 120 GB
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="truncated COLMAP array") as info:
            read_colmap_array(p)
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert str(p) in str(info.value) and "120000000000 bytes" in str(info.value)
    assert peak < 1 << 20


def test_reader_missing_file_and_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.bin"):
        read_colmap_array(tmp_path / "nope.bin")
    with pytest.raises(ValueError, match="is a folder"):
        read_colmap_array(tmp_path)


@pytest.mark.parametrize("array, match", [
    (np.zeros(4), "shape"),
    (np.zeros((2, 2, 2, 2)), "shape"),
    (np.zeros((0, 3)), "empty"),
    (np.array([[1.0, np.nan]]), "finite, found nan at row 0, column 1"),
    (np.array([[1.0], [np.inf]]), "finite"),
    (np.array([[1e39]]), "float32"),
    ([["a"]], "not an array of numbers"),
])
def test_writer_refuses(tmp_path, array, match):
    p = tmp_path / "w.bin"
    p.write_bytes(b"1&1&1&" + struct.pack("<f", 5.0))
    with pytest.raises(ValueError, match=match) as info:
        write_colmap_array(p, array)
    assert str(p) in str(info.value) and "array" in str(info.value)
    assert read_colmap_array(p).tolist() == [[5.0]]  # the old file is untouched
    assert sorted(x.name for x in tmp_path.iterdir()) == ["w.bin"]  # no temporary left


def test_writer_is_atomic_and_creates_folders(tmp_path):
    p = tmp_path / "stereo" / "depth_maps" / "a.png.geometric.bin"
    write_colmap_array(p, np.ones((2, 3)))
    write_colmap_array(p, np.full((4, 1), 2.0))
    assert read_colmap_array(p).tolist() == [[2.0]] * 4
    assert [x.name for x in p.parent.iterdir()] == [p.name]


# ---------------------------------------------------------------------------------- fuzzing
@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_colmap_dense")


@pytest.fixture(scope="module")
def valid_arrays(work) -> list[bytes]:
    out = []
    for k, shape in enumerate([(3, 4), (2, 3, 3), (1, 1)]):
        p = work / f"valid{k}.bin"
        write_colmap_array(p, np.arange(np.prod(shape), dtype=np.float32).reshape(shape))
        out.append(p.read_bytes())
    return out


def _check_result(path: Path, data: bytes) -> None:
    """Read ``path``: a clean read agrees with the header; otherwise ValueError / OSError
    naming the file, within the memory budget."""
    check_read(read_colmap_array, path, len(data))
    try:
        arr = read_colmap_array(path)
    except (ValueError, OSError):
        return
    assert arr.dtype == np.float32 and arr.ndim in (2, 3)
    assert arr.size * 4 < len(data)
    w, h, c = (int(t) for t in data.split(b"&")[:3])
    assert arr.shape == ((h, w) if c == 1 else (h, w, c))


@FUZZ
@given(which=st.integers(0, 2), changes=byte_edits(4, ("set", "cut", "ins", "count")),
       big=st.sampled_from([0, 1, 2**31, 2**32, 2**63, 2**64 - 1]))
def test_fuzz_mutated_files(work, valid_arrays, which, changes, big):
    data = apply_edits(valid_arrays[which], changes, big)
    path = work / "m.geometric.bin"
    path.write_bytes(data)
    _check_result(path, data)


HEADER_FIELDS = st.sampled_from([b"0", b"1", b"2", b"3", b"-1", b"+2", b" 2", b"2 ", b"",
                                 b"x", b"1e3", b"99999999999", b"18446744073709551617",
                                 b"9" * 30, b"\x00", b"\xff"])


@FUZZ
@given(fields=st.lists(HEADER_FIELDS, min_size=0, max_size=4),
       seps=st.lists(st.sampled_from([b"&", b"", b"&&", b"\n", b" "]), min_size=4,
                     max_size=4),
       payload=st.binary(max_size=64))
def test_fuzz_generated_headers(work, fields, seps, payload):
    data = b"".join(f + s for f, s in zip(fields, seps)) + payload
    path = work / "g.photometric.bin"
    path.write_bytes(data)
    _check_result(path, data)
