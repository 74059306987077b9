"""The 3D convolutions keep a correct weight gradient under CPU bfloat16 autocast.

torch 2.13's oneDNN bf16 Conv3d backward breaks the weight gradient on these shapes (NaN and
~1e35 entries); the truth here is the float64 gradient of the same bf16-rounded operands.
"""

from __future__ import annotations

import pytest
import torch

from cvptools.layers._bf16_conv3d import Conv3d, ConvTranspose3d
from cvptools.layers.regularization import CostRegularization3D

CASES = [  # (module, input shape): the shapes of a 160x128 training sample's residual level
    (lambda: Conv3d(32, 32, 3, padding=1, bias=False), (2, 32, 4, 64, 80)),
    (lambda: Conv3d(16, 32, 3, stride=2, padding=1, bias=False), (2, 16, 8, 128, 160)),
    (lambda: ConvTranspose3d(32, 16, 3, stride=2, padding=1, output_padding=1, bias=False),
     (2, 32, 4, 64, 80)),
    (lambda: Conv3d(16, 1, 3, padding=1), (2, 16, 8, 32, 40)),
]


def _rel(a: torch.Tensor, ref: torch.Tensor) -> float:
    return float((a.double() - ref).abs().max() / ref.abs().max())


@pytest.mark.parametrize("make,shape", CASES)
def test_bf16_autocast_gradients_match_float64(make, shape):
    torch.manual_seed(0)
    conv = make()
    x = torch.randn(*shape).bfloat16().float().requires_grad_()
    with torch.no_grad():
        conv.weight.copy_(conv.weight.bfloat16().float())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv(x)
    assert y.dtype == torch.bfloat16
    g = torch.randn_like(y, dtype=torch.float32).bfloat16()
    y.backward(g)
    # truth: the same operation in float64 on the same (bf16-exact) values
    ref = make().double()
    ref.load_state_dict(conv.state_dict())
    xd = x.detach().double().requires_grad_()
    ref(xd).backward(g.double())
    assert torch.isfinite(conv.weight.grad).all()
    assert _rel(conv.weight.grad, ref.weight.grad) < 1e-5  # accumulated in float32
    assert _rel(x.grad, xd.grad) < 2e-2  # bfloat16 input gradient
    if conv.bias is not None:
        assert _rel(conv.bias.grad, ref.bias.grad) < 1e-5
    # the forward is autocast's own bf16 convolution
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        plain = super(type(conv), conv).forward(x)
    torch.testing.assert_close(y.float(), plain.float(), rtol=0, atol=0)


def test_plain_path_outside_bf16_autocast():
    torch.manual_seed(1)
    conv = Conv3d(4, 5, 3, padding=1)
    x = torch.randn(1, 4, 4, 6, 6, dtype=torch.float64, requires_grad=True)
    conv = conv.double()
    assert torch.autograd.gradcheck(conv, (x,))


def test_regulariser_bf16_training_gradients_are_finite():
    torch.manual_seed(2)
    reg = CostRegularization3D(16).train()
    cost = torch.randn(2, 16, 8, 64, 80)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = reg(cost)
    out.float().square().mean().backward()
    for name, p in reg.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
