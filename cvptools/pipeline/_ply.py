"""Streaming PLY writer (binary little-endian) and a small vertex reader for point clouds.

The writer streams vertex chunks into a temporary file beside the target with a fixed-width
vertex count in the header (``element vertex 0000000000``), patches the count when closed and
renames the file onto the target, so memory stays bounded and no half-written cloud is ever
visible. The reader accepts ``ascii``, ``binary_little_endian`` and ``binary_big_endian``
files whose first element is ``vertex`` (other elements after it are ignored).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cvptools._atomic import atomic_path

__all__ = ["PlyWriter", "write_ply", "read_ply"]

_COUNT_WIDTH = 10
_COUNT_FIELD = b"element vertex "

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _vertex_dtype(normals: bool, colors: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    return np.dtype(fields)


class PlyWriter:
    """Context manager streaming vertices into a binary little-endian PLY.

    Args:
        path: the target ``.ply`` (replaced atomically when the ``with`` block succeeds).
        normals: write ``nx ny nz`` (float32).
        colors: write ``red green blue`` (uchar).
        comment: an optional header comment line.

    Example:
        >>> with PlyWriter("cloud.ply", normals=False) as w:
        ...     w.write(xyz, rgb)
    """

    def __init__(self, path: str | os.PathLike, normals: bool = True, colors: bool = True,
                 comment: str | None = None) -> None:
        self.path = Path(path)
        self.normals, self.colors = bool(normals), bool(colors)
        self.comment = comment
        self.dtype = _vertex_dtype(self.normals, self.colors)
        self.count = 0
        self._ctx = None
        self._file = None
        self._count_offset = 0

    def __enter__(self) -> PlyWriter:
        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        self._file = open(tmp, "wb")
        lines = [b"ply", b"format binary_little_endian 1.0"]
        if self.comment:
            lines.append(b"comment " + self.comment.replace("\n", " ").encode("ascii", "replace"))
        head = b"\n".join(lines) + b"\n"
        self._file.write(head)
        self._count_offset = len(head) + len(_COUNT_FIELD)
        self._file.write(_COUNT_FIELD + b"0" * _COUNT_WIDTH + b"\n")
        props = []
        for name in self.dtype.names:
            kind = "uchar" if self.dtype[name] == np.uint8 else "float"
            props.append(f"property {kind} {name}".encode())
        self._file.write(b"\n".join(props) + b"\nend_header\n")
        return self

    def write(self, xyz, rgb=None, normals=None) -> None:
        """Append vertices.

        Args:
            xyz: ``(N, 3)`` positions (converted to float32).
            rgb: ``(N, 3)`` colours, uint8 or floats in ``[0, 1]`` (when the file has colours).
            normals: ``(N, 3)`` unit normals (when the file has normals; zeros if None).
        """
        xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
        n = len(xyz)
        if n == 0:
            return
        rec = np.zeros(n, dtype=self.dtype)
        rec["x"], rec["y"], rec["z"] = xyz.T
        if self.normals and normals is not None:
            nrm = np.asarray(normals, dtype=np.float32).reshape(n, 3)
            rec["nx"], rec["ny"], rec["nz"] = nrm.T
        if self.colors:
            if rgb is None:
                col = np.full((n, 3), 255, dtype=np.uint8)
            else:
                col = np.asarray(rgb)
                if col.dtype != np.uint8:
                    col = np.round(np.clip(col.astype(np.float64), 0, 1) * 255).astype(np.uint8)
                col = col.reshape(n, 3)
            rec["red"], rec["green"], rec["blue"] = col.T
        self._file.write(rec.tobytes())
        self.count += n

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                if self.count >= 10**_COUNT_WIDTH:
                    raise ValueError(f"{self.path}: too many vertices ({self.count})")
                self._file.seek(self._count_offset)
                self._file.write(f"{self.count:0{_COUNT_WIDTH}d}".encode())
            self._file.close()
        except BaseException as err:
            self._file.close()
            self._ctx.__exit__(type(err), err, err.__traceback__)
            raise
        return bool(self._ctx.__exit__(exc_type, exc, tb))


def write_ply(path: str | os.PathLike, xyz, rgb=None, normals=None,
              comment: str | None = None) -> None:
    """Write a whole cloud at once (binary little-endian, atomic); see :class:`PlyWriter`."""
    with PlyWriter(path, normals=normals is not None, colors=rgb is not None,
                   comment=comment) as w:
        w.write(xyz, rgb, normals)


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY file.

    Returns:
        ``{"xyz": (N, 3) float64, "rgb": (N, 3) uint8 (if present), "normals": (N, 3)
        float32 (if present)}`` plus every vertex property by name under ``"properties"``.

    Raises:
        FileNotFoundError: missing file.
        ValueError: naming the file for anything that is not a readable PLY point cloud.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path}: not a PLY file (no 'ply' magic)")
        fmt, count, props, in_vertex, first = None, None, [], False, True
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header")
            tok = line.decode("ascii", "replace").split()
            if not tok or tok[0] in ("comment", "obj_info"):
                continue
            if tok[0] == "format":
                fmt = tok[1] if len(tok) > 1 else None
            elif tok[0] == "element":
                if first and (len(tok) < 3 or tok[1] != "vertex"):
                    raise ValueError(f"{path}: the first PLY element must be 'vertex'")
                if first:
                    try:
                        count = int(tok[2])
                    except ValueError:
                        raise ValueError(f"{path}: bad vertex count {tok[2]!r}") from None
                in_vertex, first = first, False
            elif tok[0] == "property" and in_vertex:
                if tok[1] == "list":
                    raise ValueError(f"{path}: list properties in the vertex element are not "
                                     "supported")
                if tok[1] not in _PLY_TYPES:
                    raise ValueError(f"{path}: unknown PLY type {tok[1]!r}")
                props.append((tok[2], _PLY_TYPES[tok[1]]))
            elif tok[0] == "end_header":
                break
        if count is None or not props:
            raise ValueError(f"{path}: PLY header has no vertex element")
        names = [p[0] for p in props]
        if not {"x", "y", "z"} <= set(names):
            raise ValueError(f"{path}: PLY vertices lack x, y, z")
        if fmt == "ascii":
            data = np.loadtxt(f, max_rows=count, ndmin=2) if count else np.zeros((0, len(props)))
            if data.shape[0] != count or data.shape[1] < len(props):
                raise ValueError(f"{path}: truncated ASCII PLY ({data.shape[0]} of {count} "
                                 "vertices)")
            arr = {n: data[:, i].astype(t) for i, (n, t) in enumerate(props)}
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            e = "<" if fmt == "binary_little_endian" else ">"
            dt = np.dtype([(n, e + t) for n, t in props])
            raw = f.read(dt.itemsize * count)
            if len(raw) < dt.itemsize * count:
                raise ValueError(f"{path}: truncated PLY ({len(raw) // dt.itemsize} of {count} "
                                 "vertices)")
            rec = np.frombuffer(raw, dtype=dt, count=count)
            arr = {n: rec[n] for n in names}
        else:
            raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    out = {"xyz": np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64),
           "properties": arr}
    if {"red", "green", "blue"} <= set(names):
        out["rgb"] = np.stack([arr["red"], arr["green"], arr["blue"]], 1).astype(np.uint8)
    if {"nx", "ny", "nz"} <= set(names):
        out["normals"] = np.stack([arr["nx"], arr["ny"], arr["nz"]], 1).astype(np.float32)
    return out
