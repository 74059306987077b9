"""What inference of a scene will do and cost, before running it (``cvptools plan``).

:func:`plan_scene` reads a scene's cameras and depth ranges (``cams/``, ``pair.txt``) and
applies the inference's own input plan (:func:`~cvptools.pipeline.infer.plan_input`: resize,
crop, pyramid levels). Per pyramid level it gives the image size, the hypotheses the network
sweeps there (the coarse planes at the coarsest level, the residual hypotheses elsewhere),
the planes the 0.5 px principle asks for over the whole depth range
(:func:`~cvptools.geometry.num_depth_planes`) and the depth step that moves a projection by
0.5 px at the middle of the range (:func:`~cvptools.geometry.depth_interval_for_pixel_shift`),
as medians over the reference views. The scene's focal length, baseline (distance from a
reference camera to its best source camera) and depth range are reported as well, in the
scene's unit: metres work as well as DTU's millimetres, the plan is the same.

Cost estimates, per depth map:

- **work**: the network's convolution FLOPs, counted by :mod:`torch.utils.flop_counter` on
  the network's own modules (the feature network on every level of every view, the 3D
  regulariser on every level's hypotheses), see :func:`network_flops`;
- **time** = work / :data:`MEASURED_GFLOPS`, the rate ``cvptools infer`` reached with the
  bundled weights on the machine the package's benchmarks run on (pass another rate for
  another machine);
- **memory**: the peak resident memory of a CPU run, :data:`MEMORY_BASE_GIB` +
  :data:`MEMORY_GIB_PER_MPX` per input megapixel, a straight line through the two measured
  peaks it is fitted to (almost flat in the number of views: memory does not grow with it).
"""

from __future__ import annotations

import math
import os
import statistics
from dataclasses import dataclass

import torch

from cvptools._int_checks import check_int
from cvptools.data.scene import MVSScene
from cvptools.geometry import Camera, depth_interval_for_pixel_shift, num_depth_planes
from cvptools.models import CVPConfig, CVPMVSNet
from cvptools.pipeline.infer import InputPlan, plan_input

__all__ = [
    "MEASURED_GFLOPS",
    "MEMORY_BASE_GIB",
    "MEMORY_GIB_PER_MPX",
    "LevelPlan",
    "ScenePlan",
    "estimate_memory_gib",
    "network_flops",
    "plan_scene",
]

#: Convolution GFLOP per second of the bundled weights as shipped (fp32, per-level BatchNorm
#: statistics, ``upsampling="select"``, 96 coarse planes, 5 views, 640x480: 983 GFLOP in
#: 10.17 s per depth map, ``benchmarks/forward.py``, ``benchmarks/results_forward.json``) on 2
#: shared vCPUs of an AMD EPYC with AVX2 only, torch 2.13; the host's speed varies by about
#: 30%, and machines with AVX-512 or native bfloat16 run faster (``--gflops``).
MEASURED_GFLOPS = 97.0

#: Peak resident memory of a CPU inference with the bundled weights as shipped (fp32, fast
#: engine, 5 views, glibc's default allocator) as a line in the input's megapixels, through
#: the two peaks of ``benchmarks/results_forward.json``: 0.73 GiB at 640x480 and 1.85 GiB at
#: 1600x1184.
MEMORY_BASE_GIB = 0.512
#: See :data:`MEMORY_BASE_GIB`.
MEMORY_GIB_PER_MPX = 0.709


def _flops(module: torch.nn.Module, x: torch.Tensor) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        module.eval()(x)
    return int(counter.get_total_flops())


def network_flops(
    height: int,
    width: int,
    num_views: int,
    levels: int,
    config: CVPConfig | None = None,
) -> dict[str, int]:
    """Convolution FLOPs (2 per multiply-add) of one depth map.

    The per-pixel cost of the feature network and the per-voxel cost of the regulariser are
    counted by :class:`torch.utils.flop_counter.FlopCounterMode` on the modules a
    :class:`~cvptools.models.CVPMVSNet` of ``config`` builds, run once on a tiny input; the
    totals scale them to every level (level ``l`` is ``(H >> l, W >> l)``) of every view, and
    to ``coarse_planes`` hypotheses at the coarsest level and ``residual_hypotheses`` at the
    others.

    Args:
        height, width: input size (px), divisible by ``2 ** (levels - 1)``.
        num_views: views per depth map, reference included.
        levels: pyramid levels including the input.
        config: the network's configuration (default :class:`~cvptools.models.CVPConfig`).

    Returns:
        ``{"features": ..., "regularizer": ..., "total": ...}`` in FLOPs.

    Raises:
        ValueError: non-positive sizes, view or level counts.
    """
    for name, v in (("height", height), ("width", width), ("num_views", num_views),
                    ("levels", levels)):
        check_int(v, name)
    cfg = config if config is not None else CVPConfig()
    net = CVPMVSNet(cfg)
    channels = getattr(net.feature_net, "out_channels", cfg.feature_channels[-1])
    n = 8  # pixels per side of the probe; even for the regulariser's stride-2 stage
    per_pixel = _flops(net.feature_net, torch.zeros(1, 3, n, n)) / (n * n)
    per_voxel = _flops(net.regularizer, torch.zeros(1, channels, 2, n, n)) / (2 * n * n)
    feat = reg = 0.0
    for level in range(levels):
        pixels = (height >> level) * (width >> level)
        feat += num_views * pixels * per_pixel
        hyp = cfg.coarse_planes if level == levels - 1 else cfg.residual_hypotheses
        reg += hyp * pixels * per_voxel
    return {"features": round(feat), "regularizer": round(reg), "total": round(feat + reg)}


def estimate_memory_gib(height: int, width: int) -> float:
    """Peak resident memory (GiB) of a CPU inference at ``height x width`` px (module
    docstring: :data:`MEMORY_BASE_GIB`, :data:`MEMORY_GIB_PER_MPX`)."""
    return MEMORY_BASE_GIB + MEMORY_GIB_PER_MPX * height * width / 1e6


@dataclass(frozen=True)
class LevelPlan:
    """One pyramid level of a :class:`ScenePlan` (medians over the reference views).

    Attributes:
        level: 0 = the input, ``levels - 1`` = the coarsest.
        size: ``(H, W)`` in px.
        hypotheses: depth hypotheses the network evaluates per pixel there.
        planes_needed: fronto-parallel planes over the whole depth range that keep
            neighbouring planes 0.5 px apart in the source views (mean over the sources).
        step: depth change (scene unit) that moves a projection by 0.5 px in the best
            source view, at the middle of the depth range.
    """

    level: int
    size: tuple[int, int]
    hypotheses: int
    planes_needed: int
    step: float


@dataclass(frozen=True)
class ScenePlan:
    """What :func:`plan_scene` found (module docstring).

    Attributes:
        scene: the scene's name.
        input: the :class:`~cvptools.pipeline.infer.InputPlan` (resize, crop, levels).
        num_views: views per depth map, reference included.
        reference_views: the reference views the medians are taken over.
        focal: median focal length ``(fx + fy) / 2`` at the input size (px).
        baseline: median distance between a reference camera and its best source camera
            (scene unit).
        depth_range: median ``(depth_min, depth_max)`` of the cam files (scene unit).
        levels: a :class:`LevelPlan` per level, finest first.
        flops: :func:`network_flops` of one depth map.
        seconds_per_view: estimated time of one depth map (s) at ``gflops``.
        gflops: the rate the time assumes (GFLOP/s).
        memory_gib: estimated peak resident memory of a CPU run (GiB).
        total_views: depth maps inference computes (every view of ``pair.txt``).
    """

    scene: str
    input: InputPlan
    num_views: int
    reference_views: tuple[int, ...]
    focal: float
    baseline: float
    depth_range: tuple[float, float]
    levels: tuple[LevelPlan, ...]
    flops: dict
    seconds_per_view: float
    gflops: float
    memory_gib: float
    total_views: int


def _input_camera(scene: MVSScene, vid: int, plan: InputPlan) -> Camera:
    cam = scene.cam_file(vid)
    K = plan.transform_intrinsics(torch.from_numpy(cam.intrinsics))
    h, w = plan.size
    return Camera(K[None], torch.from_numpy(cam.extrinsics)[None], h, w)


def plan_scene(
    scene: MVSScene | str | os.PathLike,
    num_views: int = 5,
    size: tuple[int, int] | None = None,
    levels: int | str = "auto",
    config: CVPConfig | None = None,
    crop: str = "center",
    max_references: int = 8,
    gflops: float = MEASURED_GFLOPS,
) -> ScenePlan:
    """The depth-sampling plan and cost of inferring ``scene`` (module docstring).

    Args:
        scene: an :class:`~cvptools.data.scene.MVSScene` or its folder.
        num_views: views per depth map, reference included (>= 2), as ``cvptools infer
            --views``.
        size: resize target ``(height, width)`` in px, or None (the images' size).
        levels: pyramid levels including the input, or ``"auto"``.
        config: the network's configuration (hypothesis counts; default
            :class:`~cvptools.models.CVPConfig`, 96 coarse planes like ``cvptools infer``).
        crop: placement of the crop to a multiple of ``2 ** levels`` (see
            :func:`~cvptools.pipeline.infer.plan_input`).
        max_references: reference views the medians use at most, evenly spread over the
            scene (>= 1).
        gflops: convolution rate the time estimate assumes (GFLOP/s, > 0).

    Returns:
        A :class:`ScenePlan`.

    Raises:
        FileNotFoundError / ValueError: an unreadable scene, or an argument out of range
            (named).
    """
    check_int(num_views, "num_views", 2)
    check_int(max_references, "max_references")
    if not (isinstance(gflops, (int, float)) and math.isfinite(gflops) and gflops > 0):
        raise ValueError(f"gflops must be finite and > 0, got {gflops!r}")
    scene = scene if isinstance(scene, MVSScene) else MVSScene(scene)
    cfg = config if config is not None else CVPConfig()
    h, w = scene.image_size()
    plan = plan_input(h, w, size, levels if levels == "auto" else int(levels), crop)
    ids = scene.view_ids
    stride = max(1, math.ceil(len(ids) / max_references))
    refs = tuple(ids[::stride][:max_references])
    n_lev = plan.levels
    planes: list[list[int]] = [[] for _ in range(n_lev)]
    steps: list[list[float]] = [[] for _ in range(n_lev)]
    focal, baseline, lo, hi = [], [], [], []
    for vid in refs:
        dmin, dmax = scene.depth_range(vid)
        srcs = scene.source_views(vid, num_views - 1)
        ref = _input_camera(scene, vid, plan)
        src = [_input_camera(scene, s, plan) for s in srcs]
        K = ref.intrinsics[0]
        focal.append(float(K[0, 0] + K[1, 1]) / 2)
        baseline.append(float((ref.centers - src[0].centers).norm()))
        lo.append(dmin)
        hi.append(dmax)
        d0 = torch.tensor([dmin], dtype=torch.float64)
        d1 = torch.tensor([dmax], dtype=torch.float64)
        for lvl in range(n_lev):
            s = 0.5 ** lvl
            r, cs = ref.scale(s), [c.scale(s) for c in src]
            planes[lvl].append(int(num_depth_planes(r, cs, d0, d1)[0]))
            mid = torch.full((1, r.height, r.width), (dmin + dmax) / 2, dtype=torch.float64)
            step = depth_interval_for_pixel_shift(mid, r, cs[0]).nanmedian()
            steps[lvl].append(float(step))
    (H, W) = plan.size
    level_plans = tuple(
        LevelPlan(lvl, (H >> lvl, W >> lvl),
                  cfg.coarse_planes if lvl == n_lev - 1 else cfg.residual_hypotheses,
                  int(statistics.median(planes[lvl])), _nanmedian(steps[lvl]))
        for lvl in range(n_lev))
    flops = network_flops(H, W, num_views, n_lev, cfg)
    return ScenePlan(
        scene=scene.name, input=plan, num_views=num_views, reference_views=refs,
        focal=statistics.median(focal), baseline=statistics.median(baseline),
        depth_range=(statistics.median(lo), statistics.median(hi)), levels=level_plans,
        flops=flops, seconds_per_view=flops["total"] / (gflops * 1e9), gflops=float(gflops),
        memory_gib=estimate_memory_gib(H, W), total_views=len(ids),
    )


def _nanmedian(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return statistics.median(finite) if finite else math.nan
