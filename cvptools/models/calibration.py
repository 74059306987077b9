"""Calibrate the per-level BatchNorm statistics of ``norm_stats="level"``.

:func:`calibrate_level_stats` runs a network with per-volume statistics (``norm_stats=
"volume"``, how it was trained to normalise) on a few scenes, records every BatchNorm's input
statistics at each pyramid level and stores their average as the network's
:class:`~cvptools.layers.LevelNormStats`. Use training (or validation) scenes at the size the
network will run at: the statistics of a level depend on its resolution and hypotheses.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

import torch
from torch import nn

from cvptools.layers.regularization import BatchNormStats

if TYPE_CHECKING:
    from cvptools.models.cvp import CVPMVSNet

__all__ = ["calibrate_level_stats", "pool_statistics"]

#: One network input: ``(images, intrinsics, extrinsics, depth_min, depth_max)`` with batch 1.
Sample = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def pool_statistics(
    records: list[tuple[torch.Tensor, torch.Tensor, int]],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance of the union of several volumes from their own statistics.

    Args:
        records: per volume ``(mean, var, count)``, ``mean`` and ``var`` ``(C,)`` (biased),
            ``count`` its voxels.

    Returns:
        ``(mean, var)``, each ``(C,)`` float64: the statistics of all voxels together (each
        volume weighted by its voxels; the variance includes the spread of the volumes'
        means).

    Raises:
        ValueError: no records or a count < 1.
    """
    if not records:
        raise ValueError("records must not be empty")
    if any(n < 1 for _, _, n in records):
        raise ValueError("every count must be >= 1")
    n = torch.tensor([float(c) for _, _, c in records], dtype=torch.float64)
    m = torch.stack([r[0].double() for r in records])
    v = torch.stack([r[1].double() for r in records])
    w = (n / n.sum())[:, None]
    mean = (w * m).sum(0)
    var = (w * (v + (m - mean) ** 2)).sum(0)
    return mean, var


def calibrate_level_stats(
    net: CVPMVSNet, samples: Iterable[Sample], progress: bool = False
) -> list[BatchNormStats]:
    """Measure per-level BatchNorm statistics and store them in ``net.level_stats``.

    Each sample runs through ``net`` with per-volume statistics (plain modules, autograd
    off); for each pyramid level (0 = coarsest) and regulariser block, the BatchNorm input
    statistics of all samples are pooled (:func:`pool_statistics`). ``net`` itself is not
    run and its config is unchanged: set ``norm_stats="level"`` (e.g.
    ``net.with_config(norm_stats="level")``) to use the result.

    Args:
        net: a :class:`~cvptools.models.CVPMVSNet` with the default regulariser.
        samples: network inputs with batch 1 (:data:`Sample`), all with the same number of
            levels (same image size, or a fixed ``levels``).
        progress: show a progress bar.

    Returns:
        The statistics per level, coarsest first (also stored in ``net.level_stats``).

    Raises:
        ValueError: ``net`` has no :class:`~cvptools.layers.LevelNormStats` (a replaced
            regulariser), no samples, a batch other than 1, or samples with different level
            counts.
    """
    if net.level_stats is None:
        raise ValueError("net has no level_stats (its regulariser is not the default one)")
    probe = net.with_config(norm_stats="volume", engine="plain").eval()
    names = {m: name for name in probe.regularizer.BLOCK_NAMES
             for m in [getattr(probe.regularizer, name)[1]]}
    records: list[dict[str, list]] = []  # per level: block -> [(mean, var, count)]
    step = [0]
    current: dict[str, tuple] = {}

    def on_bn(module: nn.Module, args: tuple) -> None:
        x = args[0].double()
        dims = [0, *range(2, x.dim())]
        current[names[module]] = (x.mean(dims), x.var(dims, unbiased=False),
                                  x.numel() // x.shape[1])

    def on_regularizer(module: nn.Module, args: tuple, output: torch.Tensor) -> None:
        if step[0] == len(records):
            records.append({name: [] for name in names.values()})
        for name, rec in current.items():
            records[step[0]][name].append(rec)
        current.clear()
        step[0] += 1

    handles = [m.register_forward_pre_hook(on_bn) for m in names]
    handles.append(probe.regularizer.register_forward_hook(on_regularizer))
    from tqdm import tqdm

    count, levels = 0, None
    try:
        for sample in tqdm(samples, desc="calibrating", unit="scene", disable=not progress):
            if sample[0].shape[0] != 1:
                raise ValueError(f"samples must have batch 1, got {sample[0].shape[0]}")
            step[0] = 0
            with torch.no_grad():
                probe(*sample)
            if levels is None:
                levels = step[0]
            elif step[0] != levels:
                raise ValueError(f"samples must share their level count: {levels}, then "
                                 f"{step[0]}")
            count += 1
    finally:
        for h in handles:
            h.remove()
    if not count:
        raise ValueError("samples must not be empty")
    stats = [{name: tuple(t.float() for t in pool_statistics(recs))
              for name, recs in level.items()} for level in records]
    net.level_stats.set_levels(stats)
    return stats
