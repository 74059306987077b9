"""The multi-scale 3D CNN that turns a cost volume into one logit per hypothesis.

The network is defined once, as data (:attr:`CostRegularization3D.BLOCKS` and
:attr:`CostRegularization3D.TOPOLOGY`) executed by one interpreter
(:meth:`CostRegularization3D.run`) over abstract operations (:class:`RegularizerOps`). The
module's own forward runs its ``nn.Module`` blocks through it; the fast inference paths of
:mod:`cvptools.engine` run folded, streamed or per-volume-statistics versions of the same
blocks through the same interpreter.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, NamedTuple, Protocol

import torch
import torch.nn.functional as F
from torch import nn

from cvptools._validation import check_shape
from cvptools.layers._bf16_conv3d import Conv3d, ConvTranspose3d

__all__ = [
    "BatchNormStats",
    "BlockSpec",
    "ConvBnReLU3d",
    "CostRegularization3D",
    "RegularizerOps",
    "per_sample_batch_stats",
]


#: Fixed BatchNorm statistics for a regulariser: block name -> ``(mean, var)``, each ``(C,)``
#: (the block's output channels), replacing that block's running statistics.
BatchNormStats = Mapping[str, tuple[torch.Tensor, torch.Tensor]]


def per_sample_batch_stats(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``module`` applied to each sample of ``x`` with its BatchNorm layers normalising by that
    sample's own statistics (training-mode BatchNorm with momentum 0: running averages
    neither used nor changed). Only the BatchNorm layers switch mode, and their mode, momentum
    and batch counters are restored afterwards.

    Args:
        module: any module whose BatchNorm layers should use per-sample statistics.
        x: ``(B, ...)`` input; ``module`` sees ``(1, ...)`` slices.

    Returns:
        The per-sample outputs concatenated along dim 0.
    """
    norms = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [(m.training, m.momentum, None if m.num_batches_tracked is None
              else m.num_batches_tracked.clone()) for m in norms]
    try:
        for m in norms:
            m.train()
            m.momentum = 0.0
        return torch.cat([module(c.unsqueeze(0)) for c in x])
    finally:
        for m, (training, momentum, tracked) in zip(norms, saved):
            m.train(training)
            m.momentum = momentum
            if tracked is not None:
                m.num_batches_tracked.copy_(tracked)


class ConvBnReLU3d(nn.Sequential):
    """``Conv3d`` (no bias) + ``BatchNorm3d`` + ``ReLU``; 3x3x3, padding 1.

    The convolution is a :class:`torch.nn.Conv3d` whose weight gradient stays correct under
    CPU bfloat16 autocast (torch 2.13's oneDNN kernel returns NaN / garbage for some shapes).

    Shape:
        ``(B, in_channels, D, H, W)`` -> ``(B, out_channels, D', H', W')`` (halved by
        ``stride=2``, rounding up).
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__(
            Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class _DeconvBnReLU3d(nn.Sequential):
    """``ConvTranspose3d`` (no bias, output padding ``stride - 1``) + BatchNorm3d + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__(
            ConvTranspose3d(
                in_channels, out_channels, 3, stride=stride, padding=1,
                output_padding=stride - 1, bias=False,
            ),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class BlockSpec(NamedTuple):
    """One conv + BatchNorm + ReLU block of :class:`CostRegularization3D`.

    Attributes:
        name: the submodule's name (its state-dict prefix).
        c_in: input width in units of ``base``, 0 meaning ``in_channels``.
        c_out: output width in units of ``base``.
        stride: 1 or 2 (every kernel is 3x3x3 with padding 1).
        transposed: a transposed conv (output padding ``stride - 1``).
    """

    name: str
    c_in: int
    c_out: int
    stride: int = 1
    transposed: bool = False


class RegularizerOps(Protocol):
    """The operations :meth:`CostRegularization3D.run` wires together.

    ``block(name, x)``: the block of that name on ``x``. ``keep(name, x)``: a handle on
    ``x`` for the skip connection called ``name`` (``x`` itself, or e.g. a queue of rows).
    ``add(x, kept)``: ``x`` plus the kept skip (may work in place on ``x``).
    ``head(x)``: the final one-output conv, giving the ``(B, M, H, W)`` logits.
    Tensors may be stand-ins (e.g. None for "no rows yet" in a streamed run).
    """

    def block(self, name: str, x: Any) -> Any: ...

    def keep(self, name: str, x: Any) -> Any: ...

    def add(self, x: Any, kept: Any) -> Any: ...

    def head(self, x: Any) -> Any: ...


class _ModuleOps:
    """:class:`RegularizerOps` of the module's own blocks (the plain forward)."""

    def __init__(self, net: CostRegularization3D, stats: BatchNormStats | None = None) -> None:
        self.net, self.stats = net, stats
        # In-place skip additions save memory in inference; autograd needs the ReLU outputs.
        self.inplace = not torch.is_grad_enabled()

    def block(self, name: str, x: torch.Tensor) -> torch.Tensor:
        if self.stats is None:
            return getattr(self.net, name)(x)
        conv, bn, act = getattr(self.net, name)
        mean, var = self.stats[name]
        return act(F.batch_norm(conv(x), mean, var, bn.weight, bn.bias, False, 0.0, bn.eps))

    def keep(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return x

    def add(self, x: torch.Tensor, kept: torch.Tensor) -> torch.Tensor:
        return x.add_(kept) if self.inplace else x + kept

    def head(self, x: torch.Tensor) -> torch.Tensor:
        return getattr(self.net, self.net.HEAD)(x).squeeze(1)


class CostRegularization3D(nn.Module):
    """The released CVP-MVSNet regulariser (docs/design.md sec. 2), shared by all pyramid levels.

    An encoder-decoder with one stride-2 stage and two skip connections; the output is one
    logit per hypothesis (softmax over hypotheses gives the probability volume). With the
    default ``base=16`` it has the released 429,713 parameters.

    The forward is the plain ``nn.Module`` computation (training, autograd, any device). Fast
    CPU inference (BatchNorm folded into fused oneDNN convs, row streaming, per-volume
    statistics) is :meth:`cvptools.engine.Engine.regularize`, which runs the same
    :attr:`TOPOLOGY`.

    Args:
        in_channels: cost-volume channels ``C`` (the feature dimension, 16).
        base: width of the first stage (16); stages use ``base``, ``2 base``, ``4 base``.

    Shape:
        ``(B, C, M, H, W)`` -> logits ``(B, M, H, W)``; ``M``, ``H``, ``W`` must be even.
    """

    #: The blocks in execution order; each is a submodule of that name.
    BLOCKS: ClassVar[tuple[BlockSpec, ...]] = (
        BlockSpec("conv0", 0, 1),
        BlockSpec("conv0a", 1, 1),
        BlockSpec("conv1", 1, 2, stride=2),
        BlockSpec("conv2", 2, 2),
        BlockSpec("conv2a", 2, 2),
        BlockSpec("conv3", 2, 4),
        BlockSpec("conv4", 4, 4),
        BlockSpec("conv4a", 4, 4),
        BlockSpec("conv5", 4, 2, transposed=True),
        BlockSpec("conv6", 2, 1, stride=2, transposed=True),
    )
    #: Names of :attr:`BLOCKS`, in order.
    BLOCK_NAMES: ClassVar[tuple[str, ...]] = tuple(b.name for b in BLOCKS)
    #: The final 3x3x3 conv (with bias) to one output channel.
    HEAD: ClassVar[str] = "prob0"
    #: The wiring, one ``(op, name)`` step at a time: ``("block", b)`` runs block ``b``;
    #: ``("keep", s)`` keeps the current tensor as skip ``s``; ``("add", s)`` adds skip ``s``
    #: (and forgets it); ``("head", HEAD)`` gives the logits.
    TOPOLOGY: ClassVar[tuple[tuple[str, str], ...]] = (
        ("block", "conv0"), ("block", "conv0a"), ("keep", "c0"),
        ("block", "conv1"), ("block", "conv2"), ("block", "conv2a"), ("keep", "c2"),
        ("block", "conv3"), ("block", "conv4"), ("block", "conv4a"),
        ("block", "conv5"), ("add", "c2"),
        ("block", "conv6"), ("add", "c0"),
        ("head", "prob0"),
    )
    #: Receptive-field radius of the network in H and W (px at the input resolution): an
    #: output pixel depends on input pixels at most this far away.
    RECEPTIVE_RADIUS = 17

    def __init__(self, in_channels: int = 16, base: int = 16) -> None:
        super().__init__()
        for spec in self.BLOCKS:
            width = {0: in_channels}.get(spec.c_in, spec.c_in * base)
            make = _DeconvBnReLU3d if spec.transposed else ConvBnReLU3d
            self.add_module(spec.name, make(width, spec.c_out * base, spec.stride))
        self.add_module(self.HEAD, Conv3d(base, 1, 3, padding=1))
        self.in_channels = in_channels

    def check_stats(self, stats: BatchNormStats) -> None:
        """``ValueError`` unless ``stats`` holds a ``(mean, var)`` pair of ``(C,)`` tensors,
        ``var >= 0``, for each block (``C`` its output channels)."""
        missing = [n for n in self.BLOCK_NAMES if n not in stats]
        if missing:
            raise ValueError(f"stats has no entry for blocks {missing}")
        for name in self.BLOCK_NAMES:
            c = getattr(self, name)[1].num_features
            pair = stats[name]
            if (len(pair) != 2 or any(not isinstance(t, torch.Tensor) or t.shape != (c,)
                                      for t in pair)):
                raise ValueError(f"stats[{name!r}] must be (mean, var) of shape ({c},)")

    def check_cost(self, cost: torch.Tensor) -> None:
        """``ValueError`` unless ``cost`` is ``(B, in_channels, M, H, W)`` with even ``M, H, W``."""
        check_shape(cost, "cost", ("B", self.in_channels, "M", "H", "W"))
        M, H, W = cost.shape[-3:]
        if M % 2 or H % 2 or W % 2:
            raise ValueError(
                f"cost volume needs even hypotheses, height and width for the stride-2 stage, "
                f"got M={M}, H={H}, W={W}"
            )

    @classmethod
    def run(cls, ops: RegularizerOps, inputs: list) -> Any:
        """Execute :attr:`TOPOLOGY` with ``ops``.

        Args:
            ops: the operations (:class:`RegularizerOps`).
            inputs: a one-element list holding the input; it is emptied, so the caller holds
                no reference and the input can be freed after the first block.

        Returns:
            What ``ops.head`` returns (the ``(B, M, H, W)`` logits).
        """
        x = inputs.pop()
        kept: dict[str, Any] = {}
        for op, name in cls.TOPOLOGY:
            if op == "block":
                x = ops.block(name, x)
            elif op == "keep":
                kept[name] = ops.keep(name, x)
            elif op == "add":
                x = ops.add(x, kept.pop(name))
            else:
                x = ops.head(x)
        return x

    def forward(self, cost: torch.Tensor, stats: BatchNormStats | None = None) -> torch.Tensor:
        """Logits ``(B, M, H, W)`` of a cost volume ``(B, C, M, H, W)``.

        Args:
            cost: the cost volume.
            stats: fixed statistics every BatchNorm normalises with instead of its own
                (batch statistics in training, running ones in eval); None: its own.
        """
        self.check_cost(cost)
        if stats is not None:
            self.check_stats(stats)
        return self.run(_ModuleOps(self, stats), [cost])
