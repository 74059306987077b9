"""Depth maps to a COLMAP dense workspace (fusion and meshing in COLMAP), and back.

:func:`write_colmap_workspace` turns one scene's inference output (the folder
:mod:`cvptools.pipeline.infer` writes: ``depth_est/``, ``confidence/``, ``images/``,
``cams/``, ``pair.txt``; read through :class:`~cvptools.pipeline.fuse.DepthMapSet`) into the
layout of ``colmap image_undistorter --output_type COLMAP`` after ``colmap
patch_match_stereo``::

    images/{id:08d}.png                         the image at the depth map's size
    sparse/cameras.bin, images.bin, points3D.bin
    stereo/depth_maps/{id:08d}.png.geometric.bin     (and .photometric.bin, the same map)
    stereo/normal_maps/{id:08d}.png.geometric.bin    (and .photometric.bin)
    stereo/consistency_graphs/                  empty
    stereo/fusion.cfg                           the images to fuse, one name a line
    stereo/patch-match.cfg                      per image: its name, then its source images

so that ``colmap stereo_fusion --workspace_path OUT --workspace_format COLMAP --input_type
geometric --output_path OUT/fused.ply`` fuses it (and ``colmap poisson_mesher`` /
``delaunay_mesher`` mesh the result). :func:`read_colmap_depth_maps` reads the depth maps of
any such workspace, COLMAP's own included, back into cvptools' conventions, so the depth
metrics of :mod:`cvptools.pipeline.evaluate` apply to them.

Conventions converted:

- **Pixel centres.** COLMAP's sparse model puts the centre of pixel ``(col, row)`` at
  ``(col + 0.5, row + 0.5)``, but its dense code does not: patch-match stereo and fusion cast
  the ray of pixel ``(col, row)`` through ``K^-1 (col, row, 1)`` with the sparse model's ``K``
  (fusion back-projects ``(col d, row d, d)``), i.e. integer pixel centres, like cvptools
  (docs/design.md sec. 3). With ``pixel_convention="dense"`` (the default) the written
  principal point is cvptools' own, so COLMAP's fusion puts every depth pixel where cvptools
  does; ``"sparse"`` writes ``cx + 0.5, cy + 0.5`` (the sparse model's convention, the
  conversion :mod:`cvptools.data.colmap` applies when importing a sparse model), which
  COLMAP's fusion then reads half a pixel off. Reading back, the same choice maps COLMAP's
  ``K`` to cvptools' (``"dense"``: unchanged).
- **Resolution.** The camera written is the depth map's (the image is resized to it when it
  differs, with the intrinsics rescaled by the half-pixel rule). COLMAP scales ``K`` to a
  smaller depth map by ``fx, cx`` times ``width_depth / width`` (``fy, cy`` likewise), and
  :func:`read_colmap_depth_maps` applies that same rule, which is COLMAP's interpretation of
  its own depth maps.
- **Poses**: world-to-camera ``R, t`` as COLMAP's ``qvec, tvec`` (the same OpenCV axes).
- **Depth**: camera-frame z in the scene's unit in both. Pixels without a finite positive
  depth, or with a confidence below ``min_confidence``, are written as 0 (COLMAP's "no depth").
- **Normals**: unit normals in the image's camera frame, oriented towards the camera, from
  :func:`~cvptools.pipeline.fuse.point_normals` (central differences of the back-projected
  depth map); a pixel with a missing 4-neighbour gets the direction towards the camera
  instead (its differences would reach a missing point); 0 where there is no depth.

The sparse model holds one PINHOLE camera and one image per view (ids ``view id + 1``) and
sparse points sampled from the depth maps themselves: about ``sparse_points`` pixels per view
on a regular grid, each kept with the source views (``pair.txt``) whose depth maps agree with
it (:func:`~cvptools.pipeline.fuse.consistency_check`, 1 px, 1 %), as a track of keypoints at
its exact projections. COLMAP's fusion picks the views it checks a pixel against from the
points the images share, so a scene whose views agree nowhere fuses nothing.
"""

from __future__ import annotations

import numbers
import os
import re
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cvptools._atomic import atomic_write_text, remove_stale_temps
from cvptools._int_checks import check_int
from cvptools.data.colmap import (
    ColmapCamera,
    ColmapImage,
    ColmapModel,
    ColmapPoint3D,
    read_colmap_model,
    rotmat_to_qvec,
    write_colmap_model,
)
from cvptools.data.colmap_dense import read_colmap_array, write_colmap_array
from cvptools.data.io import write_image
from cvptools.geometry.camera import Camera
from cvptools.pipeline.fuse import (
    DepthMapSet,
    backproject_pixels,
    consistency_check,
    point_normals,
)

__all__ = [
    "INPUT_TYPES",
    "PIXEL_CONVENTIONS",
    "ColmapDepthMap",
    "ColmapWorkspaceResult",
    "colmap_workspace_depth_path",
    "read_colmap_depth_maps",
    "write_colmap_workspace",
]

#: COLMAP's depth-map kinds (``--input_type`` of ``colmap stereo_fusion``).
INPUT_TYPES = ("geometric", "photometric")

#: ``pixel_convention`` -> what is added to cvptools' principal point ``(cx, cy)`` (px) to
#: give the ``K`` written into the COLMAP model (see the module docstring).
PIXEL_CONVENTIONS = {"dense": 0.0, "sparse": 0.5}

#: Agreement a sparse point needs with a source view's depth map (reference px, relative).
SPARSE_REPROJ_PX = 1.0
SPARSE_REL_DEPTH = 0.01

_STEREO_DIRS = ("depth_maps", "normal_maps", "consistency_graphs")


def colmap_workspace_depth_path(workspace: str | os.PathLike, image_name: str,
                                input_type: str = "geometric", kind: str = "depth") -> Path:
    """Where COLMAP keeps an image's depth (``kind="depth"``) or normal map (``"normal"``):
    ``stereo/{depth,normal}_maps/{image_name}.{input_type}.bin``.

    Raises:
        ValueError: ``input_type`` not in :data:`INPUT_TYPES` or ``kind`` not depth/normal.
    """
    if input_type not in INPUT_TYPES:
        raise ValueError(f"input_type must be one of {INPUT_TYPES}, got {input_type!r}")
    if kind not in ("depth", "normal"):
        raise ValueError(f"kind must be 'depth' or 'normal', got {kind!r}")
    return Path(workspace) / "stereo" / f"{kind}_maps" / f"{image_name}.{input_type}.bin"


def _check_convention(pixel_convention: str) -> float:
    if pixel_convention not in PIXEL_CONVENTIONS:
        raise ValueError(f"pixel_convention must be one of {sorted(PIXEL_CONVENTIONS)}, got "
                         f"{pixel_convention!r}")
    return PIXEL_CONVENTIONS[pixel_convention]


# ------------------------------------------------------------------------------ writing
@dataclass
class ColmapWorkspaceResult:
    """What :func:`write_colmap_workspace` wrote.

    Attributes:
        root: the workspace folder.
        image_names: view id -> the image's name in the workspace.
        depth_pixels: view id -> pixels written with a depth (> 0).
        num_points3D: sparse points written.
    """

    root: Path
    image_names: dict[int, str] = field(default_factory=dict)
    depth_pixels: dict[int, int] = field(default_factory=dict)
    num_points3D: int = 0


def _camera_normals(camera: Camera, depth: torch.Tensor) -> torch.Tensor:
    """``(H, W, 3)`` unit normals in the camera frame (0 where ``depth`` is 0); see the
    module docstring."""
    valid = depth > 0
    n_world = point_normals(camera, depth)
    n_cam = n_world @ camera.rotation.reshape(3, 3).T  # world -> camera frame
    # A pixel whose central difference reaches a missing neighbour: face the camera instead.
    pad = F.pad(valid[None, None].to(depth.dtype), (1, 1, 1, 1), value=1.0)[0, 0] > 0
    whole = pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    grid = camera.pixel_grid()
    rays = torch.cat([grid, torch.ones_like(grid[..., :1])], -1) @ (
        camera.intrinsics_inverse.reshape(3, 3).T)
    facing = -F.normalize(rays, dim=-1)
    n_cam = torch.where(whole[..., None], n_cam, facing)
    return torch.where(valid[..., None], n_cam, torch.zeros_like(n_cam))


class _SparseModel:
    """Sparse points with their tracks, and the keypoints of each view (COLMAP ids: view id
    + 1 for images, 1, 2, ... for points)."""

    def __init__(self, view_ids, offset: float) -> None:
        self.offset = offset
        self.points: dict[int, ColmapPoint3D] = {}
        self._xy: dict[int, list[np.ndarray]] = {v: [] for v in view_ids}
        self._ids: dict[int, list[np.ndarray]] = {v: [] for v in view_ids}
        self._count = dict.fromkeys(view_ids, 0)

    def add(self, X: np.ndarray, rgb: np.ndarray, observations) -> None:
        """Points ``X (N, 3)`` with colours ``rgb (N, 3)`` uint8, seen as
        ``(view, pixels (M, 2) in cvptools' convention, which of the N (bool (N,)))``."""
        first = len(self.points) + 1
        pids = np.arange(first, first + len(X), dtype=np.int64)
        tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(X))]
        for view, xy, sel in observations:
            sel = sel.numpy()
            self._xy[view].append(np.asarray(xy, dtype=np.float64) + self.offset)
            self._ids[view].append(pids[sel])
            for k, i in enumerate(np.nonzero(sel)[0]):
                tracks[i].append((view + 1, self._count[view] + k))
            self._count[view] += int(sel.sum())
        for i, pid in enumerate(pids.tolist()):
            t = np.array(tracks[i], dtype=np.int64)
            self.points[pid] = ColmapPoint3D(pid, X[i].astype(np.float64), rgb[i], 0.0,
                                             t[:, 0], t[:, 1])

    def keypoints(self, view: int) -> tuple[np.ndarray, np.ndarray]:
        """``xys (K, 2)`` in COLMAP's pixel coordinates and ``point3D_ids (K,)`` of a view."""
        if not self._xy[view]:
            return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
        return np.concatenate(self._xy[view]), np.concatenate(self._ids[view])


def _check_out(out: Path, overwrite: bool) -> None:
    for d in [out / "images", out / "sparse"] + [out / "stereo" / s for s in _STEREO_DIRS]:
        if d.is_dir() and any(d.iterdir()) and not overwrite:
            raise ValueError(f"{d}: exists and is not empty; pass overwrite=True to replace the "
                             "workspace")


def _remove_stale(folder: Path, keep: set[str], pattern: re.Pattern) -> None:
    """Files of an earlier workspace in ``folder`` (names matching ``pattern``) not in
    ``keep``: COLMAP would read them as views of this one."""
    if folder.is_dir():
        for p in folder.iterdir():
            if p.is_file() and pattern.fullmatch(p.name) and p.name not in keep:
                p.unlink()


def write_colmap_workspace(
    result_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    min_confidence: float = 0.0,
    num_src: int = 10,
    sparse_points: int = 1000,
    pixel_convention: str = "dense",
    overwrite: bool = False,
    progress: bool = False,
) -> ColmapWorkspaceResult:
    """Write a COLMAP dense workspace from one scene's depth maps (see the module docstring).

    Args:
        result_dir: the inference output of one scene (``OUT/{scene}`` of ``cvptools infer``
            or ``reconstruct``; any folder with ``depth_est/``, ``confidence/``, ``images/``,
            ``cams/`` and ``pair.txt``).
        out_dir: the workspace folder to write (created).
        min_confidence: a pixel keeps its depth when its confidence is at least this, in
            ``[0, 1]`` (0 keeps every finite positive depth); the others are written as 0.
        num_src: source views per image in ``patch-match.cfg`` and checked for the sparse
            points' tracks (best first from ``pair.txt``), an int >= 1.
        sparse_points: about how many pixels per view are sampled for the sparse model, an
            int >= 1.
        pixel_convention: ``"dense"`` (COLMAP's patch-match and fusion convention, default) or
            ``"sparse"`` (principal point + 0.5 px), see :data:`PIXEL_CONVENTIONS`.
        overwrite: allow writing into a workspace whose folders are not empty (files of the
            earlier workspace that this one does not write are removed).
        progress: a tqdm progress bar over the views.

    Returns:
        A :class:`ColmapWorkspaceResult`.

    Raises:
        FileNotFoundError: a missing folder or file of ``result_dir`` (naming it).
        ValueError: naming the argument or the file: an argument out of range, a confidence
            map whose size differs from its depth map's, a camera with skew (COLMAP's PINHOLE
            model has none), or a non-empty ``out_dir`` without ``overwrite``.
    """
    from tqdm.auto import tqdm

    if (isinstance(min_confidence, bool) or not isinstance(min_confidence, numbers.Real)
            or not 0.0 <= float(min_confidence) <= 1.0):
        raise ValueError(f"min_confidence must be a number in [0, 1], got {min_confidence!r}")
    num_src = check_int(num_src, "num_src")
    sparse_points = check_int(sparse_points, "sparse_points")
    offset = _check_convention(pixel_convention)
    min_confidence = float(min_confidence)
    result_dir, out = Path(result_dir), Path(out_dir)
    maps = DepthMapSet(result_dir, cache_size=max(4, num_src + 1))
    _check_out(out, overwrite)
    names = {vid: f"{vid:08d}.png" for vid in maps.view_ids}
    if overwrite:
        keep = set(names.values())
        _remove_stale(out / "images", keep, re.compile(r"\d{8}\.png"))
        for sub in ("depth_maps", "normal_maps"):
            _remove_stale(out / "stereo" / sub, {f"{n}.{t}.bin" for n in keep
                                                 for t in INPUT_TYPES},
                          re.compile(r".+\.(geometric|photometric)\.bin"))
    for d in [out / "images", out / "sparse"] + [out / "stereo" / s for s in _STEREO_DIRS]:
        d.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(d)
    remove_stale_temps(out / "stereo")

    filtered: OrderedDict[int, tuple[torch.Tensor, Camera]] = OrderedDict()

    def depth_of(vid: int) -> tuple[torch.Tensor, Camera]:
        """The view's depth (float64, 0 = none) after the confidence test, and its camera."""
        if vid in filtered:
            filtered.move_to_end(vid)
            return filtered[vid]
        depth, cam = maps.depth_and_camera(vid)
        conf = maps.confidence(vid)
        if conf.shape != depth.shape:
            raise ValueError(f"{result_dir}: view {vid}: confidence is {tuple(conf.shape)} but "
                             f"depth is {tuple(depth.shape)} (height, width)")
        d = depth.double()
        ok = torch.isfinite(d) & (d > 0) & torch.isfinite(conf) & (conf >= min_confidence)
        filtered[vid] = (torch.where(ok, d, torch.zeros_like(d)), cam)
        while len(filtered) > max(4, num_src + 1):
            filtered.popitem(last=False)
        return filtered[vid]

    result = ColmapWorkspaceResult(out, dict(names))
    cameras: dict[int, ColmapCamera] = {}
    poses: dict[int, np.ndarray] = {}
    sparse = _SparseModel(maps.view_ids, offset)
    for vid in tqdm(maps.view_ids, desc=f"mvs2colmap {maps.name}", unit="view",
                    disable=not progress):
        depth, cam = depth_of(vid)
        K = cam.intrinsics.reshape(3, 3).numpy()
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
            raise ValueError(f"{result_dir / 'cams' / f'{vid:08d}_cam.txt'}: K has skew "
                             f"{K[0, 1]:g}; COLMAP's PINHOLE camera has none")
        H, W = depth.shape
        name = names[vid]
        image = maps.image(vid, (H, W))
        write_image(out / "images" / name, image.permute(1, 2, 0).numpy())
        normals = _camera_normals(cam, depth)
        for t in INPUT_TYPES:
            write_colmap_array(colmap_workspace_depth_path(out, name, t), depth)
            write_colmap_array(colmap_workspace_depth_path(out, name, t, "normal"), normals)
        result.depth_pixels[vid] = int((depth > 0).sum())
        cameras[vid] = ColmapCamera(vid + 1, "PINHOLE", W, H, np.array(
            [K[0, 0], K[1, 1], K[0, 2] + offset, K[1, 2] + offset]))
        poses[vid] = cam.extrinsics.reshape(4, 4).numpy()

        # Sparse points: a grid of this view's depth pixels, tracked into agreeing sources.
        step = max(1, round(float(np.sqrt(H * W / sparse_points))))
        grid = torch.zeros_like(depth, dtype=torch.bool)
        grid[step // 2::step, step // 2::step] = True
        v, u = torch.nonzero(grid & (depth > 0), as_tuple=True)
        pix = torch.stack([u, v], 1).double()
        d = depth[v, u]
        agree = []
        for s in maps.source_ids(vid, num_src) if len(d) else []:
            sd, scam = depth_of(s)
            ok, _ = consistency_check(cam, pix, d, scam, sd, SPARSE_REPROJ_PX, SPARSE_REL_DEPTH)
            agree.append((s, scam, ok))
        seen = torch.zeros_like(d, dtype=torch.bool)
        for _, _, ok in agree:
            seen |= ok
        if bool(seen.any()):
            X = backproject_pixels(cam, pix[seen], d[seen])  # (N, 3) world
            rgb = (image[:, v[seen], u[seen]].T.clamp(0, 1) * 255).round().to(torch.uint8)
            obs = [(vid, pix[seen], torch.ones(len(X), dtype=torch.bool))]
            for s, scam, ok in agree:
                sel = ok[seen]
                if bool(sel.any()):
                    obs.append((s, scam.project(X[sel][None])[0][0], sel))
            sparse.add(X.numpy(), rgb.numpy(), obs)

    images = {}
    for vid in maps.view_ids:
        E = poses[vid]
        xys, ids = sparse.keypoints(vid)
        images[vid + 1] = ColmapImage(vid + 1, rotmat_to_qvec(E[:3, :3]), E[:3, 3].copy(),
                                      vid + 1, names[vid], xys, ids)
    write_colmap_model(out / "sparse", ColmapModel(
        {c.id: c for c in cameras.values()}, images, sparse.points), binary=True)
    result.num_points3D = len(sparse.points)
    cfg = []
    for vid in maps.view_ids:
        src = [names[s] for s in maps.source_ids(vid, num_src)]
        cfg += [names[vid], ", ".join(src) if src else f"__auto__, {num_src}"]
    atomic_write_text(out / "stereo" / "patch-match.cfg", "\n".join(cfg) + "\n")
    atomic_write_text(out / "stereo" / "fusion.cfg",
                      "".join(f"{names[vid]}\n" for vid in maps.view_ids))
    return result


# ------------------------------------------------------------------------------ reading
@dataclass
class ColmapDepthMap:
    """One depth map of a COLMAP workspace in cvptools' conventions.

    Attributes:
        name: the image's name in the workspace.
        view_id: the view id when the name is ``{id}.{ext}`` (as :func:`write_colmap_workspace`
            writes), else None.
        depth: ``(H, W)`` float32 camera-frame z (scene unit), 0 = no depth.
        camera: the ``(1,)`` float64 :class:`~cvptools.geometry.camera.Camera` of the depth
            map's pixel grid (integer pixel centres, ``H x W``).
    """

    name: str
    view_id: int | None
    depth: np.ndarray
    camera: Camera


def read_colmap_depth_maps(
    workspace: str | os.PathLike,
    input_type: str = "geometric",
    pixel_convention: str = "dense",
) -> dict[str, ColmapDepthMap]:
    """The depth maps of a COLMAP dense workspace with their cameras in cvptools' conventions.

    Images of the sparse model without a depth map of ``input_type`` are skipped. Non-finite
    and negative depths (COLMAP's "no depth" is ``<= 0``) are returned as 0.

    Args:
        workspace: the workspace folder (``sparse/`` and ``stereo/``, as written by
            :func:`write_colmap_workspace` or by ``colmap image_undistorter`` and ``colmap
            patch_match_stereo``).
        input_type: ``"geometric"`` or ``"photometric"``.
        pixel_convention: how the model's ``K`` relates to the depth pixels: ``"dense"``
            (COLMAP's patch-match and fusion convention, cvptools' ``K`` = COLMAP's) or
            ``"sparse"`` (cvptools' principal point = COLMAP's - 0.5 px); see the module
            docstring.

    Returns:
        Image name -> :class:`ColmapDepthMap`, in name order.

    Raises:
        FileNotFoundError: no sparse model, or no depth map of ``input_type`` at all.
        ValueError: naming the file: a malformed model or array, a camera model other than
            PINHOLE / SIMPLE_PINHOLE, or a depth map with more than one channel.
    """
    if input_type not in INPUT_TYPES:
        raise ValueError(f"input_type must be one of {INPUT_TYPES}, got {input_type!r}")
    offset = _check_convention(pixel_convention)
    workspace = Path(workspace)
    model = read_colmap_model(workspace / "sparse")
    out: dict[str, ColmapDepthMap] = {}
    for im in sorted(model.images.values(), key=lambda im: im.name):
        path = colmap_workspace_depth_path(workspace, im.name, input_type)
        if not path.is_file():
            continue
        if im.camera_id not in model.cameras:
            raise ValueError(f"{workspace / 'sparse'}: image {im.name} uses missing camera "
                             f"{im.camera_id}")
        cam = model.cameras[im.camera_id]
        depth = read_colmap_array(path)
        if depth.ndim != 2:
            raise ValueError(f"{path}: expected a depth map (1 channel), found "
                             f"{depth.shape[2]} channels")
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        H, W = depth.shape
        K = cam.intrinsics()  # sparse convention: COLMAP's principal point - 0.5
        K[:2, 2] += 0.5  # COLMAP's K as stored
        # COLMAP's own rule for a depth map smaller than its image (mvs Image::Rescale, fusion).
        K[0, :] *= W / cam.width
        K[1, :] *= H / cam.height
        K[:2, 2] -= offset
        m = re.fullmatch(r"(\d+)\.[A-Za-z]+", im.name)
        camera = Camera(torch.from_numpy(K)[None], torch.from_numpy(im.extrinsics)[None], H, W)
        out[im.name] = ColmapDepthMap(im.name, int(m.group(1)) if m else None, depth, camera)
    if not out:
        raise FileNotFoundError(f"{workspace / 'stereo' / 'depth_maps'}: no {input_type} depth "
                                "map of an image of the sparse model")
    return out
