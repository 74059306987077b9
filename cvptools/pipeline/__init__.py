"""Whole-scene pipelines: depth inference, depth-map fusion, evaluation, the demo.

Modules:
    infer: per-view depth and confidence maps of scenes (resumable, torchrun-aware).
    fuse: geometric-consistency fusion of depth maps into a coloured PLY.
    plausibility: does a depth map's range bracket the scene (photometric sharpness test).
    evaluate: depth-map metrics and the DTU point-cloud protocol.
    reconstruct: infer + fuse + evaluate in one call.
    demo: the embedded default (a held-out synthetic scene, bundled weights).

Each step takes a frozen settings dataclass (:class:`InferSettings`, :class:`FuseSettings`,
:class:`CloudMetricSettings`, :class:`ReconstructSettings`) validated when it is built, so one
value serves every scene of a dataset.

Example:
    >>> from cvptools.pipeline import InferSettings, fuse_depth_maps, infer_scenes, load_model
    >>> net = load_model()                      # bundled weights
    >>> infer_scenes("dtu/scan1", "out", net, InferSettings(num_views=5))
    >>> fuse_depth_maps("out/scan1", "out/scan1.ply")
"""

from cvptools.pipeline.evaluate import (
    CloudMetricSettings,
    depth_metrics,
    evaluate_depth_dir,
    evaluate_dtu,
    evaluate_point_cloud,
    point_cloud_metrics,
    reduce_min_spacing,
)
from cvptools.pipeline.fuse import (
    PRESETS,
    FuseSettings,
    FusionParams,
    fuse_depth_maps,
    fusion_params,
)
from cvptools.pipeline.infer import (
    InferSettings,
    discover_scenes,
    infer_scene,
    infer_scenes,
    load_model,
    plan_input,
)
from cvptools.pipeline.reconstruct import (
    ReconstructSettings,
    reconstruct,
    reconstruct_scene,
    reconstruct_scenes,
)

__all__ = [
    "PRESETS",
    "CloudMetricSettings",
    "FuseSettings",
    "FusionParams",
    "InferSettings",
    "ReconstructSettings",
    "depth_metrics",
    "discover_scenes",
    "evaluate_depth_dir",
    "evaluate_dtu",
    "evaluate_point_cloud",
    "fuse_depth_maps",
    "fusion_params",
    "infer_scene",
    "infer_scenes",
    "load_model",
    "plan_input",
    "point_cloud_metrics",
    "reconstruct",
    "reconstruct_scene",
    "reconstruct_scenes",
    "reduce_min_spacing",
]
