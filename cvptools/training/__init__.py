"""Training machinery for CVP-MVSNet: config, loop, checkpoints, DDP, metrics, datasets.

Entry points: ``cvptools train ...`` and ``torchrun --nproc_per_node N -m cvptools.train ...``
(same flags). Library use::

    from cvptools.training import TrainConfig, train
    result = train(TrainConfig(dataset="planes", epochs=2), "runs/demo")

Self-supervised adaptation to scenes without ground truth: ``cvptools adapt`` and
:func:`adapt` (:mod:`cvptools.training.adapt`, losses in :mod:`cvptools.training.selfsup`).
"""

from __future__ import annotations

from cvptools.training.adapt import AdaptConfig, Adapter, AdaptResult, adapt
from cvptools.training.checkpoint import load_checkpoint, save_checkpoint
from cvptools.training.config import TrainConfig, load_config
from cvptools.training.datasets import (
    EpochDataset,
    GlobalBatchSampler,
    PlaneSceneDataset,
    SyntheticDataset,
    build_datasets,
    photometric_augment,
)
from cvptools.training.loop import Trainer, TrainResult, build_model, train
from cvptools.training.metrics import MetricsLogger, depth_error_sums
from cvptools.training.selfsup import (
    PhotometricLoss,
    PseudoLabelLoss,
    SelfSupervisedLoss,
    SelfSupWeights,
    SmoothnessLoss,
    photometric_loss,
    pseudo_label_loss,
    selfsup_loss,
    smoothness_loss,
)

__all__ = [
    "TrainConfig",
    "load_config",
    "Trainer",
    "TrainResult",
    "train",
    "build_model",
    "load_checkpoint",
    "save_checkpoint",
    "EpochDataset",
    "GlobalBatchSampler",
    "PlaneSceneDataset",
    "SyntheticDataset",
    "build_datasets",
    "photometric_augment",
    "MetricsLogger",
    "depth_error_sums",
    "AdaptConfig",
    "Adapter",
    "AdaptResult",
    "adapt",
    "PhotometricLoss",
    "PseudoLabelLoss",
    "SelfSupervisedLoss",
    "SelfSupWeights",
    "SmoothnessLoss",
    "photometric_loss",
    "pseudo_label_loss",
    "selfsup_loss",
    "smoothness_loss",
]
