"""Minimal PLY point-cloud reader and writer (vertices only).

The writer emits binary little-endian PLY with ``x y z`` float32, optional ``nx ny nz``
float32 and optional ``red green blue`` uchar, atomically. The reader accepts ascii,
binary_little_endian and binary_big_endian files whose first element is ``vertex`` with
scalar properties (any PLY scalar type); later elements (faces, ...) are ignored.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cvptools._atomic import atomic_write_bytes

__all__ = ["write_ply_points", "read_ply_points"]

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _as_numpy(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {x.shape}")
    return x


def write_ply_points(path: str | os.PathLike, points, colors=None, normals=None) -> None:
    """Write a point cloud as binary little-endian PLY, atomically.

    Args:
        path: target ``.ply`` file (parent folders are created).
        points: ``(N, 3)`` coordinates (numpy or torch), written as float32.
        colors: optional ``(N, 3)`` RGB, uint8 or floats in ``[0, 1]`` (clipped, rounded).
        normals: optional ``(N, 3)`` normals, written as float32.

    Raises:
        ValueError: on wrong shapes, mismatched lengths or non-finite points.
    """
    pts = _as_numpy(points, "points").astype(np.float32)
    if not np.isfinite(pts).all():
        raise ValueError("points must be finite")
    n = pts.shape[0]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    if normals is not None:
        nrm = _as_numpy(normals, "normals").astype(np.float32)
        if nrm.shape[0] != n:
            raise ValueError(f"normals has {nrm.shape[0]} rows, points {n}")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols.update(nx=nrm[:, 0], ny=nrm[:, 1], nz=nrm[:, 2])
    if colors is not None:
        c = _as_numpy(colors, "colors")
        if c.shape[0] != n:
            raise ValueError(f"colors has {c.shape[0]} rows, points {n}")
        if c.dtype != np.uint8:
            c = c.astype(np.float64)
            if np.isnan(c).any():
                raise ValueError("colors contain NaN")
            c = np.round(np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        cols.update(red=c[:, 0], green=c[:, 1], blue=c[:, 2])
    data = np.empty(n, dtype=np.dtype(fields))
    for name, _ in fields:
        data[name] = cols[name]
    ply_names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by cvptools",
              f"element vertex {n}"]
    header += [f"property {ply_names[t]} {name}" for name, t in fields]
    header.append("end_header")
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + data.tobytes())


def read_ply_points(path: str | os.PathLike):
    """Read the vertices of a PLY file.

    Args:
        path: the file.

    Returns:
        ``(points, colors, normals)``: ``(N, 3)`` float32 points; ``(N, 3)`` uint8 colours or
        None when the file has no ``red green blue``; ``(N, 3)`` float32 normals or None.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file (and header line) when it is not a supported PLY.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PLY file not found: {path}")
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    nl = raw.find(b"\n", end)
    body = raw[nl + 1:] if nl >= 0 else b""
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, count, props, element = None, None, [], None
    for i, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0] in ("ply", "comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1] if len(tok) > 1 else ""
        elif tok[0] == "element":
            if element == "vertex":
                break  # the vertex block is complete
            if len(tok) != 3 or not tok[2].isdigit():
                raise ValueError(f"{path}:{i}: malformed element line {line!r}")
            element = tok[1]
            if element != "vertex":
                raise ValueError(f"{path}:{i}: the first element must be 'vertex', found "
                                 f"{element!r}")
            count = int(tok[2])
        elif tok[0] == "property" and element == "vertex":
            if len(tok) != 3 or tok[1] == "list":
                raise ValueError(f"{path}:{i}: unsupported vertex property {line!r}")
            if tok[1] not in _TYPES:
                raise ValueError(f"{path}:{i}: unknown property type {tok[1]!r}")
            props.append((tok[2], _TYPES[tok[1]]))
        else:
            raise ValueError(f"{path}:{i}: unexpected header line {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    if count is None:
        raise ValueError(f"{path}: no vertex element")
    names = [p for p, _ in props]
    for need in ("x", "y", "z"):
        if need not in names:
            raise ValueError(f"{path}: vertex property {need!r} missing")
    if fmt == "ascii":
        text = body.decode("ascii", errors="replace").split("\n")
        rows = [r.split() for r in text if r.strip()][:count]
        if len(rows) < count or any(len(r) < len(props) for r in rows):
            raise ValueError(f"{path}: {count} vertices announced, fewer found")
        table = np.array([r[: len(props)] for r in rows], dtype=np.float64).reshape(-1, len(props))
        data = {p: table[:, j] for j, p in enumerate(names)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(p, order + t if t[-1] != "1" else t) for p, t in props])
        if len(body) < dtype.itemsize * count:
            raise ValueError(f"{path}: truncated ({count} vertices announced, "
                             f"{len(body) // dtype.itemsize} present)")
        arr = np.frombuffer(body, dtype=dtype, count=count)
        data = {p: arr[p] for p in names}
    points = np.stack([data["x"], data["y"], data["z"]], 1).astype(np.float32)
    colors = normals = None
    if all(c in data for c in ("red", "green", "blue")):
        colors = np.stack([data["red"], data["green"], data["blue"]], 1).astype(np.uint8)
    if all(c in data for c in ("nx", "ny", "nz")):
        normals = np.stack([data["nx"], data["ny"], data["nz"]], 1).astype(np.float32)
    return points, colors, normals
