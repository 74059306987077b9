"""3D convolutions whose weight gradients stay correct under CPU bfloat16 autocast.

torch 2.13's oneDNN bfloat16 ``Conv3d`` / ``ConvTranspose3d`` backward returns a broken
*weight* gradient for some shapes on CPU: on a ``(2, 32, 4, 64, 80)`` input (the residual
levels of a 160x128 training sample) about 30% of its entries are NaN and the finite rest is
off by up to 1e35, so a NaN check alone cannot catch it. The input gradient is correct. Here
the forward and the input gradient stay in bfloat16 (the speed of autocast) and the weight
gradient is computed in float32 from the same bfloat16 operands. Outside CPU bfloat16
autocast with gradients these layers are plain :class:`torch.nn.Conv3d` /
:class:`torch.nn.ConvTranspose3d` (same parameters and state-dict keys).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["Conv3d", "ConvTranspose3d"]


def _needs_safe_path(x: torch.Tensor, weight: torch.Tensor) -> bool:
    return (
        x.device.type == "cpu"
        and torch.is_grad_enabled()
        and (x.requires_grad or weight.requires_grad)
        and torch.is_autocast_enabled("cpu")
        and torch.get_autocast_dtype("cpu") == torch.bfloat16
    )


class _Bf16Conv3dFunction(torch.autograd.Function):
    """bfloat16 3D (transposed) convolution with a float32 weight gradient."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, output_padding, transposed):
        xb = x.to(torch.bfloat16)
        wb = weight.to(torch.bfloat16)
        bb = None if bias is None else bias.to(torch.bfloat16)
        ctx.save_for_backward(xb, wb)
        ctx.conf = (stride, padding, output_padding, transposed)
        ctx.dtypes = (x.dtype, weight.dtype, None if bias is None else bias.dtype)
        with torch.autocast("cpu", enabled=False):
            if transposed:
                return F.conv_transpose3d(xb, wb, bb, stride, padding, output_padding)
            return F.conv3d(xb, wb, bb, stride, padding)

    @staticmethod
    def backward(ctx, grad):
        xb, wb = ctx.saved_tensors
        stride, padding, output_padding, transposed = ctx.conf
        args = (None, stride, padding, (1, 1, 1), transposed, output_padding, 1)
        gx = gw = gb = None
        with torch.autocast("cpu", enabled=False):
            if ctx.needs_input_grad[0]:
                gx = torch.ops.aten.convolution_backward(
                    grad.to(torch.bfloat16), xb, wb, *args, (True, False, False))[0]
                gx = gx.to(ctx.dtypes[0])
            if ctx.needs_input_grad[1]:
                gw = torch.ops.aten.convolution_backward(
                    grad.float(), xb.float(), wb.float(), *args, (False, True, False))[1]
                gw = gw.to(ctx.dtypes[1])
            if ctx.needs_input_grad[2]:
                gb = grad.float().sum((0, 2, 3, 4)).to(ctx.dtypes[2])
        return gx, gw, gb, None, None, None, None


class Conv3d(nn.Conv3d):
    """:class:`torch.nn.Conv3d` with a correct weight gradient under CPU bfloat16 autocast.

    Shapes and arguments as :class:`torch.nn.Conv3d`: input ``(B, C_in, D, H, W)``, output
    ``(B, C_out, D', H', W')``. The safe path covers groups 1, dilation 1, numeric padding
    with ``padding_mode="zeros"``; anything else falls back to the parent.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (_needs_safe_path(x, self.weight) and self.groups == 1
                and self.padding_mode == "zeros" and self.dilation == (1, 1, 1)
                and not isinstance(self.padding, str)):
            return _Bf16Conv3dFunction.apply(x, self.weight, self.bias, self.stride,
                                             self.padding, (0, 0, 0), False)
        return super().forward(x)


class ConvTranspose3d(nn.ConvTranspose3d):
    """:class:`torch.nn.ConvTranspose3d` with a correct weight gradient under CPU bfloat16
    autocast. Shapes as the parent; the safe path covers groups 1, dilation 1 and no
    ``output_size``."""

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        if (output_size is None and _needs_safe_path(x, self.weight) and self.groups == 1
                and self.dilation == (1, 1, 1) and self.padding_mode == "zeros"):
            return _Bf16Conv3dFunction.apply(x, self.weight, self.bias, self.stride,
                                             self.padding, self.output_padding, True)
        return super().forward(x, output_size)
