"""The network can learn: overfitting one analytic slanted-plane sample."""

from __future__ import annotations

import pytest
import torch
from cvp_scenes import plane_sample

from cvptools.losses import multilevel_depth_loss
from cvptools.models import CVPConfig, CVPMVSNet


@pytest.mark.slow
def test_overfits_a_slanted_plane_below_a_quarter_of_the_finest_spacing():
    torch.manual_seed(0)
    s = plane_sample(views=3, height=32, width=40)
    args = [s[k] for k in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")]
    net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=16, feature_channels=(8, 8, 8)))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    first = None
    for _ in range(80):
        out = net(*args)
        loss = multilevel_depth_loss(out.depths, s["depth"])
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        out = net(*args)
    err = (out.depth - s["depth"]).abs().mean()
    spacing = (out.search_ranges[0].span / net.config.residual_hypotheses).mean()
    # Spacing of the finest hypotheses: about 0.5 px of epipolar displacement.
    assert 0.2 < float(spacing) < 1.0
    assert float(err) < 0.25 * float(spacing), (float(err), float(spacing))
    assert float(loss.detach()) < 0.1 * first
