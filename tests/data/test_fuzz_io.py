"""Property-based fuzzing of the MVSNet readers in :mod:`cvptools.data.io`.

Random bytes and random mutations of valid files (truncation, flipped bytes, fields replaced
by huge, non-finite, negative or malformed numbers, wrong headers, dropped or repeated lines)
must either read cleanly into values that satisfy the readers' promises, or raise one of the
documented exceptions (``ValueError``, ``OSError``) with a message naming the file; never
another exception, a hang, or an allocation the file's size cannot justify.
"""

from __future__ import annotations

import math
import struct
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from cvptools._validation import check_camera_matrices
from cvptools.data.io import (
    MAX_IMAGE_PIXELS,
    MAX_NUM_DEPTH,
    read_cam_txt,
    read_image,
    read_pair_txt,
    read_pfm,
    write_cam_txt,
    write_image,
    write_pair_txt,
    write_pfm,
)

pytestmark = pytest.mark.timeout(120)

#: Modest, reproducible runs (the whole file takes ~20 s on 2 cores); no example database
#: written into the checkout.
FUZZ = settings(
    max_examples=120,
    deadline=2000,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

#: Replacement fields: huge, non-finite, negative, zero, malformed, overlong.
NASTY_FIELDS = [
    b"nan", b"NaN", b"inf", b"-inf", b"1e400", b"-1e400", b"1e12", b"1e308", b"-1", b"-0",
    b"0", b"0.0", b"-7", b"99999999999999999999", b"100000", b"1_000", b"0x10", b"1e", b".",
    b"+", b"--1", b"", b"abc", b"\xff\xfe", b"\x00", b"1" * 5000, b"9" * 30 + b"x",
    b"1.5", b"2", b"3", b"PF", b"Pf", b"extrinsic", b"intrinsic",
]


# ---------------------------------------------------------------------------------- helpers
def _read(reader, path: Path):
    """The reader's result, or None after a documented exception whose message names the
    file; any other exception fails the test."""
    try:
        return reader(path)
    except (ValueError, OSError) as exc:
        assert path.name in str(exc), f"message does not name the file: {exc}"
        return None


@st.composite
def mutated(draw, valid: bytes) -> bytes:
    """``valid`` after 1 to 4 random edits."""
    data = bytearray(valid)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(
            ["truncate", "flip", "field", "insert", "drop_line", "repeat_line", "header"]
        ))
        if op == "truncate":
            data = data[: draw(st.integers(0, len(data)))]
        elif op == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= draw(st.integers(1, 255))
        elif op == "field":
            fields = bytes(data).split(b" ")
            i = draw(st.integers(0, len(fields) - 1))
            fields[i] = draw(st.sampled_from(NASTY_FIELDS))
            data = bytearray(b" ".join(fields))
        elif op == "insert":
            i = draw(st.integers(0, len(data)))
            data[i:i] = draw(st.sampled_from(NASTY_FIELDS)) + draw(
                st.sampled_from([b" ", b"\n", b""]))
        elif op in ("drop_line", "repeat_line"):
            lines = bytes(data).split(b"\n")
            i = draw(st.integers(0, len(lines) - 1))
            if op == "drop_line":
                del lines[i]
            else:
                lines.insert(i, lines[i])
            data = bytearray(b"\n".join(lines))
        elif op == "header":
            data[:2] = draw(st.sampled_from([b"P5", b"pf", b"PF", b"Pf", b"\x89P", b"", b"xx"]))
    return bytes(data)


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# ---------------------------------------------------------------------------------- PFM
def _valid_pfm(work: Path) -> bytes:
    p = work / "valid.pfm"
    write_pfm(p, np.arange(12, dtype=np.float32).reshape(3, 4) - 5.5)
    return p.read_bytes()


def _check_pfm(path: Path) -> None:
    arr = _read(read_pfm, path)
    if arr is not None:
        assert arr.dtype == np.float32
        assert arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)
        assert arr.size >= 1 and arr.nbytes <= path.stat().st_size


@FUZZ
@given(
    width=st.integers(-5, 10**12), height=st.integers(-5, 10**12),
    magic=st.sampled_from([b"Pf", b"PF"]), payload=st.integers(0, 64),
)
def test_pfm_header_sizes_never_allocate_beyond_the_file(work, width, height, magic, payload):
    p = work / "sized.pfm"
    p.write_bytes(magic + b"\n%d %d\n-1\n" % (width, height) + b"\0" * payload)
    _check_pfm(p)


def test_pfm_huge_header_refused_before_allocating(work):
    p = work / "huge.pfm"
    p.write_bytes(b"Pf\n100000 100000\n-1.0\n" + b"\0" * 16)  # claims 40 GB
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"huge\.pfm: truncated .* 100000x100000 "
                                             r"\(width x height\)"):
            read_pfm(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20


# ---------------------------------------------------------------------------------- cam.txt
def _valid_cam(work: Path) -> bytes:
    p = work / "valid_cam.txt"
    c, s = math.cos(0.3), math.sin(0.3)
    E = np.array([[c, 0, s, 1.5], [0, 1, 0, -2.0], [-s, 0, c, 300.0], [0, 0, 0, 1]])
    K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    write_cam_txt(p, K, E, 425.0, 2.5, num_depth=192, depth_max=905.0)
    return p.read_bytes()


def _check_cam(path: Path) -> None:
    cam = _read(read_cam_txt, path)
    if cam is not None:
        check_camera_matrices(cam.intrinsics, cam.extrinsics)
        assert math.isfinite(cam.depth_min) and math.isfinite(cam.depth_max)
        assert 0 < cam.depth_min < cam.depth_max and cam.depth_interval > 0
        assert cam.num_depth is None or 1 <= cam.num_depth <= MAX_NUM_DEPTH


@FUZZ
@given(
    row=st.integers(0, 6), col=st.integers(0, 3),
    value=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0.0, -1.0, 2.0, 1e-300, 1e300])),
)
def test_cam_any_single_matrix_entry(work, row, col, value):
    """Every entry of E (rows 0-3) and K (rows 4-6) replaced by any float: a result the reader
    returns is always a valid camera."""
    lines = _valid_cam(work).decode().split("\n")
    line = 1 + row if row < 4 else 7 + (row - 4)
    fields = lines[line].split()
    fields[col % len(fields)] = repr(value)
    lines[line] = " ".join(fields)
    p = work / "entry_cam.txt"
    p.write_text("\n".join(lines))
    _check_cam(p)


# ---------------------------------------------------------------------------------- pair.txt
def _valid_pair(work: Path) -> bytes:
    p = work / "valid_pair.txt"
    write_pair_txt(p, {0: [(1, 10.5), (2, 3.25)], 1: [(0, 10.5), (2, 1.0)], 2: [(0, 3.25)]})
    return p.read_bytes()


def _check_pair(path: Path) -> None:
    pairs = _read(read_pair_txt, path)
    if pairs is not None:
        for ref, srcs in pairs.items():
            assert ref >= 0
            for sid, score in srcs:
                assert sid in pairs and sid != ref
                assert math.isfinite(score) and score >= 0


# ------------------------------------------------------------------- PFM, cam.txt, pair.txt
#: Per text reader: file name suffix, the writer of a valid file (returns its bytes), the
#: check of a read and the size of the random files.
READERS = {
    "pfm": (".pfm", _valid_pfm, _check_pfm, 256),
    "cam": ("_cam.txt", _valid_cam, _check_cam, 400),
    "pair": ("_pair.txt", _valid_pair, _check_pair, 200),
}


@pytest.mark.parametrize("kind", sorted(READERS))
@FUZZ
@given(st.data())
def test_random_bytes(work, kind, data):
    suffix, _, check, max_size = READERS[kind]
    p = work / f"random{suffix}"
    p.write_bytes(data.draw(st.binary(max_size=max_size)))
    check(p)


@pytest.mark.parametrize("kind", sorted(READERS))
@FUZZ
@given(st.data())
def test_mutations(work, kind, data):
    suffix, valid, check, _ = READERS[kind]
    p = work / f"mutated{suffix}"
    p.write_bytes(data.draw(mutated(valid(work))))
    check(p)


# ---------------------------------------------------------------------------------- images
def _valid_png(work: Path) -> bytes:
    p = work / "valid.png"
    write_image(p, np.random.default_rng(0).integers(0, 256, (6, 5, 3), dtype=np.uint8))
    return p.read_bytes()


def _png_header(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def _check_image(path: Path) -> None:
    img = _read(read_image, path)
    if img is not None:
        assert img.dtype == np.float32 and img.ndim == 3 and img.shape[2] == 3
        assert img.shape[0] >= 1 and img.shape[1] >= 1


def _quiet_image_warnings(test):
    """Ignore the warnings decoders give on junk (imageio probing plugins, Pillow's
    decompression-bomb warning)."""
    for mark in (
        pytest.mark.filterwarnings("ignore::DeprecationWarning"),
        pytest.mark.filterwarnings("ignore::UserWarning"),
        pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning"),
    ):
        test = mark(test)
    return test


@_quiet_image_warnings
@pytest.mark.parametrize("suffix", [".png", ".jpg"])
@settings(FUZZ, max_examples=40)
@given(data=st.binary(max_size=200))
def test_image_random_bytes(work, suffix, data):
    p = work / f"random{suffix}"
    p.write_bytes(data)
    _check_image(p)


@_quiet_image_warnings
@settings(FUZZ, max_examples=60)
@given(st.data())
def test_image_mutations(work, data):
    p = work / "mutated.png"
    p.write_bytes(data.draw(mutated(_valid_png(work))))
    _check_image(p)


@_quiet_image_warnings
@settings(FUZZ, max_examples=30)
@given(width=st.integers(0, 2**31 - 1), height=st.integers(0, 2**31 - 1))
def test_image_header_without_pixels_is_refused(work, width, height):
    """A PNG header and no pixel data is refused, whatever size it announces (above
    MAX_IMAGE_PIXELS from the header alone, before any decoder runs)."""
    p = work / "header.png"
    p.write_bytes(_png_header(width, height))
    with pytest.raises(ValueError, match=r"header\.png: ") as info:
        read_image(p)
    if width * height > MAX_IMAGE_PIXELS:
        assert "cannot read image" in str(info.value) or "header announces" in str(info.value)


_PLAIN = st.floats(0.1, 1e4)
_EXTREME = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e-300, 1e300, 0.5, 2.0, 425.0, 905.0]),
)


@FUZZ
@given(
    quat=st.tuples(*[st.floats(-1, 1)] * 4), scale=st.sampled_from([1.0, 1.0, 1.0005, 2.0, 0.0]),
    reflect=st.sampled_from([False] * 4 + [True]),
    fx=st.one_of(_PLAIN, _EXTREME), fy=st.one_of(_PLAIN, _EXTREME), t=st.floats(-1e6, 1e6),
    depth_min=st.one_of(_PLAIN, _EXTREME), depth_interval=st.one_of(_PLAIN, _EXTREME),
    num_depth=st.one_of(st.none(), st.integers(1, 300), st.integers(-2, 2 * 10**6)),
    depth_max=st.one_of(st.none(), st.floats(1e3, 1e5), _EXTREME),
)
def test_write_cam_refuses_exactly_what_the_reader_would(
    work, quat, scale, reflect, fx, fy, t, depth_min, depth_interval, num_depth, depth_max
):
    """Whatever write_cam_txt writes, read_cam_txt reads back; what it refuses, it refuses
    before creating the file."""
    q = np.array(quat)
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0, 0, 0])
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]) * scale
    if reflect:
        R[:, 0] *= -1
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, t
    K = np.array([[fx, 0, 10.0], [0, fy, 8.0], [0, 0, 1]])
    p = work / "written_cam.txt"
    p.unlink(missing_ok=True)
    try:
        write_cam_txt(p, K, E, depth_min, depth_interval, num_depth, depth_max)
    except ValueError as exc:
        event(f"refused: {str(exc).split(':')[0][:24]}")
        assert not p.exists()
        return
    event("written")
    cam = read_cam_txt(p)
    np.testing.assert_array_equal(cam.extrinsics, E)
    np.testing.assert_array_equal(cam.intrinsics, K)
