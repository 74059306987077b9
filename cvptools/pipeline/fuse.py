"""Depth-map fusion into one coloured point cloud (pure torch, no CUDA build).

Input: a scene folder in the layout :mod:`cvptools.pipeline.infer` writes (``depth_est/``,
``confidence/``, ``images/``, ``cams/``, ``pair.txt``; the same as MVSNet's outputs). For each
reference view ``r``:

1. candidates: pixels with a finite depth > 0 and confidence > ``conf``;
2. for each of its best ``num_src`` source views ``s`` (``pair.txt``), a candidate at pixel
   ``p`` with depth ``d`` is back-projected to ``X``, projected into ``s`` (pixel ``q``),
   the source depth is sampled bilinearly at ``q`` (its neighbours must be valid and differ by
   less than ``rel_depth``: no blending across a depth edge), that source point is
   back-projected and projected into ``r`` (pixel ``p'``, depth ``d'``). The views agree when
   ``|p' - p| < reproj_px`` (reference px) and ``|d' - d| / d < rel_depth``;
3. a candidate is kept when at least ``min_views`` source views agree; its depth becomes the
   mean of ``d`` and the agreeing ``d'``; it is back-projected at ``p``, coloured from the
   reference image, and given the normal of the fused depth map (central differences of
   the back-projected point map, oriented towards the camera).

Memory is bounded: one reference at a time, source depth maps loaded on demand into a small
LRU cache, points streamed into the PLY writer (binary little-endian ``x y z nx ny nz red
green blue``; written atomically). Points are written reference view by reference view in
ascending id order (:attr:`FusionResult.per_view` gives the counts, hence the offsets).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

from cvptools._atomic import remove_stale_temps
from cvptools._int_checks import check_int
from cvptools.data.io import read_cam_txt, read_image, read_pair_txt, read_pfm
from cvptools.data.ply import PlyWriter
from cvptools.data.scene import IMAGE_EXTENSIONS, image_file_size
from cvptools.geometry.camera import DEPTH_EPS, Camera, scale_intrinsics
from cvptools.geometry.warping import relative_projection

__all__ = [
    "FuseSettings",
    "FusionParams",
    "FusionResult",
    "PRESETS",
    "DepthMapSet",
    "backproject_pixels",
    "consistency_check",
    "fuse_depth_maps",
    "fused_points_per_view",
    "fusion_params",
    "point_normals",
]


@dataclass(frozen=True)
class FusionParams:
    """Thresholds of the geometric-consistency fusion.

    Attributes:
        conf: minimum confidence (exclusive) of a reference pixel, in ``[0, 1]``.
        reproj_px: maximum forward-backward reprojection error (exclusive), reference px.
        rel_depth: maximum relative depth difference ``|d' - d| / d`` (exclusive).
        min_views: source views that must agree (0 = no consistency check).
        num_src: source views checked per reference (best first from ``pair.txt``).
    """

    conf: float = 0.8
    reproj_px: float = 1.0
    rel_depth: float = 0.01
    min_views: int = 3
    num_src: int = 10

    def __post_init__(self) -> None:
        if not 0.0 <= self.conf <= 1.0:
            raise ValueError(f"conf must be in [0, 1], got {self.conf}")
        if not 0 < self.reproj_px < math.inf:
            raise ValueError(f"reproj_px must be > 0 and finite, got {self.reproj_px}")
        if not 0 < self.rel_depth < math.inf:
            raise ValueError(f"rel_depth must be > 0 and finite, got {self.rel_depth}")
        if int(self.min_views) != self.min_views or self.min_views < 0:
            raise ValueError(f"min_views must be an integer >= 0, got {self.min_views}")
        if int(self.num_src) != self.num_src or self.num_src < 0:
            raise ValueError(f"num_src must be an integer >= 0, got {self.num_src}")
        if self.min_views > self.num_src:
            raise ValueError(f"min_views={self.min_views} exceeds num_src={self.num_src}")


#: Presets: ``dtu`` follows MVSNet practice on DTU (49 views, dense overlap); ``tanks`` keeps
#: lower-confidence pixels of large outdoor scenes and asks for more agreeing views against
#: their larger outlier share; ``synthetic`` suits the small demo scenes (8-16 views, few
#: overlapping sources per view).
PRESETS: dict[str, FusionParams] = {
    "dtu": FusionParams(conf=0.8, reproj_px=1.0, rel_depth=0.01, min_views=3),
    "tanks": FusionParams(conf=0.6, reproj_px=1.0, rel_depth=0.01, min_views=4),
    "synthetic": FusionParams(conf=0.5, reproj_px=1.0, rel_depth=0.01, min_views=2),
}


def fusion_params(preset: str = "dtu", **overrides) -> FusionParams:
    """A preset with some fields replaced (``None`` values are ignored).

    Raises:
        ValueError: an unknown ``preset``, or a field value :class:`FusionParams` refuses.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    return dataclasses.replace(PRESETS[preset],
                               **{k: v for k, v in overrides.items() if v is not None})


# ------------------------------------------------------------------------------ geometry
def backproject_pixels(camera: Camera, pixels: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """World points of pixels at given depths.

    Args:
        camera: a ``(1,)`` camera.
        pixels: ``(N, 2)`` ``(u, v)`` in px (integer pixel centres).
        depth: ``(N,)`` camera-frame z (scene unit).

    Returns:
        ``(N, 3)`` world points ``E^-1 (d K^-1 (u, v, 1))``.
    """
    K = camera.intrinsics.reshape(3, 3)
    c2w = camera.camera_to_world.reshape(4, 4)
    hom = torch.cat([pixels, torch.ones_like(pixels[:, :1])], 1)
    rays = hom @ torch.linalg.inv(K).T  # (N, 3)
    rays = rays / rays[:, 2:3]
    pc = rays * depth[:, None]
    return pc @ c2w[:3, :3].T + c2w[:3, 3]


def _sample_depth(depth: torch.Tensor, pix: torch.Tensor,
                  max_span: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear depth ``(N,)`` at ``pix`` ``(N, 2)`` and whether it is usable.

    Usable: inside the image, the neighbours with a non-zero weight all valid (finite, > 0)
    and, with ``max_span``, their depths spanning less than ``max_span`` times the
    interpolated depth (no interpolation across a depth discontinuity).
    """
    H, W = depth.shape
    flat = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0).reshape(-1)
    u, v = pix[:, 0], pix[:, 1]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)  # False for NaN too
    u = torch.where(inside, u, torch.zeros_like(u))
    v = torch.where(inside, v, torch.zeros_like(v))
    u0 = u.floor().clamp(0, max(W - 2, 0))
    v0 = v.floor().clamp(0, max(H - 2, 0))
    fu, fv = u - u0, v - v0
    i00 = v0.long() * W + u0.long()
    step_u, step_v = (1 if W > 1 else 0), (W if H > 1 else 0)
    offsets = torch.tensor([0, step_u, step_v, step_u + step_v], device=depth.device)
    d4 = flat[i00[None] + offsets[:, None]]  # (4, N) corner depths
    w4 = torch.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
    used = w4 > 0
    value = (w4 * d4).sum(0)
    ok = inside & ((d4 > 0) | ~used).all(0) & (value > 0)
    if max_span is not None:
        # Unused corners take the interpolated value, which lies inside the used ones' range.
        d4 = torch.where(used, d4, value[None])
        ok = ok & ((d4.amax(0) - d4.amin(0)) < max_span * value)
    return value, ok


def consistency_check(
    ref: Camera,
    pixels: torch.Tensor,
    depth: torch.Tensor,
    src: Camera,
    src_depth: torch.Tensor,
    reproj_px: float = 1.0,
    rel_depth: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward-backward geometric consistency of reference pixels with one source depth map.

    The reference pixel ``p`` at depth ``d`` lands at ``x = d A p + b`` in the source
    (:func:`~cvptools.geometry.relative_projection`, homogeneous, ``x_z`` = source depth); the
    source depth ``d_s`` sampled at ``q = x / x_z`` is sent back with the inverse pair
    ``y = d_s A' q + b'``, giving ``p' = y / y_z`` and ``d' = y_z``.

    Args:
        ref: reference camera, batch shape ``(1,)``.
        pixels: ``(N, 2)`` reference pixels ``(u, v)``.
        depth: ``(N,)`` their depths (> 0).
        src: source camera ``(1,)``, its size that of ``src_depth``.
        src_depth: ``(H_s, W_s)`` source depth map (0 / non-finite = invalid).
        reproj_px: reprojection error bound (reference px, exclusive).
        rel_depth: relative depth difference bound (exclusive); also the largest relative
            spread of the 4 source depths a bilinear sample may blend.

    Returns:
        ``ok`` ``(N,)`` bool and ``reprojected`` ``(N,)``: the source's depth seen from the
        reference camera (``d'``), meaningful where ``ok``.
    """
    A, b = relative_projection(ref, src)
    A2, b2 = relative_projection(src, ref)
    A, b, A2, b2 = A[0], b[0], A2[0], b2[0]
    hom = torch.cat([pixels, torch.ones_like(pixels[:, :1])], 1)
    x = depth[:, None] * (hom @ A.T) + b
    zq = x[:, 2]
    front = zq > DEPTH_EPS
    q = x[:, :2] / torch.where(front, zq, torch.ones_like(zq))[:, None]
    q = torch.where(front[:, None], q, torch.full_like(q, -1.0))
    ds, ok = _sample_depth(src_depth, q, rel_depth)
    ok &= front
    ds = torch.where(ok, ds, torch.ones_like(ds))
    y = ds[:, None] * (torch.cat([q, torch.ones_like(q[:, :1])], 1) @ A2.T) + b2
    d2 = y[:, 2]
    ok &= d2 > DEPTH_EPS
    p2 = y[:, :2] / torch.where(ok, d2, torch.ones_like(d2))[:, None]
    err = (p2 - pixels).norm(dim=1)
    ok &= (err < reproj_px) & ((d2 - depth).abs() < rel_depth * depth)
    return ok, d2


def point_normals(camera: Camera, depth: torch.Tensor) -> torch.Tensor:
    """Unit normals ``(H, W, 3)`` of a depth map ``(H, W)`` seen by a ``(1,)`` camera.

    Oriented towards the camera. Central differences (one-sided at the borders) of the
    back-projected point map; pixels whose neighbours are invalid get unreliable normals.
    """
    d = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth))
    P = camera.unproject(d[None])[0]  # (H, W, 3)
    gv, gu = torch.gradient(P, dim=(0, 1))
    n = torch.linalg.cross(gv, gu)
    to_cam = camera.centers.reshape(1, 1, 3) - P
    n = torch.where(((n * to_cam).sum(-1, keepdim=True) < 0), -n, n)
    return F.normalize(n, dim=-1)


# ------------------------------------------------------------------------------ input
#: What :class:`DepthMapSet` reads in a scene's inference output.
_EXPECTED = ("depth_est/", "confidence/", "images/", "cams/", "pair.txt")


def _check_inference_output(root: Path) -> None:
    """Refuse a folder that is not an inference output, saying what it expected and found."""
    missing = [n for n in _EXPECTED if not (root / n.rstrip("/")).exists()]
    if not missing:
        return
    found = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())
    shown = ", ".join(found[:8]) + (f" and {len(found) - 8} more" if len(found) > 8 else "")
    text = (f"{root}: not an inference output: expected {', '.join(_EXPECTED)}; missing "
            f"{', '.join(missing)}; found {shown or 'nothing'}")
    if {"depth_est/", "confidence/"} <= set(missing) and (root / "images").is_dir():
        text += (". This looks like an input scene: run `cvptools infer SCENE --out OUT` (or "
                 "`cvptools reconstruct SCENE --out OUT`, which also fuses) and fuse "
                 "OUT/SCENE")
    raise FileNotFoundError(text)


class DepthMapSet:
    """The depth maps, confidences, cameras and images of one scene's inference output.

    Every view of ``pair.txt`` must have ``depth_est/{id:08d}.pfm``,
    ``confidence/{id:08d}.pfm``, ``cams/{id:08d}_cam.txt`` and ``images/{id:08d}.{png,jpg}``.
    When an image's size differs from its depth map's, the intrinsics (which refer to the
    image) are rescaled to the depth map with the half-pixel rule and the image resized.

    Raises:
        FileNotFoundError: a missing folder or file, naming what was expected and what the
            folder holds (an input scene given instead of its inference output is named
            as such).
        ValueError: malformed files or mismatched sizes.
    """

    def __init__(self, root: str | os.PathLike, cache_size: int = 4) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: no such folder (expected one scene's "
                                    "inference output, OUT/SCENE)")
        _check_inference_output(self.root)
        self.pairs = read_pair_txt(self.root / "pair.txt")
        self.view_ids = sorted(self.pairs)
        self._images: dict[int, Path] = {}
        for vid in self.view_ids:
            for key, p in self._files(vid).items():
                if not p.is_file():
                    hint = ""
                    if key in ("depth", "confidence"):
                        have = len(list(p.parent.glob("*.pfm")))
                        hint = (f" ({p.parent} holds {have} of the {len(self.view_ids)} "
                                "views of pair.txt: inference unfinished? run cvptools "
                                "infer again to resume)")
                    raise FileNotFoundError(f"{p}: missing for view {vid}{hint}")
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[int, tuple[torch.Tensor, Camera]] = OrderedDict()

    def _files(self, vid: int) -> dict[str, Path]:
        name = f"{vid:08d}"
        img = next((self.root / "images" / f"{name}{e}" for e in IMAGE_EXTENSIONS
                    if (self.root / "images" / f"{name}{e}").is_file()),
                   self.root / "images" / f"{name}.png")
        return {"depth": self.root / "depth_est" / f"{name}.pfm",
                "confidence": self.root / "confidence" / f"{name}.pfm",
                "cam": self.root / "cams" / f"{name}_cam.txt", "image": img}

    @property
    def name(self) -> str:
        """The scene's name (the folder's)."""
        return self.root.resolve().name

    def source_ids(self, vid: int, n: int) -> list[int]:
        """The ``n`` best source views of ``vid``."""
        return [s for s, _ in self.pairs[vid]][:n]

    def depth_and_camera(self, vid: int) -> tuple[torch.Tensor, Camera]:
        """``(H, W)`` float32 depth and the ``(1,)`` float64 camera at the depth's size.

        Source views go through an LRU cache of ``cache_size`` entries.
        """
        if vid in self._cache:
            self._cache.move_to_end(vid)
            return self._cache[vid]
        f = self._files(vid)
        depth = torch.from_numpy(read_pfm(f["depth"]))
        if depth.dim() != 2:
            raise ValueError(f"{f['depth']}: expected a grey (Pf) depth map")
        cam = read_cam_txt(f["cam"])
        ih, iw = image_file_size(f["image"])
        H, W = depth.shape
        K = torch.from_numpy(cam.intrinsics)
        if (ih, iw) != (H, W):
            if abs(ih / H - iw / W) > 0.02 * max(ih / H, iw / W):
                raise ValueError(
                    f"{f['image']} is {iw}x{ih} but {f['depth']} is {W}x{H}: different aspect "
                    "ratios, the depth map does not match the image"
                )
            K = scale_intrinsics(K, (W / iw, H / ih))
        camera = Camera(K[None], torch.from_numpy(cam.extrinsics)[None], H, W)
        self._cache[vid] = (depth, camera)
        while len(self._cache) > max(self.cache_size, 1):
            self._cache.popitem(last=False)
        return depth, camera

    def confidence(self, vid: int) -> torch.Tensor:
        """``(H, W)`` float32 confidence of ``vid``."""
        p = self._files(vid)["confidence"]
        c = torch.from_numpy(read_pfm(p))
        return c

    def image(self, vid: int, size: tuple[int, int]) -> torch.Tensor:
        """``(3, H, W)`` float32 RGB of ``vid`` at ``size`` (bilinear when resized)."""
        img = torch.from_numpy(read_image(self._files(vid)["image"])).permute(2, 0, 1)
        if tuple(img.shape[1:]) != tuple(size):
            img = F.interpolate(img[None], size=size, mode="bilinear", align_corners=False,
                                antialias=True)[0].clamp(0, 1)
        return img


# ------------------------------------------------------------------------------ fusion
@dataclass
class FusionResult:
    """What :func:`fuse_depth_maps` wrote.

    Attributes:
        path: the PLY file.
        num_points: vertices written.
        per_view: per reference view ``{"candidates": pixels passing the confidence test,
            "points": points kept}``, in write order (ascending id).
        params: the :class:`FusionParams` used.
    """

    path: Path
    num_points: int = 0
    per_view: dict[int, dict[str, int]] = field(default_factory=dict)
    params: FusionParams | None = None


@dataclass(frozen=True)
class FuseSettings:
    """How :func:`fuse_depth_maps` runs and what it writes, besides the thresholds
    (:class:`FusionParams`).

    Attributes:
        normals: write per-point normals.
        device: where the geometry runs (a :class:`torch.device` or a name such as ``"cpu"``).
        dtype: floating-point dtype of the geometry (float32: ~1e-4 px at 1600 px, far below
            the thresholds).
        cache_size: source depth maps kept in memory (an int >= 1).
        chunk: reference pixels checked at once, bounding the temporaries' memory (an
            int >= 1).
        progress: a tqdm bar over the reference views.

    Raises:
        ValueError: naming the field, for a value out of range or of the wrong type.
    """

    normals: bool = True
    device: torch.device | str = "cpu"
    dtype: torch.dtype = torch.float32
    cache_size: int = 4
    chunk: int = 1 << 19
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("normals", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        try:
            object.__setattr__(self, "device", torch.device(self.device))
        except (RuntimeError, TypeError):
            raise ValueError(f"device must be a torch.device or a device name such as 'cpu' "
                             f"or 'cuda:0', got {self.device!r}") from None
        if not (isinstance(self.dtype, torch.dtype) and self.dtype.is_floating_point):
            raise ValueError(f"dtype must be a floating-point torch.dtype, got {self.dtype!r}")
        for name in ("cache_size", "chunk"):
            check_int(getattr(self, name), name)


def fuse_depth_maps(
    scene_dir: str | os.PathLike,
    out_ply: str | os.PathLike,
    params: FusionParams | None = None,
    settings: FuseSettings = FuseSettings(),
    *,
    view_ids: Sequence[int] | None = None,
) -> FusionResult:
    """Fuse a scene's depth maps into one PLY (see the module docstring).

    Args:
        scene_dir: the inference output of one scene (``OUT/{scene}``).
        out_ply: target PLY (written atomically; temporary files a killed fusion left in its
            folder are removed first).
        params: thresholds (default: the ``dtu`` preset).
        settings: normals, device, dtype, memory bounds and progress (:class:`FuseSettings`).
        view_ids: reference views to fuse (default all; sources are always all views).

    Returns:
        A :class:`FusionResult`.

    Raises:
        TypeError: ``params`` is not a :class:`FusionParams` or ``settings`` not a
            :class:`FuseSettings`.
        FileNotFoundError / ValueError: missing or inconsistent inputs in ``scene_dir``, or a
            ``view_ids`` entry that is not a view of the scene.
    """
    from tqdm.auto import tqdm

    params = PRESETS["dtu"] if params is None else params
    if not isinstance(params, FusionParams):
        raise TypeError(f"params must be a FusionParams or None, got {type(params).__name__}")
    if not isinstance(settings, FuseSettings):
        raise TypeError(f"settings must be a FuseSettings, got {type(settings).__name__}")
    normals, device, dtype = settings.normals, settings.device, settings.dtype
    progress, chunk = settings.progress, settings.chunk
    remove_stale_temps(Path(out_ply).parent)  # temporaries of a killed fusion
    maps = DepthMapSet(scene_dir, settings.cache_size)
    refs = maps.view_ids if view_ids is None else [int(v) for v in view_ids]
    for v in refs:
        if v not in maps.pairs:
            raise ValueError(f"view {v} is not a view of {scene_dir}")
    result = FusionResult(Path(out_ply), params=params)
    comment = (f"cvptools fuse conf>{params.conf} reproj<{params.reproj_px}px "
               f"rel<{params.rel_depth} views>={params.min_views}")
    with PlyWriter(out_ply, normals=normals, colors=True, comment=comment) as writer:
        for ref in tqdm(refs, desc=f"fuse {maps.name}", unit="view", disable=not progress):
            depth, cam = maps.depth_and_camera(ref)
            depth = depth.to(device, dtype)
            cam = cam.to(device=device, dtype=dtype)
            conf = maps.confidence(ref).to(device, dtype)
            if conf.shape != depth.shape:
                raise ValueError(f"{scene_dir}: view {ref}: confidence is "
                                 f"{tuple(conf.shape)} but depth is {tuple(depth.shape)}")
            cand = torch.isfinite(depth) & (depth > 0) & torch.isfinite(conf) & (
                conf > params.conf)
            v, u = torch.nonzero(cand, as_tuple=True)
            pix = torch.stack([u, v], 1).to(dtype)
            d = depth[v, u]
            count = torch.zeros_like(d, dtype=torch.int64)
            dsum = torch.zeros_like(d)
            if params.min_views > 0 and len(d):
                for s in maps.source_ids(ref, params.num_src):
                    sd, scam = maps.depth_and_camera(s)
                    scam, sd = scam.to(device=device, dtype=dtype), sd.to(device, dtype)
                    for c in range(0, len(d), chunk):  # bounded temporaries
                        sl = slice(c, c + chunk)
                        ok, d2 = consistency_check(cam, pix[sl], d[sl], scam, sd,
                                                   params.reproj_px, params.rel_depth)
                        count[sl] += ok
                        dsum[sl] += torch.where(ok, d2, torch.zeros_like(d2))
            keep = count >= params.min_views
            fused = (d + dsum) / (1 + count).to(dtype)
            pk, fk = pix[keep], fused[keep]
            xyz = backproject_pixels(cam, pk, fk)
            img = maps.image(ref, tuple(depth.shape)).to(device)
            vk, uk = v[keep], u[keep]
            rgb = img[:, vk, uk].T
            nrm = None
            if normals:
                fused_map = torch.zeros_like(depth)
                fused_map[vk, uk] = fk
                nrm = point_normals(cam, fused_map)[vk, uk]
            writer.write(xyz.cpu().numpy(), rgb.cpu().numpy(),
                         None if nrm is None else nrm.cpu().numpy())
            result.per_view[ref] = {"candidates": int(len(d)), "points": int(keep.sum())}
        result.num_points = writer.count
    return result


def fused_points_per_view(result: FusionResult) -> dict[int, slice]:
    """Slices of the PLY's vertex array belonging to each reference view."""
    out, start = {}, 0
    for vid, st in result.per_view.items():
        out[vid] = slice(start, start + st["points"])
        start += st["points"]
    return out

