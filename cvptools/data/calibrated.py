"""Calibrated image sets without sparse points, and their conversion to an MVSNet-layout scene.

The pieces the importers of :mod:`cvptools.data.strecha` and :mod:`cvptools.data.middlebury`
share: strict number parsing with file and line in the messages, the two depth-range rules
(a bounding box projected into each camera, or the camera rig's principal rays), view
selection that refuses pairs without a baseline, and the writer of the scene folder
(images resized with the half-pixel rule of docs/design.md sec. 3, cameras, ``pair.txt``).

Conventions: intrinsics ``K`` in pixels with integer pixel centres (the top-left pixel's
centre at ``(0, 0)``), extrinsics ``(4, 4)`` world-to-camera with OpenCV axes, depth = z along
the optical axis in the set's unit (metres for Strecha and Middlebury).
"""

from __future__ import annotations

import math
import os
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvptools._atomic import atomic_path, atomic_write_text
from cvptools._int_checks import check_int
from cvptools.data.colmap import prepare_scene_dirs, view_selection_scores
from cvptools.data.io import (
    DEFAULT_NUM_DEPTH,
    read_image,
    write_cam_txt,
    write_image,
    write_pair_txt,
)

__all__ = [
    "CalibratedView",
    "parse_numbers",
    "check_image_name",
    "box_corners",
    "box_depth_ranges",
    "principal_ray_depths",
    "rig_depth_ranges",
    "visible_views",
    "select_source_views",
    "resolve_size",
    "write_calibrated_scene",
]

# ASCII decimal numbers only (no "1_000", no hex, no "nan"/"inf": the formats hold none).
_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z", re.ASCII)


@dataclass(frozen=True)
class CalibratedView:
    """One calibrated photograph of a set.

    Attributes:
        name: the image's file name as the set gives it.
        image_path: the image file.
        intrinsics: ``(3, 3)`` float64 ``K`` (px, integer pixel centres) for the image at
            ``height x width``.
        extrinsics: ``(4, 4)`` float64 world-to-camera ``[R | t]``.
        height: image height (px).
        width: image width (px).
    """

    name: str
    image_path: Path
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    height: int
    width: int

    @property
    def center(self) -> np.ndarray:
        """Camera centre ``C = -R^T t`` in world coordinates ``(3,)``."""
        return -self.extrinsics[:3, :3].T @ self.extrinsics[:3, 3]

    @property
    def principal_axis(self) -> np.ndarray:
        """Unit viewing direction in world coordinates ``(3,)`` (third row of ``R``)."""
        return self.extrinsics[2, :3] / np.linalg.norm(self.extrinsics[2, :3])


def parse_numbers(text: str, where: str, count: int | None = None) -> list[float]:
    """The whitespace-separated decimal numbers of ``text``.

    Args:
        text: one line (or field) of a text file.
        where: ``"FILE:LINE"``, put before every message.
        count: the number of values the field must hold (None: any).

    Returns:
        The values, all finite.

    Raises:
        ValueError: ``"{where}: ..."`` for a token that is not a decimal number (``nan``,
            ``inf``, ``1_000``, ``0x10`` included), a value that overflows to infinity, or a
            wrong count.
    """
    values = []
    for tok in text.split():
        if len(tok) > 64 or not _NUMBER.match(tok):
            raise ValueError(f"{where}: {tok[:40]!r}{'...' if len(tok) > 40 else ''} is not a "
                             "decimal number")
        v = float(tok)
        if not math.isfinite(v):
            raise ValueError(f"{where}: {tok[:40]!r} is too large (not finite)")
        values.append(v)
    if count is not None and len(values) != count:
        raise ValueError(f"{where}: expected {count} numbers, found {len(values)}")
    return values


def check_image_name(name: str, where: str) -> str:
    """``name`` unless it leaves its folder (absolute, a drive, ``..``, a separator) or is
    empty; ``ValueError`` ``"{where}: ..."`` otherwise."""
    if (not name or "/" in name or "\\" in name or name in (".", "..") or "\0" in name
            or re.match(r"^[A-Za-z]:", name)):
        raise ValueError(f"{where}: image name {name[:60]!r} must be a plain file name in the "
                         "set's folder")
    return name


# ---------------------------------------------------------------------------------- depth
def box_corners(box) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of an axis-aligned box given as ``(2, 3)`` min / max corners."""
    b = np.asarray(box, dtype=np.float64)
    if b.shape != (2, 3) or not np.isfinite(b).all():
        raise ValueError(f"box must be (2, 3) finite min / max corners, got {b.tolist()}")
    lo, hi = b.min(0), b.max(0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])])


def _check_extrinsics(extrinsics) -> np.ndarray:
    E = np.asarray(extrinsics, dtype=np.float64)
    if E.ndim != 3 or E.shape[1:] != (4, 4) or not np.isfinite(E).all():
        raise ValueError(f"extrinsics must be finite (V, 4, 4), got shape {E.shape}")
    return E


def box_depth_ranges(box, extrinsics, margin: float = 0.05,
                     names: Sequence[str] | None = None) -> np.ndarray:
    """Per camera, the depth range of an axis-aligned box (the Middlebury rule).

    Depth is linear in the point, so over the (convex) box it is extreme at corners: the
    range is ``[z_min - m (z_max - z_min), z_max + m (z_max - z_min)]`` with ``z`` the
    camera-frame depths ``(R X + t)_z`` of the 8 corners and ``m = margin``.

    Args:
        box: ``(2, 3)`` two opposite corners (scene unit).
        extrinsics: ``(V, 4, 4)`` world-to-camera.
        margin: widening of the range on each side, as a fraction of its span (``>= 0``).
        names: view names for the messages (default ``"view {index}"``).

    Returns:
        ``(V, 2)`` float64 ``(depth_min, depth_max)``.

    Raises:
        ValueError: a bad ``box`` or ``margin``, or a camera for which the widened range
            reaches depth 0 (the box is not entirely in front of it), naming the view.
    """
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be finite and >= 0, got {margin}")
    E = _check_extrinsics(extrinsics)
    X = box_corners(box)
    z = np.einsum("vj,nj->vn", E[:, 2, :3], X) + E[:, 2, 3][:, None]  # (V, 8)
    zmin, zmax = z.min(1), z.max(1)
    span = zmax - zmin
    out = np.stack([zmin - margin * span, zmax + margin * span], 1)
    for v in range(len(out)):
        if not out[v, 0] > 0:
            name = names[v] if names is not None else f"view {v}"
            raise ValueError(f"{name}: the box reaches depth {out[v, 0]:g} (not entirely in "
                             "front of the camera); check the box or lower margin")
    return out


def principal_ray_depths(centers, axes, min_angle: float = 5.0) -> np.ndarray:
    """Depths along each camera's principal ray of its closest approach to another's.

    For cameras ``r`` and ``s`` with centres ``C`` and unit axes ``a``, the points
    ``C_r + t a_r`` and ``C_s + u a_s`` closest to each other give ``t`` (the entry
    ``[r, s]``; ``u`` is the entry ``[s, r]``). A pair whose axes meet at less than
    ``min_angle`` degrees (near-parallel: the closest points are ill-conditioned) or whose
    closest points lie behind either camera gives NaN, as does the diagonal.

    Args:
        centers: ``(V, 3)`` camera centres.
        axes: ``(V, 3)`` viewing directions (normalised here).
        min_angle: smallest angle between two axes for a usable pair (degrees, ``> 0``).

    Returns:
        ``(V, V)`` float64 depths (scene unit) or NaN.
    """
    if not (math.isfinite(min_angle) and 0 < min_angle < 180):
        raise ValueError(f"min_angle must be in (0, 180) degrees, got {min_angle}")
    C = np.asarray(centers, dtype=np.float64)
    a = np.asarray(axes, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = np.clip(a @ a.T, -1.0, 1.0)  # cos of the angle between the axes
    w = C[:, None, :] - C[None, :, :]  # C_r - C_s
    d = np.einsum("rk,rsk->rs", a, w)  # a_r . w
    e = np.einsum("sk,rsk->rs", a, w)  # a_s . w
    den = 1.0 - b**2
    ok = np.degrees(np.arccos(np.abs(b))) >= min_angle
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ok, (b * e - d) / den, np.nan)
        u = np.where(ok, (e - b * d) / den, np.nan)
    ok &= (t > 0) & (u > 0)
    np.fill_diagonal(ok, False)
    return np.where(ok, t, np.nan)


def rig_depth_ranges(centers, axes, ratio: float = 2.0,
                     min_angle: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth ranges of cameras of a rig that fixates a scene (the Strecha rule).

    The scene distance ``D_r`` of camera ``r`` is the median over the other cameras of the
    depth along ``r``'s principal ray at which it passes closest to theirs
    (:func:`principal_ray_depths`: pairs at least ``min_angle`` apart, closest points in
    front of both). The range is ``[D_r / ratio, D_r * ratio]``: a scene spread over a factor
    ``ratio**2`` in depth around the point the cameras look at.

    Args:
        centers: ``(V, 3)`` camera centres.
        axes: ``(V, 3)`` viewing directions.
        ratio: how far the range extends around ``D_r``, as a factor (``> 1``).
        min_angle: see :func:`principal_ray_depths` (degrees).

    Returns:
        ``ranges`` ``(V, 2)`` and ``distance`` ``(V,)`` (``D_r``), float64, scene unit.

    Raises:
        ValueError: a bad ``ratio``, or a camera with no usable pair (a rig of parallel
            cameras fixates nothing: give the depth range explicitly), naming its index.
    """
    if not (math.isfinite(ratio) and ratio > 1):
        raise ValueError(f"ratio must be finite and > 1, got {ratio}")
    t = principal_ray_depths(centers, axes, min_angle)
    dist = np.empty(len(t))
    for r in range(len(t)):
        row = t[r][np.isfinite(t[r])]
        if not len(row):
            raise ValueError(
                f"view {r}: no other camera's principal ray meets its own at >= {min_angle:g} "
                "degrees in front of both (a rig of near-parallel cameras); give depth_range "
                "explicitly"
            )
        dist[r] = float(np.median(row))
    return np.stack([dist / ratio, dist * ratio], 1), dist


# ---------------------------------------------------------------------------------- pairs
def visible_views(points, intrinsics, extrinsics, sizes) -> list[np.ndarray]:
    """Per point, the views it projects into (in front, inside ``[0, W-1] x [0, H-1]``).

    Args:
        points: ``(P, 3)`` world points.
        intrinsics: ``(V, 3, 3)``.
        extrinsics: ``(V, 4, 4)`` world-to-camera.
        sizes: ``(V, 2)`` image sizes ``(height, width)`` (px).

    Returns:
        ``P`` int64 arrays of view indices, ascending.
    """
    X = np.asarray(points, dtype=np.float64)
    K = np.asarray(intrinsics, dtype=np.float64)
    E = _check_extrinsics(extrinsics)
    hw = np.asarray(sizes, dtype=np.float64).reshape(-1, 2)
    pc = np.einsum("vij,pj->vpi", E[:, :3, :3], X) + E[:, None, :3, 3]  # (V, P, 3)
    z = pc[..., 2]
    front = z > 1e-9
    ph = np.einsum("vij,vpj->vpi", K, pc)
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = ph[..., 0] / z, ph[..., 1] / z
    inside = (front & (u >= 0) & (v >= 0) & (u <= hw[:, None, 1] - 1)
              & (v <= hw[:, None, 0] - 1))
    return [np.nonzero(inside[:, p])[0].astype(np.int64) for p in range(len(X))]


def select_source_views(
    centers,
    points,
    tracks: Sequence[np.ndarray],
    distance,
    num_src: int = 10,
    min_baseline: float = 0.02,
    names: Sequence[str] | None = None,
) -> dict[int, list[tuple[int, float]]]:
    """Source views per reference, scored by triangulation angle, refusing short baselines.

    Scores are :func:`~cvptools.data.colmap.view_selection_scores` of the scene ``points``
    (MVSNet's Gaussian of the triangulation angle, docs/design.md sec. 5) seen by the
    ``tracks``. A view ``s`` is a source of ``r`` only when its score is > 0 and the baseline
    ``|C_s - C_r|`` exceeds ``min_baseline * distance[r]``: two photographs from (nearly) the
    same centre see no parallax, their plane sweep is flat and their depth arbitrary.

    Args:
        centers: ``(V, 3)`` camera centres.
        points: ``(P, 3)`` scene points (e.g. points of the bounding box, fixation points).
        tracks: per point, the views that see it (:func:`visible_views`).
        distance: ``(V,)`` scene distance of each view (scene unit, ``> 0``).
        num_src: sources kept per reference, best first (an int ``>= 1``).
        min_baseline: smallest baseline as a fraction of the reference's scene distance
            (``>= 0``).
        names: view names for the messages (default: indices).

    Returns:
        ``{ref: [(src, score), ...]}`` for every view, best first.

    Raises:
        ValueError: bad arguments, or a view left without any source (naming it).
    """
    check_int(num_src, "num_src")
    if not (math.isfinite(min_baseline) and min_baseline >= 0):
        raise ValueError(f"min_baseline must be finite and >= 0, got {min_baseline}")
    C = np.asarray(centers, dtype=np.float64)
    dist = np.asarray(distance, dtype=np.float64).reshape(-1)
    if dist.shape != (len(C),) or not (np.isfinite(dist).all() and (dist > 0).all()):
        raise ValueError(f"distance must be ({len(C)},) finite values > 0")
    scores = view_selection_scores(C, points, list(tracks))
    base = np.linalg.norm(C[:, None] - C[None], axis=-1)
    pairs = {}
    for r in range(len(C)):
        cand = [(s, float(scores[r, s])) for s in range(len(C))
                if s != r and scores[r, s] > 0 and base[r, s] > min_baseline * dist[r]]
        if not cand:
            name = names[r] if names is not None else f"view {r}"
            raise ValueError(
                f"{name}: no source view shares the scene with a baseline above "
                f"min_baseline={min_baseline:g} x its scene distance {dist[r]:g}"
            )
        cand.sort(key=lambda js: (-js[1], js[0]))
        pairs[r] = cand[:int(num_src)]
    return pairs


# ---------------------------------------------------------------------------------- writing
def resolve_size(height: int, width: int, size: tuple[int, int] | None = None,
                 max_size: int | None = None) -> tuple[int, int]:
    """The output image size ``(height, width)``.

    Args:
        height: source image height (px).
        width: source image width (px).
        size: an explicit ``(height, width)`` (px), or None.
        max_size: the longest side's limit (px): images larger are scaled down by
            ``max_size / max(height, width)`` (sizes rounded), smaller ones are kept.

    Raises:
        ValueError: both ``size`` and ``max_size`` given, or a value that is not a positive
            integer.
    """
    if size is not None and max_size is not None:
        raise ValueError(f"size={size!r} and max_size={max_size!r}: give one of them")
    if size is not None:
        try:
            h, w = (int(x) for x in size)
            ok = all(float(x) == int(x) for x in size)
        except (TypeError, ValueError):
            raise ValueError(f"size must be (height, width) in px, got {size!r}") from None
        if not ok or h < 1 or w < 1:
            raise ValueError(f"size must be positive integers (height, width), got {size!r}")
        return h, w
    if max_size is not None:
        check_int(max_size, "max_size", unit="px")
        s = min(1.0, max_size / max(height, width))
        return max(1, round(height * s)), max(1, round(width * s))
    return int(height), int(width)


def _resized_image(path: Path, height: int, width: int) -> np.ndarray:
    """The image at ``path`` resized to ``(height, width)`` (bilinear, antialiased,
    ``align_corners=False``: the half-pixel rule the intrinsics follow)."""
    import torch
    import torch.nn.functional as F

    img = torch.from_numpy(read_image(path)).permute(2, 0, 1)[None]
    out = F.interpolate(img, size=(height, width), mode="bilinear", align_corners=False,
                        antialias=True)
    return out[0].permute(1, 2, 0).clamp(0, 1).numpy()


def write_calibrated_scene(
    out_dir: str | os.PathLike,
    views: Sequence[CalibratedView],
    depth_ranges,
    pairs: dict[int, list[tuple[int, float]]],
    size: tuple[int, int] | None = None,
    max_size: int | None = None,
    num_depth: int = DEFAULT_NUM_DEPTH,
    overwrite: bool = False,
    progress: bool = False,
):
    """Write views, cameras and pairs as an MVSNet-layout scene (every file atomically).

    Files: ``cams/{id:08d}_cam.txt`` (depth line ``depth_min interval num_depth depth_max``
    with ``interval = (depth_max - depth_min) / num_depth``), ``images/{id:08d}.ext``,
    ``pair.txt`` and ``image_names.txt`` (``id name`` per line); view ``id`` is the index in
    ``views``. Images keep their file (copied byte for byte; formats other than JPEG / PNG
    are re-encoded as PNG) unless resized: then they are resized bilinearly with
    antialiasing (``align_corners=False``) and written as PNG, and the intrinsics follow
    through :meth:`cvptools.geometry.Camera.resize` (the half-pixel rule of docs/design.md
    sec. 3). The cameras are written before any image.

    Args:
        out_dir: the scene folder.
        views: the views.
        depth_ranges: ``(V, 2)`` ``(depth_min, depth_max)`` per view (scene unit).
        pairs: ``{view: [(source, score), ...]}`` best first.
        size: output ``(height, width)`` (px) of every image, or None.
        max_size: longest side of the output images (px), or None (see :func:`resolve_size`).
        num_depth: plane count written to the cam files.
        overwrite: allow an ``out_dir`` whose ``images/`` or ``cams/`` is not empty (stale view
            files are removed).
        progress: a tqdm bar over the images.

    Returns:
        The written scene as an :class:`~cvptools.data.scene.MVSScene`.

    Raises:
        ValueError: a non-empty output without ``overwrite``, bad sizes or depth ranges.
    """
    import torch
    from tqdm.auto import tqdm

    from cvptools.data.scene import IMAGE_EXTENSIONS, MVSScene
    from cvptools.geometry.camera import Camera

    check_int(num_depth, "num_depth")
    ranges = np.asarray(depth_ranges, dtype=np.float64)
    if ranges.shape != (len(views), 2):
        raise ValueError(f"depth_ranges must be ({len(views)}, 2), got {ranges.shape}")
    targets = [resolve_size(v.height, v.width, size, max_size) for v in views]
    out_dir = Path(out_dir)
    names = []
    for i, (v, (h, w)) in enumerate(zip(views, targets)):
        ext = v.image_path.suffix.lower()
        keep = (h, w) == (v.height, v.width) and ext in IMAGE_EXTENSIONS
        names.append(f"{i:08d}{ext if keep else '.png'}")
    img_out, cam_out = prepare_scene_dirs(out_dir, names, overwrite)
    for i, (v, (h, w)) in enumerate(zip(views, targets)):
        K = v.intrinsics
        if (h, w) != (v.height, v.width):
            cam = Camera(torch.from_numpy(np.array(K, dtype=np.float64))[None],
                         torch.from_numpy(np.array(v.extrinsics, dtype=np.float64))[None],
                         v.height, v.width)
            K = cam.resize(h, w).intrinsics[0].numpy()
        dmin, dmax = (float(x) for x in ranges[i])
        write_cam_txt(cam_out / f"{i:08d}_cam.txt", K, v.extrinsics, dmin,
                      (dmax - dmin) / num_depth, int(num_depth), dmax)
    for i in tqdm(range(len(views)), desc="convert", unit="view", disable=not progress):
        v, (h, w), dst = views[i], targets[i], img_out / names[i]
        if (h, w) != (v.height, v.width):
            write_image(dst, _resized_image(v.image_path, h, w))
        elif v.image_path.suffix.lower() in IMAGE_EXTENSIONS:
            with atomic_path(dst) as tmp:
                shutil.copyfile(v.image_path, tmp)
        else:
            write_image(dst, read_image(v.image_path))
    write_pair_txt(out_dir / "pair.txt", pairs)
    atomic_write_text(out_dir / "image_names.txt",
                      "".join(f"{i} {v.name}\n" for i, v in enumerate(views)))
    return MVSScene(out_dir, num_depth=int(num_depth))
