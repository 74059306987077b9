"""The 3D regulariser: parameter count, wiring (a functional re-derivation) and size checks."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from nets import randomise_batchnorm

from cvptools.layers import CostRegularization3D


def _reference_forward(net, x):
    """The docs/design.md sec. 2 table written with functional ops on the module's weights."""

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


def test_definition_names_and_state_dict_keys():
    """The topology is data: the block names in order, the head, and the released state-dict
    keys (``conv0.0.weight``, ``conv0.1.running_mean``, ``conv5.0.weight``, ``prob0.bias``)."""
    R = CostRegularization3D
    assert R.BLOCK_NAMES == ("conv0", "conv0a", "conv1", "conv2", "conv2a", "conv3", "conv4",
                             "conv4a", "conv5", "conv6")
    assert R.HEAD == "prob0"
    assert tuple(n for op, n in R.TOPOLOGY if op == "block") == R.BLOCK_NAMES
    assert R.TOPOLOGY[-1] == ("head", "prob0")
    bn = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    want = [k for n in R.BLOCK_NAMES for k in [f"{n}.0.weight"] + [f"{n}.1.{p}" for p in bn]]
    assert list(R().state_dict()) == want + ["prob0.weight", "prob0.bias"]
    net = R()
    assert [type(getattr(net, n)[0]).__name__ for n in R.BLOCK_NAMES] == (
        ["Conv3d"] * 8 + ["ConvTranspose3d"] * 2)
    assert net.conv1[0].stride == net.conv6[0].stride == (2, 2, 2)
    assert net.conv6[0].output_padding == (2 - 1,) * 3


def test_run_wires_the_topology_through_abstract_ops():
    """``run`` is the one interpreter of TOPOLOGY: a recording set of ops sees every step in
    order, the skips handed back to ``add`` as ``keep`` returned them."""
    calls = []

    class Record:
        def block(self, name, x):
            calls.append(("block", name, x))
            return name

        def keep(self, name, x):
            calls.append(("keep", name, x))
            return f"kept {x}"

        def add(self, x, kept):
            calls.append(("add", x, kept))
            return f"{x}+"

        def head(self, x):
            calls.append(("head", x))
            return "logits"

    inputs = ["cost"]
    assert CostRegularization3D.run(Record(), inputs) == "logits" and inputs == []
    assert calls == [
        ("block", "conv0", "cost"), ("block", "conv0a", "conv0"), ("keep", "c0", "conv0a"),
        ("block", "conv1", "conv0a"), ("block", "conv2", "conv1"), ("block", "conv2a", "conv2"),
        ("keep", "c2", "conv2a"), ("block", "conv3", "conv2a"), ("block", "conv4", "conv3"),
        ("block", "conv4a", "conv4"), ("block", "conv5", "conv4a"),
        ("add", "conv5", "kept conv2a"), ("block", "conv6", "conv5+"),
        ("add", "conv6", "kept conv0a"), ("head", "conv6+"),
    ]


def test_inference_forward_equals_the_autograd_forward():
    """The plain forward adds skips in place with autograd off: the same bits."""
    torch.manual_seed(3)
    net = randomise_batchnorm(CostRegularization3D().eval(), 3)
    x = torch.randn(1, 16, 4, 8, 10)
    with torch.no_grad():
        fast = net(x)
    assert torch.equal(fast, net(x).detach())
