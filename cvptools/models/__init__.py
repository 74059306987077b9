"""Complete depth networks built from :mod:`cvptools.layers`.

Modules, in dependency order: :mod:`~cvptools.models.legacy` (the released implementation's
numerics as switches), :mod:`~cvptools.models.config` (:class:`CVPConfig`),
:mod:`~cvptools.models.checkpoint` (reading checkpoint files, the released key table),
:mod:`~cvptools.models.cvp` (the network), :mod:`~cvptools.models.calibration` (the
per-level BatchNorm statistics of ``norm_stats="level"``), :mod:`~cvptools.models.released`
(released checkpoints: conversion, format detection).
"""

from cvptools.models.calibration import calibrate_level_stats
from cvptools.models.config import PRECISIONS, CVPConfig, legacy_config
from cvptools.models.cvp import CVPMVSNet, CVPOutput
from cvptools.models.legacy import LegacyOptions

__all__ = ["PRECISIONS", "CVPConfig", "CVPMVSNet", "CVPOutput", "LegacyOptions",
           "calibrate_level_stats", "legacy_config"]
