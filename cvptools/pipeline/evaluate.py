"""Depth-map and point-cloud metrics (the DTU protocol, docs/design.md section 6).

Depth maps: mean absolute error and the share of pixels within 1, 2 and 4 scene units (mm for
DTU and the synthetic scenes) on the pixels where the ground truth is valid (finite, > 0). The
ground truth is brought to the estimate's pixel grid exactly as the images were for inference
(``infer.json``: the same resize, with nearest-neighbour sampling, then the same crop).

Point clouds, per scan:

1. the reconstruction is reduced to a minimum spacing (0.2 mm): points are visited in a random
   order (seeded) and a point is dropped when an already kept point lies within the spacing
   (a KD-tree query per kept point), so no two kept points are closer than the spacing;
2. accuracy = mean distance from the reduced points *inside the observation mask* to the
   nearest GT point; completeness = mean distance from the GT points *above the ground plane*
   to the nearest reduced point; in both, distances ``>= max_dist`` (20 mm) are dropped as
   outliers; overall = the mean of the two;
3. precision = share of the in-mask reduced points within ``threshold`` of the GT, recall =
   share of the above-plane GT points within ``threshold`` of the reconstruction (outliers
   count as misses), f-score = their harmonic mean.

DTU's observation mask ``ObsMask{scan}_10.mat`` holds ``ObsMask`` (a boolean voxel grid),
``BB`` (2x3: min and max corner, mm) and ``Res`` (voxel size, mm); a point ``p`` is inside when
the voxel ``floor((p - BB_min) / Res + 0.5)`` (rounding half up, MATLAB's ``round`` on these
non-negative indices) lies in the grid and is set. ``Plane{scan}.mat`` holds ``P`` (4-vector):
``P . [p; 1] > 0`` is above the plane. For synthetic scenes the GT is the generator's
``points.ply``, the observation mask is the scene's evaluation box (``scene.json``
``bounds``; the GT points are sampled inside it) and no ground plane is applied (the ground is
part of the scene). The same mm thresholds as DTU apply (the synthetic scenes are built to DTU
scale: mm units, depths 450-950 mm); ``threshold`` defaults to 0.5 mm, DTU's usual f-score
threshold. At 160x128 a pixel covers ~2 mm of surface, so there f-scores at 0.5 mm are small
by construction: pass a larger ``threshold`` (e.g. 2 mm) to compare low-resolution runs.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cvptools._atomic import atomic_write_text
from cvptools._int_checks import check_int
from cvptools.data.io import read_pfm
from cvptools.data.ply import read_ply, write_ply
from cvptools.data.scene import MVSScene

__all__ = [
    "DEPTH_THRESHOLDS",
    "DTU_PATTERNS",
    "BoxMask",
    "CloudMetricSettings",
    "CloudMetrics",
    "ObservationMask",
    "above_plane",
    "depth_edge_mask",
    "depth_metrics",
    "evaluate_depth_dir",
    "evaluate_dtu",
    "evaluate_point_cloud",
    "format_table",
    "load_plane",
    "mean_summary",
    "point_cloud_metrics",
    "reduce_min_spacing",
    "write_error_ply",
    "write_json",
]

#: The stages :func:`point_cloud_metrics` reports to its ``progress``, in order.
_METRIC_STAGES = ("reduce", "accuracy", "completeness")

#: Thresholds (scene units) of the depth-map "share within" metrics.
DEPTH_THRESHOLDS = (1.0, 2.0, 4.0)

#: File names (``str.format`` with ``scan``) :func:`evaluate_dtu` tries by default, in order:
#: what ``cvptools reconstruct`` writes (``OUT/scan{n}.ply``), then the DTU / MVSNet name.
DTU_PATTERNS = ("scan{scan}.ply", "mvsnet{scan:03d}_l3.ply")


# ------------------------------------------------------------------------------ depth maps
def depth_metrics(est, gt, thresholds: Sequence[float] = DEPTH_THRESHOLDS, mask=None) -> dict:
    """Depth errors on the pixels where the ground truth is valid.

    Args:
        est: ``(H, W)`` estimated depth (numpy or torch; 0 / non-finite = no estimate).
        gt: ``(H, W)`` ground truth (0 / non-finite = invalid).
        thresholds: absolute-error thresholds (scene units).
        mask: optional ``(H, W)`` bool restricting the evaluated pixels further.

    Returns:
        ``{"mae": mean |est - gt| over GT-valid pixels that have an estimate,
        "within_{t}": share of GT-valid pixels with an estimate within t (a missing estimate
        counts as a miss), "coverage": share of GT-valid pixels with an estimate,
        "valid_pixels": count, "abs_error_sum": sum used for pooling}``.

    Raises:
        ValueError: when the shapes differ.
    """
    est = est.detach().cpu().numpy() if isinstance(est, torch.Tensor) else np.asarray(est)
    gt = gt.detach().cpu().numpy() if isinstance(gt, torch.Tensor) else np.asarray(gt)
    if est.shape != gt.shape or est.ndim != 2:
        raise ValueError(f"estimate {est.shape} and ground truth {gt.shape} must be equal (H, W)")
    valid = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    have = valid & np.isfinite(est) & (est > 0)
    err = np.abs(est[have].astype(np.float64) - gt[have])
    n = int(valid.sum())
    out = {
        "mae": float(err.mean()) if err.size else float("nan"),
        "coverage": float(have.sum() / n) if n else float("nan"),
        "valid_pixels": n,
        "abs_error_sum": float(err.sum()),
        "estimated_pixels": int(have.sum()),
    }
    for t in thresholds:
        out[f"within_{t:g}"] = float((err < t).sum() / n) if n else float("nan")
    return out


def depth_edge_mask(gt, band: int = 4, jump: float = 10.0) -> np.ndarray:
    """GT-valid pixels within ``band`` px of a depth discontinuity.

    A pixel is on an edge when the valid GT depths of its ``(2 band + 1)^2`` window span more
    than ``jump`` (scene units), or the window reaches an invalid pixel (a silhouette against
    the void). Splitting :func:`depth_metrics` with this mask separates the errors of
    coarse-to-fine methods at object boundaries (where the coarse level blends foreground and
    background beyond the residual search range) from those on surfaces.

    Args:
        gt: ``(H, W)`` ground-truth depth (numpy or torch; 0 / non-finite = invalid).
        band: half-width of the window (px), >= 0.
        jump: depth range within a window that counts as a discontinuity (scene units), > 0.

    Returns:
        ``(H, W)`` bool numpy array (False at invalid pixels).

    Example:
        >>> edges = depth_edge_mask(gt, band=4, jump=10.0)
        >>> on, off = depth_metrics(est, gt, mask=edges), depth_metrics(est, gt, mask=~edges)
    """
    g = torch.as_tensor(gt.detach().cpu().numpy() if isinstance(gt, torch.Tensor)
                        else np.asarray(gt), dtype=torch.float64)
    if g.dim() != 2:
        raise ValueError(f"gt must be (H, W), got shape {tuple(g.shape)}")
    if not (isinstance(band, int) and band >= 0):
        raise ValueError(f"band must be an int >= 0, got {band!r}")
    if not (math.isfinite(jump) and jump > 0):
        raise ValueError(f"jump must be finite and > 0, got {jump!r}")
    valid = torch.isfinite(g) & (g > 0)
    k = 2 * band + 1
    inf = torch.tensor(torch.inf, dtype=g.dtype)

    def window_max(x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(x[None, None], k, stride=1, padding=band)[0, 0]

    hi = window_max(torch.where(valid, g, -inf))
    lo = -window_max(torch.where(valid, -g, -inf))
    # max_pool2d pads with -inf: the image border is not an invalid neighbour.
    hole = window_max((~valid).to(g.dtype)) > 0
    return (valid & (((hi - lo) > jump) | hole)).numpy()


def _gt_to_estimate_grid(gt: np.ndarray, est_shape: tuple[int, int], image_size, plan,
                         where: str) -> np.ndarray:
    """Bring a GT depth map to the inference grid (nearest resize to the resized size, crop)."""
    gh, gw = gt.shape
    if plan is not None:
        ih, iw = plan["source_size"]
        rh, rw = plan["resized"]
        top, left, ch, cw = plan["crop"]
    else:
        ih, iw = image_size
        rh, rw = est_shape
        top, left, ch, cw = 0, 0, rh, rw
    if abs(gh / ih - gw / iw) > 0.02 * max(gh / ih, gw / iw):
        raise ValueError(f"{where}: GT depth is {gw}x{gh} but the image is {iw}x{ih}: "
                         "different aspect ratios, the depth map does not match the image")
    t = torch.from_numpy(np.ascontiguousarray(gt, dtype=np.float32))
    if (gh, gw) != (rh, rw):
        t = F.interpolate(t[None, None], size=(rh, rw), mode="nearest-exact")[0, 0]
    t = t[top:top + ch, left:left + cw]
    if tuple(t.shape) != tuple(est_shape):
        raise ValueError(f"{where}: GT depth maps to {t.shape[1]}x{t.shape[0]} but the estimate "
                         f"is {est_shape[1]}x{est_shape[0]}: sizes are inconsistent (was the "
                         "scene changed after inference?)")
    return t.numpy()


def evaluate_depth_dir(
    infer_dir: str | os.PathLike,
    scene_root: str | os.PathLike | None = None,
    thresholds: Sequence[float] = DEPTH_THRESHOLDS,
) -> dict:
    """Depth metrics of every view of one scene's inference output that has ground truth.

    Args:
        infer_dir: ``OUT/{scene}`` written by :func:`~cvptools.pipeline.infer.infer_scene`.
        scene_root: the original scene (with ``depths/``); default: the one recorded in
            ``infer.json``.
        thresholds: see :func:`depth_metrics`.

    Returns:
        ``{"views": {id: metrics}, "mean": pixel-pooled metrics over all views}``.

    Raises:
        FileNotFoundError: no estimates, or no scene with ground truth.
        ValueError: sizes that do not correspond.
    """
    from cvptools.pipeline.infer import read_infer_settings

    infer_dir = Path(infer_dir)
    settings = read_infer_settings(infer_dir)
    source = settings.get("source") if settings else None
    if scene_root is None:
        if not source:
            raise ValueError(f"{infer_dir}: no infer.json naming the source scene; pass the "
                             "scene with ground truth explicitly")
        scene_root = source
    elif source and Path(scene_root).resolve() != Path(source).resolve():
        raise ValueError(f"{infer_dir} was inferred from {source}, not from {scene_root}")
    scene = MVSScene(scene_root)
    plan = settings.get("plan") if settings else None
    est_dir = infer_dir / "depth_est"
    if not est_dir.is_dir():
        raise FileNotFoundError(f"{est_dir}: no depth estimates (run cvptools infer first)")
    views: dict[int, dict] = {}
    for vid in scene.view_ids:
        est_path = est_dir / f"{vid:08d}.pfm"
        gt = scene.load_depth(vid)
        if gt is None or not est_path.is_file():
            continue
        est = read_pfm(est_path)
        gt_grid = _gt_to_estimate_grid(gt.numpy(), est.shape, scene.image_size(vid), plan,
                                       f"{scene.root} view {vid}")
        mask = scene.load_mask(vid)
        if mask is not None:
            mask = _gt_to_estimate_grid(mask.numpy().astype(np.float32), est.shape,
                                        scene.image_size(vid), plan,
                                        f"{scene.root} view {vid} mask") > 0.5
        views[vid] = depth_metrics(est, gt_grid, thresholds, mask)
    if not views:
        raise FileNotFoundError(f"{scene.root}: no view has both ground truth (depths/) and an "
                                f"estimate in {est_dir}")
    return {"views": views, "mean": _pool_depth(views.values(), thresholds)}


def _pool_depth(items, thresholds) -> dict:
    items = list(items)
    n = sum(m["valid_pixels"] for m in items)
    have = sum(m["estimated_pixels"] for m in items)
    out = {
        "mae": sum(m["abs_error_sum"] for m in items) / have if have else float("nan"),
        "coverage": have / n if n else float("nan"),
        "valid_pixels": n,
        "views": len(items),
    }
    for t in thresholds:
        k = f"within_{t:g}"
        out[k] = sum(m[k] * m["valid_pixels"] for m in items) / n if n else float("nan")
    return out


# ------------------------------------------------------------------------------ point clouds
def reduce_min_spacing(points, spacing: float = 0.2, seed: int = 0,
                       chunk: int = 65536) -> np.ndarray:
    """Greedy reduction to a minimum spacing, visiting points in a seeded random order.

    A visited point is kept unless an already kept point lies within ``spacing`` (distance
    ``<= spacing``); so every pair of kept points is more than ``spacing`` apart and every
    dropped point has a kept point within ``spacing``.

    Args:
        points: ``(N, 3)``.
        spacing: minimum spacing (scene unit, DTU: 0.2 mm).
        seed: seed of the visiting order (``numpy.random.default_rng``).
        chunk: KD-tree queries issued at once (bounds memory).

    Returns:
        Sorted indices ``(M,)`` of the kept points.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    n = len(pts)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.random.default_rng(seed).permutation(n)
    tree = cKDTree(pts)
    removed = np.zeros(n, dtype=bool)
    keep: list[int] = []
    for start in range(0, n, chunk):
        idx = order[start:start + chunk]
        idx = idx[~removed[idx]]
        if not len(idx):
            continue
        neighbours = tree.query_ball_point(pts[idx], r=spacing)
        for i, nb in zip(idx.tolist(), neighbours):
            if removed[i]:
                continue
            keep.append(i)
            removed[nb] = True
    return np.sort(np.asarray(keep, dtype=np.int64))


@dataclass
class ObservationMask:
    """DTU's observation mask: a boolean voxel grid over a bounding box.

    Attributes:
        mask: ``(X, Y, Z)`` bool voxels.
        bb_min: ``(3,)`` the grid's origin (mm), the centre of voxel ``(0, 0, 0)``.
        res: voxel size (mm).
    """

    mask: np.ndarray
    bb_min: np.ndarray
    res: float

    @classmethod
    def from_mat(cls, path: str | os.PathLike) -> ObservationMask:
        """Read ``ObsMask{scan}_10.mat`` (fields ``ObsMask``, ``BB``, ``Res``)."""
        d = _loadmat(path)
        missing = [k for k in ("ObsMask", "BB", "Res") if k not in d]
        if missing:
            raise ValueError(f"{path}: not an observation mask (missing {', '.join(missing)})")
        mask = np.asarray(d["ObsMask"]).astype(bool)
        bb = np.asarray(d["BB"], dtype=np.float64)
        if mask.ndim != 3 or bb.shape != (2, 3):
            raise ValueError(f"{path}: ObsMask must be 3D and BB 2x3, got {mask.shape}, "
                             f"{bb.shape}")
        res = float(np.asarray(d["Res"]).reshape(-1)[0])
        if not res > 0:
            raise ValueError(f"{path}: Res must be > 0, got {res}")
        return cls(mask, bb[0], res)

    def contains(self, points) -> np.ndarray:
        """``(N,)`` bool: the point's voxel lies in the grid and is set."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        idx = np.floor((pts - self.bb_min) / self.res + 0.5)
        shape = np.asarray(self.mask.shape)
        inside = np.all((idx >= 0) & (idx < shape), axis=1) & np.isfinite(idx).all(1)
        out = np.zeros(len(pts), dtype=bool)
        ii = idx[inside].astype(np.int64)
        out[inside] = self.mask[ii[:, 0], ii[:, 1], ii[:, 2]]
        return out


@dataclass
class BoxMask:
    """An axis-aligned evaluation box (the synthetic scenes' ``bounds``), corners included."""

    bounds: np.ndarray  # (2, 3) min and max corner

    def contains(self, points) -> np.ndarray:
        """``(N,)`` bool: inside the box."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(self.bounds, dtype=np.float64)
        return np.all((pts >= b[0]) & (pts <= b[1]), axis=1)


def _loadmat(path) -> dict:
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return loadmat(path)
    except Exception as exc:  # scipy raises several types for non-.mat files
        raise ValueError(f"{path}: not a readable .mat file ({type(exc).__name__})") from None


def load_plane(path: str | os.PathLike) -> np.ndarray:
    """The ground plane ``P`` ``(4,)`` of DTU's ``Plane{scan}.mat``."""
    d = _loadmat(path)
    if "P" not in d:
        raise ValueError(f"{path}: not a plane file (no field 'P')")
    P = np.asarray(d["P"], dtype=np.float64).reshape(-1)
    if P.shape != (4,):
        raise ValueError(f"{path}: P must have 4 entries, got {P.shape}")
    return P


def above_plane(points, plane) -> np.ndarray:
    """``(N,)`` bool: ``P . [p; 1] > 0``."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = np.asarray(plane, dtype=np.float64).reshape(4)
    return pts @ P[:3] + P[3] > 0


@dataclass(frozen=True)
class CloudMetricSettings:
    """Settings of the point-cloud metrics (module docstring), shared by
    :func:`evaluate_point_cloud` and :func:`evaluate_dtu`.

    Attributes:
        threshold: f-score threshold ``tau`` (scene unit, mm; > 0).
        spacing: minimum spacing of the reduced reconstruction (scene unit; > 0), or None
            for no reduction.
        max_dist: distances ``>= max_dist`` are outliers, dropped from the means (> 0).
        seed: seed of the reduction's visiting order (an int >= 0).

    Raises:
        ValueError: naming the field, for a value out of range or of the wrong type.
    """

    threshold: float = 0.5
    spacing: float | None = 0.2
    max_dist: float = 20.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("threshold", "max_dist", "spacing"):
            v = getattr(self, name)
            if name == "spacing" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0 and finite, got {v}")
            object.__setattr__(self, name, float(v))
        object.__setattr__(self, "seed", check_int(self.seed, "seed", 0))


@dataclass
class CloudMetrics:
    """Point-cloud metrics of one scan (distances in the scene unit; shares in ``[0, 1]``).

    Attributes:
        accuracy, completeness, overall, precision, recall, fscore: see the module docstring
            (NaN when undefined, e.g. an empty reconstruction).
        threshold: the f-score threshold.
        num_recon, num_reduced, num_in_mask, num_gt, num_above_plane: point counts.
        num_acc_used, num_comp_used: distances below ``max_dist`` that entered the means.
        reduced: ``(M, 3)`` the reduced reconstruction.
        acc_dist: ``(M,)`` their distances to the GT (inf beyond ``max_dist``).
        in_mask: ``(M,)`` bool.
        comp_dist: ``(G,)`` GT distances to the reduced reconstruction (inf beyond).
        above: ``(G,)`` bool.
    """

    accuracy: float
    completeness: float
    overall: float
    precision: float
    recall: float
    fscore: float
    threshold: float
    num_recon: int
    num_reduced: int
    num_in_mask: int
    num_gt: int
    num_above_plane: int
    num_acc_used: int
    num_comp_used: int
    reduced: np.ndarray = field(repr=False, default=None)
    acc_dist: np.ndarray = field(repr=False, default=None)
    in_mask: np.ndarray = field(repr=False, default=None)
    comp_dist: np.ndarray = field(repr=False, default=None)
    above: np.ndarray = field(repr=False, default=None)

    def summary(self) -> dict:
        """The scalar fields as a dict."""
        keys = ("accuracy", "completeness", "overall", "precision", "recall", "fscore",
                "threshold", "num_recon", "num_reduced", "num_in_mask", "num_gt",
                "num_above_plane", "num_acc_used", "num_comp_used")
        return {k: getattr(self, k) for k in keys}


def _mean(x: np.ndarray) -> float:
    return float(x.mean()) if x.size else float("nan")


def point_cloud_metrics(
    recon,
    gt,
    mask: ObservationMask | BoxMask | None = None,
    plane=None,
    threshold: float = 0.5,
    spacing: float | None = 0.2,
    max_dist: float = 20.0,
    seed: int = 0,
    *,
    progress: Callable[[str], None] | None = None,
) -> CloudMetrics:
    """Accuracy, completeness, overall and f-score of a reconstruction (module docstring).

    Args:
        recon: ``(N, 3)`` reconstructed points.
        gt: ``(G, 3)`` ground-truth points.
        mask: observation mask (accuracy uses the reduced points inside it); None = all.
        plane: ground plane ``(4,)`` (completeness uses the GT points above it); None = all.
        threshold: f-score threshold ``tau`` (scene unit).
        spacing: minimum spacing of the reduction (None = no reduction).
        max_dist: distances ``>= max_dist`` are outliers, dropped from the means.
        seed: seed of the reduction's visiting order.
        progress: called with the name of each stage as it starts (``"reduce"``,
            ``"accuracy"``, ``"completeness"``), e.g. to update a progress bar.

    Returns:
        A :class:`CloudMetrics`.
    """
    from scipy.spatial import cKDTree

    recon = np.asarray(recon, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    recon = recon[np.isfinite(recon).all(1)]
    if not threshold > 0 or not max_dist > 0:
        raise ValueError(f"threshold and max_dist must be > 0, got {threshold}, {max_dist}")
    step = progress if progress is not None else (lambda stage: None)
    step("reduce")
    reduced = recon[reduce_min_spacing(recon, spacing, seed)] if spacing else recon
    in_mask = mask.contains(reduced) if mask is not None else np.ones(len(reduced), bool)
    above = above_plane(gt, plane) if plane is not None else np.ones(len(gt), bool)
    if len(gt) and len(reduced):
        step("accuracy")
        acc_dist, _ = cKDTree(gt).query(reduced, k=1, distance_upper_bound=max_dist)
        step("completeness")
        comp_dist, _ = cKDTree(reduced).query(gt, k=1, distance_upper_bound=max_dist)
    else:
        acc_dist, comp_dist = np.full(len(reduced), np.inf), np.full(len(gt), np.inf)
    acc_vals, comp_vals = acc_dist[in_mask], comp_dist[above]
    acc_used, comp_used = acc_vals[acc_vals < max_dist], comp_vals[comp_vals < max_dist]
    accuracy, completeness = _mean(acc_used), _mean(comp_used)
    precision = float((acc_vals < threshold).mean()) if acc_vals.size else float("nan")
    recall = float((comp_vals < threshold).mean()) if comp_vals.size else float("nan")
    if math.isnan(precision) or math.isnan(recall):
        fscore = float("nan")
    else:
        fscore = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return CloudMetrics(
        accuracy=accuracy, completeness=completeness, overall=(accuracy + completeness) / 2,
        precision=precision, recall=recall, fscore=fscore, threshold=float(threshold),
        num_recon=len(recon), num_reduced=len(reduced), num_in_mask=int(in_mask.sum()),
        num_gt=len(gt), num_above_plane=int(above.sum()), num_acc_used=len(acc_used),
        num_comp_used=len(comp_used), reduced=reduced, acc_dist=acc_dist, in_mask=in_mask,
        comp_dist=comp_dist, above=above,
    )


def write_error_ply(path: str | os.PathLike, points, dist, vmax: float,
                    valid=None, cmap: str = "turbo") -> None:
    """A PLY whose colours show per-point distances (``0 .. vmax`` through ``cmap``).

    Points outside ``valid`` (outside the mask / below the plane) are grey; distances beyond
    ``vmax`` (outliers included) get the colour of ``vmax``.
    """
    import matplotlib

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(dist, dtype=np.float64).reshape(-1)
    t = np.clip(np.where(np.isfinite(d), d, vmax) / max(vmax, 1e-12), 0, 1)
    rgb = matplotlib.colormaps[cmap](t)[:, :3]
    if valid is not None:
        rgb[~np.asarray(valid, dtype=bool)] = 0.6
    write_ply(path, pts, rgb, comment=f"distance colour scale 0..{vmax:g} ({cmap})")


def _read_points(path) -> np.ndarray:
    return read_ply(path)["xyz"]


def _check_settings(settings: object) -> CloudMetricSettings:
    if not isinstance(settings, CloudMetricSettings):
        raise TypeError(f"settings must be a CloudMetricSettings, got {type(settings).__name__}")
    return settings


def evaluate_point_cloud(
    recon_ply: str | os.PathLike,
    gt_ply: str | os.PathLike,
    obs_mask: str | os.PathLike | None = None,
    plane: str | os.PathLike | None = None,
    bounds=None,
    settings: CloudMetricSettings = CloudMetricSettings(),
    *,
    error_ply_prefix: str | os.PathLike | None = None,
    error_vmax: float | None = None,
    progress: bool = False,
) -> CloudMetrics:
    """:func:`point_cloud_metrics` of two PLY files, optionally writing error-coloured PLYs.

    Args:
        recon_ply: the reconstruction.
        gt_ply: the ground truth (DTU ``stl{scan:03d}_total.ply``, synthetic ``points.ply``).
        obs_mask: DTU ``ObsMask{scan}_10.mat``.
        plane: DTU ``Plane{scan}.mat``.
        bounds: ``(2, 3)`` evaluation box used as mask when ``obs_mask`` is None.
        settings: threshold, spacing, outlier distance and seed (:class:`CloudMetricSettings`).
        error_ply_prefix: writes ``{prefix}_accuracy.ply`` (reduced reconstruction coloured by
            its distance to the GT) and ``{prefix}_completeness.ply`` (GT coloured by its
            distance to the reconstruction).
        error_vmax: top of the colour scale (default ``4 * settings.threshold``).
        progress: a tqdm bar over the stages after the files are read (reduction, accuracy,
            completeness, error clouds), named after ``recon_ply``.

    Raises:
        TypeError: ``settings`` is not a :class:`CloudMetricSettings`.
        FileNotFoundError / ValueError: a missing or unreadable input file.
    """
    from tqdm.auto import tqdm

    s = _check_settings(settings)
    if not isinstance(progress, bool):
        raise ValueError(f"progress must be True or False, got {progress!r}")
    # The inputs are read (and checked) first, so an unreadable file is one line, no bar.
    mask = ObservationMask.from_mat(obs_mask) if obs_mask is not None else (
        BoxMask(np.asarray(bounds, dtype=np.float64)) if bounds is not None else None)
    P = load_plane(plane) if plane is not None else None
    gt = _read_points(gt_ply)
    recon = _read_points(recon_ply)
    stages = [*_METRIC_STAGES] + (["error clouds"] if error_ply_prefix else [])
    with tqdm(total=len(stages), desc=f"evaluate {Path(recon_ply).name}", unit="step",
              disable=not progress) as bar:

        def step(stage: str) -> None:
            bar.update(stages.index(stage) - bar.n)
            bar.set_postfix_str(stage)

        m = point_cloud_metrics(recon, gt, mask, P, s.threshold, s.spacing, s.max_dist, s.seed,
                                progress=step)
        if error_ply_prefix is not None:
            step("error clouds")
            vmax = 4 * s.threshold if error_vmax is None else float(error_vmax)
            prefix = str(error_ply_prefix)
            write_error_ply(prefix + "_accuracy.ply", m.reduced, m.acc_dist, vmax, m.in_mask)
            write_error_ply(prefix + "_completeness.ply", gt, m.comp_dist, vmax, m.above)
        bar.update(len(stages) - bar.n)
        bar.set_postfix_str("")
    return m


def evaluate_dtu(
    recon_dir: str | os.PathLike,
    dtu_root: str | os.PathLike,
    scans: Sequence[int],
    settings: CloudMetricSettings = CloudMetricSettings(),
    *,
    pattern: str | Sequence[str] | None = None,
    error_dir: str | os.PathLike | None = None,
    progress: bool = False,
) -> dict:
    """DTU evaluation of several scans.

    Args:
        recon_dir: folder of reconstructions named by ``pattern`` (e.g. the ``OUT`` of
            ``cvptools reconstruct``).
        dtu_root: DTU's evaluation data (``SampleSet/MVS Data``): ``Points/stl/stl{scan:03d}_
            total.ply``, ``ObsMask/ObsMask{scan}_10.mat``, ``ObsMask/Plane{scan}.mat``.
        scans: scan numbers.
        settings: threshold, spacing, outlier distance and seed (:class:`CloudMetricSettings`).
        pattern: file name of scan ``scan`` in ``recon_dir`` (``str.format`` with ``scan``,
            e.g. ``"mvsnet{scan:03d}_l3.ply"``), or several tried in order (per scan, the
            first that exists is used). None: :data:`DTU_PATTERNS`, i.e. ``scan{scan}.ply``
            (``cvptools reconstruct``'s output) and then ``mvsnet{scan:03d}_l3.ply`` (the
            DTU / MVSNet name); pass one pattern to use only that name.
        error_dir: where to write error-coloured PLYs (``scan{n}_accuracy.ply``, ...).
        progress: a tqdm bar per scan (see :func:`evaluate_point_cloud`).

    Returns:
        ``{"scans": {n: summary}, "mean": mean of each metric over the scans}``.

    Raises:
        TypeError: ``settings`` is not a :class:`CloudMetricSettings`.
        FileNotFoundError: naming the first missing file (checked before any evaluation; for
            the reconstruction, every name tried).
        ValueError: an empty or malformed ``pattern``.
    """
    _check_settings(settings)
    patterns = (DTU_PATTERNS if pattern is None else
                (pattern,) if isinstance(pattern, str) else tuple(pattern))
    if not patterns:
        raise ValueError("pattern: give at least one file name pattern")
    recon_dir, root = Path(recon_dir), Path(dtu_root)
    jobs = []
    for n in scans:
        try:
            names = [p.format(scan=int(n)) for p in patterns]
        except (KeyError, IndexError, ValueError) as exc:
            raise ValueError(f"pattern {patterns}: not a str.format pattern with the single "
                             f"field 'scan' ({type(exc).__name__}: {exc})") from None
        recon = next((recon_dir / m for m in names if (recon_dir / m).is_file()), None)
        if recon is None:
            raise FileNotFoundError(
                f"{recon_dir}: no reconstruction of DTU scan {n} (tried {', '.join(names)}; "
                "set the file name with pattern=)")
        files = (recon,
                 root / "Points" / "stl" / f"stl{int(n):03d}_total.ply",
                 root / "ObsMask" / f"ObsMask{int(n)}_10.mat",
                 root / "ObsMask" / f"Plane{int(n)}.mat")
        for f in files:
            if not f.is_file():
                raise FileNotFoundError(f"{f}: missing for DTU scan {n}")
        jobs.append((int(n), files))
    out = {}
    for n, (rec, stl, obs, pl) in jobs:
        prefix = None if error_dir is None else Path(error_dir) / f"scan{n}"
        m = evaluate_point_cloud(rec, stl, obs, pl, None, settings, error_ply_prefix=prefix,
                                 progress=progress)
        out[n] = m.summary()
    return {"scans": out, "mean": mean_summary(out.values())}


def mean_summary(items) -> dict:
    """Mean of each metric over per-scan summaries (NaN-free scans only per metric)."""
    items = list(items)
    keys = ("accuracy", "completeness", "overall", "precision", "recall", "fscore")
    out = {}
    for k in keys:
        vals = [float(m[k]) for m in items if m.get(k) is not None and not math.isnan(m[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    if items and "threshold" in items[0]:
        out["threshold"] = items[0]["threshold"]
    out["scans"] = len(items)
    return out



# ------------------------------------------------------------------------------ output
def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, Path):
        return str(x)
    return x


def write_json(path: str | os.PathLike, data: dict) -> None:
    """Write ``data`` as JSON atomically (NaN/inf become null, paths strings)."""
    atomic_write_text(path, json.dumps(_jsonable(data), indent=2) + "\n")


def format_table(rows: dict, columns: Sequence[tuple[str, str, str]]) -> str:
    """A plain-text table.

    Args:
        rows: ``{row name: {key: value}}``.
        columns: ``(key, header, format)`` triples, e.g. ``("accuracy", "acc [mm]", ".3f")``.
    """
    head = ["", *[c[1] for c in columns]]
    body = []
    for name, vals in rows.items():
        cells = [str(name)]
        for key, _, fmt in columns:
            v = vals.get(key)
            if v is None or (isinstance(v, float) and math.isnan(v)):
                cells.append("-")
            else:
                cells.append(format(v, fmt))
        body.append(cells)
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in
                       enumerate(zip(r, widths))) for r in [head, *body]]
    return "\n".join(lines)
