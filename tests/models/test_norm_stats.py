"""``CVPConfig.norm_stats="volume"``: eval-mode BatchNorm with each cost volume's statistics."""

import copy
import dataclasses

import pytest
import torch

from cvptools.engine import resolve_engine
from cvptools.models import CVPConfig, CVPMVSNet


@pytest.fixture()
def net():
    torch.manual_seed(0)
    cfg = CVPConfig(levels=2, coarse_planes=8, residual_hypotheses=4,
                    feature_channels=(8, 8, 16), norm_stats="volume")
    n = CVPMVSNet(cfg)
    for m in n.modules():  # non-trivial running statistics, so the two modes differ
        if isinstance(m, torch.nn.BatchNorm3d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
    return n.eval()


def _volume_stats(net, cost):
    """The regulariser with per-volume statistics, as the model runs it in eval mode."""
    engine = resolve_engine("auto", cost.device)
    return engine.regularize(net.regularizer, cost, volume_stats=True)


def test_volume_stats_match_train_mode_batchnorm_per_sample(net):
    cost = torch.rand(2, 16, 8, 8, 10)
    with torch.no_grad():
        got = _volume_stats(net, cost)
        ref = copy.deepcopy(net.regularizer).train()
        want = torch.cat([ref(c[None]) for c in cost])
        running = net.regularizer(cost)  # plain eval: running statistics
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert (got - running).abs().max() > 1e-3


def test_volume_stats_leave_module_state_untouched(net):
    before = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        _volume_stats(net, torch.rand(1, 16, 8, 8, 10))
    after = net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not net.regularizer.training
    momenta = {m.momentum for m in net.regularizer.modules()
               if isinstance(m, torch.nn.BatchNorm3d)}
    assert momenta == {0.1}


def test_volume_stats_are_per_sample(net):
    cost = torch.rand(2, 16, 8, 8, 10)
    with torch.no_grad():
        both = _volume_stats(net, cost)
        first = _volume_stats(net, cost[:1])
    torch.testing.assert_close(both[:1], first, rtol=1e-5, atol=1e-5)


def test_norm_stats_validated_and_round_trips():
    with pytest.raises(ValueError, match="norm_stats"):
        CVPConfig(norm_stats="batch")
    cfg = CVPConfig(norm_stats="volume")
    assert CVPConfig.from_dict(cfg.to_dict()) == cfg
    assert dataclasses.replace(cfg, norm_stats="running").norm_stats == "running"


def test_upsampling_validated_and_round_trips():
    with pytest.raises(ValueError, match="upsampling"):
        CVPConfig(upsampling="nearest")
    cfg = CVPConfig(upsampling="select")
    assert CVPConfig.from_dict(cfg.to_dict()) == cfg
    assert CVPConfig().upsampling == "bicubic"  # the paper's, unless asked
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="propagation_passes"):
            CVPConfig(propagation_passes=bad)
    cfg = CVPConfig(upsampling="select", propagation_passes=3)
    assert CVPConfig.from_dict(cfg.to_dict()) == cfg
    for bad in (0, -2, 2.0, True):
        with pytest.raises(ValueError, match="selection_views"):
            CVPConfig(selection_views=bad)
    cfg = CVPConfig(upsampling="select", selection_views=6)
    assert CVPConfig.from_dict(cfg.to_dict()) == cfg
    assert CVPConfig().selection_views == 4


def test_select_upsampling_runs_in_training_and_inference(net):
    """The selection path of the network: autograd reaches the weights; eval runs."""
    net = CVPMVSNet(dataclasses.replace(net.config, upsampling="select", norm_stats="running"))
    torch.manual_seed(1)
    B, V, H, W = 1, 3, 32, 40
    images = torch.rand(B, V, 3, H, W)
    K = torch.tensor([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]]).expand(B, V, 3, 3)
    E = torch.eye(4).repeat(B, V, 1, 1)
    E[:, 1, 0, 3], E[:, 2, 1, 3] = -2.0, 2.0
    dmin, dmax = torch.tensor([50.0]), torch.tensor([150.0])
    net.train()
    out = net(images, K, E, dmin, dmax)
    out.depth.mean().backward()
    assert net.feature_net.layers[0].weight.grad is not None
    net.eval()
    with torch.no_grad():
        assert torch.isfinite(net(images, K, E, dmin, dmax).depth).all()
