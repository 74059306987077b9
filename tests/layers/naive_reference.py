"""Naive float64 references for the layer tests.

Everything here is written with explicit loops over views and hypotheses and plain matrix
algebra (``torch.linalg.inv``, ``R X + t``, hand-written bilinear interpolation), so the
tests compare the layers against a truth that does not go through :mod:`cvptools.geometry`
(only the :class:`~cvptools.geometry.camera.Camera` container is shared).
"""

from __future__ import annotations

import math

import torch

from cvptools.geometry.camera import Camera, look_at


def make_rig(
    seed: int,
    views: int,
    sizes: list[tuple[int, int]],
    batch: int = 1,
    distance: float = 10.0,
    spread: float = 2.5,
    focal: float = 12.0,
) -> Camera:
    """``(batch, views)`` float64 cameras looking at the origin from ``z < 0``.

    Every view of image size ``sizes[i]`` = ``(H_i, W_i)``; returns one :class:`Camera` per
    view in a list when the sizes differ (a Camera holds one image size), else one stacked.
    """
    g = torch.Generator().manual_seed(seed)
    cams = []
    for i, (h, w) in enumerate(sizes[:views]):
        Ks, Es = [], []
        for _ in range(batch):
            off = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 2 * spread
            if i == 0:
                off = off * 0.2
            center = torch.tensor([0.0, 0.0, -distance], dtype=torch.float64) + off
            target = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 0.5
            roll = float(torch.rand(1, generator=g)) * 0.3 - 0.15
            down = torch.tensor([-math.sin(roll), math.cos(roll), 0.0], dtype=torch.float64)
            Es.append(look_at(center, target, down))
            f = focal * (0.9 + 0.2 * float(torch.rand(1, generator=g)))
            cx = (w - 1) / 2 + float(torch.rand(1, generator=g)) - 0.5
            cy = (h - 1) / 2 + float(torch.rand(1, generator=g)) - 0.5
            Ks.append(
                torch.tensor([[f, 0.0, cx], [0.0, f * 1.02, cy], [0.0, 0.0, 1.0]],
                             dtype=torch.float64)
            )
        cams.append(Camera(torch.stack(Ks), torch.stack(Es), h, w))
    return cams


def naive_project(
    ref: Camera, src: Camera, b: int, depth: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source pixel ``(u, v)`` and source depth of every reference pixel at ``depth (H, W)``.

    Unproject ``d K_0^-1 (u, v, 1)``, to world by ``R_0^T (X - t_0)``, into the source by
    ``R_i X + t_i`` and ``K_i``; all float64, batch element ``b``.
    """
    H, W = ref.height, ref.width
    K0 = ref.intrinsics[b].double()
    R0, t0 = ref.extrinsics[b, :3, :3].double(), ref.extrinsics[b, :3, 3].double()
    Ki = src.intrinsics[b].double()
    Ri, ti = src.extrinsics[b, :3, :3].double(), src.extrinsics[b, :3, 3].double()
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
        indexing="ij",
    )
    p = torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)
    rays = torch.linalg.inv(K0) @ p
    rays = rays / rays[2:3]
    X_cam = rays * depth.reshape(1, -1).double()
    X_world = R0.T @ (X_cam - t0[:, None])
    X_src = Ri @ X_world + ti[:, None]
    q = Ki @ X_src
    z = X_src[2]
    return (q[0] / q[2]).reshape(H, W), (q[1] / q[2]).reshape(H, W), z.reshape(H, W)


def naive_bilinear(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of ``image (C, Hs, Ws)`` at pixel positions ``u, v (H, W)``; 0 outside."""
    C, Hs, Ws = image.shape
    x0, y0 = torch.floor(u), torch.floor(v)
    out = torch.zeros(C, *u.shape, dtype=torch.float64)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            w = (1 - (u - xi).abs()) * (1 - (v - yi).abs())
            inside = (xi >= 0) & (xi <= Ws - 1) & (yi >= 0) & (yi <= Hs - 1)
            xc = xi.clamp(0, Ws - 1).long()
            yc = yi.clamp(0, Hs - 1).long()
            vals = image.double()[:, yc, xc]
            out += torch.where(inside, w, torch.zeros_like(w)) * vals
    return out


def naive_warp(
    src_feature: torch.Tensor, ref: Camera, src: Camera, b: int, depth: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warped features ``(C, H, W)`` and validity ``(H, W)`` of one view at one depth map."""
    u, v, z = naive_project(ref, src, b, depth)
    finite = torch.isfinite(u) & torch.isfinite(v)
    valid = (
        (z > 1e-6) & finite & (u >= 0) & (u <= src.width - 1) & (v >= 0) & (v <= src.height - 1)
    )
    u = torch.where(finite, u, torch.full_like(u, -1e4))
    v = torch.where(finite, v, torch.full_like(v, -1e4))
    warped = naive_bilinear(src_feature, u, v)
    return torch.where(valid, warped, torch.zeros_like(warped)), valid


def naive_variance(
    ref_feature: torch.Tensor,
    src_features: list[torch.Tensor],
    ref: Camera,
    srcs: list[Camera],
    b: int,
    hypotheses: torch.Tensor,
) -> torch.Tensor:
    """The masked variance ``(C, M, H, W)`` by loops over hypotheses and views (two-pass).

    Per pixel and hypothesis the views that see it (the reference always) are averaged:
    ``mean = sum_{i in S} f_i / |S|``, ``var = sum_{i in S} (f_i - mean)^2 / |S|``.
    """
    C, H, W = ref_feature.shape
    M = hypotheses.shape[0]
    out = torch.zeros(C, M, H, W, dtype=torch.float64)
    for m in range(M):
        d = hypotheses[m]
        depth = d.expand(H, W) if d.dim() == 0 else d
        feats = [ref_feature.double()]
        masks = [torch.ones(H, W, dtype=torch.bool)]
        for f, cam in zip(src_features, srcs):
            w, ok = naive_warp(f, ref, cam, b, depth)
            feats.append(w)
            masks.append(ok)
        n = torch.stack(masks).double().sum(0)
        mean = sum(torch.where(k, f, torch.zeros_like(f)) for f, k in zip(feats, masks)) / n
        var = sum(
            torch.where(k, (f - mean) ** 2, torch.zeros_like(f)) for f, k in zip(feats, masks)
        ) / n
        out[:, m] = var
    return out
