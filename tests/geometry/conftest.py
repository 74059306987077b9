"""Shared fixtures for the geometry tests: random look-at rigs and analytic ray-cast scenes.

The helpers here compute geometry with plain matrix algebra (``torch.linalg.solve``, explicit
``R X + t``) so the tests have a truth that does not go through the code under test.
Fixtures return factories so a test can build as many rigs / images as it needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch

from cvptools.geometry.camera import Camera, look_at


def _uniform(g: torch.Generator, lo: float, hi: float, n: int = 1) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)


def random_rig(
    seed: int,
    views: int = 3,
    batch: int = 1,
    dtype: torch.dtype = torch.float64,
    height: int = 48,
    width: int = 64,
    spread_deg: float = 20.0,
    distance: tuple[float, float] = (500.0, 900.0),
    skew: float = 0.0,
) -> tuple[Camera, torch.Tensor]:
    """A ``(batch, views)`` look-at rig around a target near the world origin.

    Cameras sit ``distance`` units from the target, on the ``z < 0`` side, within ``spread_deg``
    of the ``-z`` axis, with a random roll of up to 10 degrees, so all of them see the plane
    ``z = 0`` from the same side. ``K`` has ``fx ~ fy`` in ``[80, 200]`` and the principal point
    within 2 px of the image centre.

    Returns:
        The cameras and the targets ``(batch, 3)``.
    """
    g = torch.Generator().manual_seed(seed)
    Ks, Es, targets = [], [], []
    for _ in range(batch):
        target = torch.cat([_uniform(g, -20, 20, 2), torch.zeros(1, dtype=torch.float64)])
        Kb, Eb = [], []
        for _ in range(views):
            theta = math.radians(float(_uniform(g, 0.0, spread_deg)))
            phi = float(_uniform(g, 0.0, 2 * math.pi))
            direction = torch.tensor(
                [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                 -math.cos(theta)], dtype=torch.float64,
            )
            center = target + float(_uniform(g, *distance)) * direction
            roll = math.radians(float(_uniform(g, -10.0, 10.0)))
            down = torch.tensor([-math.sin(roll), math.cos(roll), 0.0], dtype=torch.float64)
            Eb.append(look_at(center, target, down))
            fx = float(_uniform(g, 80.0, 200.0))
            fy = fx * float(_uniform(g, 0.97, 1.03))
            cx = (width - 1) / 2 + float(_uniform(g, -2.0, 2.0))
            cy = (height - 1) / 2 + float(_uniform(g, -2.0, 2.0))
            Kb.append(torch.tensor([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
                                   dtype=torch.float64))
        Ks.append(torch.stack(Kb))
        Es.append(torch.stack(Eb))
        targets.append(target)
    cams = Camera(torch.stack(Ks).to(dtype), torch.stack(Es).to(dtype), height, width)
    return cams, torch.stack(targets).to(dtype)


def rectified_pair(
    focal: float, baseline: float, height: int, width: int, dtype: torch.dtype = torch.float64,
    batch: int = 1,
) -> tuple[Camera, Camera]:
    """Rectified stereo: reference at the origin, source centre at ``(baseline, 0, 0)``.

    A reference pixel ``u`` at depth ``d`` lands at ``u - focal * baseline / d`` in the source.
    """
    K = torch.tensor(
        [[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]],
        dtype=dtype,
    ).expand(batch, 3, 3)
    E_ref = torch.eye(4, dtype=dtype).expand(batch, 4, 4)
    E_src = torch.eye(4, dtype=dtype).repeat(batch, 1, 1)
    E_src[:, 0, 3] = -baseline
    return Camera(K, E_ref, height, width), Camera(K, E_src, height, width)


def pixel_rays(cam: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres ``(B, 3)`` and world ray directions ``(B, H, W, 3)`` with camera-frame z = 1.

    Computed with ``torch.linalg.solve`` on ``K`` and ``R^T``, not with :class:`Camera` methods.
    """
    K = cam.intrinsics.double()
    R = cam.extrinsics[..., :3, :3].double()
    t = cam.extrinsics[..., :3, 3].double()
    v, u = torch.meshgrid(
        torch.arange(cam.height, dtype=torch.float64),
        torch.arange(cam.width, dtype=torch.float64),
        indexing="ij",
    )
    p = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3).T  # (3, HW)
    ray_cam = torch.linalg.solve(K, p.expand(*K.shape[:-2], 3, p.shape[-1]))  # (B, 3, HW)
    ray_cam = ray_cam / ray_cam[..., 2:3, :]
    ray_world = R.transpose(-1, -2) @ ray_cam
    centers = -(R.transpose(-1, -2) @ t.unsqueeze(-1)).squeeze(-1)
    return centers, ray_world.transpose(-1, -2).reshape(*K.shape[:-2], cam.height, cam.width, 3)


def project_points(cam: Camera, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference pinhole projection ``K (R X + t)`` of ``(B, N, 3)`` points, float64, no masking."""
    K = cam.intrinsics.double()
    R = cam.extrinsics[..., :3, :3].double()
    t = cam.extrinsics[..., :3, 3].double()
    pc = points.double() @ R.transpose(-1, -2) + t.unsqueeze(-2)
    ph = pc @ K.transpose(-1, -2)
    return ph[..., :2] / ph[..., 2:3], pc[..., 2]


def render_plane(
    cam: Camera,
    normal: torch.Tensor,
    offset: torch.Tensor,
    texture: Callable[[torch.Tensor], torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray-cast the plane ``normal . X = offset`` into every pixel of ``cam`` (batch ``(B,)``).

    Args:
        normal: ``(B, 3)`` plane normals (world).
        offset: ``(B,)``.
        texture: maps world points ``(B, H, W, 3)`` to intensities ``(B, H, W, C)``.

    Returns:
        Image ``(B, C, H, W)`` and depth ``(B, H, W)`` (camera-frame z of the hit), float64.
    """
    centers, rays = pixel_rays(cam)
    n = normal.double()[:, None, None, :]
    t = (offset.double()[:, None, None] - (centers[:, None, None, :] * n).sum(-1)) / (
        (rays * n).sum(-1)
    )
    points = centers[:, None, None, :] + t.unsqueeze(-1) * rays
    return texture(points).permute(0, 3, 1, 2), t


class RayProjector:
    """Explicit projection of reference pixels at depth ``d`` into a source view (float64)."""

    def __init__(self, ref: Camera, src: Camera):
        self.centers, self.rays = pixel_rays(ref)
        self.src = src

    def __call__(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``d`` ``(K, B, H, W)`` -> pixels ``(K, B, H, W, 2)``, source depth ``(K, B, H, W)``."""
        pts = self.centers[None, :, None, None, :] + d.double()[..., None] * self.rays[None]
        K, B, H, W = d.shape
        pts = pts.permute(1, 0, 2, 3, 4).reshape(B, K * H * W, 3)
        pix, z = project_points(self.src, pts)
        pix = pix.view(B, K, H, W, 2).transpose(0, 1)
        return pix, z.view(B, K, H, W).transpose(0, 1)


def bisection_bounds(
    ref: Camera, src: Camera, depth: torch.Tensor, radius: float, iters: int = 80
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths below / above ``depth`` (``(B, H, W)``) whose projection is ``radius`` px away.

    Along the reference ray the projection runs monotonically along the epipolar line, so the
    predicate "in front of the source camera and closer than ``radius`` to the projection at
    ``depth``" holds on an interval around ``depth``; its two ends are bracketed by doubling /
    halving the depth, then found by bisection. No closed form is used. Where no such depth
    exists (the epipole or the ray's vanishing point is within ``radius``): NaN.
    """
    ray = RayProjector(ref, src)
    depth = depth.double()
    q0 = ray(depth[None])[0][0]

    def near(d):
        q, z = ray(d)
        return (z > 0) & ((q - q0).norm(dim=-1) < radius)

    k = torch.arange(1, 51, dtype=torch.float64)[:, None, None, None]
    out = []
    for sign in (-1.0, 1.0):
        inside = near(depth[None] * 2.0 ** (sign * k))  # (50, B, H, W)
        found = (~inside).any(0)
        first = (~inside).double().argmax(0)  # first step that leaves the interval
        outer = depth * 2.0 ** (sign * (first + 1))
        inner = depth * 2.0 ** (sign * first)
        for _ in range(iters):
            mid = (inner + outer) / 2
            ok = near(mid[None])[0]
            inner = torch.where(ok, mid, inner)
            outer = torch.where(ok, outer, mid)
        bound = (inner + outer) / 2
        out.append(torch.where(found, bound, torch.full_like(bound, math.nan)))
    return out[0], out[1]


@pytest.fixture(autouse=True)
def _single_thread():
    """Run each geometry test on one intra-op thread, then restore the setting.

    The tensors here are tiny: on a busy 2-core machine torch's thread pool makes such ops
    10-100x slower (threads wait on a core that another process holds).
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def make_rig() -> Callable[..., tuple[Camera, torch.Tensor]]:
    """Factory: ``make_rig(seed, views=3, batch=1, dtype=float64, ...) -> (cams, targets)``."""
    return random_rig


@pytest.fixture
def make_rectified() -> Callable[..., tuple[Camera, Camera]]:
    """Factory: ``make_rectified(focal, baseline, height, width, dtype, batch) -> (ref, src)``."""
    return rectified_pair


@pytest.fixture
def reference_projection() -> Callable[[Camera, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """``project(cam, points (B, N, 3)) -> (pixels, depth)`` by explicit ``K (R X + t)``."""
    return project_points


@pytest.fixture
def reference_rays() -> Callable[[Camera], tuple[torch.Tensor, torch.Tensor]]:
    """``rays(cam) -> (centers (B, 3), directions (B, H, W, 3))`` with camera z = 1."""
    return pixel_rays


@pytest.fixture
def plane_renderer() -> Callable[..., tuple[torch.Tensor, torch.Tensor]]:
    """``render(cam, normal, offset, texture) -> (image (B, C, H, W), depth (B, H, W))``."""
    return render_plane


@pytest.fixture
def ray_projector() -> Callable[[Camera, Camera], RayProjector]:
    """``ray_projector(ref, src)(d (K, B, H, W)) -> (pixels, source depth)``, explicit."""
    return RayProjector


@pytest.fixture
def bisect_bounds() -> Callable[..., tuple[torch.Tensor, torch.Tensor]]:
    """``bisect_bounds(ref, src, depth, radius) -> (lower, upper)`` by brute-force bisection."""
    return bisection_bounds
