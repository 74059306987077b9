"""COLMAP's dense array format: the ``.bin`` depth maps and normal maps of ``stereo/``.

Layout of a file (COLMAP's ``mvs::Mat<float>``, as its ``Read`` / ``Write`` define it):

1. an ASCII header ``{width}&{height}&{channels}&``: three positive decimal integers, each
   ended by ``&``, no newline;
2. right after the third ``&``, ``width * height * channels`` little-endian float32 values, the
   value of column ``x``, row ``y``, channel ``c`` at index ``x + width * (y + height * c)``:
   the column-major order of a ``(width, height, channels)`` array, i.e. one row-major
   ``(height, width)`` plane after the other.

A depth map has 1 channel (camera-frame z in the scene's unit, ``<= 0`` = no depth); a normal
map has 3 (the unit normal in the camera frame of its image). Python code sees these arrays as
``(H, W)`` and ``(H, W, 3)``, rows top-down, like :func:`~cvptools.data.io.read_pfm`.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from cvptools._atomic import atomic_path

__all__ = ["read_colmap_array", "write_colmap_array"]

#: Bytes :func:`read_colmap_array` looks at for the header (3 fields of <= 19 digits, 3 ``&``;
#: C++ stream parsing skips whitespace before a number, so a few blanks are allowed too).
_HEADER_BYTES = 96
_FIELD = re.compile(rb"[ \t\r\n\v\f]*([0-9]{1,19})")


def _header(head: bytes, path: Path) -> tuple[int, int, int, int]:
    """``(width, height, channels, payload offset)`` of the header at the start of ``head``."""
    values, pos = [], 0
    for name in ("width", "height", "channels"):
        m = _FIELD.match(head, pos)
        if m is None:
            raise ValueError(f"{path}: bad COLMAP array header: {name} (field {len(values) + 1}"
                             f" of 'width&height&channels&') is not a decimal integer, found "
                             f"{head[pos:pos + 16]!r}")
        end = m.end()
        if head[end:end + 1] != b"&":
            raise ValueError(f"{path}: bad COLMAP array header: {name} must be followed by '&',"
                             f" found {head[end:end + 8]!r}")
        value = int(m.group(1))
        if value < 1:
            raise ValueError(f"{path}: bad COLMAP array header: {name} {value} must be >= 1")
        values.append(value)
        pos = end + 1
    return values[0], values[1], values[2], pos


def read_colmap_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP dense array (a ``.geometric.bin`` / ``.photometric.bin`` depth or normal
    map; layout in the module docstring).

    The header is checked against the file size before anything is allocated: a header that
    announces more (or fewer) values than the file holds is refused. Values are returned as
    stored (NaN and infinity included).

    Args:
        path: the ``.bin`` file.

    Returns:
        float32 array in native byte order: ``(H, W)`` for 1 channel, ``(H, W, C)`` for
        ``C > 1`` channels; rows top-down, ``[y, x, c]`` = the value at column ``x``, row
        ``y``, channel ``c``.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file, for a malformed header, a payload shorter or longer
            than the header announces, or a folder.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, expected a COLMAP .bin array file")
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        width, height, channels, offset = _header(f.read(_HEADER_BYTES), path)
        count = width * height * channels  # Python ints: no overflow
        need, have = 4 * count, size - offset
        if have != need:
            what = ("truncated" if have < need
                    else f"{have - need} unexpected bytes after the data of")
            raise ValueError(
                f"{path}: {what} COLMAP array: the header announces {width}x{height}x{channels}"
                f" (width x height x channels) float32 = {need} bytes, the file holds {have}"
            )
        f.seek(offset)
        data = np.fromfile(f, dtype="<f4", count=count)
    if data.size != count:  # the file shrank while it was read
        raise ValueError(f"{path}: truncated COLMAP array ({data.size} of {count} values read)")
    planes = data.reshape(channels, height, width).astype(np.float32, copy=False)
    if channels == 1:
        return planes[0]
    return np.ascontiguousarray(planes.transpose(1, 2, 0))


def write_colmap_array(path: str | os.PathLike, array) -> None:
    """Write a COLMAP dense array atomically (layout in the module docstring).

    Args:
        path: target file (parent folders are created), e.g.
            ``stereo/depth_maps/{image name}.geometric.bin``.
        array: ``(H, W)`` (1 channel, a depth map) or ``(H, W, C)`` (``C`` channels, e.g. a
            normal map ``(H, W, 3)``); a numpy array, a torch tensor (any device) or nested
            sequences; written as little-endian float32. Values must be finite: COLMAP marks
            a missing depth by a value ``<= 0`` (write 0), and its fusion does not skip NaN.

    Raises:
        ValueError: naming ``array`` and the file, for another number of dimensions, an empty
            array, a value that is not a finite number, or one outside float32's range.
        OSError: from the file system.
    """
    path = Path(path)
    if hasattr(array, "detach") and hasattr(array, "cpu"):
        array = array.detach().cpu().numpy()
    try:
        arr = np.asarray(array, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"array (for {path}) is not an array of numbers: {exc}") from None
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3:
        raise ValueError(f"array (for {path}) must have shape (H, W) or (H, W, C), got "
                         f"{arr.shape}")
    if arr.size == 0:
        raise ValueError(f"array (for {path}) must not be empty, got shape {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        y, x, c = (int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"array (for {path}) must be finite, found {arr[y, x, c]} at row {y}, "
                         f"column {x}, channel {c} (write 0 where there is no depth)")
    big = np.abs(arr) > np.finfo(np.float32).max
    if big.any():
        y, x, c = (int(i) for i in np.argwhere(big)[0])
        raise ValueError(f"array (for {path}) has {arr[y, x, c]:g} at row {y}, column {x}, "
                         f"channel {c}, outside float32's range")
    height, width, channels = arr.shape
    planes = np.ascontiguousarray(arr.transpose(2, 0, 1), dtype="<f4")  # (C, H, W)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(f"{width}&{height}&{channels}&".encode("ascii"))
        planes.tofile(f)
