"""The layers compose into other depth networks: a one-level plane-sweep network."""

from __future__ import annotations

import torch
from cvp_scenes import plane_sample
from torch import nn

from cvptools.geometry.camera import Camera
from cvptools.layers import DepthRegression, VarianceCostVolume, plane_hypotheses


class TinyPlaneSweep(nn.Module):
    """2-layer 2D features, variance cost, a 2-layer 3D CNN, soft-argmax over planes."""

    def __init__(self, planes: int = 16) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 4, 3, padding=1)
        )
        self.cost = VarianceCostVolume()
        self.regularize = nn.Sequential(
            nn.Conv3d(4, 4, 3, padding=1), nn.ReLU(), nn.Conv3d(4, 1, 3, padding=1)
        )
        self.regress = DepthRegression()
        self.planes = planes

    def forward(self, images, intrinsics, extrinsics, depth_min, depth_max):
        B, V, _, H, W = images.shape
        cams = Camera(intrinsics, extrinsics, H, W)
        f = self.features(images.flatten(0, 1)).view(B, V, -1, H, W)
        hyp = plane_hypotheses(depth_min, depth_max, self.planes)
        cost = self.cost(f[:, 0], f[:, 1:], cams.view(0), cams[:, 1:], hyp)
        logits = self.regularize(cost).squeeze(1)
        return self.regress(logits, hyp)


def test_a_different_network_runs_and_learns():
    torch.manual_seed(0)
    s = plane_sample(views=3, height=16, width=20)
    net = TinyPlaneSweep()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    args = [s[k] for k in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")]
    losses = []
    for _ in range(40):
        depth, conf, prob = net(*args)
        loss = (depth - s["depth"]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert depth.shape == (1, 16, 20) and prob.shape == (1, 16, 16, 20)
    assert bool(((conf >= 0) & (conf <= 1 + 1e-6)).all())
    torch.testing.assert_close(prob.sum(1), torch.ones(1, 16, 20))
    assert min(losses[-5:]) < 0.3 * losses[0], losses
