"""Networks with non-trivial BatchNorm statistics for the engine tests."""

from __future__ import annotations

import torch
from nets import randomise_batchnorm

from cvptools.geometry.camera import Camera
from cvptools.layers import CostRegularization3D, VarianceRows, variance_cost_volume


def regularizer(seed: int = 0, dtype: torch.dtype = torch.float32) -> CostRegularization3D:
    """An eval-mode regulariser with random weights and BatchNorm statistics."""
    torch.manual_seed(seed)
    return randomise_batchnorm(CostRegularization3D().to(dtype).eval(), seed)


def plain(net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The module's own forward with autograd off."""
    with torch.no_grad():
        return net(x)


def cost_rows(height: int, width: int, planes: int = 4, sources: int = 2, seed: int = 0):
    """A :class:`~cvptools.layers.VarianceRows` of 16 channels over a ``height x width``
    reference seen by ``sources`` cameras translated along x (at 46x84 with 2 sources, 88% of
    the samples seen by both, 4% by one, 7% by none), and its whole volume. Call with
    autograd off."""
    g = torch.Generator().manual_seed(seed)
    V = sources + 1
    K = torch.tensor([[width * 0.8, 0, width / 2], [0, width * 0.8, height / 2], [0, 0, 1.0]])
    E = torch.eye(4).repeat(1, V, 1, 1)
    E[0, :, 0, 3] = torch.linspace(0, 0.6, V)  # baselines along x (scene unit)
    cams = Camera(K.repeat(1, V, 1, 1), E, height, width)
    ref, srcs = cams.view(0), cams[:, 1:]
    feats = torch.rand(1, V, 16, height, width, generator=g)
    hyp = torch.linspace(4.0, 8.0, planes)[None]
    rows = VarianceRows(feats[:, 0], feats[:, 1:], ref, srcs, hyp)
    return rows, variance_cost_volume(feats[:, 0], feats[:, 1:], ref, srcs, hyp)
