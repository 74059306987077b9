"""Inference, fusion and (where ground truth exists) evaluation of scenes in one call.

Per scene ``S`` under ``out_root``: ``S/`` holds the inference outputs
(:mod:`cvptools.pipeline.infer`), ``S.ply`` the fused cloud (:mod:`cvptools.pipeline.fuse`;
for DTU ``scan{n}.ply``, the first name ``cvptools evaluate --dtu-root`` looks for),
``S/metrics.json`` the metrics and ``S/eval/`` error-coloured PLYs. ``out_root/metrics.json``
gathers every scene and the means. Ground truth is used when present: ``depths/`` in the scene
(depth metrics), ``points.ply`` + ``scene.json`` (synthetic scenes: point-cloud metrics inside
the scene's ``bounds``) or, with ``dtu_eval``, DTU's ``Points/stl`` and ``ObsMask`` files for
scenes named ``scan{n}``.

``seconds_per_view`` in the metrics is the inference timing of ``S/infer.json``, that is of
the runs that computed the views (also when this run resumed them all), and ``timing_source``
says where it comes from (a key of :data:`~cvptools.pipeline.infer.TIMING_SOURCES`):
``"unknown"``, with ``seconds_per_view: null``, when every view was resumed and no earlier run
recorded a timing.

:class:`ReconstructSettings` gathers the settings of the three steps (an
:class:`~cvptools.pipeline.infer.InferSettings`, the fusion thresholds, the evaluation's), so one
value serves every scene of a dataset.

Under torchrun every rank infers its share of the views; rank 0 then waits for the others
(a gloo barrier when ``MASTER_ADDR`` is set, else by polling for the finished views) and
fuses and evaluates alone.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from cvptools._atomic import remove_stale_temps
from cvptools.data.scene import MVSScene
from cvptools.models import CVPMVSNet
from cvptools.pipeline.evaluate import (
    DEPTH_THRESHOLDS,
    CloudMetricSettings,
    evaluate_depth_dir,
    evaluate_point_cloud,
    mean_summary,
    write_json,
)
from cvptools.pipeline.fuse import FuseSettings, FusionParams, fuse_depth_maps, fusion_params
from cvptools.pipeline.infer import (
    InferenceResult,
    InferSettings,
    infer_scene,
    open_scenes,
    view_paths,
)
from cvptools.runtime import ThreadGovernor

__all__ = ["ReconstructSettings", "SceneReport", "reconstruct", "reconstruct_scene",
           "reconstruct_scenes", "wait_for_views"]


@dataclass(frozen=True)
class ReconstructSettings:
    """How :func:`reconstruct_scene` infers, fuses and evaluates a scene.

    Attributes:
        infer: the inference settings (views, size, crop, device, resumption, progress;
            :class:`~cvptools.pipeline.infer.InferSettings`). Fusion runs on the same device
            (the CPU when ``infer.device`` is None); fusion and evaluation show progress bars
            when inference does.
        fusion: fusion thresholds; None = the ``dtu`` preset, or ``synthetic`` for scenes with
            a ``scene.json``.
        evaluate: compute metrics where ground truth exists.
        threshold: f-score threshold of the point-cloud metrics (scene unit, mm; > 0).
        dtu_eval: DTU evaluation data root (``Points/stl``, ``ObsMask``) for ``scan{n}``
            scenes, or None.

    Raises:
        ValueError: naming the field, for a value out of range or of the wrong type.
    """

    infer: InferSettings = InferSettings()
    fusion: FusionParams | None = None
    evaluate: bool = True
    threshold: float = 0.5
    dtu_eval: str | os.PathLike | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.infer, InferSettings):
            raise ValueError(f"infer must be an InferSettings, got {type(self.infer).__name__}")
        if self.fusion is not None and not isinstance(self.fusion, FusionParams):
            raise ValueError(f"fusion must be None or a FusionParams, "
                             f"got {type(self.fusion).__name__}")
        if not isinstance(self.evaluate, bool):
            raise ValueError(f"evaluate must be True or False, got {self.evaluate!r}")
        CloudMetricSettings(threshold=self.threshold)  # the same check, naming "threshold"
        object.__setattr__(self, "threshold", float(self.threshold))
        if self.dtu_eval is not None and not isinstance(self.dtu_eval, (str, os.PathLike)):
            raise ValueError(f"dtu_eval must be None or a folder, got {self.dtu_eval!r}")



@dataclass
class SceneReport:
    """What :func:`reconstruct_scene` produced for one scene.

    Attributes:
        scene: the scene's name.
        inference: the :class:`~cvptools.pipeline.infer.InferenceResult`.
        ply: the fused cloud.
        num_points: its vertex count.
        depth: pooled depth metrics (None without GT depth).
        cloud: point-cloud metric summary (None without GT points).
        fuse_seconds, eval_seconds: wall times (s).
        extra: further entries of the JSON form (e.g. the fusion thresholds).
    """

    scene: str
    inference: InferenceResult
    ply: Path
    num_points: int = 0
    depth: dict | None = None
    cloud: dict | None = None
    fuse_seconds: float = 0.0
    eval_seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def seconds_per_view(self) -> float:
        """Inference wall time per view (s) of the runs that computed the views (the timing
        of ``infer.json``, kept across resumed runs); NaN when unknown."""
        timing = self.inference.timing
        if timing and timing.get("seconds_per_view") is not None:
            return float(timing["seconds_per_view"])
        return float("nan")

    def to_dict(self) -> dict:
        """JSON form (``seconds_per_view`` and ``timing_source``: module docstring)."""
        inf = self.inference
        return {
            "scene": self.scene, "ply": str(self.ply), "num_points": self.num_points,
            "views_computed": len(inf.computed), "views_skipped": len(inf.skipped),
            "seconds_per_view": self.seconds_per_view, "timing_source": inf.timing_source,
            "fuse_seconds": self.fuse_seconds, "eval_seconds": self.eval_seconds,
            "input_size": list(inf.plan.size), "levels": inf.plan.levels,
            "depth": self.depth, "cloud": self.cloud, **self.extra,
        }


def wait_for_views(out_dir: Path, view_ids, timeout: float = 24 * 3600.0) -> None:
    """Block until every view of ``view_ids`` has both PFMs in ``out_dir`` (other ranks)."""
    if torch.distributed.is_available() and os.environ.get("MASTER_ADDR"):
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("gloo")
        dist.barrier()
        return
    t0 = time.monotonic()
    while True:
        missing = [v for v in view_ids if not (view_paths(out_dir, v)["confidence"].is_file())]
        if not missing:
            return
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"{out_dir}: views {missing[:5]} not finished by other ranks")
        time.sleep(2.0)


def _dtu_scan(name: str) -> int | None:
    m = re.fullmatch(r"scan(\d+)", name)
    return int(m.group(1)) if m else None


def _check_settings(settings: object) -> ReconstructSettings:
    if not isinstance(settings, ReconstructSettings):
        raise TypeError(f"settings must be a ReconstructSettings, got "
                        f"{type(settings).__name__}")
    return settings


def reconstruct_scene(
    scene: MVSScene | str | os.PathLike,
    out_root: str | os.PathLike,
    model: CVPMVSNet,
    settings: ReconstructSettings = ReconstructSettings(),
    *,
    rank: int = 0,
    world_size: int = 1,
    threads: ThreadGovernor | None = None,
) -> SceneReport | None:
    """Infer, fuse and evaluate one scene (module docstring).

    Args:
        scene: an :class:`~cvptools.data.scene.MVSScene` or its folder.
        out_root: output root.
        model: the network (see :func:`~cvptools.pipeline.infer.infer_scene`).
        settings: inference, fusion and evaluation settings (:class:`ReconstructSettings`).
        rank: this process's rank (see :func:`~cvptools.pipeline.infer.infer_scene`).
        world_size: number of processes.
        threads: a :class:`~cvptools.runtime.ThreadGovernor` for the inference (see
            :func:`~cvptools.pipeline.infer.infer_scene`).

    Returns:
        A :class:`SceneReport` on rank 0, None on other ranks.

    Raises:
        TypeError: ``settings`` is not a :class:`ReconstructSettings` (or ``model`` not a
            network).
        FileNotFoundError / ValueError: as :func:`~cvptools.pipeline.infer.infer_scene` and
            the evaluation's inputs.
    """
    _check_settings(settings)
    if not isinstance(scene, MVSScene):
        scene = MVSScene(scene)
    synthetic_meta = scene.root / "scene.json"
    fusion = settings.fusion
    if fusion is None:
        fusion = fusion_params("synthetic" if synthetic_meta.is_file() else "dtu")
    inf = infer_scene(scene, out_root, model, settings.infer, rank=rank, world_size=world_size,
                      threads=threads)
    if world_size > 1:
        wait_for_views(inf.out_dir, scene.view_ids)
    if rank != 0:
        return None
    ply = Path(out_root) / f"{scene.name}.ply"
    t0 = time.perf_counter()
    device = settings.infer.device
    fuse = FuseSettings(device="cpu" if device is None else device,
                        progress=settings.infer.progress)
    fused = fuse_depth_maps(inf.out_dir, ply, fusion, fuse)
    report = SceneReport(scene.name, inf, ply, fused.num_points,
                         fuse_seconds=time.perf_counter() - t0)
    report.extra["fusion"] = {"conf": fusion.conf, "reproj_px": fusion.reproj_px,
                              "rel_depth": fusion.rel_depth, "min_views": fusion.min_views}
    metric = CloudMetricSettings(threshold=settings.threshold)
    dtu_eval = settings.dtu_eval
    if settings.evaluate:
        t0 = time.perf_counter()
        eval_dir = inf.out_dir / "eval"
        remove_stale_temps(eval_dir)  # temporaries of a killed evaluation
        if any(v.depth_path is not None for v in scene.views):
            report.depth = evaluate_depth_dir(inf.out_dir, scene.root, DEPTH_THRESHOLDS)["mean"]
        gt_ply = scene.root / "points.ply"
        if gt_ply.is_file():
            bounds = None
            if synthetic_meta.is_file():
                try:
                    bounds = json.loads(synthetic_meta.read_text()).get("bounds")
                except ValueError:
                    raise ValueError(f"{synthetic_meta}: not valid JSON") from None
            eval_dir.mkdir(parents=True, exist_ok=True)
            m = evaluate_point_cloud(ply, gt_ply, bounds=bounds, settings=metric,
                                     error_ply_prefix=eval_dir / "cloud",
                                     progress=settings.infer.progress)
            report.cloud = m.summary()
        elif dtu_eval is not None and _dtu_scan(scene.name) is not None:
            n = _dtu_scan(scene.name)
            root = Path(dtu_eval)
            eval_dir.mkdir(parents=True, exist_ok=True)
            m = evaluate_point_cloud(
                ply, root / "Points" / "stl" / f"stl{n:03d}_total.ply",
                root / "ObsMask" / f"ObsMask{n}_10.mat", root / "ObsMask" / f"Plane{n}.mat",
                settings=metric, error_ply_prefix=eval_dir / "cloud",
                progress=settings.infer.progress,
            )
            report.cloud = m.summary()
        report.eval_seconds = time.perf_counter() - t0
        write_json(inf.out_dir / "metrics.json", report.to_dict())
    return report


def reconstruct_scenes(
    scenes: Iterable[MVSScene | str | os.PathLike],
    out_root: str | os.PathLike,
    model: CVPMVSNet,
    settings: ReconstructSettings = ReconstructSettings(),
    *,
    rank: int = 0,
    world_size: int = 1,
    threads: ThreadGovernor | None = None,
) -> dict[str, SceneReport]:
    """:func:`reconstruct_scene` over ``scenes`` (folders or
    :class:`~cvptools.data.scene.MVSScene`) with the same ``settings`` (and ``threads``
    governor); with ``settings.evaluate`` writes ``out_root/metrics.json`` (per scene and the
    mean of the cloud metrics).

    Returns:
        ``{scene: report}`` (empty on ranks other than 0).
    """
    _check_settings(settings)
    reports = {}
    for s in scenes:
        r = reconstruct_scene(s, out_root, model, settings, rank=rank, world_size=world_size,
                              threads=threads)
        if r is not None:
            reports[r.scene] = r
    if reports and settings.evaluate:
        summary = {name: r.to_dict() for name, r in reports.items()}
        clouds = [r.cloud for r in reports.values() if r.cloud]
        mean = {"cloud": mean_summary(clouds) if clouds else None}
        write_json(Path(out_root) / "metrics.json", {"scenes": summary, "mean": mean})
    return reports


def reconstruct(
    path: str | os.PathLike,
    out_root: str | os.PathLike,
    model: CVPMVSNet,
    settings: ReconstructSettings = ReconstructSettings(),
    *,
    rank: int = 0,
    world_size: int = 1,
    threads: ThreadGovernor | None = None,
) -> dict[str, SceneReport]:
    """:func:`reconstruct_scenes` over every scene under ``path`` (one scene, a folder of
    scenes, DTU test or Tanks and Temples layout). All scenes are opened (validated) before
    inference starts."""
    _check_settings(settings)
    return reconstruct_scenes(open_scenes(path), out_root, model, settings, rank=rank,
                              world_size=world_size, threads=threads)
