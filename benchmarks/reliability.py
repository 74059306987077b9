"""Reliability benchmark: bad inputs through the readers, the CLI and the network, counted.

Drives one or more source trees of cvptools through six case groups and classifies every
case's outcome:

- ``fuzz``: mutated, truncated and garbage files (fixed seed) through the readers
  ``read_pfm``, ``read_cam_txt``, ``read_pair_txt``, the PLY reader ``evaluate`` uses and
  ``read_colmap_model`` (text and binary), each read in a worker process with a per-case
  watchdog, traced-memory and resident-memory bounds.
- ``files``: a synthetic scene (made once with ``cvptools synth``, cached) copied with one
  broken file each, through ``infer``, ``fuse``, ``evaluate`` and ``colmap2mvs``.
- ``options``: bad option values across the subcommands.
- ``tensors``: bad tensors through ``CVPMVSNet.forward`` (random weights, 64x80).
- ``diskfull``: ``fuse``, ``evaluate --json``, ``infer`` and ``colmap2mvs`` writing into a
  folder whose writes fail with ``ENOSPC`` after N bytes (a ``sitecustomize`` on
  ``PYTHONPATH`` wraps ``open`` / ``os.write`` for files under that folder).
- ``resume``: ``infer`` killed with SIGKILL after K finished views, run again, compared byte
  for byte with an uninterrupted run, temp files counted.

Outcome classes: ``ok`` (a valid input that worked, or a fuzzed file that still parsed),
``clean`` (a documented error: exit 2 and one ``cvptools CMD: error:`` line naming the broken
file; ``ValueError`` / ``OSError`` naming the file; a warning for a suspicious tensor),
``unclear`` (the right exception type or exit status without the file name, or not one line),
``traceback`` (any other exception or a crash), ``hang`` (over the per-case timeout),
``excess_memory`` (a read allocating beyond what its file can hold, or ``MemoryError``),
``silent_wrong`` (a broken input accepted with exit 0 or a returned result). Independently,
a case is counted under ``data loss`` when it left temp files, a partial final file, a copy of
a file from outside the input folder, or a resumed output that differs from an uninterrupted
run.

Each tree runs in its own interpreter: ``PYTHONPATH=TREE python -m cvptools ...`` (the
worker checks that ``cvptools`` imports from ``TREE``). Usage::

    .venv/bin/python benchmarks/reliability.py --tree before=../old --tree after=. \\
        --json benchmarks/results_reliability.json
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import math
import os
import random
import re
import selectors
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = [
    "GROUPS",
    "OUTCOMES",
    "Case",
    "Worker",
    "classify_cli",
    "classify_exception",
    "fuzz_cases",
    "main",
    "run_group",
    "summarise",
    "table",
]

HERE = Path(__file__).resolve()
GROUPS = ("fuzz", "files", "options", "tensors", "diskfull", "resume")
OUTCOMES = ("ok", "clean", "unclear", "traceback", "hang", "excess_memory", "silent_wrong")

#: Memory a read may use whatever the file holds, bytes (traced Python/numpy allocations).
TRACED_BUDGET = 64 * 2**20
#: Resident-memory growth a read may show whatever the file holds, bytes.
RSS_BUDGET = 256 * 2**20
#: Allowed allocation per byte of input file.
PER_BYTE = 200

_ERROR_LINE = re.compile(r"^cvptools(?: [\w-]+)?: error: ")
_TEMP_NAME = re.compile(r"\.tmp-|\.tmp$|^tmp[\w]{6,}$")
SCENE = "scene_20000"


# ------------------------------------------------------------------------------ classifiers
def classify_exception(exc_type: str | None, message: str, names: list[str],
                       documented: bool) -> str:
    """Outcome of a library call that raised ``exc_type`` (None: it returned).

    Args:
        exc_type: the exception's class name, or None when the call returned.
        message: its message.
        names: strings of which one must appear in the message (the file's path or name);
            empty: any message will do.
        documented: whether the exception is a ``ValueError`` / ``OSError`` (subclasses
            included).

    Returns:
        ``"ok"`` (returned), ``"clean"``, ``"unclear"``, ``"excess_memory"`` (MemoryError)
        or ``"traceback"``.
    """
    if exc_type is None:
        return "ok"
    if exc_type == "MemoryError":
        return "excess_memory"
    if not documented:
        return "traceback"
    if names and not any(n in message for n in names):
        return "unclear"
    return "clean"


def classify_cli(rc: int | None, stderr: str, timed_out: bool, broken: bool,
                 names: list[str] | None = None) -> str:
    """Outcome of one CLI run.

    Args:
        rc: exit status (negative: killed by that signal; None when it timed out).
        stderr: what it wrote on stderr.
        timed_out: whether it ran past its timeout.
        broken: whether its input was broken (exit 0 is then ``"silent_wrong"``).
        names: strings of which the error line must contain one (the broken file's name);
            None or empty: any error line will do.

    Returns:
        ``"hang"``, ``"traceback"`` (a Python traceback, a crash by signal, or an exit status
        other than 0 and 2 with a traceback-like stderr), ``"ok"``, ``"silent_wrong"``,
        ``"clean"`` (exit 2, the last stderr line ``cvptools CMD: error: ...`` naming the
        file) or ``"unclear"`` (any other failure).
    """
    if timed_out:
        return "hang"
    if "Traceback (most recent call last)" in stderr or (rc is not None and rc < 0):
        return "traceback"
    if rc == 0:
        return "silent_wrong" if broken else "ok"
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    if rc == 2 and lines and _ERROR_LINE.match(lines[-1]):
        if names and not any(n in lines[-1] for n in names):
            return "unclear"
        return "clean"
    return "unclear"


# ------------------------------------------------------------------------------ small I/O
def write_pfm_bytes(a: np.ndarray) -> bytes:
    """A PFM file of ``a`` ((H, W) or (H, W, 3) float), little-endian, bottom row first."""
    a = np.asarray(a, dtype="<f4")
    kind = "PF" if a.ndim == 3 else "Pf"
    h, w = a.shape[:2]
    return f"{kind}\n{w} {h}\n-1\n".encode() + np.ascontiguousarray(a[::-1]).tobytes()


def pfm_whole(path: Path) -> bool:
    """Whether ``path`` is a PFM whose payload matches its header (this script's own check)."""
    try:
        data = path.read_bytes()
        parts = data.split(b"\n", 3)
        kind, (w, h), _scale = parts[0], map(int, parts[1].split()), float(parts[2])
        ch = 3 if kind == b"PF" else 1
        return kind in (b"PF", b"Pf") and len(parts[3]) == w * h * ch * 4 and w > 0 and h > 0
    except (OSError, ValueError, IndexError):
        return False


def read_pfm_array(path: Path) -> np.ndarray:
    """A grey little-endian PFM as (H, W) float32 (this script's own reader)."""
    data = path.read_bytes()
    parts = data.split(b"\n", 3)
    w, h = map(int, parts[1].split())
    return np.frombuffer(parts[3], dtype="<f4", count=w * h).reshape(h, w)[::-1]


def parse_cam(text: str) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """(E (4, 4), K (3, 3), depth line values) of an MVSNet cam.txt."""
    lines = [ln.split() for ln in text.splitlines() if ln.strip()]
    e = np.array([float(v) for ln in lines[1:5] for v in ln]).reshape(4, 4)
    k = np.array([float(v) for ln in lines[6:9] for v in ln]).reshape(3, 3)
    return e, k, [float(v) for v in lines[9]]


def format_cam(e: np.ndarray, k: np.ndarray, depth: list[float]) -> str:
    """An MVSNet cam.txt (``repr`` of each float, so NaN and inf are written as such)."""
    rows = ["extrinsic", *(" ".join(repr(float(v)) for v in r) for r in e), "",
            "intrinsic", *(" ".join(repr(float(v)) for v in r) for r in k), "",
            " ".join(repr(float(v)) if i != 2 else str(int(v)) for i, v in enumerate(depth))]
    return "\n".join(rows) + "\n"


def ply_bytes(xyz: np.ndarray, ascii_: bool = False, extra_header: str = "",
              count: str | None = None) -> bytes:
    """A PLY of ``xyz`` (N, 3) with colours, binary little-endian or ASCII."""
    n = len(xyz)
    head = ["ply", f"format {'ascii' if ascii_ else 'binary_little_endian'} 1.0",
            f"element vertex {n if count is None else count}",
            "property float x", "property float y", "property float z",
            "property uchar red", "property uchar green", "property uchar blue"]
    if extra_header:
        head.append(extra_header)
    head.append("end_header")
    rgb = (np.arange(3 * n).reshape(n, 3) % 256).astype(np.uint8)
    if ascii_:
        body = "".join(f"{x:.4f} {y:.4f} {z:.4f} {r} {g} {b}\n"
                       for (x, y, z), (r, g, b) in zip(xyz, rgb, strict=True)).encode()
    else:
        rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                 ("r", "u1"), ("g", "u1"), ("b", "u1")])
        rec["x"], rec["y"], rec["z"] = np.asarray(xyz, dtype=np.float32).T
        rec["r"], rec["g"], rec["b"] = rgb.T
        body = rec.tobytes()
    return ("\n".join(head) + "\n").encode() + body


def rot_to_qvec(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    t = np.trace(r)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0] * 4
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q / np.linalg.norm(q) * (1 if q[0] >= 0 else -1)


@dataclasses.dataclass
class ColmapSpec:
    """A small COLMAP model: per camera (id, model, w, h, params), per image (id, qvec,
    tvec, camera id, name, [(x, y, point id)]), per point (id, xyz, rgb, error,
    [(image id, point2D index)])."""

    cameras: list
    images: list
    points: list

    def text(self) -> dict[str, str]:
        """cameras.txt, images.txt, points3D.txt (COLMAP text format)."""
        cams = "# Camera list\n" + "".join(
            f"{c[0]} {c[1]} {c[2]} {c[3]} {' '.join(repr(float(p)) for p in c[4])}\n"
            for c in self.cameras)
        ims = "# Image list\n"
        for i in self.images:
            ims += (f"{i[0]} {' '.join(repr(float(v)) for v in i[1])} "
                    f"{' '.join(repr(float(v)) for v in i[2])} {i[3]} {i[4]}\n")
            ims += " ".join(f"{x!r} {y!r} {pid}" for x, y, pid in i[5]) + "\n"
        pts = "# 3D point list\n" + "".join(
            f"{p[0]} {' '.join(repr(float(v)) for v in p[1])} {' '.join(str(v) for v in p[2])} "
            f"{p[3]!r} {' '.join(f'{a} {b}' for a, b in p[4])}\n" for p in self.points)
        return {"cameras.txt": cams, "images.txt": ims, "points3D.txt": pts}

    def binary(self) -> dict[str, bytes]:
        """cameras.bin, images.bin, points3D.bin (COLMAP binary format, little-endian)."""
        model_ids = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "OPENCV": 4}
        cams = struct.pack("<Q", len(self.cameras))
        for c in self.cameras:
            cams += struct.pack("<iiQQ", c[0], model_ids[c[1]], c[2], c[3])
            cams += struct.pack(f"<{len(c[4])}d", *c[4])
        ims = struct.pack("<Q", len(self.images))
        for i in self.images:
            ims += struct.pack("<i4d3di", i[0], *i[1], *i[2], i[3]) + i[4].encode() + b"\0"
            ims += struct.pack("<Q", len(i[5]))
            for x, y, pid in i[5]:
                ims += struct.pack("<ddq", x, y, pid)
        pts = struct.pack("<Q", len(self.points))
        for p in self.points:
            pts += struct.pack("<Q3d3Bd", p[0], *p[1], *p[2], p[3])
            pts += struct.pack("<Q", len(p[4]))
            for a, b in p[4]:
                pts += struct.pack("<ii", a, b)
        return {"cameras.bin": cams, "images.bin": ims, "points3D.bin": pts}


def tiny_colmap() -> ColmapSpec:
    """A hand-written 2-image, 3-point PINHOLE model (the fuzzing seed)."""
    cams = [(1, "PINHOLE", 80, 64, [100.0, 100.0, 40.0, 32.0])]
    ims = [(1, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 1, "a.png",
            [(10.5, 12.5, 1), (30.0, 20.0, 2), (5.0, 5.0, -1)]),
           (2, [0.9961947, 0.0, 0.0871557, 0.0], [-1.0, 0.0, 0.0], 1, "b.png",
            [(12.0, 12.5, 1), (33.0, 21.0, 3)])]
    pts = [(1, [0.1, 0.2, 5.0], [10, 20, 30], 0.5, [(1, 0), (2, 0)]),
           (2, [0.4, 0.3, 6.0], [200, 100, 0], 0.25, [(1, 1)]),
           (3, [0.5, 0.3, 6.5], [1, 2, 3], 1.0, [(2, 1)])]
    return ColmapSpec(cams, ims, pts)


# ------------------------------------------------------------------------------ fuzzing
NASTY_TOKENS = ["nan", "inf", "-inf", "-1", "0", "-0", "1e308", "1e-320", "abc", "",
                "99999999999999999999", "18446744073709551616", "9223372036854775808",
                "300", "-300", "1e12", "0x10", "1,5", "NaN", "+", "1e999"]
_NUMBER = re.compile(rb"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")


def _seeds() -> dict[str, list[tuple[str, dict[str, bytes]]]]:
    """Valid seed files per reader: [(seed name, {file name: bytes})]."""
    yy, xx = np.mgrid[0:64, 0:80]
    depth = (500 + xx + 0.5 * yy).astype(np.float32)
    cam = format_cam(
        np.array([[0.98480775, 0.0, 0.17364818, -10.0], [0.0, 1.0, 0.0, 2.5],
                  [-0.17364818, 0.0, 0.98480775, 600.0], [0, 0, 0, 1]]),
        np.array([[287.3, 0.0, 79.5], [0.0, 287.3, 63.5], [0, 0, 1]]),
        [425.0, 2.5, 192, 905.0])
    pair = "4\n0\n3 1 275.5 2 198.0 3 95.5\n1\n3 2 280.8 0 274.4 3 217.3\n" \
           "2\n3 1 205.9 3 194.4 0 141.8\n3\n3 2 263.6 1 202.2 0 88.9\n"
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-50, 50, (120, 3))
    model = tiny_colmap()
    return {
        "pfm": [("grey", {"d.pfm": write_pfm_bytes(depth)}),
                ("colour", {"c.pfm": write_pfm_bytes(np.stack([depth[:6, :8]] * 3, -1))})],
        "cam_txt": [("cam", {"00000001_cam.txt": cam.encode()})],
        "pair_txt": [("pair", {"pair.txt": pair.encode()})],
        "ply": [("binary", {"r.ply": ply_bytes(xyz)}), ("ascii", {"a.ply": ply_bytes(xyz[:20],
                                                                                      True)})],
        "colmap_txt": [("text", {k: v.encode() for k, v in model.text().items()})],
        "colmap_bin": [("binary", model.binary())],
    }


def _named_attacks(reader: str) -> list[tuple[str, str, bytes | None]]:
    """Hand-made broken files: [(case name, file name, content[, None])]: a file the reader
    must refuse (accepting it counts as silent_wrong), or with a 4th item one it may accept
    (trailing data, a later element it does not read, a value valid in the format)."""
    seeds = _seeds()
    if reader == "pfm":
        grey = seeds["pfm"][0][1]["d.pfm"]
        payload = grey.split(b"\n", 3)[3]
        return [("header_100000x100000", "d.pfm", b"Pf\n100000 100000\n-1\n" + payload[:64]),
                ("negative_width", "d.pfm", b"Pf\n-80 64\n-1\n" + payload),
                ("zero_size", "d.pfm", b"Pf\n0 0\n-1\n"),
                ("scale_zero", "d.pfm", b"Pf\n80 64\n0\n" + payload),
                ("scale_nan", "d.pfm", b"Pf\n80 64\nnan\n" + payload),
                ("payload_short", "d.pfm", grey[:-10]),
                ("payload_long", "d.pfm", grey + b"\0" * 8, None),
                ("header_only", "d.pfm", b"Pf\n80 64\n-1\n"),
                ("empty", "d.pfm", b""),
                ("magic_p6", "d.pfm", b"P6\n80 64\n255\n" + payload),
                ("huge_int", "d.pfm", b"Pf\n99999999999999999999999 1\n-1\n")]
    if reader == "cam_txt":
        text = seeds["cam_txt"][0][1]["00000001_cam.txt"].decode()
        e, k, d = parse_cam(text)
        out = []
        for name, fn in [("rotation_zero", lambda e, k: e.__setitem__((slice(0, 3),) * 2, 0)),
                         ("rotation_x2", lambda e, k: e.__setitem__(
                             (slice(0, 3),) * 2, 2 * e[:3, :3])),
                         ("rotation_det_-1", lambda e, k: e.__setitem__(0, -e[0])),
                         ("fx_negative", lambda e, k: k.__setitem__((0, 0), -k[0, 0])),
                         ("fx_zero", lambda e, k: k.__setitem__((0, 0), 0.0)),
                         ("tvec_nan", lambda e, k: e.__setitem__((0, 3), float("nan"))),
                         ("K_inf", lambda e, k: k.__setitem__((0, 2), float("inf"))),
                         ("last_row", lambda e, k: e.__setitem__((3, 0), 1.0))]:
            e2, k2 = e.copy(), k.copy()
            fn(e2, k2)
            out.append((name, "00000001_cam.txt", format_cam(e2, k2, d).encode()))
        out += [("depth_swapped", "00000001_cam.txt", format_cam(e, k, [905, 2.5, 192, 425])
                 .encode()),
                ("interval_negative", "00000001_cam.txt", format_cam(e, k, [425, -2.5])
                 .encode()),
                ("num_depth_1e12", "00000001_cam.txt",
                 format_cam(e, k, [425, 2.5]).encode()[:-1] + b" 1000000000000\n"),
                ("missing_depth_line", "00000001_cam.txt",
                 "\n".join(text.splitlines()[:9]).encode()),
                ("empty", "00000001_cam.txt", b"")]
        return out
    if reader == "pair_txt":
        return [("score_nan", "pair.txt", b"2\n0\n1 1 nan\n1\n1 0 2.0\n"),
                ("score_inf", "pair.txt", b"2\n0\n1 1 inf\n1\n1 0 2.0\n"),
                ("score_negative", "pair.txt", b"2\n0\n1 1 -3\n1\n1 0 2.0\n"),
                ("id_out_of_range", "pair.txt", b"2\n0\n1 7 1.0\n1\n1 0 2.0\n"),
                ("id_negative", "pair.txt", b"2\n-1\n1 1 1.0\n1\n1 0 2.0\n"),
                ("self_pair", "pair.txt", b"2\n0\n1 0 1.0\n1\n1 0 2.0\n"),
                ("count_huge", "pair.txt", b"99999999999999999999\n0\n1 1 1.0\n"),
                ("source_count_huge", "pair.txt", b"2\n0\n1000000000000 1 1.0\n1\n1 0 2.0\n"),
                ("truncated", "pair.txt", b"2\n0\n2 1 1.0\n"),
                ("empty", "pair.txt", b"")]
    if reader == "ply":
        xyz = np.random.default_rng(1).uniform(-1, 1, (10, 3))
        good = ply_bytes(xyz)
        head, body = good.split(b"end_header\n", 1)
        return [("truncated_header", "r.ply", head[:40]),
                ("nameless_property", "r.ply", head + b"property float\nend_header\n" + body),
                ("vertex_1e12", "r.ply", ply_bytes(xyz, count="1000000000000")),
                ("vertex_negative", "r.ply", ply_bytes(xyz, count="-5")),
                ("vertex_2^64", "r.ply", ply_bytes(xyz, count="18446744073709551616")),
                ("bad_ascii_row", "r.ply",
                 ply_bytes(xyz, True).replace(b"\n", b"\nfoo bar\n", 12)[::1]),
                ("duplicate_property", "r.ply",
                 good.replace(b"property float z\n", b"property float z\nproperty float x\n")),
                ("body_truncated", "r.ply", good[:-7]),
                ("unknown_format", "r.ply", good.replace(b"binary_little_endian", b"binary_mid")),
                ("list_property_huge", "r.ply",
                 head + b"element face 1000000000000\nproperty list uchar int vertex_indices\n"
                 b"end_header\n" + body, None),
                ("empty", "r.ply", b"")]
    model = tiny_colmap()
    if reader == "colmap_txt":
        t = model.text()
        pts, ims, cams = t["points3D.txt"], t["images.txt"], t["cameras.txt"]
        return [("rgb_300", "points3D.txt", pts.replace(" 10 20 30 ", " 300 20 30 ").encode()),
                ("rgb_-1", "points3D.txt", pts.replace(" 10 20 30 ", " -1 20 30 ").encode()),
                ("track_id_2^63", "points3D.txt",
                 pts.replace("\n1 ", "\n9223372036854775808 ", 1).encode(), None),
                ("point_id_2^64", "images.txt", ims.replace(" 1 30.0", " 18446744073709551616 "
                                                             "30.0", 1).encode()),
                ("fx_nan", "cameras.txt", cams.replace("100.0 100.0", "nan 100.0").encode(),
                 None),
                ("camera_width_-1", "cameras.txt", cams.replace(" 80 64 ", " -1 64 ").encode()),
                ("image_line_short", "images.txt", ims.replace(" 1 a.png", " a.png").encode()),
                ("points_odd_tokens", "images.txt",
                 ims.replace(" 2 5.0 5.0 -1", " 2 5.0").encode()),
                ("empty_cameras", "cameras.txt", b"")]
    b = model.binary()
    return [("camera_count_2^40", "cameras.bin", struct.pack("<Q", 2**40) + b["cameras.bin"][8:]),
            ("image_count_2^40", "images.bin", struct.pack("<Q", 2**40) + b["images.bin"][8:]),
            ("points_count_2^62", "points3D.bin",
             struct.pack("<Q", 2**62) + b["points3D.bin"][8:]),
            ("name_unterminated", "images.bin", b["images.bin"].split(b"a.png")[0] + b"a.png"),
            ("model_id_99", "cameras.bin", b["cameras.bin"][:12] + struct.pack("<i", 99)
             + b["cameras.bin"][16:]),
            ("truncated_points", "points3D.bin", b["points3D.bin"][:-3]),
            ("empty_images", "images.bin", b"")]


def _mutate(data: bytes, rng: random.Random, text: bool) -> tuple[str, bytes]:
    """One random mutation of ``data``: (what was done, result)."""
    op = rng.choices(["bytes", "token", "lines", "cut", "count", "garbage"],
                     [30, 25 if text else 0, 15, 10, 10, 10])[0]
    out = bytearray(data)
    if op == "bytes":
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(max(1, len(out)))
            kind = rng.choice(["set", "ins", "del"])
            if kind == "set" and out:
                out[i] = rng.randrange(256)
            elif kind == "ins":
                out[i:i] = bytes([rng.randrange(256)])
            elif out:
                del out[i]
        return "bytes", bytes(out)
    if op == "token":
        spans = [m.span() for m in _NUMBER.finditer(data)]
        for _ in range(rng.randint(1, 3)):
            if not spans:
                break
            a, b = rng.choice(spans)
            tok = rng.choice(NASTY_TOKENS).encode()
            data = data[:a] + tok + data[b:]
            spans = [m.span() for m in _NUMBER.finditer(data)]
        return "token", data
    if op == "lines":
        if text:
            lines = data.split(b"\n")
            i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
            how = rng.choice(["delete", "duplicate", "swap"])
            if how == "delete":
                del lines[i]
            elif how == "duplicate":
                lines.insert(i, lines[j])
            else:
                lines[i], lines[j] = lines[j], lines[i]
            return f"line-{how}", b"\n".join(lines)
        i, n = rng.randrange(max(1, len(out))), rng.randint(1, 64)
        if rng.random() < 0.5:
            del out[i:i + n]
            return "chunk-delete", bytes(out)
        out[i:i] = out[i:i + n]
        return "chunk-duplicate", bytes(out)
    if op == "cut":
        return "truncate", bytes(out[:rng.randrange(max(1, len(out)))])
    if op == "count":  # a size or id field made huge, negative or NaN
        if text:
            spans = [m.span() for m in _NUMBER.finditer(data)]
            a, b = rng.choice(spans[:12]) if spans else (0, 0)
            tok = rng.choice(["1000000000000", "-1", "9223372036854775807", "4294967296",
                              "100000 100000"]).encode()
            return "big-number", data[:a] + tok + data[b:]
        i = rng.randrange(max(1, len(out) - 8)) & ~3
        val = rng.choice([struct.pack("<Q", 2**40), struct.pack("<q", -1),
                          struct.pack("<d", float("nan")), struct.pack("<d", float("inf")),
                          struct.pack("<Q", 2**63), struct.pack("<i", -7) * 2])
        out[i:i + 8] = val
        return "big-field", bytes(out)
    n = rng.choice([0, 1, 7, 100, 2000])
    if rng.random() < 0.5:
        return "garbage-bytes", bytes(rng.randrange(256) for _ in range(n))
    alphabet = "0123456789 .-+eE\nnaif\t"
    return "garbage-text", "".join(rng.choice(alphabet) for _ in range(n)).encode()


def fuzz_cases(reader: str, n: int, seed: int) -> list[dict]:
    """The ``reader``'s cases: its named attacks, then ``n`` random mutations of its seeds.

    Returns:
        ``[{"name", "files": {name: bytes}, "target": mutated file name, "broken": bool,
        "op": mutation}]``, the same for the same ``(reader, n, seed)``.
    """
    seeds = _seeds()[reader]
    base = dict(seeds[0][1])
    cases = []
    for name, fname, content, *tolerated in _named_attacks(reader):
        files = dict(base)
        files[fname] = content
        cases.append({"name": f"{reader}/{name}", "files": files, "target": fname,
                      "broken": not tolerated, "op": "named"})
    text = reader in ("cam_txt", "pair_txt", "colmap_txt")
    for i in range(n):
        rng = random.Random(f"{seed}:{reader}:{i}")
        sname, sfiles = seeds[i % len(seeds)]
        target = rng.choice(sorted(sfiles))
        use_text = text or (reader == "ply" and sname == "ascii")
        op, content = _mutate(sfiles[target], rng, use_text)
        files = dict(sfiles)
        files[target] = content
        cases.append({"name": f"{reader}/{sname}-{i:04d}", "files": files, "target": target,
                      "broken": None, "op": op})
    return cases


# ------------------------------------------------------------------------------ worker
def _worker_main() -> int:
    """In-tree worker: one JSON request per stdin line, one JSON answer per line."""
    proto = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # library prints go to stderr, the protocol keeps its own stream
    import tracemalloc
    import warnings

    import cvptools
    from cvptools.data import colmap as colmap_mod
    from cvptools.data import io as io_mod
    from cvptools.pipeline import evaluate as evaluate_mod

    readers: dict[str, Callable] = {
        "pfm": io_mod.read_pfm, "cam_txt": io_mod.read_cam_txt,
        "pair_txt": io_mod.read_pair_txt, "ply": evaluate_mod.read_ply,
        "colmap_txt": colmap_mod.read_colmap_model, "colmap_bin": colmap_mod.read_colmap_model,
    }
    meta = {"cvptools_file": cvptools.__file__,
            "ply_reader": f"{evaluate_mod.read_ply.__module__}.read_ply"}
    proto.write(json.dumps({"ready": meta}) + "\n")
    proto.flush()
    model_cache: dict = {}

    def status(field: str) -> int:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
        return 0

    for line in sys.stdin:
        req = json.loads(line)
        res: dict = {"exc_type": None, "message": "", "documented": False}
        if req["kind"] == "read":
            try:
                with open("/proc/self/clear_refs", "w") as f:
                    f.write("5")  # resets VmHWM to the current RSS
            except OSError:
                pass
            rss0 = status("VmRSS")
            tracemalloc.start()
            try:
                value = readers[req["reader"]](req["path"])
                del value
            except Exception as exc:  # noqa: BLE001 - classified by the parent
                res.update(exc_type=type(exc).__name__, message=str(exc)[:400],
                           documented=isinstance(exc, (ValueError, OSError)))
            res["traced_peak"] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            res["rss_growth"] = max(0, status("VmHWM") - rss0)
        else:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    out = _forward_case(req, model_cache)
                    res.update(out)
                except Exception as exc:  # noqa: BLE001
                    res.update(exc_type=type(exc).__name__, message=str(exc)[:400],
                               documented=isinstance(exc, ValueError))
            res["warnings"] = [f"{w.category.__name__}: {str(w.message)[:200]}"
                               for w in caught if "cvptools" in str(w.filename)]
        proto.write(json.dumps(res) + "\n")
        proto.flush()
    return 0


def _forward_case(req: dict, cache: dict) -> dict:
    """Runs one bad-tensor case in the worker (inside the tree's interpreter)."""
    import torch

    from cvptools.models import CVPConfig, CVPMVSNet

    if "net" not in cache:
        torch.manual_seed(0)
        torch.set_num_threads(1)
        cache["net"] = CVPMVSNet(CVPConfig(levels=2, coarse_planes=16,
                                           residual_hypotheses=8)).eval()
    net = cache["net"]
    z = np.load(req["inputs"])
    img, k, e = (torch.from_numpy(z[n].copy()) for n in ("images", "K", "E"))
    dmin, dmax = torch.tensor([float(z["dmin"])]), torch.tensor([float(z["dmax"])])
    case = req["case"]
    if case == "images_x255":
        img = img * 255
    elif case == "images_-1..1":
        img = img * 2 - 1
    elif case == "nan_pixel":
        img[0, 1, 0, 10, 10] = float("nan")
    elif case == "inf_pixel":
        img[0, 0, 2, 5, 5] = float("inf")
    elif case == "images_uint8":
        img = (img * 255).to(torch.uint8)
    elif case == "images_float64_cams_float32":
        img = img.double()
    elif case == "rotation_zero":
        e[0, 1, :3, :3] = 0
    elif case == "rotation_x2":
        e[0, 1, :3, :3] *= 2
    elif case == "rotation_det_-1":
        e[0, 1, 0, :] *= -1
    elif case == "reference_rotation_zero":
        e[0, 0, :3, :3] = 0
    elif case == "fx_negative":
        k[0, 1, 0, 0] *= -1
    elif case == "fx_zero":
        k[0, 2, 0, 0] = 0
    elif case == "extrinsics_nan":
        e[0, 2, 1, 3] = float("nan")
    elif case == "extrinsics_last_row":
        e[0, 1, 3, 0] = 1.0
    elif case == "intrinsics_last_row":
        k[0, 1, 2, 0] = 0.5
    elif case == "batch_0":
        img, k, e = img[:0], k[:0], e[:0]
        dmin, dmax = dmin[:0], dmax[:0]
    elif case == "images_4d":
        img = img[0]
    elif case == "intrinsics_4x4":
        k = torch.eye(4).expand(1, 3, 4, 4).clone()
    elif case == "views_mismatch":
        k = k[:, :2]
    elif case == "single_view":
        img, k, e = img[:, :1], k[:, :1], e[:, :1]
    elif case == "channels_1":
        img = img[:, :, :1]
    elif case == "depth_min_eq_max":
        dmax = dmin.clone()
    elif case == "depth_min_gt_max":
        dmin, dmax = dmax, dmin
    elif case == "depth_min_negative":
        dmin = -dmin
    elif case == "depth_nan":
        dmax = torch.tensor([float("nan")])
    elif case == "depth_shape_(1,2)":
        dmin = dmin.expand(1, 2)
    elif case == "size_63x80":
        img = img[..., :63, :]
    elif case == "size_2x2":
        img = img[..., :2, :2]
    elif case != "control":
        raise KeyError(case)
    with torch.inference_mode():
        out = net(img, k, e, dmin, dmax)
    conf = out.confidence.float()
    return {"conf_mean": float(conf.mean()) if conf.numel() else None,
            "depth_finite": bool(torch.isfinite(out.depth).all())}


TENSOR_CASES = ["control", "images_x255", "images_-1..1", "nan_pixel", "inf_pixel",
                "images_uint8", "images_float64_cams_float32", "rotation_zero", "rotation_x2",
                "rotation_det_-1", "reference_rotation_zero", "fx_negative", "fx_zero",
                "extrinsics_nan", "extrinsics_last_row", "intrinsics_last_row", "batch_0",
                "images_4d", "intrinsics_4x4", "views_mismatch", "single_view", "channels_1",
                "depth_min_eq_max", "depth_min_gt_max", "depth_min_negative", "depth_nan",
                "depth_shape_(1,2)", "size_63x80", "size_2x2"]
#: Cases that are valid inputs (running is right; a mixed-dtype input may also be refused).
TENSOR_VALID = {"control", "images_float64_cams_float32", "size_63x80"}


def tree_env(tree: Path, extra_path: str | None = None, **extra: str) -> dict[str, str]:
    """Environment running ``tree``'s cvptools first on the path, single-threaded."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree) + (os.pathsep + extra_path if extra_path else "")
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1",
               PYTHONWARNINGS="ignore::DeprecationWarning", TQDM_DISABLE="1")
    env.update(extra)
    return env


class Worker:
    """A worker process of one tree with a per-request watchdog (killed and restarted on a
    timeout).

    Args:
        tree: the source tree (its parent of ``cvptools/``).
        start_timeout: seconds the interpreter may take to import cvptools.
    """

    def __init__(self, tree: Path, start_timeout: float = 300.0):
        self.tree = tree
        self.start_timeout = start_timeout
        self.proc: subprocess.Popen | None = None
        self.meta: dict = {}

    def _start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(HERE), "--worker"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=tree_env(self.tree),
            text=True, start_new_session=True)
        ready = self._readline(self.start_timeout)
        if ready is None:
            self.close()
            raise RuntimeError(f"worker for {self.tree} did not start")
        self.meta = json.loads(ready)["ready"]

    def _readline(self, timeout: float) -> str | None:
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        try:
            if not sel.select(timeout):
                return None
        finally:
            sel.close()
        return self.proc.stdout.readline() or None

    def call(self, req: dict, timeout: float) -> dict | None:
        """The worker's answer to ``req``, or None when it took over ``timeout`` seconds or
        died (the worker is then killed; the next call starts a fresh one)."""
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        line = self._readline(timeout)
        if line is None:
            died = self.proc.poll()
            self.close()
            return {"died": died} if died is not None else None
        return json.loads(line)

    def close(self) -> None:
        """Ends the worker process."""
        if self.proc is not None:
            if self.proc.poll() is None:
                with _suppress():
                    os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            self.proc = None


class _suppress:
    def __enter__(self):
        return self

    def __exit__(self, *exc) -> bool:
        return exc[0] is not None and issubclass(exc[0], OSError)


# ------------------------------------------------------------------------------ CLI cases
@dataclasses.dataclass
class Case:
    """One CLI case.

    Attributes:
        name: ``command/what``.
        args: the command line after ``python -m cvptools``; ``{w}`` is the case folder,
            ``{scene}`` its scene copy, ``{ref}`` its fusion input, ``{ply}`` a valid cloud.
        broken: whether the input is broken (exit 0 is then silent_wrong).
        names: strings of which the error line must contain one.
        setup: prepares the case folder (called with it).
        absent_on_failure: paths (under the case folder) that must not exist after a failure.
        check: called with (case folder, exit status) after the run; returns data-loss flags
            and may return ``"silent_wrong"`` to override an exit 0.
        env: extra environment.
        extra_path: a folder added to PYTHONPATH after the tree.
    """

    name: str
    args: list[str]
    broken: bool = True
    names: list[str] = dataclasses.field(default_factory=list)
    setup: Callable[[Path], None] | None = None
    absent_on_failure: list[str] = dataclasses.field(default_factory=list)
    check: Callable[[Path, int | None], list[str]] | None = None
    env: dict[str, str] = dataclasses.field(default_factory=dict)
    extra_path: str | None = None


def temp_files(folder: Path) -> list[str]:
    """Temp-file names left under ``folder`` (relative paths)."""
    if not folder.exists():
        return []
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if _TEMP_NAME.search(p.name))


def run_cli(tree: Path, case: Case, work: Path, timeout: float) -> dict:
    """Runs ``case`` against ``tree`` in ``work`` and classifies it."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    if case.setup:
        case.setup(work)
    before_temps = set(temp_files(work))
    args = [a.format(w=work, scene=work / SCENE, ref=work / "ref" / SCENE,
                     ply=work / "rec.ply") for a in case.args]
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "cvptools", *args], cwd=work,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=tree_env(tree, case.extra_path, **case.env),
                            start_new_session=True)
    try:
        _, err = proc.communicate(timeout=timeout)
        rc, timed_out = proc.returncode, False
    except subprocess.TimeoutExpired:
        with _suppress():
            os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        rc, timed_out = None, True
    wall = time.monotonic() - t0
    outcome = classify_cli(rc, err, timed_out, case.broken, case.names)
    flags = [f"temp file left: {t}" for t in temp_files(work) if t not in before_temps]
    if rc not in (0, None):
        flags += [f"left after failure: {p}" for p in case.absent_on_failure
                  if (work / p).exists() and (not (work / p).is_dir()
                                              or any((work / p).iterdir()))]
    if case.check:
        extra = case.check(work, rc)
        if "silent_wrong" in extra and outcome == "ok":
            outcome = "silent_wrong"
        flags += [f for f in extra if f != "silent_wrong"]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return {"name": case.name, "outcome": outcome, "data_loss": flags, "rc": rc,
            "wall_s": round(wall, 2),
            "stderr_last": lines[-1][:300] if lines else "",
            "stderr_lines": len(lines),
            **({"traceback_tail": [ln[:200] for ln in lines[-3:]]}
               if outcome == "traceback" else {})}


# ------------------------------------------------------------------------------ fixtures
@dataclasses.dataclass
class Fixtures:
    """Cached inputs shared by the CLI groups (tree-independent)."""

    cache: Path
    scene: Path  # the synthetic scene
    ref: Path  # a fusion input built from the scene's exact depths
    colmap: Path  # a COLMAP text model of the scene (sparse/, images/)


def make_fixtures(cache: Path, synth_tree: Path) -> Fixtures:
    """The synthetic scene (``cvptools synth`` with ``synth_tree``, once) and the inputs built
    from it by this script."""
    root = cache / "synth"
    scene = root / SCENE
    if not (scene / "pair.txt").exists():
        if root.exists():
            shutil.rmtree(root)
        subprocess.run([sys.executable, "-m", "cvptools", "synth", str(root), "--scenes", "1",
                        "--size", "160x128", "--views", "4", "--point-spacing", "2"],
                       check=True, env=tree_env(synth_tree), stdout=subprocess.DEVNULL)
    ref = cache / "ref" / SCENE
    if not (ref / "pair.txt").exists():
        tmp = cache / "ref.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        dst = tmp / SCENE
        for sub in ("images", "cams"):
            shutil.copytree(scene / sub, dst / sub)
        shutil.copy(scene / "pair.txt", dst / "pair.txt")
        (dst / "depth_est").mkdir()
        (dst / "confidence").mkdir()
        for p in sorted((scene / "depths").glob("*.pfm")):
            d = read_pfm_array(p)
            (dst / "depth_est" / p.name).write_bytes(write_pfm_bytes(d))
            (dst / "confidence" / p.name).write_bytes(write_pfm_bytes(np.ones_like(d)))
        if ref.parent.exists():
            shutil.rmtree(ref.parent)
        tmp.rename(ref.parent)
    colmap = cache / "colmap"
    if not (colmap / "sparse" / "points3D.txt").exists():
        if colmap.exists():
            shutil.rmtree(colmap)
        (colmap / "sparse").mkdir(parents=True)
        (colmap / "images").mkdir()
        for name, text in scene_colmap(scene).text().items():
            (colmap / "sparse" / name).write_text(text)
        for i in range(3):
            shutil.copy(scene / "images" / f"{i:08d}.png", colmap / "images" / f"view{i}.png")
    return Fixtures(cache, scene, ref, colmap)


def scene_colmap(scene: Path, views: int = 3) -> ColmapSpec:
    """A COLMAP text model of the scene's first ``views`` views: PINHOLE cameras (principal
    point +0.5 px: COLMAP puts pixel centres at half-integers), poses from the cam files, 3D
    points from view 0's exact depth on a pixel grid with their projections as tracks."""
    cams, ims, pts = [], [], []
    es, ks = [], []
    for i in range(views):
        e, k, _ = parse_cam((scene / "cams" / f"{i:08d}_cam.txt").read_text())
        es.append(e)
        ks.append(k)
        cams.append((i + 1, "PINHOLE", 160, 128,
                     [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5]))
    depth = read_pfm_array(scene / "depths" / "00000000.pfm")
    obs: list[list] = [[] for _ in range(views)]
    pid = 0
    for v in range(8, 128, 16):
        for u in range(8, 160, 16):
            d = float(depth[v, u])
            if not (np.isfinite(d) and d > 0):
                continue
            xc = d * np.linalg.solve(ks[0], [u, v, 1.0])
            xw = es[0][:3, :3].T @ (xc - es[0][:3, 3])
            track = []
            for i in range(views):
                p = ks[i] @ (es[i][:3, :3] @ xw + es[i][:3, 3])
                if p[2] <= 0:
                    continue
                x, y = p[0] / p[2], p[1] / p[2]
                if 0 <= x < 160 and 0 <= y < 128:
                    track.append((i + 1, len(obs[i])))
                    obs[i].append((round(float(x) + 0.5, 4), round(float(y) + 0.5, 4), pid + 1))
            if len(track) >= 2:
                pid += 1
                pts.append((pid, [round(float(c), 5) for c in xw], [120, 130, 140], 0.5, track))
            else:  # drop the observations of a point seen once
                for i, _ in track:
                    obs[i - 1].pop()
    for i in range(views):
        ims.append((i + 1, list(rot_to_qvec(es[i][:3, :3])), list(es[i][:3, 3]), i + 1,
                    f"view{i}.png", obs[i]))
    return ColmapSpec(cams, ims, pts)


def _copy_scene(fx: Fixtures, w: Path) -> Path:
    shutil.copytree(fx.scene, w / SCENE, ignore=shutil.ignore_patterns("depths", "masks"))
    return w / SCENE


def _copy_ref(fx: Fixtures, w: Path) -> Path:
    shutil.copytree(fx.ref, w / "ref" / SCENE)
    return w / "ref" / SCENE


def _edit_cam(path: Path, fn: Callable[[np.ndarray, np.ndarray, list], None]) -> None:
    e, k, d = parse_cam(path.read_text())
    fn(e, k, d)
    path.write_text(format_cam(e, k, d))


def _cam_edits() -> dict[str, Callable]:
    def rot_zero(e, k, d):
        e[:3, :3] = 0

    def rot_x2(e, k, d):
        e[:3, :3] *= 2

    def det_neg(e, k, d):
        e[0] *= -1

    def neg_fx(e, k, d):
        k[0, 0] *= -1

    def fx_zero(e, k, d):
        k[0, 0] = 0

    def nan_t(e, k, d):
        e[1, 3] = float("nan")

    def nan_k(e, k, d):
        k[1, 2] = float("nan")

    def swapped(e, k, d):
        d[:] = [d[3], -d[1], d[2], d[0]] if len(d) == 4 else [d[0] + 1000, -d[1]]

    return {"rotation_zero": rot_zero, "rotation_x2": rot_x2, "rotation_det_-1": det_neg,
            "fx_negative": neg_fx, "fx_zero": fx_zero, "tvec_nan": nan_t, "K_nan": nan_k,
            "depth_range_swapped": swapped}


def _pair_texts() -> dict[str, str]:
    ok = "4\n0\n3 1 275.5 2 198.0 3 95.5\n1\n3 2 280.8 0 274.4 3 217.3\n" \
         "2\n3 1 205.9 3 194.4 0 141.8\n3\n3 2 263.6 1 202.2 0 88.9\n"
    return {"pair_score_nan": ok.replace("275.5", "nan"),
            "pair_score_inf": ok.replace("275.5", "inf"),
            "pair_score_negative": ok.replace("275.5", "-275.5"),
            "pair_id_99": ok.replace("3 1 275.5", "3 99 275.5"),
            "pair_self": ok.replace("3 1 275.5", "3 0 275.5"),
            "pair_truncated": ok[:30]}


def files_cases(fx: Fixtures) -> list[Case]:
    """Group ``files``: one broken file per case through infer, fuse, evaluate, colmap2mvs."""
    cases: list[Case] = []
    infer = ["infer", "{scene}", "--out", "{w}/out", "--views", "3", "--planes", "48",
             "--quiet"]
    cam1 = f"{SCENE}/cams/00000001_cam.txt"

    def scene_with(edit: Callable[[Path], None] | None = None):
        def setup(w: Path) -> None:
            s = _copy_scene(fx, w)
            if edit:
                edit(s)
        return setup

    cases.append(Case("infer/control", infer, broken=False, setup=scene_with()))
    for name, fn in _cam_edits().items():
        cases.append(Case(f"infer/cam_{name}", infer, names=["00000001_cam.txt"],
                          setup=scene_with(lambda s, fn=fn: _edit_cam(
                              s / "cams" / "00000001_cam.txt", fn))))
    cases.append(Case("infer/cam_missing_depth_line", infer, names=["00000001_cam.txt"],
                      setup=scene_with(lambda s: (s / "cams" / "00000001_cam.txt").write_text(
                          "\n".join((fx.scene / cam1[len(SCENE) + 1:]).read_text()
                                    .splitlines()[:9])))))
    cases.append(Case("infer/cam_file_missing", infer, names=["00000001_cam.txt", "cams"],
                      setup=scene_with(lambda s: (s / "cams" / "00000001_cam.txt").unlink())))
    for name, text in _pair_texts().items():
        cases.append(Case(f"infer/{name}", infer, names=["pair.txt"],
                          setup=scene_with(lambda s, t=text: (s / "pair.txt").write_text(t))))

    def cut_png(s: Path, keep: float) -> None:
        p = s / "images" / "00000001.png"
        p.write_bytes(p.read_bytes()[:int(len(p.read_bytes()) * keep)])

    cases.append(Case("infer/image_truncated", infer, names=["00000001.png"],
                      setup=scene_with(lambda s: cut_png(s, 0.5))))
    cases.append(Case("infer/image_empty", infer, names=["00000001.png"],
                      setup=scene_with(lambda s: cut_png(s, 0.0))))
    cases.append(Case("infer/image_text", infer, names=["00000001.png"],
                      setup=scene_with(lambda s: (s / "images" / "00000001.png").write_text(
                          "not an image\n"))))

    # fuse on a fusion input made from the exact depths
    fuse = ["fuse", "{ref}", "--out", "{w}/cloud.ply", "--quiet"]

    def ref_with(edit: Callable[[Path], None] | None = None):
        def setup(w: Path) -> None:
            r = _copy_ref(fx, w)
            if edit:
                edit(r)
        return setup

    def pfm_edit(sub: str, how: str):
        def edit(r: Path) -> None:
            p = r / sub / "00000001.pfm"
            data = p.read_bytes()
            if how == "empty":
                p.write_bytes(b"")
            elif how == "truncated":
                p.write_bytes(data[:len(data) // 2])
            elif how == "garbage_header":
                p.write_bytes(b"Pf\nxx yy\n-1\n" + data[20:])
            elif how == "wrong_size":
                p.write_bytes(write_pfm_bytes(np.ones((32, 40), np.float32)))
            elif how == "missing":
                p.unlink()
        return edit

    cases.append(Case("fuse/control", fuse, broken=False, setup=ref_with()))
    for sub in ("depth_est", "confidence"):
        for how in ("empty", "truncated", "garbage_header", "wrong_size", "missing"):
            cases.append(Case(f"fuse/{sub}_{how}", fuse, names=["00000001.pfm", sub],
                              setup=ref_with(pfm_edit(sub, how)),
                              absent_on_failure=["cloud.ply"]))
    for name in ("rotation_zero", "fx_negative", "tvec_nan"):
        fn = _cam_edits()[name]
        cases.append(Case(f"fuse/cam_{name}", fuse, names=["00000001_cam.txt"],
                          setup=ref_with(lambda r, fn=fn: _edit_cam(
                              r / "cams" / "00000001_cam.txt", fn)),
                          absent_on_failure=["cloud.ply"]))
    cases.append(Case("fuse/pair_score_nan", fuse, names=["pair.txt"],
                      setup=ref_with(lambda r: (r / "pair.txt").write_text(
                          _pair_texts()["pair_score_nan"])), absent_on_failure=["cloud.ply"]))

    # evaluate with a broken reconstruction
    evaluate = ["evaluate", "--ply", "{ply}", "--scene", str(fx.scene), "--json",
                "{w}/m.json"]

    def rec(content: Callable[[], bytes]):
        def setup(w: Path) -> None:
            (w / "rec.ply").write_bytes(content())
        return setup

    pts = fx.scene / "points.ply"
    xyz = np.random.default_rng(2).uniform(-100, 100, (50, 3))
    good = ply_bytes(xyz)
    head = good.split(b"end_header\n", 1)[0]
    cases.append(Case("evaluate/control", evaluate, broken=False,
                      setup=rec(lambda: pts.read_bytes())))
    for name, content in [
        ("ply_truncated_header", lambda: head[:40]),
        ("ply_nameless_property", lambda: good.replace(b"end_header", b"property float\n"
                                                       b"end_header")),
        ("ply_vertex_1e12", lambda: ply_bytes(xyz, count="1000000000000")),
        ("ply_vertex_negative", lambda: ply_bytes(xyz, count="-3")),
        ("ply_bad_ascii_row", lambda: ply_bytes(xyz, True).replace(b"\n", b"\n1 2 x\n", 12)),
        ("ply_duplicate_property", lambda: good.replace(b"property float z\n",
                                                        b"property float z\nproperty float y\n")),
        ("ply_body_truncated", lambda: pts.read_bytes()[:-1001]),
        ("ply_empty", lambda: b""),
        ("ply_not_ply", lambda: b"solid stl\nendsolid\n"),
    ]:
        cases.append(Case(f"evaluate/{name}", evaluate, names=["rec.ply"], setup=rec(content),
                          absent_on_failure=["m.json"]))

    # colmap2mvs with a broken model
    conv = ["colmap2mvs", "{w}/sparse", "{w}/data/images", "{w}/mvs", "--quiet"]
    secret = b"\x89PNG secret outside the images folder"

    def copied_secret(w: Path, rc: int | None) -> list[str]:
        out = w / "mvs"
        files = [p for p in out.rglob("*") if p.is_file()] if out.exists() else []
        return [f"file from outside the images folder copied: {p.relative_to(w)}"
                for p in files if p.read_bytes() == secret]

    def model(edit: Callable[[dict], None] | None = None):
        def setup(w: Path) -> None:
            (w / "sparse").mkdir()
            shutil.copytree(fx.colmap / "images", w / "data" / "images")
            (w / "data" / "secret.png").write_bytes(secret)
            (w / "secret_abs.png").write_bytes(secret)
            files = {n: (fx.colmap / "sparse" / n).read_text() for n in
                     ("cameras.txt", "images.txt", "points3D.txt")}
            if edit:
                edit(files, w)
            for n, t in files.items():
                (w / "sparse" / n).write_text(t)
        return setup

    def sub(fname: str, old: str, new: str, count: int = 1):
        def edit(files: dict, w: Path) -> None:
            assert old in files[fname], (fname, old)
            files[fname] = files[fname].replace(old, new.format(w=w), count)
        return edit

    def first_point_field(i: int, value: str):
        def edit(files: dict, w: Path) -> None:
            lines = files["points3D.txt"].splitlines()
            tok = lines[1].split()
            tok[i] = value
            lines[1] = " ".join(tok)
            files["points3D.txt"] = "\n".join(lines) + "\n"
        return edit

    def camera_param(i: int, value: str):
        def edit(files: dict, w: Path) -> None:
            lines = files["cameras.txt"].splitlines()
            tok = lines[2].split()  # camera 2 (view 1)
            tok[4 + i] = value
            lines[2] = " ".join(tok)
            files["cameras.txt"] = "\n".join(lines) + "\n"
        return edit

    def image_field(i: int, value: str):
        def edit(files: dict, w: Path) -> None:
            lines = files["images.txt"].splitlines()
            tok = lines[3].split()  # image 2 (view 1)
            tok[i] = value.format(w=w)
            lines[3] = " ".join(tok)
            files["images.txt"] = "\n".join(lines) + "\n"
        return edit

    def track_id(value: str):
        def edit(files: dict, w: Path) -> None:
            files["points3D.txt"] = files["points3D.txt"].replace("\n1 ", f"\n{value} ", 1)
            files["images.txt"] = re.sub(r"(\S+ \S+) 1(?= |$)", rf"\1 {value}",
                                         files["images.txt"], count=1, flags=re.M)
        return edit

    names = {"cam": ["cameras.txt"], "img": ["images.txt"], "pts": ["points3D.txt"]}
    cases.append(Case("colmap2mvs/control", conv, broken=False, setup=model(),
                      check=copied_secret))
    for name, edit, nm in [
        ("rgb_300", first_point_field(4, "300"), names["pts"]),
        ("rgb_-1", first_point_field(5, "-1"), names["pts"]),
        ("track_id_2^63", track_id("9223372036854775808"), names["pts"] + names["img"]),
        ("name_dotdot", image_field(9, "../secret.png"), names["img"] + ["secret.png"]),
        ("name_absolute", image_field(9, "{w}/secret_abs.png"), names["img"] + ["secret_abs"]),
        ("name_duplicate", image_field(9, "view0.png"), names["img"] + ["view0.png"]),
        ("pinhole_fx_0", camera_param(0, "0"), names["cam"]),
        ("pinhole_fx_negative", camera_param(0, "-287.3"), names["cam"]),
        ("pinhole_cx_nan", camera_param(2, "nan"), names["cam"]),
        ("tvec_nan", image_field(6, "nan"), names["img"]),
        ("qvec_zero", lambda f, w: [image_field(i, "0")(f, w) for i in range(1, 5)],
         names["img"]),
        ("image_missing_on_disk", image_field(9, "nothere.png"), names["img"] + ["nothere"]),
        ("images_txt_truncated", lambda f, w: f.__setitem__("images.txt", f["images.txt"][:60]),
         names["img"]),
    ]:
        cases.append(Case(f"colmap2mvs/{name}", conv, names=nm, setup=model(edit),
                          absent_on_failure=["mvs/images", "mvs/cams", "mvs/pair.txt"],
                          check=copied_secret))
    return cases


def options_cases(fx: Fixtures) -> list[Case]:
    """Group ``options``: bad option values across the subcommands."""
    cases: list[Case] = []

    def scene(w: Path) -> None:
        _copy_scene(fx, w)
        (w / "afile").write_text("x\n")
        (w / "adir").mkdir()
        (w / "note.txt").write_text("not a checkpoint\n")

    def ref(w: Path) -> None:
        _copy_ref(fx, w)
        (w / "afile").write_text("x\n")
        (w / "adir").mkdir()
        shutil.copy(fx.scene / "points.ply", w / "rec.ply")

    infer = ["infer", "{scene}", "--out", "{w}/out", "--views", "3", "--planes", "48",
             "--quiet"]
    for flag, value in [("--views", "0"), ("--views", "-1"), ("--views", "1"),
                        ("--size", "0x0"), ("--size", "-160x128"), ("--size", "abc"),
                        ("--size", "2x2"), ("--levels", "0"), ("--levels", "9"),
                        ("--planes", "0"), ("--planes", "3"), ("--planes", "-2"),
                        ("--weights", "/dev/null"), ("--weights", "{w}/missing.pt"),
                        ("--weights", "{w}/note.txt"), ("--weights", "{w}/adir"),
                        ("--out", "{w}/afile"), ("--device", "bogus"),
                        ("--device", "cuda:7")]:
        args = list(infer)
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
        cases.append(Case(f"infer/{flag}={value.replace('{w}/', '')}", args, setup=scene,
                          names=[flag]))
    fuse = ["fuse", "{ref}", "--out", "{w}/cloud.ply", "--quiet"]
    for flag, value in [("--conf", "-1"), ("--conf", "2"), ("--conf", "nan"),
                        ("--reproj-px", "0"), ("--reproj-px", "-1"), ("--rel-depth", "inf"),
                        ("--min-views", "-1"), ("--num-src", "0"), ("--out", "{w}/adir"),
                        ("--out", "{w}/afile/x.ply"), ("--device", "bogus")]:
        args = list(fuse)
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
        cases.append(Case(f"fuse/{flag}={value.replace('{w}/', '')}", args, setup=ref,
                          names=[flag]))
    cases.append(Case("fuse/missing_scene", ["fuse", "{w}/nope", "--out", "{w}/c.ply"],
                      setup=ref, names=["nope"]))
    ev = ["evaluate", "--ply", "{ply}", "--scene", str(fx.scene)]
    for flag, value in [("--spacing", "inf"), ("--spacing", "0"), ("--spacing", "-1"),
                        ("--spacing", "nan"), ("--threshold", "0"), ("--threshold", "nan"),
                        ("--max-dist", "0"), ("--max-dist", "-5"), ("--json", "{w}/adir"),
                        ("--json", "{w}/afile/m.json"), ("--error-ply", "{w}/afile/e")]:
        cases.append(Case(f"evaluate/{flag}={value.replace('{w}/', '')}",
                          [*ev, flag, value], setup=ref, names=[flag]))
    cases.append(Case("evaluate/no_inputs", ["evaluate"], setup=ref))
    cases.append(Case("evaluate/--ply=missing", ["evaluate", "--ply", "{w}/none.ply", "--scene",
                                                 str(fx.scene)], setup=ref, names=["none.ply"]))
    rec = ["reconstruct", "{scene}", "--out", "{w}/rec", "--views", "3", "--planes", "48",
           "--quiet", "--no-eval"]
    for flag, value in [("--views", "0"), ("--conf", "2"), ("--out", "{w}/afile"),
                        ("--threshold", "-1")]:
        args = list(rec)
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
        if flag == "--threshold":
            args.remove("--no-eval")
        cases.append(Case(f"reconstruct/{flag}={value.replace('{w}/', '')}", args, setup=scene,
                          names=[flag]))

    def colmap(w: Path) -> None:
        shutil.copytree(fx.colmap, w / "c")
        (w / "afile").write_text("x\n")

    conv = ["colmap2mvs", "{w}/c/sparse", "{w}/c/images", "{w}/mvs", "--quiet"]
    for flag, value in [("--num-depth", "0"), ("--num-depth", "1000000000000"),
                        ("--num-src", "0"), ("--num-src", "-1"), ("--relax", "-1"),
                        ("--relax", "nan")]:
        cases.append(Case(f"colmap2mvs/{flag}={value}", [*conv, flag, value], setup=colmap,
                          names=[flag], absent_on_failure=["mvs/images", "mvs/cams"]))
    cases.append(Case("colmap2mvs/OUT=file", conv[:3] + ["{w}/afile", "--quiet"], setup=colmap,
                      names=["afile"]))
    train = ["train", "--out", "{w}/run", "--dataset", "planes", "--train-scenes", "2",
             "--val-scenes", "0", "--epochs", "1", "--max-steps-per-epoch", "1",
             "--batch-size", "1", "--height", "32", "--width", "40", "--coarse-planes", "8",
             "--num-views", "2", "--quiet", "--no-progress"]
    for flag, value in [("--batch-size", "0"), ("--lr", "-1"), ("--lr", "nan"),
                        ("--height", "0"), ("--levels", "0"), ("--coarse-planes", "3"),
                        ("--num-views", "1"), ("--out", "{w}/afile"),
                        ("--config", "{w}/nothere.json"), ("--config", "{w}/adir"),
                        ("--dataset", "bogus"), ("--epochs", "-1")]:
        args = list(train)
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
        cases.append(Case(f"train/{flag}={value.replace('{w}/', '')}", args, setup=scene,
                          names=[flag, "nothere", "adir", "afile"]))
    synth = ["synth", "{w}/s", "--scenes", "1", "--size", "40x32", "--views", "3",
             "--point-spacing", "0", "--supersample", "1"]
    for flag, value in [("--size", "0x0"), ("--size", "axb"), ("--views", "0"),
                        ("--scenes", "-1"), ("--supersample", "0"), ("--point-spacing", "-1"),
                        ("--seed", "-5")]:
        args = list(synth)
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
        cases.append(Case(f"synth/{flag}={value}", args, setup=scene, names=[flag]))
    for flag, value in [("--size", "0x0"), ("--depth-min", "0"), ("--depth-min", "-1"),
                        ("--depth-max", "nan"), ("--depth-min", "1000"),
                        ("--baseline-deg", "0"), ("--baseline-deg", "200")]:
        cases.append(Case(f"plan/{flag}={value}", ["plan", flag, value], setup=None,
                          names=[flag]))
    return cases


_SITECUSTOMIZE = '''"""Writes under $RELIABILITY_ENOSPC_DIR fail (ENOSPC) after N bytes."""
import builtins, errno, io, os
_DIR = os.path.realpath(os.environ["RELIABILITY_ENOSPC_DIR"])
_LEFT = [int(os.environ.get("RELIABILITY_ENOSPC_BYTES", "0"))]
_MARK = os.environ.get("RELIABILITY_ENOSPC_MARK")
_open, _write = io.open, os.write


def _under(p):
    try:
        return os.path.realpath(p).startswith(_DIR + os.sep)
    except (TypeError, ValueError):
        return False


def _spend(n, name):
    if n > _LEFT[0]:
        _LEFT[0] = 0
        if _MARK:
            with _open(_MARK, "a") as f:
                f.write(str(name) + "\\n")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(name))
    _LEFT[0] -= n


class _Full:
    def __init__(self, f, name):
        self._f, self._name = f, name

    def write(self, b):
        _spend(len(b), self._name)
        return self._f.write(b)

    def writelines(self, lines):
        for ln in lines:
            self.write(ln)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()
        return False

    def __iter__(self):
        return iter(self._f)

    def __getattr__(self, name):
        return getattr(self._f, name)


def _full_open(file, mode="r", *args, **kwargs):
    f = _open(file, mode, *args, **kwargs)
    if any(c in mode for c in "wax+") and not isinstance(file, int) and _under(file):
        return _Full(f, file)
    return f


def _full_write(fd, data):
    try:
        name = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        name = ""
    if name and _under(name):
        _spend(len(data), name)
    return _write(fd, data)


builtins.open = io.open = _full_open
os.write = _full_write
'''


def diskfull_cases(fx: Fixtures) -> list[Case]:
    """Group ``diskfull``: writers on a disk that fills after N bytes."""
    cases: list[Case] = []
    hook = fx.cache / "enospc"
    hook.mkdir(exist_ok=True)
    (hook / "sitecustomize.py").write_text(_SITECUSTOMIZE)

    def full(n: int) -> dict[str, str]:
        return {"RELIABILITY_ENOSPC_DIR": "{full}", "RELIABILITY_ENOSPC_BYTES": str(n)}

    def injected(w: Path, rc: int | None) -> list[str]:
        return [] if (w / "enospc.log").exists() or rc not in (0,) else \
            ["silent_wrong"]  # exit 0 and the hook never fired: the case tested nothing

    def ref(w: Path) -> None:
        _copy_ref(fx, w)
        (w / "full").mkdir()
        shutil.copy(fx.scene / "points.ply", w / "rec.ply")

    def scene(w: Path) -> None:
        _copy_scene(fx, w)
        (w / "full").mkdir()

    def colmap(w: Path) -> None:
        shutil.copytree(fx.colmap, w / "c")
        (w / "full").mkdir()

    def case(name, args, setup, n, absent, broken=True):
        cases.append(Case(name, args, setup=setup, env=full(n), extra_path=str(hook),
                          absent_on_failure=absent, broken=broken,
                          names=["No space left", "disk is full", "full/"],
                          check=injected if broken else None))

    for n in (0, 64, 100_000):
        case(f"fuse/enospc_after_{n}B", ["fuse", "{ref}", "--out", "{w}/full/cloud.ply",
                                         "--quiet"], ref, n, ["full/cloud.ply"])
    for n in (0, 16):
        case(f"evaluate/json_enospc_after_{n}B",
             ["evaluate", "--ply", "{ply}", "--scene", str(fx.scene), "--json",
              "{w}/full/m.json"], ref, n, ["full/m.json"])
    for n in (0, 60_000):
        case(f"infer/enospc_after_{n}B",
             ["infer", "{scene}", "--out", "{w}/full/out", "--views", "3", "--planes", "48",
              "--quiet"], scene, n, [])
    case("colmap2mvs/enospc_after_0B",
         ["colmap2mvs", "{w}/c/sparse", "{w}/c/images", "{w}/full/mvs", "--quiet"], colmap, 0,
         ["full/mvs/cams", "full/mvs/pair.txt"])
    case("fuse/control_hook_unlimited", ["fuse", "{ref}", "--out", "{w}/full/cloud.ply",
                                          "--quiet"], ref, 10**12, [], broken=False)
    return cases


def _resolve_env(case: Case, w: Path) -> None:
    case.env = {k: v.replace("{full}", str(w / "full")) for k, v in case.env.items()}
    if "RELIABILITY_ENOSPC_DIR" in case.env:
        case.env["RELIABILITY_ENOSPC_MARK"] = str(w / "enospc.log")


# ------------------------------------------------------------------------------ groups
def run_fuzz(tree: Path, work: Path, seed: int, per_reader: int, timeout: float,
             readers: list[str] | None = None) -> tuple[list[dict], dict]:
    """Group ``fuzz``: every case of every reader through one worker of ``tree``."""
    worker = Worker(tree)
    results = []
    try:
        for reader in readers or ["pfm", "cam_txt", "pair_txt", "ply", "colmap_txt",
                                  "colmap_bin"]:
            for c in fuzz_cases(reader, per_reader, seed):
                d = work / "fuzz" / "case"
                if d.exists():
                    shutil.rmtree(d)
                d.mkdir(parents=True)
                for name, content in c["files"].items():
                    (d / name).write_bytes(content)
                target = d / c["target"]
                path = d if reader.startswith("colmap") else target
                res = worker.call({"kind": "read", "reader": reader, "path": str(path)},
                                  timeout)
                size = sum(len(v) for v in c["files"].values())
                results.append(_classify_read(c, res, target, size))
    finally:
        worker.close()
    return results, worker.meta


def _classify_read(c: dict, res: dict | None, target: Path, size: int) -> dict:
    out = {"name": c["name"], "op": c["op"], "data_loss": []}
    if res is None:
        return {**out, "outcome": "hang"}
    if "died" in res:
        return {**out, "outcome": "traceback", "exc_type": f"worker died ({res['died']})"}
    outcome = classify_exception(res["exc_type"], res["message"],
                                 [str(target), target.name], res["documented"])
    if outcome == "ok" and c["broken"]:
        outcome = "silent_wrong"
    if (res["traced_peak"] > TRACED_BUDGET + PER_BYTE * size
            or res["rss_growth"] > RSS_BUDGET + PER_BYTE * size):
        outcome = "excess_memory"
    out.update(outcome=outcome, exc_type=res["exc_type"],
               traced_peak_mib=round(res["traced_peak"] / 2**20, 1),
               rss_growth_mib=round(res["rss_growth"] / 2**20, 1))
    if outcome != "ok":
        out["message"] = res["message"][:240]
    return out


def run_tensors(tree: Path, fx: Fixtures, work: Path, timeout: float,
                cases: list[str] | None = None) -> list[dict]:
    """Group ``tensors``: bad tensors through ``CVPMVSNet.forward`` (random weights, 64x80,
    3 views of the synthetic scene)."""
    from PIL import Image

    work.mkdir(parents=True, exist_ok=True)
    inputs = work / "inputs.npz"
    imgs, ks, es, dmin, dmax = [], [], [], None, None
    for i in range(3):
        im = Image.open(fx.scene / "images" / f"{i:08d}.png").convert("RGB").resize(
            (80, 64), Image.BILINEAR)
        imgs.append(np.asarray(im, dtype=np.float32).transpose(2, 0, 1) / 255)
        e, k, d = parse_cam((fx.scene / "cams" / f"{i:08d}_cam.txt").read_text())
        k = k.copy()
        k[:2, :2] *= 0.5  # half the size; pixel centres at integers: c' = (c + 0.5) / 2 - 0.5
        k[:2, 2] = (k[:2, 2] + 0.5) * 0.5 - 0.5
        ks.append(k)
        es.append(e)
        if i == 0:
            dmin, dmax = d[0], d[3] if len(d) > 3 else d[0] + d[1] * 192
    np.savez(inputs, images=np.stack(imgs)[None], K=np.stack(ks)[None].astype(np.float32),
             E=np.stack(es)[None].astype(np.float32), dmin=dmin, dmax=dmax)
    worker = Worker(tree)
    results = []
    try:
        for name in cases or TENSOR_CASES:
            res = worker.call({"kind": "forward", "case": name, "inputs": str(inputs)}, timeout)
            out = {"name": f"forward/{name}", "data_loss": []}
            if res is None:
                results.append({**out, "outcome": "hang"})
                continue
            if "died" in res:
                results.append({**out, "outcome": "traceback", "exc_type": "worker died"})
                continue
            valid = name in TENSOR_VALID
            if res["exc_type"] is None:
                if valid:
                    outcome = "ok"
                elif res.get("warnings"):
                    outcome = "clean"  # warned
                else:
                    outcome = "silent_wrong"
            else:
                outcome = "clean" if res["documented"] else "traceback"
            out.update(outcome=outcome, exc_type=res["exc_type"],
                       message=res["message"][:240], warnings=res.get("warnings", []),
                       conf_mean=res.get("conf_mean"), depth_finite=res.get("depth_finite"))
            results.append(out)
    finally:
        worker.close()
    return results


def run_resume(tree: Path, fx: Fixtures, work: Path, timeout: float) -> list[dict]:
    """Group ``resume``: ``infer`` killed after K finished views, resumed, compared byte for
    byte with an uninterrupted run; plus resumes over an emptied or truncated depth map."""
    base = ["infer", str(fx.scene), "--views", "3", "--planes", "48", "--quiet"]
    results = []
    ref = work / "uninterrupted"
    if ref.exists():
        shutil.rmtree(ref)
    r = subprocess.run([sys.executable, "-m", "cvptools", *base, "--out", str(ref)],
                       env=tree_env(tree), capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        last = [ln for ln in r.stderr.splitlines() if ln.strip()][-1:] or [""]
        return [{"name": "infer/uninterrupted", "outcome": classify_cli(
            r.returncode, r.stderr, False, False), "data_loss": [], "rc": r.returncode,
            "stderr_last": last[0][:300]}]
    outputs = sorted(str(p.relative_to(ref)) for p in ref.rglob("*.pfm"))

    def compare(out: Path) -> list[str]:
        flags = [f"temp file left: {t}" for t in temp_files(out)]
        for rel in outputs:
            a, b = ref / rel, out / rel
            if not b.exists():
                flags.append(f"missing after resume: {rel}")
            elif a.read_bytes() != b.read_bytes():
                flags.append(f"differs from the uninterrupted run: {rel}" +
                             ("" if pfm_whole(b) else " (not a whole PFM)"))
        return flags

    for k in (1, 3):
        out = work / f"kill_after_{k}"
        if out.exists():
            shutil.rmtree(out)
        p = subprocess.Popen([sys.executable, "-m", "cvptools", *base, "--out", str(out)],
                             env=tree_env(tree), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        t0 = time.monotonic()
        while p.poll() is None and time.monotonic() - t0 < timeout:
            if len(list(out.glob(f"{SCENE}/depth_est/*.pfm"))) >= k:
                break
            time.sleep(0.05)
        killed = p.poll() is None
        with _suppress():
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        r = subprocess.run([sys.executable, "-m", "cvptools", *base, "--out", str(out)],
                           env=tree_env(tree), capture_output=True, text=True, timeout=timeout)
        outcome = classify_cli(r.returncode, r.stderr, False, False)
        results.append({"name": f"infer/sigkill_after_{k}_views", "outcome": outcome,
                        "killed_mid_run": killed, "rc": r.returncode,
                        "data_loss": compare(out) if r.returncode == 0 else []})
    for how in ("empty", "truncated"):
        for sub in ("depth_est", "confidence"):
            out = work / f"resume_{sub}_{how}"
            if out.exists():
                shutil.rmtree(out)
            shutil.copytree(ref, out)
            f = out / SCENE / sub / "00000002.pfm"
            f.write_bytes(b"" if how == "empty" else f.read_bytes()[:1000])
            r = subprocess.run([sys.executable, "-m", "cvptools", *base, "--out", str(out)],
                               env=tree_env(tree), capture_output=True, text=True,
                               timeout=timeout)
            flags = compare(out) if r.returncode == 0 else []
            outcome = classify_cli(r.returncode, r.stderr, False, False,
                                   ["00000002.pfm", sub])
            if outcome == "ok" and flags:
                outcome = "silent_wrong"  # reported the view done, left it broken
            results.append({"name": f"infer/resume_over_{how}_{sub}", "outcome": outcome,
                            "rc": r.returncode, "data_loss": flags})
    return results


def run_group(group: str, tree: Path, fx: Fixtures | None, work: Path, args) -> dict:
    """Runs one group on one tree: ``{"cases": [...], "meta": {...}}``."""
    t0 = time.monotonic()
    meta: dict = {}
    if group == "fuzz":
        cases, meta = run_fuzz(tree, work, args.seed, args.per_reader, args.read_timeout,
                               args.readers)
    elif group == "tensors":
        cases = run_tensors(tree, fx, work / "tensors", args.case_timeout,
                            args.tensor_cases)
    elif group == "resume":
        cases = run_resume(tree, fx, work / "resume", args.case_timeout)
    else:
        make = {"files": files_cases, "options": options_cases, "diskfull": diskfull_cases}
        todo = make[group](fx)
        if args.limit:
            todo = todo[:args.limit]

        def one(i_case):
            i, c = i_case
            w = work / group / f"{i:03d}"
            if c.env:
                _resolve_env(c, w)
            try:
                return run_cli(tree, c, w, args.case_timeout)
            except Exception as exc:  # noqa: BLE001 - a harness fault, kept out of the counts
                return {"name": c.name, "outcome": "harness_error", "data_loss": [],
                        "message": f"{type(exc).__name__}: {exc}"[:300]}

        with cf.ThreadPoolExecutor(args.jobs) as ex:
            cases = list(ex.map(one, enumerate(todo)))
    return {"cases": cases, "meta": meta, "wall_s": round(time.monotonic() - t0, 1)}


# ------------------------------------------------------------------------------ report
def summarise(cases: list[dict]) -> dict[str, int]:
    """Counts per outcome class, plus ``tried`` and ``data_loss`` (cases the harness itself
    failed on are left out and counted as ``harness_error``)."""
    counts = {"tried": 0, **{k: 0 for k in OUTCOMES}, "data_loss": 0, "harness_error": 0}
    for c in cases:
        if c["outcome"] == "harness_error":
            counts["harness_error"] += 1
            continue
        counts["tried"] += 1
        counts[c["outcome"]] += 1
        counts["data_loss"] += bool(c.get("data_loss"))
    return counts


COLUMNS = [("tried", "tried"), ("ok", "ok"), ("clean", "clean errors"),
           ("unclear", "unclear msg"), ("traceback", "tracebacks"), ("hang", "hangs"),
           ("excess_memory", "excess memory"), ("silent_wrong", "silent wrong"),
           ("data_loss", "data loss")]


def table(results: dict[str, dict[str, dict]], groups: list[str]) -> str:
    """Markdown table: one row per group, each cell ``tree1 → tree2 ...`` counts."""
    trees = list(results)
    head = "| case group | " + " | ".join(h for _, h in COLUMNS) + " |"
    lines = [f"Cells: {' → '.join(trees)}.", "", head,
             "|---" * (len(COLUMNS) + 1) + "|"]
    for g in groups:
        cells = []
        sums = {t: results[t][g]["summary"] if g in results[t] else None for t in trees}
        for key, _ in COLUMNS:
            cells.append(" → ".join("n/a" if sums[t] is None else str(sums[t][key])
                                    for t in trees))
        lines.append(f"| {g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _scrub(obj, subs: list[tuple[str, str]]):
    if isinstance(obj, str):
        for a, b in subs:
            obj = obj.replace(a, b)
        return obj
    if isinstance(obj, list):
        return [_scrub(v, subs) for v in obj]
    if isinstance(obj, dict):
        return {k: _scrub(v, subs) for k, v in obj.items()}
    return obj


def main(argv: list[str] | None = None) -> int:
    """Command line: ``--tree [NAME=]PATH`` (repeatable), ``--groups``, ``--seed``,
    ``--json``; see ``--help``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tree", action="append", default=[],
                    help="[NAME=]PATH of a source tree (repeatable; unnamed trees are called "
                         "before, after when two are given; default: this repository)")
    ap.add_argument("--groups", default=",".join(GROUPS),
                    help=f"comma-separated case groups (default {','.join(GROUPS)})")
    ap.add_argument("--seed", type=int, default=21, help="fuzzing seed (default 21)")
    ap.add_argument("--per-reader", type=int, default=250,
                    help="random mutations per reader, besides the named attacks (count; "
                         "default 250)")
    ap.add_argument("--readers", default=None,
                    help="comma-separated readers to fuzz (default all: pfm, cam_txt, "
                         "pair_txt, ply, colmap_txt, colmap_bin)")
    ap.add_argument("--tensor-cases", default=None, help="comma-separated forward cases")
    ap.add_argument("--limit", type=int, default=0,
                    help="first N cases of each CLI group only (count; 0 = all)")
    ap.add_argument("--jobs", type=int, default=2, help="CLI cases run at once (default 2)")
    ap.add_argument("--read-timeout", type=float, default=20.0,
                    help="seconds a reader case may take before it counts as a hang")
    ap.add_argument("--case-timeout", type=float, default=300.0,
                    help="seconds a CLI / forward case may take before it counts as a hang")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "rel_cache",
                    help="cache and work folder (default TMPDIR/rel_cache)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--combine", type=Path, nargs="+", default=None, metavar="RESULTS",
                    help="merge results files written by --json (trees in the given order) "
                         "into one table / --json file instead of running anything")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return _worker_main()
    if args.combine:
        docs = [json.loads(p.read_text()) for p in args.combine]
        merged = dict(docs[0])
        merged["trees"] = {n: t for d in docs for n, t in d["trees"].items()}
        merged["command"] = [d["command"] for d in docs]
        groups = [g for g in GROUPS if any(g in t for t in merged["trees"].values())]
        merged["groups"] = groups
        merged["table"] = table(merged["trees"], groups)
        print(merged["table"])
        if args.json:
            _write_json(args.json, merged)
        return 0
    args.readers = args.readers.split(",") if args.readers else None
    args.tensor_cases = args.tensor_cases.split(",") if args.tensor_cases else None
    groups = [g for g in args.groups.split(",") if g]
    unknown = set(groups) - set(GROUPS)
    if unknown:
        ap.error(f"--groups: unknown {sorted(unknown)}; choose from {', '.join(GROUPS)}")
    specs = args.tree or [str(HERE.parent.parent)]
    default_names = ["before", "after"] if len(specs) == 2 else [
        f"tree{i}" for i in range(len(specs))]
    trees: dict[str, Path] = {}
    for i, spec in enumerate(specs):
        name, _, path = spec.rpartition("=")
        trees[name or default_names[i]] = Path(path).resolve()
    for name, path in trees.items():
        if not (path / "cvptools" / "__init__.py").is_file():
            ap.error(f"--tree {name}={path}: no cvptools/ package there")
    args.cache.mkdir(parents=True, exist_ok=True)
    fx = None
    if set(groups) - {"fuzz"}:
        fx = make_fixtures(args.cache, next(iter(trees.values())))
    results: dict[str, dict] = {}
    for name, path in trees.items():
        results[name] = {}
        work = args.cache / "work" / name
        for g in groups:
            print(f"[{name}] {g} ...", file=sys.stderr, flush=True)
            try:
                r = run_group(g, path, fx, work, args)
            except Exception as exc:  # noqa: BLE001 - keep the other groups' results
                r = {"cases": [], "meta": {"harness_error": f"{type(exc).__name__}: {exc}"},
                     "wall_s": 0.0}
            r["summary"] = summarise(r["cases"])
            results[name][g] = r
            print(f"[{name}] {g}: {r['summary']} ({r['wall_s']} s)", file=sys.stderr,
                  flush=True)
    print(table(results, groups))
    if args.json:
        subs = []
        for name, path in trees.items():
            subs.append((str(path), f"<{name}>"))
        subs += [(str(args.cache), "<cache>"), (str(Path.home()), "<home>"),
                 (sys.prefix, "<venv>"), (tempfile.gettempdir(), "<tmp>")]
        subs.sort(key=lambda s: -len(s[0]))
        doc = {"benchmark": "benchmarks/reliability.py",
               "command": "benchmarks/reliability.py " + " ".join(
                   a for a in (argv if argv is not None else sys.argv[1:])),
               "seed": args.seed, "per_reader": args.per_reader, "groups": groups,
               "outcomes": list(OUTCOMES),
               "trees": {n: {g: {"summary": r["summary"], "wall_s": r["wall_s"],
                                 "meta": r["meta"], "cases": r["cases"]}
                             for g, r in res.items()} for n, res in results.items()},
               "table": table(results, groups)}
        _write_json(args.json, _scrub(doc, subs))
    return 0


def _write_json(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
