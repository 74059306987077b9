"""Networks with non-trivial BatchNorm statistics for the engine tests."""

from __future__ import annotations

import torch

from cvptools.layers import CostRegularization3D


def randomise_batchnorm(net: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Random running statistics and affine weights in every BatchNorm3d of ``net`` (so a test
    sees them used), reproducibly from ``seed``; returns ``net``."""
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm3d):
            n = m.num_features
            m.running_mean.copy_(0.2 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(n, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(n, generator=g))
    return net


def regularizer(seed: int = 0, dtype: torch.dtype = torch.float32) -> CostRegularization3D:
    """An eval-mode regulariser with random weights and BatchNorm statistics."""
    torch.manual_seed(seed)
    return randomise_batchnorm(CostRegularization3D().to(dtype).eval(), seed)


def plain(net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The module's own forward with autograd off."""
    with torch.no_grad():
        return net(x)
