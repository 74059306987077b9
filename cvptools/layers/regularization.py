"""The multi-scale 3D CNN that turns a cost volume into one logit per hypothesis."""

from __future__ import annotations

import torch
from torch import nn

from cvptools._validation import check_shape

__all__ = ["ConvBnReLU3d", "CostRegularization3D"]


class ConvBnReLU3d(nn.Sequential):
    """``Conv3d`` (no bias) + ``BatchNorm3d`` + ``ReLU``; 3x3x3, padding 1."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__(
            nn.Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class _DeconvBnReLU3d(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__(
            nn.ConvTranspose3d(
                in_channels, out_channels, 3, stride=stride, padding=1,
                output_padding=stride - 1, bias=False,
            ),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class CostRegularization3D(nn.Module):
    """The released CVP-MVSNet regulariser (DESIGN.md sec. 2), shared by all pyramid levels.

    An encoder-decoder with one stride-2 stage and two skip connections; the output is one
    logit per hypothesis (softmax over hypotheses gives the probability volume). With the
    default ``base=16`` it has the released 429,713 parameters.

    Args:
        in_channels: cost-volume channels ``C`` (the feature dimension, 16).
        base: width of the first stage (16); stages use ``base``, ``2 base``, ``4 base``.

    Shape:
        ``(B, C, M, H, W)`` -> logits ``(B, M, H, W)``; ``M``, ``H``, ``W`` must be even.
    """

    def __init__(self, in_channels: int = 16, base: int = 16) -> None:
        super().__init__()
        b1, b2, b4 = base, 2 * base, 4 * base
        self.conv0 = ConvBnReLU3d(in_channels, b1)
        self.conv0a = ConvBnReLU3d(b1, b1)
        self.conv1 = ConvBnReLU3d(b1, b2, stride=2)
        self.conv2 = ConvBnReLU3d(b2, b2)
        self.conv2a = ConvBnReLU3d(b2, b2)
        self.conv3 = ConvBnReLU3d(b2, b4)
        self.conv4 = ConvBnReLU3d(b4, b4)
        self.conv4a = ConvBnReLU3d(b4, b4)
        self.conv5 = _DeconvBnReLU3d(b4, b2, stride=1)
        self.conv6 = _DeconvBnReLU3d(b2, b1, stride=2)
        self.prob0 = nn.Conv3d(b1, 1, 3, padding=1)
        self.in_channels = in_channels

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        """Logits ``(B, M, H, W)`` of a cost volume ``(B, C, M, H, W)``."""
        check_shape(cost, "cost", ("B", self.in_channels, "M", "H", "W"))
        M, H, W = cost.shape[-3:]
        if M % 2 or H % 2 or W % 2:
            raise ValueError(
                f"cost volume needs even hypotheses, height and width for the stride-2 stage, "
                f"got M={M}, H={H}, W={W}"
            )
        c0 = self.conv0a(self.conv0(cost))
        c2 = self.conv2a(self.conv2(self.conv1(c0)))
        x = self.conv4a(self.conv4(self.conv3(c2)))
        # In-place skip additions save memory in inference, but autograd needs the ReLU outputs.
        inplace = not torch.is_grad_enabled()
        x = self.conv5(x)
        x = x.add_(c2) if inplace else x + c2
        del c2
        x = self.conv6(x)
        x = x.add_(c0) if inplace else x + c0
        del c0
        return self.prob0(x).squeeze(1)
