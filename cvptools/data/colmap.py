"""COLMAP sparse models (text and binary) and their conversion to an MVSNet-layout scene.

COLMAP stores world-to-camera poses as a unit quaternion ``qvec = (qw, qx, qy, qz)`` and a
translation ``tvec`` (OpenCV axes, the same as cvptools). Its pixel convention differs from
cvptools': COLMAP puts the *corner* of the image at (0, 0), so the centre of the top-left pixel
is (0.5, 0.5), whereas cvptools puts pixel centres at integers (docs/design.md section 3). Hence
the principal point converts as ``cx_cvptools = cx_colmap - 0.5`` (same for y), done by
:meth:`ColmapCamera.intrinsics` and by the writer of :func:`colmap_to_mvsnet`.

File layouts follow COLMAP's documented formats: ``cameras``, ``images``, ``points3D`` as
``.txt`` or little-endian ``.bin``.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import struct
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cvptools._atomic import atomic_path, atomic_write_bytes, atomic_write_text, temp_path
from cvptools._int_checks import check_int
from cvptools.data.io import (
    DEFAULT_NUM_DEPTH,
    read_image,
    write_cam_txt,
    write_image,
    write_pair_txt,
)

__all__ = [
    "CAMERA_MODELS",
    "ColmapCamera",
    "ColmapImage",
    "ColmapPoint3D",
    "ColmapModel",
    "read_colmap_model",
    "write_colmap_model",
    "qvec_to_rotmat",
    "rotmat_to_qvec",
    "view_selection_scores",
    "prepare_scene_dirs",
    "colmap_to_mvsnet",
]

#: COLMAP camera models: name -> (model id, number of parameters).
CAMERA_MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
    "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5),
    "THIN_PRISM_FISHEYE": (10, 12),
    "RAD_TAN_THIN_PRISM_FISHEYE": (11, 16),
}
_MODEL_BY_ID = {mid: (name, n) for name, (mid, n) in CAMERA_MODELS.items()}
_PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def _distortion_error(camera_id: int, model: str) -> ValueError:
    return ValueError(
        f"COLMAP camera {camera_id} uses the {model} model, which has distortion (or is not a "
        "pinhole): only PINHOLE and SIMPLE_PINHOLE are supported. Run COLMAP's image "
        "undistorter first (`colmap image_undistorter --image_path IMAGES --input_path "
        "SPARSE --output_path DENSE`) and convert DENSE/sparse with DENSE/images."
    )


# ---------------------------------------------------------------------------------- rotations
def qvec_to_rotmat(qvec) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of a quaternion ``(qw, qx, qy, qz)`` (normalised first).

    kornia's ``quaternion_to_rotation_matrix`` (Hamilton, real part first: COLMAP's order),
    in float64.
    """
    import torch
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    q = np.asarray(qvec, dtype=np.float64)
    norm = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(q).all() or norm < 1e-12:
        raise ValueError(f"qvec must be 4 finite numbers, not all zero, got {qvec!r}")
    return quaternion_to_rotation_matrix(torch.from_numpy(q / norm)).numpy()


def rotmat_to_qvec(R) -> np.ndarray:
    """Unit quaternion ``(qw, qx, qy, qz)`` with ``qw >= 0`` of a rotation matrix ``(3, 3)``.

    kornia's ``rotation_matrix_to_quaternion`` in float64, renormalised and with the sign
    fixed to ``qw >= 0`` (kornia leaves the sign open when ``trace(R) <= 0``).
    """
    import torch
    from kornia.geometry.conversions import rotation_matrix_to_quaternion

    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    q = rotation_matrix_to_quaternion(torch.from_numpy(R.copy())).numpy()
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


# ---------------------------------------------------------------------------------- model
@dataclass
class ColmapCamera:
    """A COLMAP camera.

    Attributes:
        id: camera id.
        model: model name, e.g. ``"PINHOLE"`` (see :data:`CAMERA_MODELS`).
        width: image width (px).
        height: image height (px).
        params: model parameters in COLMAP order (``f cx cy`` or ``fx fy cx cy`` for the
            pinhole models), principal point in COLMAP's pixel convention.
    """

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def intrinsics(self) -> np.ndarray:
        """``K (3, 3)`` float64 in cvptools' convention (integer pixel centres: cx - 0.5).

        Raises:
            ValueError: for a model other than PINHOLE / SIMPLE_PINHOLE (mentions
                ``colmap image_undistorter``).
        """
        p = np.asarray(self.params, dtype=np.float64)
        if self.model == "SIMPLE_PINHOLE":
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        elif self.model == "PINHOLE":
            fx, fy, cx, cy = p[:4]
        else:
            raise _distortion_error(self.id, self.model)
        return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])


@dataclass
class ColmapImage:
    """A registered COLMAP image.

    Attributes:
        id: image id.
        qvec: ``(4,)`` world-to-camera rotation as ``(qw, qx, qy, qz)``.
        tvec: ``(3,)`` world-to-camera translation.
        camera_id: id of its :class:`ColmapCamera`.
        name: file name relative to the image folder.
        xys: ``(N, 2)`` keypoint positions (COLMAP pixel convention).
        point3D_ids: ``(N,)`` int64 3D point of each keypoint, -1 for none.
    """

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))

    @property
    def rotation(self) -> np.ndarray:
        """World-to-camera rotation ``(3, 3)``."""
        return qvec_to_rotmat(self.qvec)

    @property
    def extrinsics(self) -> np.ndarray:
        """World-to-camera ``(4, 4)`` float64."""
        E = np.eye(4)
        E[:3, :3] = self.rotation
        E[:3, 3] = np.asarray(self.tvec, dtype=np.float64)
        return E

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates ``(3,)``."""
        return -self.rotation.T @ np.asarray(self.tvec, dtype=np.float64)


@dataclass
class ColmapPoint3D:
    """A COLMAP 3D point.

    Attributes:
        id: point id.
        xyz: ``(3,)`` world position.
        rgb: ``(3,)`` uint8 colour.
        error: reprojection error (px).
        image_ids: ``(L,)`` int ids of the images observing it (the track).
        point2D_idxs: ``(L,)`` keypoint index in each of those images.
    """

    id: int
    xyz: np.ndarray
    rgb: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.uint8))
    error: float = 0.0
    image_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    point2D_idxs: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass
class ColmapModel:
    """A COLMAP sparse model: dicts of cameras, images and points keyed by id."""

    cameras: dict[int, ColmapCamera] = field(default_factory=dict)
    images: dict[int, ColmapImage] = field(default_factory=dict)
    points3D: dict[int, ColmapPoint3D] = field(default_factory=dict)


# ---------------------------------------------------------------------------------- binary
_INT32 = (-(2**31), 2**31 - 1)
_UINT32 = (0, 2**32 - 1)
_INT64 = (-(2**63), 2**63 - 1)


class _Reader:
    """Little-endian records of a COLMAP ``.bin`` file; errors name the file and byte offset."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def fail(self, what: str, at: int | None = None) -> ValueError:
        return ValueError(f"{self.path}: {what} at byte {self.pos if at is None else at}")

    def take(self, fmt: str):
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise self.fail("truncated COLMAP binary file")
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def count(self, min_record: int, what: str) -> int:
        """A record count, checked against the bytes left (``min_record`` bytes each)."""
        at = self.pos
        (n,) = self.take("<Q")
        if n * min_record > len(self.data) - self.pos:
            raise self.fail(f"truncated COLMAP binary file: {n} {what} announced, "
                            f"{len(self.data) - self.pos} bytes left", at)
        return n

    def array(self, dtype, count: int) -> np.ndarray:
        dtype = np.dtype(dtype)
        size = dtype.itemsize * count
        if count < 0 or self.pos + size > len(self.data):
            raise self.fail(f"truncated COLMAP binary file ({count} records of "
                            f"{dtype.itemsize} bytes announced)")
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos).copy()
        self.pos += size
        return out

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise self.fail("truncated COLMAP binary file (unterminated name)")
        try:
            s = self.data[self.pos:end].decode("utf-8")
        except UnicodeDecodeError:
            raise self.fail("image name is not UTF-8") from None
        self.pos = end + 1
        return s

    def done(self) -> None:
        if self.pos != len(self.data):
            raise self.fail(f"{len(self.data) - self.pos} unexpected bytes after the last "
                            "record")


_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK = np.dtype([("image_id", "<i4"), ("idx", "<i4")])


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    r = _Reader(path)
    n = r.count(struct.calcsize("<iiQQ"), "cameras")
    cams = {}
    for _ in range(n):
        at = r.pos
        cid, mid, w, h = r.take("<iiQQ")
        if mid not in _MODEL_BY_ID:
            raise r.fail(f"camera {cid} has unknown model id {mid}", at)
        if cid in cams:
            raise r.fail(f"camera {cid} appears twice", at)
        name, k = _MODEL_BY_ID[mid]
        cams[cid] = ColmapCamera(cid, name, int(w), int(h), r.array("<f8", k))
    r.done()
    return cams


def _read_images_bin(path: Path) -> dict[int, ColmapImage]:
    r = _Reader(path)
    n = r.count(struct.calcsize("<idddddddi") + 1 + 8, "images")
    images = {}
    for _ in range(n):
        at = r.pos
        iid, qw, qx, qy, qz, tx, ty, tz, cid = r.take("<idddddddi")
        if iid in images:
            raise r.fail(f"image {iid} appears twice", at)
        name = r.cstring()
        (m,) = r.take("<Q")
        pts = r.array(_POINT2D, m)
        images[iid] = ColmapImage(
            iid, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cid, name,
            np.stack([pts["x"], pts["y"]], axis=1), pts["id"].astype(np.int64),
        )
    r.done()
    return images


def _read_points3D_bin(path: Path) -> dict[int, ColmapPoint3D]:
    r = _Reader(path)
    n = r.count(struct.calcsize("<QdddBBBdQ"), "points")
    points = {}
    for _ in range(n):
        at = r.pos
        pid, x, y, z, cr, cg, cb, err, L = r.take("<QdddBBBdQ")
        if pid in points:
            raise r.fail(f"point {pid} appears twice", at)
        track = r.array(_TRACK, L)
        points[pid] = ColmapPoint3D(
            int(pid), np.array([x, y, z]), np.array([cr, cg, cb], dtype=np.uint8), float(err),
            track["image_id"].astype(np.int64), track["idx"].astype(np.int64),
        )
    r.done()
    return points


def _write_binary(path: Path, model: ColmapModel) -> None:
    out = [struct.pack("<Q", len(model.cameras))]
    for c in model.cameras.values():
        if c.model not in CAMERA_MODELS:
            raise ValueError(f"camera {c.id}: unknown model {c.model!r}")
        mid, k = CAMERA_MODELS[c.model]
        p = np.asarray(c.params, dtype="<f8")
        if p.shape != (k,):
            raise ValueError(f"camera {c.id}: {c.model} needs {k} params, got {p.shape}")
        out.append(struct.pack("<iiQQ", c.id, mid, c.width, c.height) + p.tobytes())
    atomic_write_bytes(path / "cameras.bin", b"".join(out))

    out = [struct.pack("<Q", len(model.images))]
    for im in model.images.values():
        xys = np.asarray(im.xys, dtype=np.float64).reshape(-1, 2)
        ids = np.asarray(im.point3D_ids, dtype=np.int64).reshape(-1)
        if len(xys) != len(ids):
            raise ValueError(f"image {im.id}: {len(xys)} xys but {len(ids)} point3D_ids")
        pts = np.empty(len(ids), dtype=_POINT2D)
        pts["x"], pts["y"], pts["id"] = xys[:, 0], xys[:, 1], ids
        out.append(
            struct.pack("<idddddddi", im.id, *map(float, im.qvec), *map(float, im.tvec),
                        im.camera_id)
            + im.name.encode("utf-8") + b"\0" + struct.pack("<Q", len(ids)) + pts.tobytes()
        )
    atomic_write_bytes(path / "images.bin", b"".join(out))

    out = [struct.pack("<Q", len(model.points3D))]
    for p in model.points3D.values():
        img = np.asarray(p.image_ids).reshape(-1)
        idx = np.asarray(p.point2D_idxs).reshape(-1)
        if len(img) != len(idx):
            raise ValueError(f"point {p.id}: {len(img)} image_ids but {len(idx)} point2D_idxs")
        track = np.empty(len(img), dtype=_TRACK)
        track["image_id"], track["idx"] = img, idx
        rgb = [int(v) for v in np.asarray(p.rgb).reshape(3)]
        out.append(
            struct.pack("<QdddBBBdQ", p.id, *map(float, p.xyz), *rgb, float(p.error), len(img))
            + track.tobytes()
        )
    atomic_write_bytes(path / "points3D.bin", b"".join(out))


# ---------------------------------------------------------------------------------- text
def _data_lines(path: Path, keep_blank: bool = False) -> list[tuple[int, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 text file (byte {exc.start})") from None
    out = []
    for i, line in enumerate(text.splitlines()):
        s = line.strip()
        if s.startswith("#"):
            continue
        if s or keep_blank:
            out.append((i + 1, s))
    return out


def _nums(tokens: list[str], where: str, kind=float, lo: int | None = None,
          hi: int | None = None, what: str = "value") -> list:
    """``tokens`` as numbers; integers must lie in ``[lo, hi]`` (``ValueError`` naming
    ``where``)."""
    try:
        vals = [kind(t) for t in tokens]
    except ValueError:
        raise ValueError(f"{where}: non-numeric {what} in {' '.join(tokens)[:60]!r}") from None
    for t, v in zip(tokens, vals):
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ValueError(f"{where}: {what} {t[:30]} out of range [{lo}, {hi}]")
    return vals


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cams = {}
    for lineno, s in _data_lines(path):
        where = f"{path}:{lineno}"
        t = s.split()
        if len(t) < 4:
            raise ValueError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'")
        model = t[1].upper()
        if model not in CAMERA_MODELS:
            raise ValueError(f"{where}: unknown camera model {t[1][:30]!r}")
        (cid,) = _nums([t[0]], where, int, *_UINT32, what="camera id")
        w, h = _nums([t[2], t[3]], where, int, 0, 2**63 - 1, what="image size")
        k = CAMERA_MODELS[model][1]
        if len(t) - 4 != k:
            raise ValueError(f"{where}: {model} needs {k} parameters, found {len(t) - 4}")
        if cid in cams:
            raise ValueError(f"{where}: camera {cid} appears twice")
        cams[cid] = ColmapCamera(cid, model, w, h, np.array(_nums(t[4:], where,
                                                                   what="parameter")))
    return cams


def _read_images_txt(path: Path) -> dict[int, ColmapImage]:
    lines = _data_lines(path, keep_blank=True)
    images = {}
    i = 0
    while i < len(lines):
        lineno, s = lines[i]
        if not s:
            i += 1
            continue
        where = f"{path}:{lineno}"
        t = s.split()
        if len(t) < 10:
            raise ValueError(
                f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'"
            )
        (iid,) = _nums([t[0]], where, int, *_UINT32, what="image id")
        q = _nums(t[1:5], where, what="qvec")
        tv = _nums(t[5:8], where, what="tvec")
        (cid,) = _nums([t[8]], where, int, *_UINT32, what="camera id")
        name = " ".join(t[9:])
        if iid in images:
            raise ValueError(f"{where}: image {iid} appears twice")
        pts_line, pts = lines[i + 1] if i + 1 < len(lines) else (lineno + 1, "")
        pt = pts.split()
        pwhere = f"{path}:{pts_line}"
        if len(pt) % 3:
            raise ValueError(f"{pwhere}: POINTS2D must be triples 'X Y POINT3D_ID'")
        xy = np.array(_nums(pt[0::3] + pt[1::3], pwhere, what="keypoint coordinate"),
                      dtype=np.float64).reshape(2, -1).T
        ids = np.array(_nums(pt[2::3], pwhere, int, -1, _INT64[1], what="POINT3D_ID"),
                       dtype=np.int64)
        images[iid] = ColmapImage(iid, np.array(q), np.array(tv), cid, name, xy.copy(), ids)
        i += 2
    return images


def _read_points3D_txt(path: Path) -> dict[int, ColmapPoint3D]:
    points = {}
    for lineno, s in _data_lines(path):
        where = f"{path}:{lineno}"
        t = s.split()
        if len(t) < 8 or (len(t) - 8) % 2:
            raise ValueError(
                f"{where}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, "
                "POINT2D_IDX)'"
            )
        (pid,) = _nums([t[0]], where, int, 0, 2**64 - 1, what="point id")
        xyz = _nums(t[1:4], where, what="coordinate")
        rgb = _nums(t[4:7], where, int, 0, 255, what="colour")
        (err,) = _nums([t[7]], where, what="error")
        track = np.array(_nums(t[8:], where, int, *_UINT32, what="track entry"),
                         dtype=np.int64).reshape(-1, 2)
        if pid in points:
            raise ValueError(f"{where}: point {pid} appears twice")
        points[pid] = ColmapPoint3D(pid, np.array(xyz), np.array(rgb, dtype=np.uint8), err,
                                    track[:, 0].copy(), track[:, 1].copy())
    return points


def _write_text(path: Path, model: ColmapModel) -> None:
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(model.cameras)}",
    ]
    for c in model.cameras.values():
        if c.model not in CAMERA_MODELS:
            raise ValueError(f"camera {c.id}: unknown model {c.model!r}")
        k = CAMERA_MODELS[c.model][1]
        p = np.asarray(c.params, dtype=np.float64).reshape(-1)
        if len(p) != k:
            raise ValueError(f"camera {c.id}: {c.model} needs {k} params, got {len(p)}")
        lines.append(" ".join([str(c.id), c.model, str(c.width), str(c.height)]
                              + [repr(float(v)) for v in p]))
    atomic_write_text(path / "cameras.txt", "\n".join(lines) + "\n")

    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(model.images)}",
    ]
    for im in model.images.values():
        vals = [repr(float(v)) for v in list(im.qvec) + list(im.tvec)]
        lines.append(" ".join([str(im.id)] + vals + [str(im.camera_id), im.name]))
        xys = np.asarray(im.xys, dtype=np.float64).reshape(-1, 2)
        ids = np.asarray(im.point3D_ids, dtype=np.int64).reshape(-1)
        lines.append(" ".join(f"{x!r} {y!r} {int(p)}" for (x, y), p in
                              zip(xys.tolist(), ids.tolist())))
    atomic_write_text(path / "images.txt", "\n".join(lines) + "\n")

    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(model.points3D)}",
    ]
    for p in model.points3D.values():
        vals = [repr(float(v)) for v in p.xyz] + [str(int(v)) for v in np.asarray(p.rgb)]
        track = " ".join(f"{int(a)} {int(b)}" for a, b in zip(p.image_ids, p.point2D_idxs))
        lines.append(" ".join([str(p.id)] + vals + [repr(float(p.error)), track]).rstrip())
    atomic_write_text(path / "points3D.txt", "\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------- public IO
_NAMES = ("cameras", "images", "points3D")


def _model_dir(path: Path) -> tuple[Path, str]:
    """The folder holding the model and its format ``"bin"`` or ``"txt"``."""
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: COLMAP sparse model folder not found")
    for cand in (path, path / "0"):
        for ext in ("bin", "txt"):
            if all((cand / f"{n}.{ext}").is_file() for n in _NAMES):
                return cand, ext
    found = [p.name for p in path.iterdir() if p.stem in _NAMES]
    if found:
        raise FileNotFoundError(
            f"{path}: incomplete COLMAP model (found {', '.join(sorted(found))}; need "
            "cameras, images and points3D, all .bin or all .txt)"
        )
    raise FileNotFoundError(
        f"{path}: no COLMAP model here (expected cameras, images, points3D as .bin or .txt)"
    )


def read_colmap_model(path: str | os.PathLike) -> ColmapModel:
    """Read a COLMAP sparse model, binary or text (auto-detected; binary preferred).

    Args:
        path: the model folder (``sparse/0``); a folder whose ``0/`` sub-folder holds the
            model is accepted too.

    Returns:
        The :class:`ColmapModel`.

    Raises:
        FileNotFoundError: when the folder or a model file is missing.
        ValueError: naming the file (and line, for text) on malformed content, or an image
            whose camera the model does not hold.
    """
    folder, ext = _model_dir(Path(path))
    if ext == "bin":
        model = ColmapModel(
            _read_cameras_bin(folder / "cameras.bin"),
            _read_images_bin(folder / "images.bin"),
            _read_points3D_bin(folder / "points3D.bin"),
        )
    else:
        model = ColmapModel(
            _read_cameras_txt(folder / "cameras.txt"),
            _read_images_txt(folder / "images.txt"),
            _read_points3D_txt(folder / "points3D.txt"),
        )
    for im in model.images.values():
        if im.camera_id not in model.cameras:
            raise ValueError(
                f"{folder / ('images.' + ext)}: image {im.id} ({im.name}) uses camera "
                f"{im.camera_id}, which {folder / ('cameras.' + ext)} does not hold"
            )
    return model


def write_colmap_model(
    path: str | os.PathLike, model: ColmapModel, binary: bool = True
) -> None:
    """Write a COLMAP sparse model (each file atomically) in binary or text form.

    Args:
        path: target folder (created).
        model: the model; camera parameters in COLMAP's order and pixel convention.
        binary: ``.bin`` files if True, ``.txt`` otherwise.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (_write_binary if binary else _write_text)(path, model)


# ---------------------------------------------------------------------------------- conversion
def view_selection_scores(
    centers: np.ndarray,
    points: np.ndarray,
    tracks: list[np.ndarray],
    theta0: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
) -> np.ndarray:
    """MVSNet view-selection scores of every pair of views.

    ``score(i, j) = sum over points seen by both of G(theta)``, with ``theta`` the
    triangulation angle (degrees) between the rays from the point to the two camera centres
    and ``G(theta) = exp(-(theta - theta0)^2 / (2 sigma1^2))`` for ``theta <= theta0``, else
    ``exp(-(theta - theta0)^2 / (2 sigma2^2))`` (docs/design.md section 5).

    Args:
        centers: ``(V, 3)`` camera centres.
        points: ``(P, 3)`` 3D points.
        tracks: per point, the (distinct) indices ``0..V-1`` of the views observing it.
        theta0: preferred angle (degrees).
        sigma1: spread below ``theta0`` (degrees).
        sigma2: spread above ``theta0`` (degrees).

    Returns:
        ``(V, V)`` symmetric float64 scores, zero diagonal.
    """
    centers = np.asarray(centers, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    V = len(centers)
    S = np.zeros((V, V))
    by_len: dict[int, list[int]] = {}
    for k, t in enumerate(tracks):
        if len(t) >= 2:
            by_len.setdefault(len(t), []).append(k)
    for L, ks in by_len.items():
        chunk = max(1, 4_000_000 // (L * L))
        for s in range(0, len(ks), chunk):
            sel = ks[s:s + chunk]
            idx = np.stack([np.asarray(tracks[k], dtype=np.int64) for k in sel])  # (n, L)
            d = centers[idx] - points[sel][:, None, :]  # (n, L, 3)
            d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
            cos = np.clip(np.einsum("nid,njd->nij", d, d), -1.0, 1.0)
            theta = np.degrees(np.arccos(cos))
            sigma = np.where(theta <= theta0, sigma1, sigma2)
            g = np.exp(-((theta - theta0) ** 2) / (2.0 * sigma**2))
            g[:, np.arange(L), np.arange(L)] = 0.0
            np.add.at(S, (idx[:, :, None].repeat(L, 2), idx[:, None, :].repeat(L, 1)), g)
    np.fill_diagonal(S, 0.0)
    return S


def _check_image_name(name: str, where) -> str:
    """The normalised form of a model's image name; ``ValueError`` for a name that leaves
    the image folder (absolute, a drive, ``..``) or is empty."""
    parts = re.split(r"[\\/]", name)
    if (not name.strip() or name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name)
            or ".." in parts or "\0" in name):
        raise ValueError(f"{where}: image name {name!r} points outside the image folder "
                         "(absolute, a drive or '..'); names must be relative paths inside it")
    key = "/".join(p for p in parts if p not in ("", "."))
    if not key:
        raise ValueError(f"{where}: image name {name!r} names no file")
    return key


def _check_camera(cam: ColmapCamera, where) -> None:
    """``ValueError`` unless ``cam`` is a pinhole camera with a usable ``K``."""
    if cam.model not in _PINHOLE_MODELS:
        raise _distortion_error(cam.id, cam.model)
    if not (1 <= cam.width <= 2**31 and 1 <= cam.height <= 2**31):
        raise ValueError(f"{where}: camera {cam.id}: image size {cam.width}x{cam.height} must "
                         "be positive")
    p = np.asarray(cam.params, dtype=np.float64)
    K = cam.intrinsics()
    if not np.isfinite(p).all():
        raise ValueError(f"{where}: camera {cam.id}: parameters {p.tolist()} must be finite")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"{where}: camera {cam.id}: focal lengths fx={K[0, 0]:g}, "
                         f"fy={K[1, 1]:g} must be > 0")


def _check_pose(im: ColmapImage, where) -> None:
    """``ValueError`` naming the image unless its ``qvec`` and ``tvec`` are usable."""
    t = np.asarray(im.tvec, dtype=np.float64)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise ValueError(f"{where}: image {im.name}: tvec {t.tolist()} must be 3 finite numbers")
    try:
        R = im.rotation
    except ValueError as exc:
        raise ValueError(f"{where}: image {im.name}: {exc}") from None
    if not np.isfinite(-R.T @ t).all():
        raise ValueError(f"{where}: image {im.name}: camera centre is not finite")


def _link_or_copy(src: Path, dst: Path, link: str) -> None:
    if link == "copy":
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
        return
    tmp = temp_path(dst)
    os.symlink(src.resolve(), tmp)
    try:
        os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def prepare_scene_dirs(out_dir: str | os.PathLike, image_names: Sequence[str],
                       overwrite: bool) -> tuple[Path, Path]:
    """Create the ``images/`` and ``cams/`` folders of an MVSNet-layout scene about to be
    written, refusing to mix it with an earlier one.

    Args:
        out_dir: the scene folder.
        image_names: the file names of the scene's images in ``images/``, view ``i`` at
            index ``i`` (``{i:08d}.ext``); the cameras are ``{i:08d}_cam.txt``.
        overwrite: allow folders that are not empty; the view files of an earlier scene
            that this one does not replace (``{id:08d}.ext``, ``{id:08d}_cam.txt``) are
            removed, since the scene reader would take them for views.

    Returns:
        ``(images folder, cams folder)``.

    Raises:
        ValueError: ``images/`` or ``cams/`` is not empty and ``overwrite`` is False.
    """
    img_out, cam_out = Path(out_dir) / "images", Path(out_dir) / "cams"
    for d in (img_out, cam_out):
        if d.is_dir() and any(d.iterdir()) and not overwrite:
            raise ValueError(
                f"{d}: exists and is not empty; pass overwrite=True to replace "
                "the scene"
            )
    img_out.mkdir(parents=True, exist_ok=True)
    cam_out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        keep_img = set(image_names)
        keep_cam = {f"{v:08d}_cam.txt" for v in range(len(image_names))}
        for p in img_out.iterdir():
            if re.fullmatch(r"\d{8}\.[A-Za-z]+", p.name) and p.name not in keep_img:
                p.unlink()
        for p in cam_out.iterdir():
            if re.fullmatch(r"\d{8}_cam\.txt", p.name) and p.name not in keep_cam:
                p.unlink()
    return img_out, cam_out


def colmap_to_mvsnet(
    sparse_dir: str | os.PathLike,
    images_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    num_src: int = 10,
    link: str = "copy",
    theta0: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
    depth_percentiles: tuple[float, float] = (1.0, 99.0),
    relax: float = 0.1,
    num_depth: int = DEFAULT_NUM_DEPTH,
    overwrite: bool = False,
    progress: bool = False,
):
    """Convert an undistorted COLMAP sparse model and its images into an MVSNet-layout scene.

    Views are numbered ``0..N-1`` in sorted image-name order; ``out/images/{id:08d}.ext``
    (suffix lower-cased; formats other than JPEG/PNG are re-encoded as PNG),
    ``out/cams/{id:08d}_cam.txt``, ``out/pair.txt`` and ``out/image_names.txt`` (``id name``
    per line) are written, each file atomically.

    - Cameras: ``K`` from the PINHOLE / SIMPLE_PINHOLE parameters with the principal point
      moved by -0.5 px into cvptools' integer-pixel-centre convention (see the module
      docstring); extrinsics from ``qvec``/``tvec``.
    - Pairs: the ``num_src`` best views by :func:`view_selection_scores` (views sharing no
      point are left out, so a view may list fewer).
    - Depth range per view: the ``depth_percentiles`` of the depths (camera z) of the sparse
      points it observes, relaxed to ``p_lo * (1 - relax)`` and ``p_hi * (1 + relax)``;
      written as ``depth_min interval num_depth depth_max`` with
      ``interval = (depth_max - depth_min) / num_depth``. A view observing fewer than 2
      points in front of it gets the union of the other views' ranges (with a warning).

    Args:
        sparse_dir: COLMAP model folder (``.bin`` or ``.txt``; see :func:`read_colmap_model`).
        images_dir: the folder the model's image names are relative to (for an undistorted
            model, the undistorter's ``images/``).
        out_dir: the scene folder to write.
        num_src: source views per reference.
        link: ``"copy"`` or ``"symlink"`` (absolute links to the originals).
        theta0, sigma1, sigma2: view-selection angle and spreads (degrees).
        depth_percentiles: ``(low, high)`` percentiles of the point depths, in ``[0, 100]``.
        relax: relative margin applied to the depth range, in ``[0, 1)``.
        num_depth: plane count written to the cam files.
        overwrite: allow writing into an ``out_dir`` whose ``images/`` or ``cams/`` is not
            empty (stale view files are removed).
        progress: show a tqdm progress bar while writing the views.

    Returns:
        The written scene as an :class:`~cvptools.data.scene.MVSScene`.

    Raises:
        FileNotFoundError: for a missing model, image folder or image.
        ValueError: for a camera model with distortion (run ``colmap image_undistorter``
            first), an image whose size differs from its camera's, or bad arguments.
    """
    from tqdm.auto import tqdm

    from cvptools.data.scene import IMAGE_EXTENSIONS, MVSScene, image_file_size

    if link not in ("copy", "symlink"):
        raise ValueError(f"link must be 'copy' or 'symlink', got {link!r}")
    num_src, num_depth = check_int(num_src, "num_src"), check_int(num_depth, "num_depth")
    lo, hi = (float(p) for p in depth_percentiles)
    if not 0 <= lo < hi <= 100:
        raise ValueError(f"depth_percentiles must satisfy 0 <= low < high <= 100, got "
                         f"{depth_percentiles!r}")
    if not 0 <= relax < 1:
        raise ValueError(f"relax must be in [0, 1), got {relax}")
    if not (math.isfinite(theta0) and sigma1 > 0 and sigma2 > 0 and math.isfinite(sigma1)
            and math.isfinite(sigma2)):
        raise ValueError(f"theta0, sigma1 and sigma2 must be finite, the sigmas > 0, got "
                         f"{theta0}, {sigma1}, {sigma2}")
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    model = read_colmap_model(sparse_dir)
    if not images_dir.is_dir():
        raise FileNotFoundError(f"{images_dir}: image folder not found")
    if not model.images:
        raise ValueError(f"{sparse_dir}: the COLMAP model has no registered images")
    seen_names: dict[str, str] = {}
    for im in model.images.values():
        key = _check_image_name(im.name, sparse_dir)
        if key in seen_names:
            raise ValueError(f"{sparse_dir}: images {seen_names[key]!r} and {im.name!r} name "
                             "the same file; each view needs its own image")
        seen_names[key] = im.name
        if im.camera_id not in model.cameras:
            raise ValueError(f"{sparse_dir}: image {im.name} uses missing camera {im.camera_id}")
    for cid in sorted({im.camera_id for im in model.images.values()}):
        _check_camera(model.cameras[cid], sparse_dir)
    for im in model.images.values():
        _check_pose(im, sparse_dir)

    order = sorted(model.images.values(), key=lambda im: im.name)
    new_id = {im.id: k for k, im in enumerate(order)}
    sources = []
    for im in order:
        src = images_dir / im.name
        if not src.is_file():
            raise FileNotFoundError(f"{src}: image of the COLMAP model not found")
        cam = model.cameras[im.camera_id]
        h, w = image_file_size(src)
        if (h, w) != (cam.height, cam.width):
            raise ValueError(
                f"{src}: image is {w}x{h} but its COLMAP camera {cam.id} is "
                f"{cam.width}x{cam.height}: use the images the model was made from (the "
                "undistorter's output), or rescale the model"
            )
        sources.append(src)

    Ks = [model.cameras[im.camera_id].intrinsics() for im in order]
    Es = [im.extrinsics for im in order]
    centers = np.stack([im.center for im in order])
    pts = list(model.points3D.values())
    xyz = np.stack([p.xyz for p in pts]) if pts else np.zeros((0, 3))
    tracks = [np.unique([new_id[i] for i in p.image_ids if int(i) in new_id]) for p in pts]
    scores = view_selection_scores(centers, xyz, tracks, theta0, sigma1, sigma2)

    # Per-view point depths.
    seen: list[list[int]] = [[] for _ in order]
    for k, t in enumerate(tracks):
        for v in t:
            seen[int(v)].append(k)
    ranges: list[tuple[float, float] | None] = []
    for v, ks in enumerate(seen):
        z = (xyz[ks] @ Es[v][:3, :3].T + Es[v][:3, 3])[:, 2] if ks else np.zeros(0)
        z = z[np.isfinite(z) & (z > 0)]
        if len(z) < 2:
            ranges.append(None)
            continue
        plo, phi = np.percentile(z, [lo, hi])
        dmin, dmax = plo * (1 - relax), phi * (1 + relax)
        if not dmax > dmin:  # all points at one depth
            dmin, dmax = plo * (1 - max(relax, 0.01)), phi * (1 + max(relax, 0.01))
        ranges.append((float(dmin), float(dmax)))
    known = [r for r in ranges if r is not None]
    if not known:
        raise ValueError(f"{sparse_dir}: no 3D point lies in front of a camera that observes it")
    fallback = (min(r[0] for r in known), max(r[1] for r in known))
    for v, r in enumerate(ranges):
        if r is not None and not (math.isfinite(r[0]) and math.isfinite(r[1]) and 0 < r[0] < r[1]
                                  and math.isfinite((r[1] - r[0]) / num_depth)):
            raise ValueError(f"{sparse_dir}: image {order[v].name}: its sparse points give the "
                             f"unusable depth range {r[0]:g}..{r[1]:g}")
    lacking = [order[v].name for v, r in enumerate(ranges) if r is None]
    if lacking:
        warnings.warn(
            f"{len(lacking)} image(s) observe fewer than 2 sparse points (e.g. {lacking[0]}); "
            f"they get the scene-wide depth range {fallback[0]:g}..{fallback[1]:g}",
            stacklevel=2,
        )

    # Output folder.
    names = []
    for v, src in enumerate(sources):
        ext = src.suffix.lower()
        names.append(f"{v:08d}{ext if ext in IMAGE_EXTENSIONS else '.png'}")
    img_out, cam_out = prepare_scene_dirs(out_dir, names, overwrite)

    # The cameras first: write_cam_txt checks each before writing it, and the checks above
    # make those pass, so no image is copied for a scene whose cameras cannot be written.
    for v in range(len(order)):
        dmin, dmax = ranges[v] if ranges[v] is not None else fallback
        write_cam_txt(cam_out / f"{v:08d}_cam.txt", Ks[v], Es[v], dmin,
                      (dmax - dmin) / num_depth, num_depth, dmax)
    for v in tqdm(range(len(order)), desc="colmap2mvs", unit="view", disable=not progress):
        src, dst = sources[v], img_out / names[v]
        if src.suffix.lower() in IMAGE_EXTENSIONS:
            _link_or_copy(src, dst, link)
        else:
            write_image(dst, read_image(src))

    pairs = {}
    for v in range(len(order)):
        cand = [(j, float(scores[v, j])) for j in range(len(order))
                if j != v and scores[v, j] > 0]
        cand.sort(key=lambda js: (-js[1], js[0]))
        pairs[v] = cand[:num_src]
    write_pair_txt(out_dir / "pair.txt", pairs)
    atomic_write_text(out_dir / "image_names.txt",
                      "".join(f"{v} {im.name}\n" for v, im in enumerate(order)))
    return MVSScene(out_dir, num_depth=num_depth)
