"""Quality of depth maps without ground truth: multi-view geometric and photometric agreement.

Two measures, each a tensor function for one reference view and a scene-level summary:

- **Geometric consistency**: a reference pixel at its estimated depth agrees with a source
  view when the forward-backward reprojection through the source's depth map lands within
  ``reproj_px`` of it and returns a depth within ``rel_depth`` of its own
  (:func:`cvptools.pipeline.fuse.consistency_check`, the test fusion keeps points by); the
  pixel is *consistent* when at least ``min_views`` of its source views agree
  (:func:`consistent_view_count`, :func:`consistency_mask`). The share of consistent pixels
  among the valid ones (finite depth > 0, confidence above a threshold) is the scene figure.
- **Photometric error**: each source image warped into the reference at the estimated depth
  (:func:`cvptools.geometry.warping.warp_to_reference`, bilinear, pixel centres at integers),
  the mean absolute RGB difference (images in ``[0, 1]``) to the reference, averaged (or,
  robust to occlusions, minimised) over the sources whose warp lands inside their image
  (:func:`photometric_error`). It is differentiable with respect to the depth and the
  images, so it can serve as a self-supervised loss.

Neither needs ground truth; both reward a depth map that the other views confirm. Textureless
regions show their limit: a flat wrong depth that every view estimates alike is consistent,
and a uniform colour warps to a low photometric error at any depth.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from cvptools._int_checks import check_int
from cvptools._validation import check_shape, check_tensor
from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import warp_at_depth_map
from cvptools.pipeline.fuse import DepthMapSet, consistency_check

__all__ = [
    "REDUCTIONS",
    "consistent_view_count",
    "consistency_mask",
    "photometric_error",
    "ViewConsistency",
    "view_consistency",
    "ConsistencyReport",
    "scene_consistency",
]

#: Values of ``reduce`` of :func:`photometric_error`.
REDUCTIONS = ("mean", "min")


def _valid_depth(depth: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(depth) & (depth > 0)


def _check_unbatched_camera(cam: object, name: str, size: tuple[int, int]) -> Camera:
    if not isinstance(cam, Camera) or tuple(cam.batch_shape) != (1,):
        raise ValueError(f"{name} must be a cvptools.geometry.Camera of batch shape (1,)")
    if cam.image_size != tuple(size):
        raise ValueError(f"{name} is {cam.width}x{cam.height} but its depth map is "
                         f"{size[1]}x{size[0]} (W x H)")
    return cam


def consistent_view_count(
    ref: Camera,
    depth: torch.Tensor,
    sources: Sequence[tuple[Camera, torch.Tensor]],
    reproj_px: float = 1.0,
    rel_depth: float = 0.01,
    chunk: int = 1 << 19,
) -> torch.Tensor:
    """Per reference pixel, the number of source views whose depth map agrees with its depth.

    The agreement test is :func:`cvptools.pipeline.fuse.consistency_check` (forward-backward
    reprojection error ``< reproj_px`` reference px and relative depth difference
    ``< rel_depth``).

    Args:
        ref: the reference camera, batch shape ``(1,)``, of the depth map's size.
        depth: ``(H, W)`` reference depth (scene unit; 0 / non-finite = invalid).
        sources: ``(camera, depth)`` per source view: a ``(1,)`` camera and its
            ``(H_s, W_s)`` depth map, the camera of the depth map's size.
        reproj_px: reprojection bound (reference px, exclusive, ``> 0``).
        rel_depth: relative depth bound (exclusive, ``> 0``).
        chunk: pixels checked at once (bounds the temporaries' memory; an int ``>= 1``).

    Returns:
        ``(H, W)`` int64 counts in ``[0, len(sources)]``, 0 at invalid pixels; on
        ``depth``'s device.

    Raises:
        ValueError: wrong shapes, cameras that are not ``(1,)`` or do not match their depth
            map's size, or bounds that are not positive.
    """
    check_tensor(depth, "depth")
    check_shape(depth, "depth", ("H", "W"))
    _check_unbatched_camera(ref, "ref", tuple(depth.shape))
    if not (reproj_px > 0 and rel_depth > 0):
        raise ValueError(f"reproj_px and rel_depth must be > 0, got {reproj_px}, {rel_depth}")
    check_int(chunk, "chunk")
    for k, (cam, d) in enumerate(sources):
        check_tensor(d, f"sources[{k}] depth")
        check_shape(d, f"sources[{k}] depth", ("H", "W"))
        _check_unbatched_camera(cam, f"sources[{k}] camera", tuple(d.shape))
    valid = _valid_depth(depth)
    v, u = torch.nonzero(valid, as_tuple=True)
    pix = torch.stack([u, v], 1).to(ref.dtype)
    d = depth[v, u].to(ref.dtype)
    count = torch.zeros(len(d), dtype=torch.int64, device=depth.device)
    for cam, sd in sources:
        sd = sd.to(cam.dtype)
        for c in range(0, len(d), chunk):
            sl = slice(c, c + chunk)
            ok, _ = consistency_check(ref, pix[sl], d[sl], cam, sd, reproj_px, rel_depth)
            count[sl] += ok
    out = torch.zeros(depth.shape, dtype=torch.int64, device=depth.device)
    out[v, u] = count
    return out


def consistency_mask(
    ref: Camera,
    depth: torch.Tensor,
    sources: Sequence[tuple[Camera, torch.Tensor]],
    min_views: int = 2,
    reproj_px: float = 1.0,
    rel_depth: float = 0.01,
) -> torch.Tensor:
    """``(H, W)`` bool: valid pixels on which at least ``min_views`` source views agree.

    Args:
        ref, depth, sources, reproj_px, rel_depth: see :func:`consistent_view_count`.
        min_views: agreeing source views required (an int ``>= 1``).

    Returns:
        The mask, on ``depth``'s device.
    """
    check_int(min_views, "min_views")
    return consistent_view_count(ref, depth, sources, reproj_px, rel_depth) >= min_views


def photometric_error(
    ref_image: torch.Tensor,
    ref: Camera,
    depth: torch.Tensor,
    src_images: Sequence[torch.Tensor],
    src_cameras: Sequence[Camera],
    reduce: str = "mean",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric error of a depth map: sources warped into the reference at that depth.

    Each source image is sampled at the projections of the reference pixels at ``depth``
    (:func:`~cvptools.geometry.warping.warp_to_reference`: bilinear, ``align_corners=True``,
    a sample is valid when its point is in front of the source and inside its image). The
    error of a (pixel, source) pair is the mean over channels of ``|I_ref - I_warped|``; a
    pixel's error is the mean (``reduce="mean"``) or the minimum (``"min"``, robust to
    occlusions) over its valid sources.

    Args:
        ref_image: ``(B, C, H, W)`` reference images (e.g. RGB in ``[0, 1]``).
        ref: reference cameras, batch shape ``(B,)``, image size ``(H, W)``.
        depth: ``(B, H, W)`` depths (scene unit; 0 / non-finite = invalid).
        src_images: per source view ``(B, C, H_s, W_s)``.
        src_cameras: per source view cameras ``(B,)`` of size ``(H_s, W_s)``.
        reduce: ``"mean"`` or ``"min"`` over the sources.

    Returns:
        ``error`` ``(B, H, W)`` (image units; 0 where not ``valid``) and ``valid``
        ``(B, H, W)`` bool: the depth is valid and at least one source sample is.
        Differentiable with respect to ``depth``, the images and the cameras where valid.

    Raises:
        ValueError: wrong shapes, mismatched batch sizes or devices, a bad ``reduce``, or
            as many source images as cameras not given.
    """
    if reduce not in REDUCTIONS:
        raise ValueError(f"reduce must be one of {REDUCTIONS}, got {reduce!r}")
    check_tensor(ref_image, "ref_image")
    check_shape(ref_image, "ref_image", ("B", "C", ref.height, ref.width))
    check_tensor(depth, "depth")
    check_shape(depth, "depth", (ref_image.shape[0], ref.height, ref.width))
    if len(src_images) != len(src_cameras) or not len(src_images):
        raise ValueError(f"src_images ({len(src_images)}) and src_cameras "
                         f"({len(src_cameras)}) must be as many, at least one")
    ok_depth = _valid_depth(depth)
    errors, valids = [], []
    for k, (img, cam) in enumerate(zip(src_images, src_cameras)):
        check_tensor(img, f"src_images[{k}]")
        check_shape(img, f"src_images[{k}]", (ref_image.shape[0], ref_image.shape[1],
                                              cam.height, cam.width))
        # Invalid estimates are warped at depth 1 and masked out.
        warped, valid = warp_at_depth_map(img, ref, cam, depth.to(cam.dtype), ok_depth)
        diff = (warped.to(ref_image.dtype) - ref_image).abs().mean(1)  # (B, H, W)
        errors.append(diff)
        valids.append(valid & ok_depth)
    err = torch.stack(errors)  # (N, B, H, W)
    val = torch.stack(valids)
    n = val.sum(0)
    if reduce == "mean":
        total = torch.where(val, err, torch.zeros_like(err)).sum(0)
        out = total / n.clamp_min(1).to(err.dtype)
    else:
        big = torch.full_like(err, float("inf"))
        out = torch.where(val, err, big).amin(0)
        out = torch.where(n > 0, out, torch.zeros_like(out))
    return out, n > 0


# ------------------------------------------------------------------------------ scenes
@dataclass
class ViewConsistency:
    """The per-pixel measures of one reference view of an inference output.

    Attributes:
        view: the view id.
        depth: ``(H, W)`` estimated depth.
        confidence: ``(H, W)`` its confidence.
        count: ``(H, W)`` int64 agreeing source views (:func:`consistent_view_count`).
        num_sources: the source views checked.
        error: ``(H, W)`` photometric error (:func:`photometric_error`), or None.
        error_valid: ``(H, W)`` bool where ``error`` is defined, or None.
    """

    view: int
    depth: torch.Tensor
    confidence: torch.Tensor
    count: torch.Tensor
    num_sources: int
    error: torch.Tensor | None = None
    error_valid: torch.Tensor | None = None


def view_consistency(
    maps: DepthMapSet,
    view: int,
    num_src: int = 10,
    reproj_px: float = 1.0,
    rel_depth: float = 0.01,
    photometric: bool = True,
    reduce: str = "mean",
) -> ViewConsistency:
    """Geometric and photometric measures of one view of an inference output.

    Args:
        maps: the scene's depth maps, cameras and images (:class:`~cvptools.pipeline.fuse.
            DepthMapSet`).
        view: the reference view id.
        num_src: its best source views (``pair.txt``) that are checked (an int ``>= 1``).
        reproj_px, rel_depth: agreement bounds (see :func:`consistent_view_count`).
        photometric: also compute the photometric error (images at the depth maps' size).
        reduce: see :func:`photometric_error`.

    Returns:
        A :class:`ViewConsistency` (CPU float64 geometry).
    """
    check_int(num_src, "num_src")
    if view not in maps.pairs:
        raise ValueError(f"view {view} is not a view of {maps.root}")
    depth, cam = maps.depth_and_camera(view)
    cam = cam.to(dtype=torch.float64)
    srcs = maps.source_ids(view, num_src)
    sources = []
    for s in srcs:
        sd, scam = maps.depth_and_camera(s)
        sources.append((scam.to(dtype=torch.float64), sd))
    count = consistent_view_count(cam, depth, sources, reproj_px, rel_depth)
    conf = maps.confidence(view)
    if conf.shape != depth.shape:
        raise ValueError(f"{maps.root}: view {view}: confidence is {tuple(conf.shape)} but "
                         f"depth is {tuple(depth.shape)}")
    out = ViewConsistency(view, depth, conf, count, len(srcs))
    if photometric and srcs:
        size = tuple(depth.shape)
        ref_img = maps.image(view, size)[None].double()
        imgs = [maps.image(s, (c.height, c.width))[None].double()
                for s, (c, _) in zip(srcs, sources)]
        err, ok = photometric_error(ref_img, cam, depth[None].double(), imgs,
                                    [c for c, _ in sources], reduce)
        out.error, out.error_valid = err[0].float(), ok[0]
    return out


@dataclass
class ConsistencyReport:
    """What :func:`scene_consistency` measured, pooled over the views.

    Attributes:
        scene: the scene's name.
        rows: one dict per confidence threshold ``t``: ``conf`` (``t``), ``kept`` (share of
            all pixels with a valid depth and confidence > ``t``), ``consistent`` (share of
            the kept pixels on which ``min_views`` sources agree), ``photometric`` (mean
            photometric error over the kept pixels where it is defined, image units) and the
            pixel counts ``pixels``, ``kept_pixels``, ``consistent_pixels``.
        per_view: ``{view: row}`` at the first threshold.
        settings: the arguments (``num_src``, ``min_views``, ``reproj_px``, ``rel_depth``,
            ``reduce``).
    """

    scene: str
    rows: list[dict] = field(default_factory=list)
    per_view: dict[int, dict] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON form."""
        return {"scene": self.scene, "rows": self.rows,
                "per_view": {str(k): v for k, v in self.per_view.items()},
                "settings": self.settings}


def _row(t: float, pixels: int, kept: int, consistent: int, err_sum: float,
         err_n: int) -> dict:
    return {"conf": float(t), "pixels": pixels, "kept_pixels": kept,
            "consistent_pixels": consistent, "kept": kept / pixels if pixels else float("nan"),
            "consistent": consistent / kept if kept else float("nan"),
            "photometric": err_sum / err_n if err_n else float("nan")}


def scene_consistency(
    scene_dir: str | os.PathLike | DepthMapSet,
    conf_thresholds: Sequence[float] = (0.0,),
    num_src: int = 10,
    min_views: int = 2,
    reproj_px: float = 1.0,
    rel_depth: float = 0.01,
    photometric: bool = True,
    reduce: str = "mean",
    view_ids: Sequence[int] | None = None,
    progress: bool = False,
) -> ConsistencyReport:
    """Geometric consistency and photometric error of a scene's inference output.

    Args:
        scene_dir: an inference output folder (``depth_est/``, ``confidence/``, ``images/``,
            ``cams/``, ``pair.txt``; :class:`~cvptools.pipeline.fuse.DepthMapSet`) or the
            set itself.
        conf_thresholds: confidence thresholds ``t`` (exclusive; ``0`` keeps every valid
            depth), one row each.
        num_src: best source views checked per reference.
        min_views: agreeing sources that make a pixel consistent (``1 <= min_views``).
        reproj_px, rel_depth: agreement bounds (see :func:`consistent_view_count`).
        photometric: also average the photometric error.
        reduce: see :func:`photometric_error`.
        view_ids: reference views (default all).
        progress: a tqdm bar over the views.

    Returns:
        A :class:`ConsistencyReport`.

    Raises:
        FileNotFoundError / ValueError: missing or inconsistent inputs, bad arguments.
    """
    from tqdm.auto import tqdm

    maps = scene_dir if isinstance(scene_dir, DepthMapSet) else DepthMapSet(scene_dir)
    ts = [float(t) for t in conf_thresholds]
    if not ts or not all(0 <= t <= 1 for t in ts):
        raise ValueError(f"conf_thresholds must be values in [0, 1], got {conf_thresholds!r}")
    check_int(min_views, "min_views")
    views = maps.view_ids if view_ids is None else [int(v) for v in view_ids]
    totals = [[0, 0, 0, 0.0, 0] for _ in ts]
    report = ConsistencyReport(maps.name, settings={
        "num_src": num_src, "min_views": min_views, "reproj_px": reproj_px,
        "rel_depth": rel_depth, "reduce": reduce})
    for vid in tqdm(views, desc=f"consistency {maps.name}", unit="view",
                    disable=not progress, leave=False):
        vc = view_consistency(maps, vid, num_src, reproj_px, rel_depth, photometric, reduce)
        valid = _valid_depth(vc.depth)
        good = vc.count >= min_views
        for k, t in enumerate(ts):
            kept = valid & torch.isfinite(vc.confidence) & (vc.confidence > t)
            row = [vc.depth.numel(), int(kept.sum()), int((kept & good).sum()), 0.0, 0]
            if vc.error is not None:
                m = kept & vc.error_valid
                row[3], row[4] = float(vc.error[m].double().sum()), int(m.sum())
            if k == 0:
                report.per_view[vid] = _row(t, *row)
            for j in range(5):
                totals[k][j] += row[j]
    report.rows = [_row(t, *tot) for t, tot in zip(ts, totals)]
    return report
