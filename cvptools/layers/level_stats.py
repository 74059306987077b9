"""Fixed BatchNorm statistics of a regulariser, one set per pyramid level.

CVP-MVSNet runs one regulariser on every level's cost volume: a plane sweep at the coarsest
level, residual searches of a few hypotheses at the finer ones. Their cost volumes have
different statistics, and training normalises each with its own batch statistics, so a single
running average fits no level well. :class:`LevelNormStats` holds one calibrated set per level,
counted from the coarsest (0: the plane sweep, 1: the first residual level, ...); a level
beyond the calibrated ones uses the last set. Fixed statistics let an inference engine fold
every BatchNorm into its convolution (and stream the volume), which per-volume statistics do
not allow. :func:`cvptools.models.calibrate_level_stats` measures them.
"""

from __future__ import annotations

import torch
from torch import nn

from cvptools.layers.regularization import BatchNormStats, CostRegularization3D

__all__ = ["LevelNormStats"]


class LevelNormStats(nn.Module):
    """Per-level BatchNorm statistics of a :class:`CostRegularization3D` (module doc).

    The statistics are two buffers, ``mean`` and ``var``, of shape ``(L, S)``: ``L`` calibrated
    levels (0 until :meth:`set_levels`), ``S`` the sum of the blocks' output channels in
    :attr:`CostRegularization3D.BLOCKS` order. Loading a state dict resizes them to the stored
    ``L``; a state dict without them (weights saved before calibration) leaves ``L = 0``.

    Args:
        regularizer: the regulariser whose blocks' channel counts define ``S``.
    """

    def __init__(self, regularizer: CostRegularization3D) -> None:
        super().__init__()
        self.block_channels = tuple(
            (name, getattr(regularizer, name)[1].num_features)
            for name in regularizer.BLOCK_NAMES
        )
        total = sum(c for _, c in self.block_channels)
        self.register_buffer("mean", torch.zeros(0, total))
        self.register_buffer("var", torch.ones(0, total))

    @property
    def levels(self) -> int:
        """Number of calibrated levels ``L`` (0: none)."""
        return self.mean.shape[0]

    def set_levels(self, stats: list[BatchNormStats]) -> None:
        """Store ``stats[l]`` as level ``l``'s statistics (coarsest first).

        Raises:
            ValueError: an empty list, a missing block, a wrong shape or a negative or
                non-finite variance.
        """
        if not stats:
            raise ValueError("stats must hold at least one level")
        means, variances = [], []
        for level, table in enumerate(stats):
            row_m, row_v = [], []
            for name, c in self.block_channels:
                if name not in table:
                    raise ValueError(f"stats[{level}] has no entry for block {name!r}")
                m, v = (torch.as_tensor(t, dtype=torch.float32) for t in table[name])
                if m.shape != (c,) or v.shape != (c,):
                    raise ValueError(f"stats[{level}][{name!r}] must be (mean, var) of shape "
                                     f"({c},), got {tuple(m.shape)}, {tuple(v.shape)}")
                if not (torch.isfinite(m).all() and torch.isfinite(v).all() and (v >= 0).all()):
                    raise ValueError(f"stats[{level}][{name!r}]: values must be finite, "
                                     f"variances >= 0")
                row_m.append(m)
                row_v.append(v)
            means.append(torch.cat(row_m))
            variances.append(torch.cat(row_v))
        device = self.mean.device
        self.mean = torch.stack(means).to(device)
        self.var = torch.stack(variances).to(device)

    def clear(self) -> None:
        """Forget the calibrated statistics (``L = 0``), e.g. after the weights changed."""
        self.mean = self.mean[:0].clone()
        self.var = self.var[:0].clone()

    def level(self, index: int) -> BatchNormStats:
        """The statistics of level ``index`` (0 = coarsest; beyond the last calibrated level,
        the last): block name -> ``(mean, var)``.

        Raises:
            ValueError: nothing is calibrated, or ``index < 0``.
        """
        if self.levels == 0:
            raise ValueError(
                "no calibrated BatchNorm statistics: run cvptools.models.calibrate_level_stats "
                "on a few scenes first, or use norm_stats='volume' or 'running'"
            )
        if index < 0:
            raise ValueError(f"index must be >= 0, got {index}")
        i = min(index, self.levels - 1)
        out, start = {}, 0
        for name, c in self.block_channels:
            out[name] = (self.mean[i, start:start + c], self.var[i, start:start + c])
            start += c
        return out

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict,
                              missing_keys, unexpected_keys, error_msgs) -> None:
        for name in ("mean", "var"):
            key = prefix + name
            if key in state_dict:
                t = state_dict[key]
                if t.dim() == 2 and t.shape[1] == self.mean.shape[1]:
                    setattr(self, name, getattr(self, name).new_empty(t.shape))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict,
                                      missing_keys, unexpected_keys, error_msgs)
        for name in ("mean", "var"):  # weights saved before calibration: none stored
            if prefix + name in missing_keys and prefix + "mean" not in state_dict \
                    and prefix + "var" not in state_dict:
                missing_keys.remove(prefix + name)
