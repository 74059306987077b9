"""Networks with non-trivial BatchNorm statistics for the engine tests."""

from __future__ import annotations

import torch
from nets import randomise_batchnorm

from cvptools.layers import CostRegularization3D


def regularizer(seed: int = 0, dtype: torch.dtype = torch.float32) -> CostRegularization3D:
    """An eval-mode regulariser with random weights and BatchNorm statistics."""
    torch.manual_seed(seed)
    return randomise_batchnorm(CostRegularization3D().to(dtype).eval(), seed)


def plain(net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The module's own forward with autograd off."""
    with torch.no_grad():
        return net(x)
