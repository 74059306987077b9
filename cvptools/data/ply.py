"""PLY point clouds (vertices only): one streaming atomic writer and one validating reader.

The writer, :class:`PlyWriter`, streams vertex chunks as binary little-endian PLY (``x y z``
float32, optional ``nx ny nz`` float32, optional ``red green blue`` uchar) into a temporary
file beside the target, with a fixed-width vertex count in the header (``element vertex
0000000257``) that is patched when it closes, then renames the file onto the target: memory
stays bounded and no half-written cloud is ever visible. :func:`write_ply` and
:func:`write_ply_points` write a whole cloud through it.

The reader, :func:`read_ply` (and :func:`read_ply_points` on top of it), accepts ``ascii``,
``binary_little_endian`` and ``binary_big_endian`` files whose first element is ``vertex``
with scalar properties of any PLY type; later elements (faces, ...) are ignored. It checks
the whole header (magic, one format line, element and property syntax, known types, unique
property names, ``end_header``) and the vertex count against the file's size before it
allocates anything, and reports every problem as a ``ValueError`` naming the file (and the
header line or data line).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cvptools._atomic import atomic_path

__all__ = ["PlyWriter", "write_ply", "read_ply", "write_ply_points", "read_ply_points"]

_COUNT_WIDTH = 10
_COUNT_FIELD = b"element vertex "
#: A header longer than this is refused (real headers are a few hundred bytes).
_MAX_HEADER = 1 << 16

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


# ---------------------------------------------------------------------------------- writing
def _vertex_dtype(normals: bool, colors: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    return np.dtype(fields)


def _rows3(x, name: str, n: int | None = None) -> np.ndarray:
    """``x`` (numpy or torch) as an ``(N, 3)`` array; ``n`` rows if given."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {x.shape}")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"{name} has {x.shape[0]} rows, points {n}")
    return x


def _colours_u8(c: np.ndarray) -> np.ndarray:
    if c.dtype == np.uint8:
        return c
    c = c.astype(np.float64)
    if np.isnan(c).any():
        raise ValueError("colors contain NaN")
    return np.round(np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)


class PlyWriter:
    """Context manager streaming vertices into a binary little-endian PLY, atomically.

    Args:
        path: the target ``.ply`` (parent folders are created; replaced atomically when the
            ``with`` block succeeds, untouched when it fails).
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
        try:
            self._file = open(tmp, "wb")
            lines = [b"ply", b"format binary_little_endian 1.0"]
            if self.comment:
                text = self.comment.replace("\r", " ").replace("\n", " ")
                lines.append(b"comment " + text.encode("ascii", "replace"))
            head = b"\n".join(lines) + b"\n"
            self._file.write(head)
            self._count_offset = len(head) + len(_COUNT_FIELD)
            self._file.write(_COUNT_FIELD + b"0" * _COUNT_WIDTH + b"\n")
            props = []
            for name in self.dtype.names:
                kind = "uchar" if self.dtype[name] == np.uint8 else "float"
                props.append(f"property {kind} {name}".encode())
            self._file.write(b"\n".join(props) + b"\nend_header\n")
        except BaseException as err:
            if self._file is not None:
                self._file.close()
            self._ctx.__exit__(type(err), err, err.__traceback__)
            raise
        return self

    def write(self, xyz, rgb=None, normals=None) -> None:
        """Append vertices.

        Args:
            xyz: ``(N, 3)`` finite positions (numpy or torch; written as float32).
            rgb: ``(N, 3)`` colours, uint8 or floats in ``[0, 1]`` (clipped, rounded); white
                when the file has colours and this is None.
            normals: ``(N, 3)`` normals (when the file has normals; zeros if None).

        Raises:
            ValueError: on wrong shapes, mismatched lengths, non-finite positions or NaN
                colours.
        """
        xyz = _rows3(xyz, "points").astype(np.float32)
        n = len(xyz)
        if not np.isfinite(xyz).all():
            raise ValueError("points must be finite")
        rec = np.zeros(n, dtype=self.dtype)
        rec["x"], rec["y"], rec["z"] = xyz.T
        if self.normals and normals is not None:
            nrm = _rows3(normals, "normals", n).astype(np.float32)
            rec["nx"], rec["ny"], rec["nz"] = nrm.T
        if self.colors:
            col = (np.full((n, 3), 255, np.uint8) if rgb is None
                   else _colours_u8(_rows3(rgb, "colors", n)))
            rec["red"], rec["green"], rec["blue"] = col.T
        if n:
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
    """Write a whole cloud at once (binary little-endian, atomic); see :class:`PlyWriter`.

    Args:
        path: target ``.ply``.
        xyz: ``(N, 3)`` finite positions.
        rgb: optional ``(N, 3)`` colours, uint8 or floats in ``[0, 1]``.
        normals: optional ``(N, 3)`` normals.
        comment: optional header comment.

    Raises:
        ValueError: on wrong shapes, mismatched lengths, non-finite positions or NaN colours
            (the target is left untouched).
    """
    with PlyWriter(path, normals=normals is not None, colors=rgb is not None,
                   comment=comment) as w:
        w.write(xyz, rgb, normals)


def write_ply_points(path: str | os.PathLike, points, colors=None, normals=None) -> None:
    """Write a point cloud as binary little-endian PLY, atomically (see :func:`write_ply`).

    Args:
        path: target ``.ply`` file (parent folders are created).
        points: ``(N, 3)`` coordinates (numpy or torch), written as float32.
        colors: optional ``(N, 3)`` RGB, uint8 or floats in ``[0, 1]`` (clipped, rounded).
        normals: optional ``(N, 3)`` normals, written as float32.

    Raises:
        ValueError: on wrong shapes, mismatched lengths or non-finite points.
    """
    pts = _rows3(points, "points")
    # Shapes are checked up front so no file is created for a bad call.
    if normals is not None:
        _rows3(normals, "normals", len(pts))
    if colors is not None:
        _rows3(colors, "colors", len(pts))
    write_ply(path, pts, colors, normals, comment="written by cvptools")


# ---------------------------------------------------------------------------------- reading
def _header(path: Path, f, size: int) -> tuple[str, int, list[tuple[str, str]], int]:
    """Parse and check the header: ``(format, vertex count, vertex properties, data start)``."""
    first = f.readline(16)
    if first.rstrip(b"\r\n") != b"ply":
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic on the first line)")
    fmt = None
    elements: list[str] = []
    count = None
    props: list[tuple[str, str]] = []
    lineno = 1
    while True:
        lineno += 1
        raw = f.readline(_MAX_HEADER)
        if f.tell() > _MAX_HEADER:
            raise ValueError(f"{path}: PLY header longer than {_MAX_HEADER} bytes "
                             "(no end_header)")
        if not raw:
            raise ValueError(f"{path}: truncated PLY header (no end_header after line "
                             f"{lineno - 1})")
        if not raw.endswith(b"\n"):
            raise ValueError(f"{path}:{lineno}: truncated PLY header (no end_header)")
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise ValueError(f"{path}:{lineno}: PLY header line is not ASCII") from None
        where = f"{path}:{lineno}"
        tok = line.split()
        if not tok:
            raise ValueError(f"{where}: empty PLY header line")
        key = tok[0]
        if key in ("comment", "obj_info"):
            continue
        if key == "end_header":
            if len(tok) != 1:
                raise ValueError(f"{where}: malformed line {line[:60]!r}")
            break
        if key == "format":
            if fmt is not None:
                raise ValueError(f"{where}: second format line")
            if len(tok) != 3 or tok[1] not in _FORMATS or tok[2] != "1.0":
                raise ValueError(f"{where}: unsupported PLY format line {line[:60]!r} (expected "
                                 f"'format {{{'|'.join(_FORMATS)}}} 1.0')")
            fmt = tok[1]
        elif key == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise ValueError(f"{where}: malformed element line {line[:60]!r} (expected "
                                 "'element NAME COUNT', COUNT an integer >= 0)")
            if tok[1] in elements:
                raise ValueError(f"{where}: element {tok[1]!r} declared twice")
            if not elements:
                if tok[1] != "vertex":
                    raise ValueError(f"{where}: the first element must be 'vertex', found "
                                     f"{tok[1]!r}")
                count = int(tok[2])
            elements.append(tok[1])
        elif key == "property":
            if not elements:
                raise ValueError(f"{where}: property before any element")
            is_list = len(tok) > 1 and tok[1] == "list"
            if is_list:
                if len(tok) != 5 or tok[2] not in _TYPES or tok[3] not in _TYPES:
                    raise ValueError(f"{where}: malformed list property {line[:60]!r} "
                                     "(expected 'property list COUNT_TYPE ITEM_TYPE NAME')")
                if len(elements) == 1:
                    raise ValueError(f"{where}: list properties in the vertex element are "
                                     "not supported")
                continue
            if len(tok) != 3:
                raise ValueError(f"{where}: malformed property line {line[:60]!r} (expected "
                                 "'property TYPE NAME')")
            if tok[1] not in _TYPES:
                raise ValueError(f"{where}: unknown property type {tok[1]!r}")
            if len(elements) == 1:
                if any(tok[2] == p for p, _ in props):
                    raise ValueError(f"{where}: vertex property {tok[2]!r} declared twice")
                props.append((tok[2], _TYPES[tok[1]]))
        else:
            raise ValueError(f"{where}: unexpected PLY header line {line[:60]!r}")
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no format line")
    if count is None:
        raise ValueError(f"{path}: PLY header has no vertex element")
    names = [p for p, _ in props]
    for need in ("x", "y", "z"):
        if need not in names:
            raise ValueError(f"{path}: vertex property {need!r} missing")
    start = f.tell()
    per_vertex = (sum(np.dtype(t).itemsize for _, t in props) if fmt != "ascii"
                  else 2 * len(props))  # ascii: at least one digit and a separator each
    if count * per_vertex > size - start + (1 if fmt == "ascii" else 0):
        have = (size - start) // per_vertex
        raise ValueError(f"{path}: truncated PLY ({count} vertices announced, the file holds "
                         f"{'at most ' if fmt == 'ascii' else ''}{have})")
    return fmt, count, props, start


def _ascii_vertices(path: Path, f, count: int, props: list[tuple[str, str]],
                    header_lines: int) -> dict[str, np.ndarray]:
    k = len(props)
    text = f.read()
    try:
        text = text.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: ASCII PLY data holds a non-ASCII byte at offset "
                         f"{exc.start}") from None
    rows: list[list[str]] = []
    lineno = header_lines
    for line in text.splitlines():
        lineno += 1
        if len(rows) == count:
            break
        tok = line.split()
        if not tok:
            continue
        if len(tok) != k:
            raise ValueError(f"{path}:{lineno}: vertex row has {len(tok)} values, the header "
                             f"declares {k} properties")
        rows.append(tok)
    if len(rows) < count:
        raise ValueError(f"{path}: truncated ASCII PLY ({len(rows)} of {count} vertices)")
    out = {}
    for j, (name, t) in enumerate(props):
        col = [r[j] for r in rows]
        try:
            vals = np.array(col, dtype=np.float64) if count else np.zeros(0)
        except ValueError:
            bad = next(i for i, s in enumerate(col) if not _is_number(s))
            raise ValueError(f"{path}:{_row_line(text, header_lines, bad)}: property {name!r}: "
                             f"{col[bad][:30]!r} is not a number") from None
        dt = np.dtype(t)
        if dt.kind in "iu":
            info = np.iinfo(dt)
            ok = np.isfinite(vals) & (vals == np.round(vals)) & (vals >= info.min) & (
                vals <= info.max)
            if not ok.all():
                bad = int(np.flatnonzero(~ok)[0])
                raise ValueError(f"{path}:{_row_line(text, header_lines, bad)}: property "
                                 f"{name!r} of type {dt.name}: {col[bad][:30]!r} is out of "
                                 "range")
        out[name] = vals.astype(dt)
    return out


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _row_line(text: str, header_lines: int, row: int) -> int:
    """File line number of the ``row``-th non-empty data line."""
    seen = -1
    for i, line in enumerate(text.splitlines()):
        if line.strip():
            seen += 1
            if seen == row:
                return header_lines + i + 1
    return header_lines + 1


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY file (see the module docstring for what is checked).

    Args:
        path: the file.

    Returns:
        ``{"xyz": (N, 3) float64, "rgb": (N, 3) (if present), "normals": (N, 3) float32 (if
        present), "properties": every vertex property by name}``. Colours keep their stored
        type: uint8 for ``uchar``, float for ``float`` / ``double`` (no rounding).

    Raises:
        FileNotFoundError: missing file.
        IsADirectoryError: ``path`` is a folder.
        ValueError: naming the file (and line) for anything that is not a readable PLY point
            cloud.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, not a PLY file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: PLY file not found")
    size = path.stat().st_size
    with open(path, "rb") as f:
        fmt, count, props, start = _header(path, f, size)
        if fmt == "ascii":
            f.seek(0)
            header_lines = f.read(start).count(b"\n")
            arr = _ascii_vertices(path, f, count, props, header_lines)
        else:
            e = "<" if fmt == "binary_little_endian" else ">"
            dt = np.dtype([(n, e + t) for n, t in props])
            raw = f.read(dt.itemsize * count)
            if len(raw) < dt.itemsize * count:  # the file shrank since the size check
                raise ValueError(f"{path}: truncated PLY ({len(raw) // dt.itemsize} of "
                                 f"{count} vertices)")
            rec = np.frombuffer(raw, dtype=dt, count=count)
            arr = {n: rec[n].astype(rec[n].dtype.newbyteorder("=")) for n, _ in props}
    names = set(arr)
    out = {"xyz": np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64),
           "properties": arr}
    if {"red", "green", "blue"} <= names:
        out["rgb"] = np.stack([arr["red"], arr["green"], arr["blue"]], 1)
    if {"nx", "ny", "nz"} <= names:
        out["normals"] = np.stack([arr["nx"], arr["ny"], arr["nz"]], 1).astype(np.float32)
    return out


def read_ply_points(path: str | os.PathLike):
    """Read the vertices of a PLY file as ``(points, colors, normals)``.

    Args:
        path: the file.

    Returns:
        ``(N, 3)`` float32 points; ``(N, 3)`` colours in their stored type (uint8 for
        ``uchar``, floats for ``float`` / ``double``) or None when the file has no ``red
        green blue``; ``(N, 3)`` float32 normals or None.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file (and line) when it is not a supported PLY.
    """
    cloud = read_ply(path)
    return cloud["xyz"].astype(np.float32), cloud.get("rgb"), cloud.get("normals")
