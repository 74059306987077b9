"""Cost-volume-pyramid building blocks, each usable on its own in another network.

Example:
    >>> from cvptools.layers import FeatureNet, VarianceCostVolume, CostRegularization3D
"""

from cvptools.layers.candidates import DepthCandidateSelection, select_depth_candidates
from cvptools.layers.cost_volume import VarianceCostVolume, VarianceRows, variance_cost_volume
from cvptools.layers.hypotheses import (
    ResidualHypotheses,
    plane_hypotheses,
    residual_hypotheses,
    upsample_depth,
)
from cvptools.layers.level_stats import LevelNormStats
from cvptools.layers.pyramid import (
    DEFAULT_FEATURE_CHANNELS,
    FeatureNet,
    FeaturePyramid,
    ImagePyramid,
    downsample_image,
    image_pyramid,
)
from cvptools.layers.regression import DepthRegression, soft_argmax_depth, window_confidence
from cvptools.layers.regularization import (
    BatchNormStats,
    ConvBnReLU3d,
    CostRegularization3D,
    per_sample_batch_stats,
)

__all__ = [
    "DEFAULT_FEATURE_CHANNELS",
    "BatchNormStats",
    "ConvBnReLU3d",
    "CostRegularization3D",
    "DepthCandidateSelection",
    "DepthRegression",
    "FeatureNet",
    "FeaturePyramid",
    "ImagePyramid",
    "LevelNormStats",
    "ResidualHypotheses",
    "VarianceCostVolume",
    "VarianceRows",
    "downsample_image",
    "image_pyramid",
    "per_sample_batch_stats",
    "plane_hypotheses",
    "residual_hypotheses",
    "select_depth_candidates",
    "soft_argmax_depth",
    "upsample_depth",
    "variance_cost_volume",
    "window_confidence",
]
