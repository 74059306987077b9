"""The 3D regulariser: parameter count, wiring (a functional re-derivation) and size checks."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from naive_reference import randomise_batchnorm

from cvptools.layers import CostRegularization3D


def _reference_forward(net, x):
    """The DESIGN.md sec. 2 table written with functional ops on the module's weights."""

    def bn_relu(y, bn):
        y = F.batch_norm(y, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0,
                         bn.eps)
        return F.relu(y)

    def block(name, y, stride=1):
        seq = getattr(net, name)
        return bn_relu(F.conv3d(y, seq[0].weight, None, stride, 1), seq[1])

    def deconv(name, y, stride):
        seq = getattr(net, name)
        y = F.conv_transpose3d(y, seq[0].weight, None, stride, 1, output_padding=stride - 1)
        return bn_relu(y, seq[1])

    c0 = block("conv0a", block("conv0", x))
    c2 = block("conv2a", block("conv2", block("conv1", c0, stride=2)))
    c4 = block("conv4a", block("conv4", block("conv3", c2)))
    c5 = deconv("conv5", c4, 1) + c2
    c6 = deconv("conv6", c5, 2) + c0
    return F.conv3d(c6, net.prob0.weight, net.prob0.bias, 1, 1)[:, 0]


def test_parameter_count():
    net = CostRegularization3D()
    n = sum(p.numel() for p in net.parameters())
    # Hand count: 3x3x3 kernels (27 cin cout), BN weight+bias (2 c), prob0 bias 1.
    convs = [(16, 16), (16, 16), (16, 32), (32, 32), (32, 32), (32, 64), (64, 64), (64, 64),
             (64, 32), (32, 16)]
    hand = sum(27 * a * b + 2 * b for a, b in convs) + 27 * 16 + 1
    assert n == hand == 429_713


def test_forward_matches_functional_table():
    torch.manual_seed(0)
    net = CostRegularization3D().double().eval()
    randomise_batchnorm(net)
    x = torch.randn(2, 16, 4, 6, 8, dtype=torch.float64)
    with torch.no_grad():
        got = net(x)
        want = _reference_forward(net, x)
    assert got.shape == (2, 4, 6, 8)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-9)


def test_other_widths():
    net = CostRegularization3D(in_channels=8, base=4).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 8, 2, 4, 6))
    assert out.shape == (1, 2, 4, 6)


@pytest.mark.parametrize("shape", [(3, 4, 6), (4, 5, 6), (4, 4, 7)])
def test_odd_sizes_are_refused(shape):
    net = CostRegularization3D()
    with pytest.raises(ValueError, match="even"):
        net(torch.zeros(1, 16, *shape))


def test_wrong_channels_name_the_argument():
    with pytest.raises(ValueError, match="cost"):
        CostRegularization3D()(torch.zeros(1, 8, 4, 4, 4))
