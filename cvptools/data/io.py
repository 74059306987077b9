"""Readers and writers of the MVSNet formats: PFM depth maps, ``cam.txt``, ``pair.txt``, images.

Conventions (docs/design.md sections 3 and 5): extrinsics are 4x4 world-to-camera matrices
(OpenCV axes), intrinsics are in pixels with integer pixel centres, depth is camera-frame z in the
scene's unit. Every writer is atomic (a temporary file beside the target, renamed onto it), so
an interrupted write never leaves a half-written file. Every reader raises ``FileNotFoundError``
for a missing file and ``ValueError`` naming the file (and line, for text formats) for a
malformed one.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from cvptools._atomic import atomic_path, atomic_write_bytes, atomic_write_text
from cvptools._validation import check_camera_matrices

__all__ = [
    "CamFile",
    "PfmHeader",
    "read_pfm",
    "read_pfm_header",
    "write_pfm",
    "read_cam_txt",
    "write_cam_txt",
    "read_pair_txt",
    "write_pair_txt",
    "read_image",
    "write_image",
    "DEFAULT_NUM_DEPTH",
    "MAX_NUM_DEPTH",
    "MAX_IMAGE_PIXELS",
]

#: Depth-plane count assumed when a ``cam.txt`` gives only ``depth_min depth_interval``
#: (MVSNet practice; the released CVP-MVSNet loader used 256).
DEFAULT_NUM_DEPTH = 192
#: Largest depth-plane count a ``cam.txt`` may give (a plane sweep over more is a typo).
MAX_NUM_DEPTH = 1_000_000
#: Largest image :func:`read_image` decodes (width x height), checked from the header first.
MAX_IMAGE_PIXELS = 100_000_000
#: Longest integer field the text readers convert (Python refuses > 4300 digits anyway).
_MAX_INT_DIGITS = 18

PathLike = str | os.PathLike


def _to_numpy(array, name: str) -> np.ndarray:
    """Accept numpy arrays, torch tensors (any device) and nested sequences."""
    if hasattr(array, "detach") and hasattr(array, "cpu"):
        array = array.detach().cpu().numpy()
    try:
        return np.asarray(array)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise ValueError(f"{name} could not be converted to an array: {exc}") from exc


def _check_exists(path: Path) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, expected a file")


# ---------------------------------------------------------------------------------- PFM
class PfmHeader(NamedTuple):
    """The header of a PFM file (see :func:`read_pfm_header`).

    Attributes:
        channels: 1 (``Pf``, grey) or 3 (``PF``, colour).
        width: image width (px).
        height: image height (px).
        scale: the header's scale; negative = little-endian payload.
        offset: byte offset of the payload (after the header's ending whitespace byte).
    """

    channels: int
    width: int
    height: int
    scale: float
    offset: int


#: Bytes of a file :func:`read_pfm_header` reads at most (4 fields of <= 64 bytes each).
_PFM_HEADER_BYTES = 4 * 66


def _parse_pfm_header(data: bytes, path: Path) -> PfmHeader:
    """The header at the start of ``data`` (the file's first bytes or all of it)."""
    # Header: three whitespace-separated fields after the magic, one whitespace byte after
    # the scale, then the payload. Writers disagree on newlines, so parse tokens.
    pos = 0
    tokens: list[bytes] = []
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
            if pos - start > 64:
                raise ValueError(f"{path}: bad PFM header (field {len(tokens) + 1} too long)")
        if start == pos:
            raise ValueError(
                f"{path}: bad PFM header (truncated after {len(tokens)} of 4 fields)"
            )
        tokens.append(data[start:pos])
    if pos >= len(data):
        raise ValueError(f"{path}: truncated PFM file (no pixel data after the header)")
    pos += 1  # the single whitespace byte ending the header
    magic = tokens[0]
    if magic == b"PF":
        channels = 3
    elif magic == b"Pf":
        channels = 1
    else:
        raise ValueError(
            f"{path}: bad PFM header: magic {magic[:8]!r}, expected b'PF' (colour) or b'Pf' (grey)"
        )
    if not all(re.fullmatch(rb"[+-]?[0-9]{1,%d}" % _MAX_INT_DIGITS, t) for t in tokens[1:3]):
        raise ValueError(
            f"{path}: bad PFM header: size {tokens[1][:16]!r} {tokens[2][:16]!r} is not two "
            "integers (width height)"
        )
    width, height = int(tokens[1]), int(tokens[2])
    if width < 1 or height < 1:
        raise ValueError(
            f"{path}: bad PFM header: size {width}x{height} (width x height) must be positive"
        )
    if not _FLOAT.match(tokens[3].decode("ascii", "replace")):
        raise ValueError(f"{path}: bad PFM header: scale {tokens[3][:16]!r} is not a number")
    scale = float(tokens[3])
    if scale == 0 or not math.isfinite(scale):
        raise ValueError(f"{path}: bad PFM header: scale {scale} must be finite and non-zero")
    return PfmHeader(channels, width, height, scale, pos)


def read_pfm_header(path: PathLike) -> PfmHeader:
    """Read and check only the header of a PFM file (see :func:`read_pfm`).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file, on a bad header.
    """
    path = Path(path)
    _check_exists(path)
    with open(path, "rb") as f:
        return _parse_pfm_header(f.read(_PFM_HEADER_BYTES), path)


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM image (a depth map, usually).

    The header is ``Pf`` (grey) or ``PF`` (colour), then ``W H``, then a scale whose sign
    gives the byte order (negative = little-endian, positive = big-endian); rows are stored
    bottom-up. NaN and infinity are returned as stored.

    Args:
        path: the ``.pfm`` file.

    Returns:
        float32 array, ``(H, W)`` for ``Pf`` or ``(H, W, 3)`` for ``PF``, rows top-down,
        native byte order.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file, on a bad header or a truncated payload.
    """
    path = Path(path)
    _check_exists(path)
    data = path.read_bytes()
    channels, width, height, scale, pos = _parse_pfm_header(data, path)
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    count = width * height * channels
    need = count * 4
    have = len(data) - pos
    if have < need:
        raise ValueError(
            f"{path}: truncated PFM file: {have} bytes of pixel data, expected {need} "
            f"for {width}x{height} (width x height) x {channels} float32"
        )
    if have == need + 1 and data[pos - 1 : pos + 1] == b"\r\n":
        pos += 1  # a header ended with CRLF (Windows writers)
    arr = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(arr.reshape(shape)[::-1]).astype(np.float32, copy=False)


def write_pfm(path: PathLike, array, little_endian: bool = True) -> None:
    """Write a PFM image atomically.

    Args:
        path: target file (parent folders are created).
        array: ``(H, W)`` grey or ``(H, W, 3)`` colour (``(H, W, 1)`` is written grey);
            numpy array or torch tensor, converted to float32. NaN/inf are kept.
        little_endian: byte order of the payload (scale ``-1`` if True, ``1`` otherwise).

    Raises:
        ValueError: on another shape or an empty array.
    """
    arr = _to_numpy(array, "array")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)):
        raise ValueError(f"array must have shape (H, W) or (H, W, 3), got {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"array must not be empty, got shape {arr.shape}")
    h, w = arr.shape[:2]
    magic = "PF" if arr.ndim == 3 else "Pf"
    dtype = np.dtype("<f4") if little_endian else np.dtype(">f4")
    header = f"{magic}\n{w} {h}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    payload = np.ascontiguousarray(arr[::-1], dtype=dtype).tobytes()
    atomic_write_bytes(path, header + payload)


# ---------------------------------------------------------------------------------- cam.txt
@dataclass
class CamFile:
    """The contents of an MVSNet ``cam.txt``.

    Attributes:
        intrinsics: ``(3, 3)`` float64 camera matrix ``K`` (pixels, integer pixel centres).
        extrinsics: ``(4, 4)`` float64 world-to-camera matrix.
        depth_min: nearest depth (scene unit).
        depth_interval: depth-plane spacing (scene unit).
        num_depth: plane count given by the file, or None when it gives none.
        depth_max: farthest depth, resolved by the reader's ``depth_max_policy``.
    """

    intrinsics: np.ndarray
    extrinsics: np.ndarray
    depth_min: float
    depth_interval: float
    num_depth: int | None
    depth_max: float


# Unambiguous (no nested repetition that backtracks on long fields), ASCII digits only.
_FLOAT = re.compile(
    r"[+-]?(?:(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|nan|inf|infinity)\Z",
    re.IGNORECASE | re.ASCII,
)


def _parse_floats(text: str, where: str, expect: int | None = None) -> list[float]:
    fields = text.split()
    values = []
    for f in fields:
        if not _FLOAT.match(f):
            raise ValueError(f"{where}: {f[:40]!r}{'...' if len(f) > 40 else ''} is not a "
                             "number")
        values.append(float(f))
    if expect is not None and len(values) != expect:
        raise ValueError(f"{where}: expected {expect} numbers, found {len(values)}")
    return values


def read_cam_txt(
    path: PathLike,
    depth_max_policy: str | float = "auto",
    num_depth: int = DEFAULT_NUM_DEPTH,
) -> CamFile:
    """Read an MVSNet ``cam.txt``.

    Layout: a line ``extrinsic``, 4 lines of the world-to-camera matrix, (blank), a line
    ``intrinsic``, 3 lines of ``K``, (blank), then ``depth_min depth_interval [num_depth
    [depth_max]]``. Blank lines are skipped; anything after the depth line is ignored.

    ``depth_max`` is resolved as follows:

    - ``depth_max_policy="auto"`` (default): the file's ``depth_max`` if it has one, else
      ``depth_min + depth_interval * N`` with ``N`` the file's ``num_depth`` if present, else
      the ``num_depth`` argument (192 in MVSNet practice, so DTU's ``425 2.5`` gives 905; the
      released CVP-MVSNet loader used 256, i.e. 1065).
    - ``depth_max_policy="interval"``: always ``depth_min + depth_interval * N`` (``N`` as
      above), ignoring a ``depth_max`` in the file.
    - a float: that value, whatever the file says (explicit override).

    Args:
        path: the file.
        depth_max_policy: ``"auto"``, ``"interval"`` or a float, see above.
        num_depth: plane count used when the file gives none.

    Returns:
        A :class:`CamFile` (float64 matrices).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: ``"FILE:LINE: message"`` for a missing line, a non-numeric or
            non-finite value, depth_min >= depth_max (saying when they look swapped), a
            non-positive interval, a ``num_depth`` outside ``[1, MAX_NUM_DEPTH]``, or a camera
            :func:`cvptools._validation.check_camera_matrices` refuses (a rotation block that
            is not orthonormal with det +1, a focal length <= 0, last rows other than
            ``(0, 0, 0, 1)`` / ``(0, 0, 1)``, a singular ``K``); also for a ``num_depth``
            argument outside ``[1, MAX_NUM_DEPTH]``.
    """
    path = Path(path)
    _check_exists(path)
    if not (depth_max_policy in ("auto", "interval") or isinstance(depth_max_policy, (int, float))):
        raise ValueError(
            f"depth_max_policy must be 'auto', 'interval' or a number, got {depth_max_policy!r}"
        )
    if isinstance(depth_max_policy, bool):
        raise ValueError(f"depth_max_policy must be 'auto', 'interval' or a number, got "
                         f"{depth_max_policy!r}")
    _check_num_depth(num_depth, "num_depth")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    # (line number, stripped content) of the non-blank lines.
    lines = [(i + 1, s.strip()) for i, s in enumerate(text.splitlines()) if s.strip()]
    n_total = len(text.splitlines())
    cursor = 0

    def take(what: str) -> tuple[int, str]:
        nonlocal cursor
        if cursor >= len(lines):
            raise ValueError(f"{path}:{n_total + 1}: missing {what} (file ended)")
        item = lines[cursor]
        cursor += 1
        return item

    lineno, s = take("the 'extrinsic' line")
    if s.lower() != "extrinsic":
        raise ValueError(f"{path}:{lineno}: expected 'extrinsic', found {s[:40]!r}")
    rows = []
    ext_line = lines[cursor][0] if cursor < len(lines) else n_total + 1
    for r in range(4):
        lineno, s = take(f"extrinsic row {r + 1} of 4")
        if s.lower() == "intrinsic":
            raise ValueError(f"{path}:{lineno}: missing extrinsic row {r + 1} of 4")
        rows.append(_parse_floats(s, f"{path}:{lineno}", 4))
    extrinsics = np.array(rows, dtype=np.float64)
    lineno, s = take("the 'intrinsic' line")
    if s.lower() != "intrinsic":
        raise ValueError(f"{path}:{lineno}: expected 'intrinsic', found {s[:40]!r}")
    rows = []
    int_line = lines[cursor][0] if cursor < len(lines) else n_total + 1
    for r in range(3):
        lineno, s = take(f"intrinsic row {r + 1} of 3")
        rows.append(_parse_floats(s, f"{path}:{lineno}", 3))
    intrinsics = np.array(rows, dtype=np.float64)
    depth_line, s = take("the depth line 'depth_min depth_interval [num_depth [depth_max]]'")
    where = f"{path}:{depth_line}"
    values = _parse_floats(s, where)
    if not 2 <= len(values) <= 4:
        raise ValueError(
            f"{where}: expected 2 to 4 numbers 'depth_min depth_interval [num_depth "
            f"[depth_max]]', found {len(values)}"
        )

    check_camera_matrices(
        intrinsics, extrinsics, f"{path}:",
        names=(f"{int_line}: intrinsic matrix", f"{ext_line}: extrinsic matrix"),
    )
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: depth values must be finite, got {values}")

    depth_min, depth_interval = values[0], values[1]
    file_num_depth: int | None = None
    if len(values) >= 3:
        if values[2] != int(values[2]) or not 1 <= values[2] <= MAX_NUM_DEPTH:
            raise ValueError(
                f"{where}: num_depth must be an integer in [1, {MAX_NUM_DEPTH}], got "
                f"{values[2]:g}"
            )
        file_num_depth = int(values[2])
    file_depth_max = values[3] if len(values) == 4 else None
    planes = file_num_depth if file_num_depth is not None else int(num_depth)
    if depth_interval <= 0:
        if len(values) == 4 and values[3] < depth_min:
            raise ValueError(
                f"{where}: depth_min {depth_min:g} > depth_max {values[3]:g} and the interval "
                f"{depth_interval:g} is negative: they look swapped"
            )
        raise ValueError(f"{where}: depth_interval must be > 0, got {depth_interval:g}")
    if depth_min <= 0:
        raise ValueError(f"{where}: depth_min must be > 0 (in front of the camera), got "
                         f"{depth_min:g}")
    if isinstance(depth_max_policy, (int, float)):
        depth_max = float(depth_max_policy)
        source = "depth_max_policy"
    elif depth_max_policy == "auto" and file_depth_max is not None:
        depth_max = file_depth_max
        source = "the file's depth_max"
    else:
        depth_max = depth_min + depth_interval * planes
        source = f"depth_min + {planes} * depth_interval"
    if not math.isfinite(depth_max) or depth_max <= depth_min:
        hint = ""
        if depth_max > 0 and depth_max < depth_min:
            hint = ": they look swapped"
        raise ValueError(
            f"{where}: depth_min {depth_min:g} must be < depth_max {depth_max:g} "
            f"(from {source}){hint}"
        )
    return CamFile(
        intrinsics=intrinsics,
        extrinsics=extrinsics,
        depth_min=float(depth_min),
        depth_interval=float(depth_interval),
        num_depth=file_num_depth,
        depth_max=float(depth_max),
    )


def _check_num_depth(value: object, name: str) -> None:
    """``ValueError`` unless ``value`` is an integer in ``[1, MAX_NUM_DEPTH]``."""
    try:
        ok = float(value) == int(value) and 1 <= int(value) <= MAX_NUM_DEPTH
    except (TypeError, ValueError, OverflowError):
        ok = False
    if isinstance(value, bool) or not ok:
        raise ValueError(f"{name} must be an integer in [1, {MAX_NUM_DEPTH}], got {value!r}")


def _fmt(x: float) -> str:
    """Shortest text that reads back to the same float64."""
    x = float(x)
    return repr(x) if math.isfinite(x) else str(x)


def write_cam_txt(
    path: PathLike,
    intrinsics,
    extrinsics,
    depth_min: float,
    depth_interval: float,
    num_depth: int | None = None,
    depth_max: float | None = None,
) -> None:
    """Write an MVSNet ``cam.txt`` atomically (values round-trip exactly through float64).

    The depth line has 2 numbers (``depth_min depth_interval``), 3 when ``num_depth`` is
    given, 4 when ``depth_max`` is given too. With ``depth_max`` but no ``num_depth`` the
    plane count is derived as ``round((depth_max - depth_min) / depth_interval)`` (at least 1)
    so the 4-number form can be written.

    Args:
        path: target file.
        intrinsics: ``(3, 3)`` ``K`` (numpy or torch).
        extrinsics: ``(4, 4)`` world-to-camera (numpy or torch); ``(3, 4)`` is completed.
        depth_min: nearest depth (> 0).
        depth_interval: plane spacing (> 0).
        num_depth: optional plane count (an integer in ``[1, MAX_NUM_DEPTH]``).
        depth_max: optional farthest depth (> depth_min).

    Raises:
        ValueError: before anything is written, for whatever :func:`read_cam_txt` would
            refuse in the file: wrong shapes, a camera
            :func:`cvptools._validation.check_camera_matrices` refuses, invalid depth values
            (including a ``depth_max`` the reader would compute as non-finite or equal to
            ``depth_min``), a plane count outside ``[1, MAX_NUM_DEPTH]``.
    """
    K = _to_numpy(intrinsics, "intrinsics").astype(np.float64)
    E = _to_numpy(extrinsics, "extrinsics").astype(np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics must have shape (3, 3), got {K.shape}")
    if E.shape == (3, 4):
        E = np.vstack([E, [0.0, 0.0, 0.0, 1.0]])
    if E.shape != (4, 4):
        raise ValueError(f"extrinsics must have shape (4, 4), got {E.shape}")
    check_camera_matrices(K, E)
    depth_min, depth_interval = float(depth_min), float(depth_interval)
    if not (math.isfinite(depth_min) and depth_min > 0):
        raise ValueError(f"depth_min must be finite and > 0, got {depth_min}")
    if not (math.isfinite(depth_interval) and depth_interval > 0):
        raise ValueError(f"depth_interval must be finite and > 0, got {depth_interval}")
    depth = [_fmt(depth_min), _fmt(depth_interval)]
    if depth_max is not None:
        depth_max = float(depth_max)
        if not (math.isfinite(depth_max) and depth_max > depth_min):
            raise ValueError(f"depth_max must be finite and > depth_min {depth_min}, got "
                             f"{depth_max}")
        if num_depth is None:
            derived = max(1.0, (depth_max - depth_min) / depth_interval)
            if not derived <= MAX_NUM_DEPTH:  # also catches an overflow to inf
                raise ValueError(
                    f"(depth_max - depth_min) / depth_interval = {derived:g} planes exceeds "
                    f"{MAX_NUM_DEPTH}: pass num_depth or a larger depth_interval"
                )
            num_depth = max(1, round(derived))
    if num_depth is not None:
        _check_num_depth(num_depth, "num_depth")
        depth.append(str(int(num_depth)))
    implied = depth_min + depth_interval * (DEFAULT_NUM_DEPTH if num_depth is None
                                            else int(num_depth))
    if depth_max is None and not (math.isfinite(implied) and implied > depth_min):
        raise ValueError(
            f"depth_min {depth_min:g} + planes * depth_interval {depth_interval:g} = "
            f"{implied:g} is not a depth range a reader can use: pass depth_max"
        )
    if depth_max is not None:
        depth.append(_fmt(depth_max))
    lines = ["extrinsic"]
    lines += [" ".join(_fmt(v) for v in row) for row in E]
    lines += ["", "intrinsic"]
    lines += [" ".join(_fmt(v) for v in row) for row in K]
    lines += ["", " ".join(depth), ""]
    atomic_write_text(path, "\n".join(lines))


# ---------------------------------------------------------------------------------- pair.txt
def read_pair_txt(
    path: PathLike, num_views: int | None = None
) -> dict[int, list[tuple[int, float]]]:
    """Read an MVSNet ``pair.txt``.

    Layout: the view count ``V``; then per view a line with the reference id and a line
    ``n id_1 score_1 ... id_n score_n`` (best first). Blank lines are skipped.

    Args:
        path: the file.
        num_views: number of views that exist (ids ``0 .. num_views-1``); defaults to the
            file's ``V``.

    Returns:
        ``{ref_id: [(src_id, score), ...]}`` in file order (references as listed, sources
        best first).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: ``"FILE:LINE: message"`` for a wrong count, a non-numeric field, a
            score that is NaN, infinite or negative, a duplicate reference, an id outside
            ``[0, V)`` or a source that is not listed as a reference (an absent view), or a
            view paired with itself.
    """
    pairs, _ = _read_pair_lines(path, num_views)
    return pairs


def _read_pair_lines(
    path: PathLike, num_views: int | None = None, id_bound: int | None = None
) -> tuple[dict[int, list[tuple[int, float]]], dict[int, tuple[int, int]]]:
    """:func:`read_pair_txt` plus ``{ref: (reference line, source line)}`` line numbers.

    ``id_bound`` (if given) replaces the id limit by ``max(V, id_bound)`` (scenes whose ids
    are not contiguous).
    """
    path = Path(path)
    _check_exists(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    raw = text.splitlines()
    lines = [(i + 1, s.strip()) for i, s in enumerate(raw) if s.strip()]
    if not lines:
        raise ValueError(f"{path}:1: empty file, expected the view count")

    def as_int(tok: str, where: str, what: str) -> int:
        if not re.fullmatch(r"[+-]?[0-9]+", tok):
            raise ValueError(f"{where}: {what} {tok[:40]!r} is not an integer")
        if len(tok.lstrip("+-")) > _MAX_INT_DIGITS:
            raise ValueError(f"{where}: {what} {tok[:40]}... has more than {_MAX_INT_DIGITS} "
                             "digits")
        return int(tok)

    lineno, s = lines[0]
    fields = s.split()
    if len(fields) != 1:
        raise ValueError(f"{path}:{lineno}: expected the view count alone, found {s[:40]!r}")
    count = as_int(fields[0], f"{path}:{lineno}", "view count")
    if count < 0:
        raise ValueError(f"{path}:{lineno}: view count must be >= 0, got {count}")
    bound = count if num_views is None else int(num_views)
    if id_bound is not None:
        bound = max(count, int(id_bound))
    if num_views is not None and count > bound:
        raise ValueError(f"{path}:{lineno}: lists {count} views but only {bound} exist")
    if len(lines) - 1 < 2 * count:
        missing_line = len(raw) + 1
        raise ValueError(
            f"{path}:{missing_line}: file ended after {(len(lines) - 1) // 2} of {count} "
            "views (each needs a reference line and a source line)"
        )
    if len(lines) - 1 > 2 * count:
        extra_line = lines[1 + 2 * count][0]
        raise ValueError(
            f"{path}:{extra_line}: unexpected content after the {count} views the first line "
            "announces"
        )
    pairs: dict[int, list[tuple[int, float]]] = {}
    src_lines: dict[int, int] = {}
    ref_lines: dict[int, int] = {}
    for k in range(count):
        ref_line, ref_s = lines[1 + 2 * k]
        where = f"{path}:{ref_line}"
        f = ref_s.split()
        if len(f) != 1:
            raise ValueError(f"{where}: expected one reference id, found {ref_s[:40]!r}")
        ref = as_int(f[0], where, "reference id")
        if not 0 <= ref < bound:
            raise ValueError(f"{where}: reference id {ref} is outside [0, {bound})")
        if ref in pairs:
            raise ValueError(f"{where}: reference id {ref} listed twice")
        src_line, src_s = lines[2 + 2 * k]
        where = f"{path}:{src_line}"
        f = src_s.split()
        n = as_int(f[0], where, "source count")
        if n < 0 or len(f) != 1 + 2 * n:
            raise ValueError(
                f"{where}: source count {n} needs {2 * n} numbers after it, found {len(f) - 1}"
            )
        srcs = []
        seen = set()
        for j in range(n):
            sid = as_int(f[1 + 2 * j], where, "source id")
            if not _FLOAT.match(f[2 + 2 * j]):
                raise ValueError(f"{where}: score {f[2 + 2 * j][:40]!r} is not a number")
            score = float(f[2 + 2 * j])
            if not (math.isfinite(score) and score >= 0):
                raise ValueError(
                    f"{where}: score {f[2 + 2 * j][:40]} of source {sid} of view {ref} must be "
                    "finite and >= 0"
                )
            if not 0 <= sid < bound:
                raise ValueError(
                    f"{where}: source id {sid} of view {ref} is outside [0, {bound}) "
                    "(an absent view)"
                )
            if sid == ref:
                raise ValueError(f"{where}: view {ref} lists itself as a source")
            if sid in seen:
                raise ValueError(f"{where}: source id {sid} listed twice for view {ref}")
            seen.add(sid)
            srcs.append((sid, score))
        pairs[ref] = srcs
        src_lines[ref] = src_line
        ref_lines[ref] = ref_line
    for ref, srcs in pairs.items():
        for sid, _ in srcs:
            if sid not in pairs:
                raise ValueError(
                    f"{path}:{src_lines[ref]}: source id {sid} of view {ref} is not listed as "
                    "a reference view (an absent view)"
                )
    return pairs, {r: (ref_lines[r], src_lines[r]) for r in pairs}


def write_pair_txt(path: PathLike, pairs: dict[int, list[tuple[int, float]]]) -> None:
    """Write an MVSNet ``pair.txt`` atomically.

    Args:
        path: target file.
        pairs: ``{ref_id: [(src_id, score), ...]}``, written in the dict's order (sources in
            list order, which should be best first).

    Raises:
        ValueError: on negative ids or scores that are non-finite or negative (what
            :func:`read_pair_txt` refuses), before anything is written.
    """
    out = [str(len(pairs))]
    for ref, srcs in pairs.items():
        if int(ref) != ref or int(ref) < 0:
            raise ValueError(f"pairs: reference id {ref!r} must be a non-negative integer")
        out.append(str(int(ref)))
        fields = [str(len(srcs))]
        for sid, score in srcs:
            if int(sid) != sid or int(sid) < 0:
                raise ValueError(f"pairs: source id {sid!r} of view {ref} must be a "
                                 "non-negative integer")
            if not (math.isfinite(float(score)) and float(score) >= 0):
                raise ValueError(f"pairs: score {score!r} of pair ({ref}, {sid}) must be finite "
                                 "and >= 0")
            fields += [str(int(sid)), _fmt(score)]
        out.append(" ".join(fields))
    atomic_write_text(path, "\n".join(out) + "\n")


# ---------------------------------------------------------------------------------- images
def read_image(path: PathLike) -> np.ndarray:
    """Read an image as float32 RGB in ``[0, 1]``.

    Grey images are expanded to 3 channels, an alpha channel is dropped; 8-bit images are
    divided by 255, 16-bit ones by 65535; float images are returned as stored.

    Args:
        path: an image file any imageio plugin reads (PNG, JPEG, ...).

    Returns:
        ``(H, W, 3)`` float32.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file when it cannot be decoded, is empty, or its header
            announces more than :data:`MAX_IMAGE_PIXELS` pixels (refused before decoding).
    """
    import imageio.v3 as iio

    path = Path(path)
    _check_exists(path)
    try:
        shape = tuple(int(n) for n in iio.improps(path).shape)
    except Exception as exc:
        raise ValueError(f"{path}: cannot read image ({type(exc).__name__}: {exc})") from None
    spatial = shape[:-1] if len(shape) >= 3 and shape[-1] <= 4 else shape
    if math.prod(spatial) > MAX_IMAGE_PIXELS:
        size = f"{spatial[-1]}x{spatial[-2]} (width x height)" if len(spatial) >= 2 else spatial
        raise ValueError(
            f"{path}: image header announces {size}, more than {MAX_IMAGE_PIXELS} pixels"
        )
    try:
        img = np.asarray(iio.imread(path))
    except Exception as exc:
        raise ValueError(f"{path}: cannot read image ({type(exc).__name__}: {exc})") from None
    if img.ndim == 3 and img.shape[0] == 1 and img.shape[-1] not in (1, 2, 3, 4):
        img = img[0]  # a one-frame stack
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"{path}: unsupported image shape {img.shape} (height, width, ...)")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f"{path}: empty image, {img.shape[1]}x{img.shape[0]} (width x height)")
    if img.shape[2] in (2, 4):  # drop alpha
        img = img[..., :-1]
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    if img.dtype == np.uint8:
        out = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        out = img.astype(np.float32) / 65535.0
    elif img.dtype == np.bool_:
        out = img.astype(np.float32)
    elif np.issubdtype(img.dtype, np.floating):
        out = img.astype(np.float32)
    else:
        raise ValueError(f"{path}: unsupported image dtype {img.dtype}")
    return np.ascontiguousarray(out)


def write_image(path: PathLike, array) -> None:
    """Write an 8-bit image atomically; the format follows the suffix (``.png``, ``.jpg``...).

    Args:
        path: target file.
        array: ``(H, W)``, ``(H, W, 3)`` or ``(H, W, 4)``; uint8, or floats in ``[0, 1]``
            (clipped, then rounded to ``round(255 x)``); numpy array or torch tensor.

    Raises:
        ValueError: on another shape, a NaN, or an unsupported dtype.
    """
    import imageio.v3 as iio

    arr = _to_numpy(array, "array")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] in (3, 4))):
        raise ValueError(f"array must have shape (H, W), (H, W, 3) or (H, W, 4), got {arr.shape}")
    if arr.dtype == np.uint8:
        out = arr
    elif np.issubdtype(arr.dtype, np.floating) or arr.dtype == np.bool_:
        arr = arr.astype(np.float64)
        if np.isnan(arr).any():
            raise ValueError("array contains NaN")
        out = np.round(np.clip(arr, 0.0, 1.0) * 255.0).astype(np.uint8)
    else:
        raise ValueError(f"array must be uint8 or floating point in [0, 1], got {arr.dtype}")
    path = Path(path)
    suffix = path.suffix.lower()
    kwargs = {"quality": 95} if suffix in (".jpg", ".jpeg") else {}
    if suffix in (".jpg", ".jpeg") and out.ndim == 3 and out.shape[2] == 4:
        out = out[..., :3]  # JPEG has no alpha
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.ascontiguousarray(out), extension=suffix or ".png", **kwargs)

