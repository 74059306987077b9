"""Network helpers shared by the layer and engine tests (this folder is on ``sys.path``)."""

from __future__ import annotations

import torch

__all__ = ["randomise_batchnorm"]


def randomise_batchnorm(net: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Give every BatchNorm3d of ``net`` random running statistics and affine weights (so a
    test sees them used), reproducibly from ``seed``; returns ``net``."""
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm3d):
            n = m.num_features
            m.running_mean.copy_(0.2 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(n, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(n, generator=g))
    return net
