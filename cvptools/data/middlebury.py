"""The Middlebury multi-view sets (Seitz et al. 2006: temple, dino): reader and importer.

A ``*_par.txt`` file holds the image count on its first line, then one line per image::

    name k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3

with ``x = K (R X + t)``: ``[R | t]`` is world-to-camera, the image origin top-left, metres.
``K`` is taken as it is, with the top-left pixel's centre at ``(0, 0)`` (cvptools'
convention, docs/design.md sec. 3). The set's ``README.txt`` gives the object's bounding box
as two corners ``(x y z)`` on the lines after the words "bounding box".

Depth range (:func:`cvptools.data.calibrated.box_depth_ranges`): the bounding box's 8 corners
projected into each camera give its nearest and farthest depth, widened by ``margin`` times
the span on each side. Pairs: the ring holds photographs taken from (nearly) the same centre
(the gantry reaches a viewpoint twice, from above and upside down), so a source must lie
farther than ``min_baseline`` times the reference's distance to the box centre.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvptools._validation import check_camera_matrices
from cvptools.data.calibrated import (
    CalibratedView,
    box_depth_ranges,
    check_image_name,
    parse_numbers,
    select_source_views,
    visible_views,
    write_calibrated_scene,
)
from cvptools.data.io import DEFAULT_NUM_DEPTH

__all__ = [
    "MiddleburyCamera",
    "read_middlebury_par",
    "read_middlebury_bbox",
    "read_middlebury_views",
    "middlebury_to_mvsnet",
]

#: Largest ``*_par.txt`` / ``README.txt`` read (a few hundred views at most).
_MAX_BYTES = 1 << 22


@dataclass(frozen=True)
class MiddleburyCamera:
    """One line of a ``*_par.txt`` file.

    Attributes:
        name: the image file name.
        image_path: the image, in the par file's folder.
        intrinsics: ``(3, 3)`` float64 ``K`` (px).
        extrinsics: ``(4, 4)`` float64 world-to-camera ``[R | t]`` (metres).
        line: the line number in the par file.
    """

    name: str
    image_path: Path
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    line: int


def _read_text(path: Path, what: str) -> str:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, expected {what}")
    with open(path, "rb") as f:
        data = f.read(_MAX_BYTES + 1)
    if len(data) > _MAX_BYTES:
        raise ValueError(f"{path}: larger than {_MAX_BYTES} bytes, not {what}")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None


def read_middlebury_par(path: str | os.PathLike,
                        check_images: bool = True) -> list[MiddleburyCamera]:
    """Read a Middlebury ``*_par.txt`` file (layout in the module docstring).

    Blank lines are skipped.

    Args:
        path: the file.
        check_images: require every image to exist in the file's folder.

    Returns:
        One :class:`MiddleburyCamera` per image line, in file order.

    Raises:
        FileNotFoundError: ``path`` missing, or (with ``check_images``) an image missing,
            naming the par file's line.
        ValueError: ``"FILE:LINE: message"`` for a count that is not a non-negative integer
            or does not match the lines, a line without 21 decimal numbers after the name, a
            name that leaves the folder or repeats, or a camera
            :func:`cvptools._validation.check_camera_matrices` refuses (focal lengths <= 0,
            last row of ``K`` other than ``(0, 0, 1)``, a rotation that is not orthonormal
            with det +1).
    """
    path = Path(path)
    text = _read_text(path, "a Middlebury *_par.txt file")
    lines = [(i + 1, s.strip()) for i, s in enumerate(text.splitlines()) if s.strip()]
    if not lines:
        raise ValueError(f"{path}:1: empty file, expected the image count")
    lineno, s = lines[0]
    if not re.fullmatch(r"[0-9]{1,9}", s):
        raise ValueError(f"{path}:{lineno}: image count {s[:40]!r} is not a non-negative "
                         "integer")
    count = int(s)
    if len(lines) - 1 != count:
        where = lines[count + 1][0] if len(lines) - 1 > count else len(text.splitlines()) + 1
        raise ValueError(f"{path}:{where}: the first line announces {count} images, the file "
                         f"has {len(lines) - 1} image lines")
    cams, seen = [], {}
    for lineno, s in lines[1:]:
        where = f"{path}:{lineno}"
        name, _, rest = s.partition(" ")
        check_image_name(name, where)
        if name in seen:
            raise ValueError(f"{where}: image {name[:60]!r} already on line {seen[name]}")
        seen[name] = lineno
        v = parse_numbers(rest, where, 21)
        K = np.array(v[0:9]).reshape(3, 3)
        E = np.eye(4)
        E[:3, :3] = np.array(v[9:18]).reshape(3, 3)
        E[:3, 3] = v[18:21]
        check_camera_matrices(K, E, f"{where}: ", names=("K", "rotation R"))
        image = path.parent / name
        if check_images and not image.is_file():
            raise FileNotFoundError(f"{where}: image {image} not found")
        cams.append(MiddleburyCamera(name, image, K, E, lineno))
    return cams


def read_middlebury_bbox(path: str | os.PathLike) -> np.ndarray:
    """The bounding box of a Middlebury set's ``README.txt``.

    The first two parenthesised triples ``(x y z)`` after the words "bounding box"
    (case-insensitive; the first line mentioning them).

    Args:
        path: the README file.

    Returns:
        ``(2, 3)`` float64: the min corner, then the max corner (metres).

    Raises:
        FileNotFoundError: ``path`` missing.
        ValueError: ``"FILE:LINE: message"`` when there is no "bounding box" line, fewer than
            two triples after it, a triple without 3 decimal numbers, or a box of zero
            extent along an axis.
    """
    path = Path(path)
    text = _read_text(path, "a Middlebury README.txt")
    raw = text.splitlines()
    start = next((i for i, s in enumerate(raw) if "bounding box" in s.lower()), None)
    if start is None:
        raise ValueError(f"{path}:1: no line mentions the 'bounding box'")
    corners, at = [], []
    for i in range(start, len(raw)):
        line = raw[i]
        if i == start:  # "The (tight) bounding box ...": only what follows the words
            line = line[line.lower().index("bounding box") + len("bounding box"):]
        for m in re.finditer(r"\(([^()]*)\)", line):
            corners.append(parse_numbers(m.group(1).replace(",", " "), f"{path}:{i + 1}", 3))
            at.append(i + 1)
            if len(corners) == 2:
                break
        if len(corners) == 2:
            break
    if len(corners) < 2:
        raise ValueError(f"{path}:{start + 1}: expected two corners '(x y z)' after the "
                         f"'bounding box' line, found {len(corners)}")
    box = np.array(corners)
    lo, hi = box.min(0), box.max(0)
    if not (hi > lo).all():
        raise ValueError(f"{path}:{at[1]}: bounding box {box.tolist()} has zero extent along "
                         "an axis")
    return np.stack([lo, hi])


def _par_file(src: Path) -> Path:
    if src.is_file():
        return src
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: no such folder or file (a Middlebury set: *_par.txt, "
                                "README.txt and the images)")
    found = sorted(src.glob("*_par.txt"))
    if len(found) != 1:
        raise FileNotFoundError(f"{src}: expected one *_par.txt file, found {len(found)}"
                                + (f" ({', '.join(p.name for p in found)}): pass the file"
                                   if found else ""))
    return found[0]


def read_middlebury_views(src: str | os.PathLike) -> list[CalibratedView]:
    """The calibrated views of a Middlebury set: its ``*_par.txt`` (the one in the folder
    ``src``, or ``src`` itself) with the image sizes read from the image headers.

    Raises:
        FileNotFoundError / ValueError: as :func:`read_middlebury_par`, or an unreadable
            image.
    """
    from cvptools.data.scene import image_file_size

    par = _par_file(Path(src))
    views = []
    for c in read_middlebury_par(par):
        h, w = image_file_size(c.image_path)
        views.append(CalibratedView(c.name, c.image_path, c.intrinsics, c.extrinsics, h, w))
    if not views:
        raise ValueError(f"{par}:1: the file lists no image")
    return views


def middlebury_to_mvsnet(
    src: str | os.PathLike,
    out_dir: str | os.PathLike,
    bbox=None,
    margin: float = 0.05,
    size: tuple[int, int] | None = None,
    max_size: int | None = None,
    num_src: int = 10,
    min_baseline: float = 0.02,
    num_depth: int = DEFAULT_NUM_DEPTH,
    overwrite: bool = False,
    progress: bool = False,
):
    """Convert a Middlebury set into an MVSNet-layout scene.

    - Cameras: :func:`read_middlebury_views`; view ids ``0..N-1`` in par-file order, the
      original names in ``image_names.txt``.
    - Depth range per view: the bounding box rule of the module docstring.
    - Pairs: 27 points of the box (a 3x3x3 grid) are the scene points; sources are scored by
      their triangulation angles at the points both see and must lie farther than
      ``min_baseline`` times the reference's depth of the box centre
      (:func:`~cvptools.data.calibrated.select_source_views`).
    - Images: copied, or resized to ``size`` / ``max_size`` with the intrinsics rescaled
      (:func:`~cvptools.data.calibrated.write_calibrated_scene`).

    Args:
        src: the set's folder (holding one ``*_par.txt``, ``README.txt`` and the images), or
            its par file.
        out_dir: the scene folder to write.
        bbox: ``(2, 3)`` two opposite corners (metres) overriding the README's.
        margin: depth-range widening on each side, a fraction of the span (``>= 0``).
        size: output ``(height, width)`` in px, or None.
        max_size: output longest side in px, or None (not with ``size``).
        num_src: source views per reference in ``pair.txt``.
        min_baseline: smallest source baseline as a fraction of the scene distance.
        num_depth: plane count written to the cam files.
        overwrite: replace an existing scene in ``out_dir``.
        progress: a tqdm bar while writing the images.

    Returns:
        The written :class:`~cvptools.data.scene.MVSScene`.

    Raises:
        FileNotFoundError: missing par file, README (without ``bbox``) or image.
        ValueError: malformed files, bad arguments (named), a box not in front of a camera,
            or a view without a usable source.
    """
    par = _par_file(Path(src))
    views = read_middlebury_views(par)
    if bbox is None:
        bbox = read_middlebury_bbox(par.parent / "README.txt")
    E = np.stack([v.extrinsics for v in views])
    K = np.stack([v.intrinsics for v in views])
    names = [str(v.image_path) for v in views]
    ranges = box_depth_ranges(bbox, E, margin, names)
    lo, hi = np.asarray(bbox, dtype=np.float64).min(0), np.asarray(bbox, dtype=np.float64).max(0)
    grid = np.stack(np.meshgrid(*[np.linspace(lo[k], hi[k], 3) for k in range(3)],
                                indexing="ij"), -1).reshape(-1, 3)
    centre = (lo + hi) / 2
    dist = E[:, 2, :3] @ centre + E[:, 2, 3]
    tracks = visible_views(grid, K, E, [(v.height, v.width) for v in views])
    centers = np.stack([v.center for v in views])
    pairs = select_source_views(centers, grid, tracks, np.maximum(dist, 1e-12), num_src,
                                min_baseline, names)
    return write_calibrated_scene(out_dir, views, ranges, pairs, size, max_size, num_depth,
                                  overwrite, progress)
