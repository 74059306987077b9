"""Strecha et al.'s (EPFL) multi-view sets (fountain-P11, Herz-Jesu, ...): reader and importer.

A ``.camera`` file (one per image, named ``{image}.camera``) holds plain numbers, one row a
line: rows 1-3 the intrinsic matrix ``K`` (px, full resolution), row 4 the radial distortion
(three zeros for the undistorted images), rows 5-7 the rotation ``R`` whose *columns* are the
camera axes in world coordinates (camera-to-world), row 8 the camera centre ``C`` (world
coordinates, metres), row 9 the image size ``W H``. A world point ``X`` projects to
``K R^T (X - C)``, so the world-to-camera matrix is ``[R^T | -R^T C]``. ``K`` is taken as it
is, with the top-left pixel's centre at ``(0, 0)`` (cvptools' convention, docs/design.md
sec. 3).

The sets carry no 3D points, so :func:`strecha_to_mvsnet` takes the depth range from the
camera rig (:func:`cvptools.data.calibrated.rig_depth_ranges`): the scene distance ``D`` of a
view is the median depth along its principal ray at which the other cameras' principal rays
pass closest to it (the point the photographer aimed every camera at), and the range is
``[D / depth_ratio, D * depth_ratio]`` (fountain-P11: ``D`` = 8.0-10.6 m, so with the default
``depth_ratio = 2`` the ranges span 4.0-21.2 m).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvptools._validation import check_camera_matrices
from cvptools.data.calibrated import (
    CalibratedView,
    parse_numbers,
    rig_depth_ranges,
    select_source_views,
    visible_views,
    write_calibrated_scene,
)
from cvptools.data.io import DEFAULT_NUM_DEPTH

__all__ = ["StrechaCamera", "read_strecha_camera", "read_strecha_views", "strecha_to_mvsnet"]

#: Largest ``.camera`` file read (the format holds 26 numbers).
_MAX_BYTES = 1 << 16


@dataclass(frozen=True)
class StrechaCamera:
    """The contents of a Strecha ``.camera`` file.

    Attributes:
        intrinsics: ``(3, 3)`` float64 ``K`` (px).
        distortion: ``(3,)`` float64 radial distortion coefficients (row 4).
        rotation: ``(3, 3)`` float64 camera-to-world rotation (columns = camera axes).
        center: ``(3,)`` float64 camera centre in world coordinates (metres).
        width: image width (px).
        height: image height (px).
    """

    intrinsics: np.ndarray
    distortion: np.ndarray
    rotation: np.ndarray
    center: np.ndarray
    width: int
    height: int

    @property
    def extrinsics(self) -> np.ndarray:
        """World-to-camera ``(4, 4)`` float64 ``[R^T | -R^T C]``."""
        E = np.eye(4)
        E[:3, :3] = self.rotation.T
        E[:3, 3] = -self.rotation.T @ self.center
        return E


def read_strecha_camera(path: str | os.PathLike) -> StrechaCamera:
    """Read a Strecha ``.camera`` file (layout in the module docstring).

    Blank lines are skipped; the 9 rows must hold 3, 3, 3, 3, 3, 3, 3, 3 and 2 numbers.

    Args:
        path: the file.

    Returns:
        A :class:`StrechaCamera`.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: ``"FILE:LINE: message"`` for a missing row, a field that is not a
            decimal number, an image size that is not two positive integers, or a camera
            :func:`cvptools._validation.check_camera_matrices` refuses (focal lengths <= 0,
            last row of ``K`` other than ``(0, 0, 1)``, a rotation that is not orthonormal
            with det +1).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, expected a .camera file")
    data = path.read_bytes()[: _MAX_BYTES + 1]
    if len(data) > _MAX_BYTES:
        raise ValueError(f"{path}: larger than {_MAX_BYTES} bytes, not a .camera file")
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    lines = [(i + 1, s) for i, s in enumerate(text.splitlines()) if s.strip()]
    rows = []
    for k, count in enumerate([3] * 8 + [2]):
        if k >= len(lines):
            raise ValueError(f"{path}:{len(text.splitlines()) + 1}: missing row {k + 1} of 9 "
                             "(K, distortion, R, C, W H)")
        lineno, s = lines[k]
        rows.append(parse_numbers(s, f"{path}:{lineno}", count))
    if len(lines) > 9:
        raise ValueError(f"{path}:{lines[9][0]}: unexpected content after the 9 rows")
    K = np.array(rows[0:3])
    R = np.array(rows[4:7])
    C = np.array(rows[7])
    w, h = rows[8]
    size_line = lines[8][0]
    if not (w == int(w) and h == int(h) and 1 <= w <= 2**31 and 1 <= h <= 2**31):
        raise ValueError(f"{path}:{size_line}: image size {w:g} {h:g} must be two positive "
                         "integers (W H)")
    E = np.eye(4)
    E[:3, :3] = R.T
    E[:3, 3] = -R.T @ C
    if not np.isfinite(E).all():
        raise ValueError(f"{path}:{lines[7][0]}: camera centre too large (not finite)")
    check_camera_matrices(
        K, E, f"{path}:",
        names=(f"{lines[0][0]}: intrinsic matrix K (rows 1-3)",
               f"{lines[4][0]}: rotation R (rows 5-7)"),
    )
    return StrechaCamera(K, np.array(rows[3]), R, C, int(w), int(h))


def _camera_files(root: Path) -> list[Path]:
    for d in (root / "gt_dense_cameras", root):
        found = sorted(p for p in d.glob("*.camera") if p.is_file()) if d.is_dir() else []
        if found:
            return found
    return []


def read_strecha_views(root: str | os.PathLike) -> list[CalibratedView]:
    """The calibrated views of a Strecha set folder.

    Layout: camera files ``*.camera`` in ``root/gt_dense_cameras/`` (or in ``root``), each
    named after its image (``0000.jpg.camera`` -> ``0000.jpg``), the images in
    ``root/images/``, ``root`` or beside the camera file. Views are sorted by camera file
    name.

    Args:
        root: the set's folder.

    Returns:
        One :class:`~cvptools.data.calibrated.CalibratedView` per camera file.

    Raises:
        FileNotFoundError: no folder, no camera file, or a camera file's image missing
            (naming the camera file).
        ValueError: a malformed camera file (see :func:`read_strecha_camera`), one with
            non-zero distortion, or an image whose size differs from its camera's (naming
            both).
    """
    from cvptools.data.scene import image_file_size

    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such folder (a Strecha set: gt_dense_cameras/ "
                                "and images/)")
    files = _camera_files(root)
    if not files:
        raise FileNotFoundError(f"{root}: no *.camera file in {root / 'gt_dense_cameras'} or "
                                f"{root}")
    views = []
    for f in files:
        cam = read_strecha_camera(f)
        if np.abs(cam.distortion).max() > 0:
            raise ValueError(f"{f}:4: radial distortion {cam.distortion.tolist()} is not zero: "
                             "use the set's undistorted images and cameras")
        name = f.name[: -len(".camera")]
        image = next((d / name for d in (root / "images", root, f.parent)
                      if (d / name).is_file()), None)
        if image is None:
            raise FileNotFoundError(f"{f}: its image {name} is not in {root / 'images'}, "
                                    f"{root} or {f.parent}")
        h, w = image_file_size(image)
        if (h, w) != (cam.height, cam.width):
            raise ValueError(f"{image}: image is {w}x{h} but {f} says {cam.width}x{cam.height} "
                             "(W H): use the images the cameras were calibrated for")
        views.append(CalibratedView(name, image, cam.intrinsics, cam.extrinsics, h, w))
    return views


def strecha_to_mvsnet(
    src: str | os.PathLike,
    out_dir: str | os.PathLike,
    size: tuple[int, int] | None = None,
    max_size: int | None = None,
    num_src: int = 10,
    depth_ratio: float = 2.0,
    min_angle: float = 5.0,
    min_baseline: float = 0.02,
    depth_range: tuple[float, float] | None = None,
    num_depth: int = DEFAULT_NUM_DEPTH,
    overwrite: bool = False,
    progress: bool = False,
):
    """Convert a Strecha set into an MVSNet-layout scene.

    - Cameras: :func:`read_strecha_views`; view ids ``0..N-1`` in camera-file order, the
      original names in ``image_names.txt``.
    - Depth range per view: the rig rule of the module docstring
      (:func:`~cvptools.data.calibrated.rig_depth_ranges` with ``depth_ratio`` and
      ``min_angle``), or ``depth_range`` for every view.
    - Pairs: the fixation point of every view (on its principal ray at its scene distance
      ``D``) is a scene point seen by the views it projects into; sources are scored by
      their triangulation angles at those points and must lie farther than
      ``min_baseline * D`` from the reference
      (:func:`~cvptools.data.calibrated.select_source_views`).
    - Images: copied, or resized to ``size`` / ``max_size`` with the intrinsics rescaled
      (:func:`~cvptools.data.calibrated.write_calibrated_scene`).

    Args:
        src: the set's folder (see :func:`read_strecha_views`).
        out_dir: the scene folder to write.
        size: output ``(height, width)`` in px, or None.
        max_size: output longest side in px, or None (not with ``size``).
        num_src: source views per reference in ``pair.txt``.
        depth_ratio: the range's extent around the scene distance, a factor > 1.
        min_angle: smallest angle between two principal rays used for the scene distance
            (degrees).
        min_baseline: smallest source baseline as a fraction of the scene distance.
        depth_range: ``(depth_min, depth_max)`` in metres for every view, overriding the rig
            rule (needed for a rig of parallel cameras).
        num_depth: plane count written to the cam files.
        overwrite: replace an existing scene in ``out_dir``.
        progress: a tqdm bar while writing the images.

    Returns:
        The written :class:`~cvptools.data.scene.MVSScene`.

    Raises:
        FileNotFoundError: missing folder, camera file or image.
        ValueError: malformed files, bad arguments (named), or a view without a usable
            source.
    """
    views = read_strecha_views(src)
    E = np.stack([v.extrinsics for v in views])
    K = np.stack([v.intrinsics for v in views])
    centers = np.stack([v.center for v in views])
    axes = np.stack([v.principal_axis for v in views])
    if depth_range is not None:
        lo, hi = (float(x) for x in depth_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise ValueError(f"depth_range must be (min, max) with 0 < min < max, got "
                             f"{depth_range!r}")
        ranges = np.tile([lo, hi], (len(views), 1))
        dist = np.full(len(views), math.sqrt(lo * hi))
    else:
        ranges, dist = rig_depth_ranges(centers, axes, depth_ratio, min_angle)
    points = centers + dist[:, None] * axes
    tracks = visible_views(points, K, E, [(v.height, v.width) for v in views])
    pairs = select_source_views(centers, points, tracks, dist, num_src, min_baseline,
                                names=[str(v.image_path) for v in views])
    return write_calibrated_scene(out_dir, views, ranges, pairs, size, max_size, num_depth,
                                  overwrite, progress)
