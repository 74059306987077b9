"""Plane-sweep homographies and differentiable warping of source features to the reference view.

Both fronto-parallel planes (paper eq. 1) and per-pixel depth hypotheses (paper eq. 3) go
through one code path: a reference pixel ``p`` at depth ``d`` lands in the source view at

    x_s ~ d * A p + b,    A = K_s R_s R_r^-1 K_r^-1,    b = K_s (t_s - R_s R_r^-1 t_r),

which is exactly ``H(d) p`` for the plane ``z_r = d``: ``H(d) = A + b e_3^T K_r^-1 / d``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import convert_points_to_homogeneous, normalize_pixel_coordinates

from cvptools._validation import check_batch, check_positive, check_same_device, check_shape
from cvptools.geometry.camera import DEPTH_EPS, Camera

__all__ = [
    "relative_projection",
    "plane_sweep_homographies",
    "project_reference_rays",
    "warp_to_reference",
]


def _check_pair(ref: Camera, src: Camera) -> int:
    if not isinstance(ref, Camera) or not isinstance(src, Camera):
        raise ValueError("ref and src must be cvptools.geometry.Camera objects")
    if len(ref.batch_shape) != 1:
        raise ValueError(f"ref must have batch shape (B,), got {tuple(ref.batch_shape)}")
    if len(src.batch_shape) != 1:
        raise ValueError(f"src must have batch shape (B,), got {tuple(src.batch_shape)}")
    check_batch(ref.batch_shape[0], src.batch_shape[0], "src")
    check_same_device(("ref", ref.intrinsics), ("src", src.intrinsics))
    return ref.batch_shape[0]


def relative_projection(ref: Camera, src: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """The affine map from reference pixels and depth to homogeneous source pixels.

    Args:
        ref: reference cameras, batch shape ``(B,)``.
        src: source cameras, batch shape ``(B,)``.

    Returns:
        ``A`` ``(B, 3, 3)`` and ``b`` ``(B, 3)`` such that a reference pixel ``p = (u, v, 1)``
        at depth ``d`` projects to ``d A p + b`` (homogeneous source pixel, last entry = source
        depth).
    """
    _check_pair(ref, src)
    R_rel = src.rotation @ ref.rotation.transpose(-1, -2)
    t_rel = src.translation - (R_rel @ ref.translation.unsqueeze(-1)).squeeze(-1)
    A = src.intrinsics @ R_rel @ torch.linalg.inv(ref.intrinsics)
    b = (src.intrinsics @ t_rel.unsqueeze(-1)).squeeze(-1)
    return A, b


def plane_sweep_homographies(ref: Camera, src: Camera, depths: torch.Tensor) -> torch.Tensor:
    """Homographies from reference to source pixels for fronto-parallel planes (paper eq. 1).

    The planes are ``z = d`` in the reference camera frame (normal = reference principal axis).

    Args:
        ref: reference cameras, batch shape ``(B,)``.
        src: source cameras, batch shape ``(B,)``.
        depths: plane depths ``(B, M)``, > 0, in the scene unit.

    Returns:
        ``(B, M, 3, 3)`` homographies mapping homogeneous reference pixels to source pixels.
    """
    B = _check_pair(ref, src)
    check_shape(depths, "depths", ("B", "M"))
    check_batch(B, depths.shape[0], "depths")
    check_same_device(("ref", ref.intrinsics), ("depths", depths))
    check_positive(depths, "depths")
    A, b = relative_projection(ref, src)
    K_inv_row = torch.linalg.inv(ref.intrinsics)[:, 2, :]  # e_3^T K_r^-1, (B, 3)
    outer = b.unsqueeze(-1) * K_inv_row.unsqueeze(-2)  # (B, 3, 3)
    return A.unsqueeze(1) + outer.unsqueeze(1) / depths.to(A.dtype)[..., None, None]


def _check_hypotheses(depth_hypotheses: torch.Tensor, B: int, H: int, W: int) -> torch.Tensor:
    if depth_hypotheses.dim() == 2:
        check_shape(depth_hypotheses, "depth_hypotheses", ("B", "M"))
    else:
        check_shape(depth_hypotheses, "depth_hypotheses", ("B", "M", H, W))
    check_batch(B, depth_hypotheses.shape[0], "depth_hypotheses")
    check_positive(depth_hypotheses.detach(), "depth_hypotheses")
    if depth_hypotheses.dim() == 2:
        # Planes are constant per-pixel hypotheses: a broadcast view, no copy.
        depth_hypotheses = depth_hypotheses[:, :, None, None].expand(-1, -1, H, W)
    return depth_hypotheses


def project_reference_rays(
    ref: Camera, src: Camera, depth_hypotheses: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project every reference pixel at every hypothesis depth into the source view.

    Args:
        ref: reference cameras ``(B,)``; their image size ``(H, W)`` defines the pixel grid.
        src: source cameras ``(B,)``.
        depth_hypotheses: ``(B, M)`` plane depths or ``(B, M, H, W)`` per-pixel depths (> 0).

    Returns:
        ``pixels`` ``(B, M, H, W, 2)`` source pixel coordinates ``(u, v)`` and
        ``front`` ``(B, M, H, W)`` bool, False where the point is behind the source camera
        (those pixels are set to -1e4, far outside any image).
    """
    B = _check_pair(ref, src)
    H, W = ref.image_size
    check_same_device(("ref", ref.intrinsics), ("depth_hypotheses", depth_hypotheses))
    d = _check_hypotheses(depth_hypotheses, B, H, W)
    rays, b = _reference_rays(ref, src, d.dtype)
    pix, front = _project_rays(d, rays, b)
    pix = torch.where(front.unsqueeze(-1), pix, torch.full_like(pix, -1e4))
    return pix, front


def _reference_rays(
    ref: Camera, src: Camera, dtype: torch.dtype, at: torch.Tensor | None = None
) -> tuple[torch.Tensor, ...]:
    """``(A p, b)``: ``(B, H, W, 3)`` per reference pixel ``p`` and ``(B, 3)`` (module doc);
    with ``at`` ``(B, P)`` flat pixel indices (``v W + u``), ``(B, P, 3)`` for those only."""
    A, b = relative_projection(ref, src)
    A, b = A.to(dtype), b.to(dtype)
    grid = convert_points_to_homogeneous(ref.pixel_grid().to(dtype))  # (H, W, 3)
    if at is None:
        return torch.einsum("bij,hwj->bhwi", A, grid), b
    return torch.einsum("bij,bpj->bpi", A, grid.reshape(-1, 3)[at]), b


def _normalized_reference_rays(
    ref: Camera, src: Camera, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_reference_rays` followed by ``N``, the map from source pixels to
    ``grid_sample``'s normalised coordinates (``align_corners=True``):
    ``N = [[2 / (W_s - 1), 0, -1], [0, 2 / (H_s - 1), -1], [0, 0, 1]]``.

    Projecting with these rays gives normalised coordinates directly, inside ``[-1, 1]^2``
    exactly where the pixel is inside ``[0, W_s - 1] x [0, H_s - 1]`` (up to rounding); the
    last entry is still the source depth. Needs ``H_s, W_s >= 2``.
    """
    Hs, Ws = src.image_size
    rays, b = _reference_rays(ref, src, dtype)
    N = torch.tensor(
        [[2.0 / (Ws - 1), 0.0, -1.0], [0.0, 2.0 / (Hs - 1), -1.0], [0.0, 0.0, 1.0]],
        dtype=dtype, device=rays.device,
    )
    return rays @ N.T, b @ N.T


def _project_to_grid(
    depth: torch.Tensor, rays: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``grid_sample`` coordinates ``(B, M, h, w, 2)`` and validity ``(B, M, h, w)`` of depths
    ``(B, M, h, w)`` along rays ``(B, h, w, 3)`` / ``(B, 3)`` from
    :func:`_normalized_reference_rays`: valid where in front of the source camera and inside
    ``[-1, 1]^2`` (the source image); invalid points get finite or non-finite garbage."""
    x = torch.addcmul(b[:, None, None, None, :], depth.unsqueeze(-1), rays.unsqueeze(1))
    z = x[..., 2]
    grid = x[..., :2] / z.unsqueeze(-1)
    return grid, (grid.abs().amax(-1) <= 1) & (z > DEPTH_EPS)


def _project_rays(
    depth: torch.Tensor, rays: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Source pixels ``(B, M, h, w, 2)`` and in-front mask of depths ``(B, M, h, w)`` along
    ``rays`` ``(B, h, w, 3)``; pixels of points behind the source camera are finite garbage."""
    x = depth.unsqueeze(-1) * rays.unsqueeze(1) + b[:, None, None, None, :]  # (B, M, h, w, 3)
    z = x[..., 2]
    front = z > DEPTH_EPS
    z_safe = torch.where(front, z, torch.ones_like(z))
    return x[..., :2] / z_safe.unsqueeze(-1), front


def _inside_source(pix: torch.Tensor, front: torch.Tensor, Hs: int, Ws: int) -> torch.Tensor:
    """Valid samples: in front of the source camera and inside ``[0, Ws-1] x [0, Hs-1]``."""
    u, v = pix[..., 0], pix[..., 1]
    return front & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)


def warp_to_reference(
    src_features: torch.Tensor, ref: Camera, src: Camera, depth_hypotheses: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp source features onto the reference pixel grid at each depth hypothesis.

    One code path serves plane sweeps (``(B, M)`` hypotheses, paper eq. 1) and per-pixel
    residual hypotheses (``(B, M, H, W)``, paper eq. 3). Sampling is bilinear with
    ``align_corners=True`` (pixel centres at integers). A sample is valid when its point is in
    front of the source camera and its projection lies inside ``[0, W_s-1] x [0, H_s-1]``;
    invalid samples are exactly zero. Differentiable w.r.t. ``src_features`` and
    ``depth_hypotheses``.

    Args:
        src_features: source feature maps ``(B, C, H_s, W_s)`` matching ``src``'s image size.
        ref: reference cameras ``(B,)`` with image size ``(H, W)`` (the output grid).
        src: source cameras ``(B,)`` with image size ``(H_s, W_s)``.
        depth_hypotheses: ``(B, M)`` or ``(B, M, H, W)`` depths (> 0, scene unit).

    Returns:
        ``volume`` ``(B, C, M, H, W)`` and ``valid`` ``(B, M, H, W)`` (bool).

    Example:
        >>> vol, valid = warp_to_reference(feat_src, cams.view(0), cams.view(1), planes)
    """
    B = _check_pair(ref, src)
    check_shape(src_features, "src_features", ("B", "C", src.height, src.width))
    check_batch(B, src_features.shape[0], "src_features")
    check_same_device(("src_features", src_features), ("ref", ref.intrinsics))
    H, W = ref.image_size
    Hs, Ws = src.image_size
    pix, front = project_reference_rays(ref, src, depth_hypotheses)
    M = pix.shape[1]
    valid = _inside_source(pix, front, Hs, Ws)
    norm = normalize_pixel_coordinates(pix, Hs, Ws).to(src_features.dtype)
    sampled = F.grid_sample(
        src_features,
        norm.reshape(B, M * H, W, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    volume = sampled.view(B, -1, M, H, W) * valid.unsqueeze(1).to(sampled.dtype)
    return volume, valid
