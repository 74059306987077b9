"""Analytic test scenes for the network tests: a textured slanted plane seen by a small rig.

Images are rendered by ray casting every pixel centre onto the plane ``n . X = c`` and
evaluating a smooth texture at the hit point, so the ground-truth depth is exact.
"""

from __future__ import annotations

import math

import torch

from cvptools.geometry.camera import look_at


def rig(
    views: int,
    height: int,
    width: int,
    baseline: float = 3.0,
    distance: float = 10.0,
    focal: float | None = None,
    jitter: float = 0.0,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics ``(V, 3, 3)`` and extrinsics ``(V, 4, 4)`` (float64) of a ring rig.

    The reference sits at ``(0, 0, -distance)``; sources on a circle of radius ``baseline``
    around it, all looking at the origin.
    """
    g = torch.Generator().manual_seed(seed)
    f = float(width) if focal is None else focal
    Ks, Es = [], []
    for i in range(views):
        ang = 2 * math.pi * (i - 1) / max(views - 1, 1) + 0.3
        r = 0.0 if i == 0 else baseline * (1 + jitter * float(torch.rand(1, generator=g)))
        c = torch.tensor([r * math.cos(ang), r * math.sin(ang), -distance], dtype=torch.float64)
        Es.append(look_at(c, torch.zeros(3, dtype=torch.float64),
                          torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)))
        Ks.append(torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]],
                               dtype=torch.float64))
    return torch.stack(Ks), torch.stack(Es)


def texture(points: torch.Tensor) -> torch.Tensor:
    """Smooth RGB texture in [0, 1] of world points ``(..., 3)`` -> ``(..., 3)``."""
    x, y = points[..., 0], points[..., 1]
    base = (
        torch.sin(1.7 * x + 0.4 * y) + torch.sin(1.1 * y - 0.8 * x + 1.0)
        + 0.5 * torch.sin(2.9 * x + 2.3 * y + 2.0)
    )
    chans = [0.5 + 0.18 * base, 0.5 + 0.15 * torch.sin(2.1 * y + 0.5 * x), 0.5 + 0.12 * base
             * torch.cos(0.7 * x)]
    return torch.stack(chans, -1).clamp(0, 1)


def render_plane(
    K: torch.Tensor,
    E: torch.Tensor,
    height: int,
    width: int,
    normal: torch.Tensor,
    offset: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray-cast ``normal . X = offset`` into every pixel of each view (float64).

    Returns:
        images ``(V, 3, H, W)`` and depth ``(V, H, W)`` (camera z of the hit).
    """
    V = K.shape[0]
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    p = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3).T
    n = normal.double() / normal.double().norm()
    imgs, depths = [], []
    for i in range(V):
        R, t = E[i, :3, :3], E[i, :3, 3]
        ray_cam = torch.linalg.solve(K[i], p)
        ray_cam = ray_cam / ray_cam[2:3]  # camera z = 1 per unit of ray parameter
        ray = R.T @ ray_cam
        center = -R.T @ t
        s = (offset - n @ center) / (n @ ray)  # = camera depth since ray z = 1
        X = center[:, None] + s[None] * ray
        imgs.append(texture(X.T).T.reshape(3, height, width))
        depths.append(s.reshape(height, width))
    return torch.stack(imgs), torch.stack(depths)


def plane_sample(
    views: int = 3, height: int = 32, width: int = 40, batch: int = 1, **rig_kw
) -> dict[str, torch.Tensor]:
    """A float32 batch of the slanted-plane scene with its exact reference depth."""
    K, E = rig(views, height, width, **rig_kw)
    imgs, depth = render_plane(K, E, height, width, torch.tensor([0.25, -0.2, 1.0]), 0.0)
    return {
        "images": imgs.float().expand(batch, -1, -1, -1, -1).clone(),
        "intrinsics": K.float().expand(batch, -1, -1, -1).clone(),
        "extrinsics": E.float().expand(batch, -1, -1, -1).clone(),
        "depth": depth[0].float().expand(batch, -1, -1).clone(),
        "depth_min": torch.full((batch,), 7.0),
        "depth_max": torch.full((batch,), 13.0),
    }


def calibrate(net: torch.nn.Module, args: list[torch.Tensor], seed: int = 0) -> torch.nn.Module:
    """Scale-preserving random weights with BatchNorm statistics of ``args``; eval mode.

    PyTorch's default init shrinks activations layer by layer (the regulariser's logits of a
    default-initialised network vary by ~1e-7, so its softmax is flat and any precision looks
    exact). Kaiming-normal convs and BatchNorm running statistics taken from one forward pass
    give unit-scale activations and decisive probabilities, like a trained network.
    """
    torch.manual_seed(seed)
    for m in net.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d, torch.nn.ConvTranspose3d)):
            torch.nn.init.kaiming_normal_(m.weight, a=0.1, nonlinearity="leaky_relu")
            if m.bias is not None:
                torch.nn.init.zeros_(m.bias)
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None  # cumulative average: the one batch's statistics
    net.train()
    with torch.no_grad():
        net(*args)
    return net.eval()
