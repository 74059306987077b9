"""No history effects: a failed capability probe changes nothing for later forwards.

The model cases run twice in one process, before and after a forward whose fast-path
capability probe is forced to fail; the outputs after equal those before bit for bit, and the
forward in between (plain modules, with a warning) agrees to float rounding.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from cvp_scenes import calibrate, plane_sample

from cvptools.engine import OneDNNProbe, fastconv, resolve_engine
from cvptools.models import CVPConfig, CVPMVSNet

CASES = {
    "paper, 2 levels": {"levels": 2, "coarse_planes": 16},
    "volume statistics, select": {
        "levels": 2, "coarse_planes": 16, "norm_stats": "volume", "upsampling": "select",
    },
    "released numerics": {"levels": 2, "coarse_planes": 16, "legacy": True},
}


def _net(kw: dict, sample: dict) -> CVPMVSNet:
    net = CVPMVSNet(CVPConfig(**kw))
    args = [sample[k] for k in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")]
    return calibrate(net, args)


def _run(net: CVPMVSNet, sample: dict) -> list[torch.Tensor]:
    args = [sample[k] for k in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")]
    with torch.no_grad():
        out = net(*args)
    return out.depths + out.confidences + out.logits


@pytest.mark.skipif(
    resolve_engine("auto", torch.device("cpu")).name != "fast",
    reason="the fast CPU engine is not available here (its probe failed)",
)
def test_outputs_do_not_depend_on_a_failed_probe(monkeypatch):
    sample = plane_sample(views=3, height=32, width=40)
    nets = {name: _net(kw, sample) for name, kw in CASES.items()}
    before = {name: _run(net, sample) for name, net in nets.items()}
    with monkeypatch.context() as m:
        m.setattr(fastconv, "probe_onednn", lambda: OneDNNProbe(False, "mkldnn op", "forced"))
        assert resolve_engine("plain", torch.device("cpu")).name == "plain"
        with pytest.warns(RuntimeWarning, match="forced"):
            assert resolve_engine("auto", torch.device("cpu")).name == "plain"
        with pytest.raises(ValueError, match="engine"):
            resolve_engine("fast", torch.device("cpu"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            during = {name: _run(net, sample) for name, net in nets.items()}
    after = {name: _run(net, sample) for name, net in nets.items()}
    for name in CASES:
        for a, b, c in zip(before[name], during[name], after[name], strict=True):
            assert torch.equal(a, c), name  # no history: bit-identical
            assert torch.allclose(a, b, rtol=1e-3, atol=1e-3), name  # plain path: rounding
