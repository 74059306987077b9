"""Self-supervised losses: depth learnt from the images alone, through the package's geometry.

Three terms, each a function and an ``nn.Module`` holding its settings:

- **photometric consistency** (:func:`photometric_loss`, :class:`PhotometricLoss`): each
  source image is warped onto the reference pixel grid at the predicted depth
  (:func:`cvptools.geometry.warping.warp_at_depth_map`) and compared with the
  reference image by ``alpha (1 - SSIM) / 2 + (1 - alpha) L1 + g L1(gradients)``; occlusions
  are handled by the per-pixel minimum over the source views (``occlusion="min"``) or by the
  warp's visibility mask alone (``"mean"``);
- **edge-aware smoothness** (:func:`smoothness_loss`, :class:`SmoothnessLoss`): first or
  second differences of the mean-normalised depth, down-weighted where the image has edges;
- **pseudo-labels** (:func:`pseudo_label_loss`, :class:`PseudoLabelLoss`): L1 to depths that
  passed a cross-view geometric check, in units of ``scale`` (e.g. the coarse plane spacing).

:func:`selfsup_loss` / :class:`SelfSupervisedLoss` apply them at every pyramid level of a
:class:`~cvptools.models.CVPOutput` with the images halved by
:func:`cvptools.layers.pyramid.image_pyramid` and the cameras by
:meth:`cvptools.geometry.Camera.scale` (the half-pixel rule the network's levels use).
Images are RGB in ``[0, 1]``; depths are camera-frame z in the scene unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from cvptools._validation import check_batch, check_shape
from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import warp_at_depth_map
from cvptools.layers.pyramid import image_pyramid

__all__ = [
    "OCCLUSION_MODES",
    "SSIM_C1",
    "SSIM_C2",
    "ssim_dissimilarity",
    "SSIMDissimilarity",
    "image_gradients",
    "photometric_error",
    "warp_sources",
    "photometric_error_map",
    "photometric_loss",
    "PhotometricLoss",
    "smoothness_loss",
    "SmoothnessLoss",
    "pseudo_label_loss",
    "PseudoLabelLoss",
    "SelfSupWeights",
    "selfsup_loss",
    "SelfSupervisedLoss",
]

#: How the per-source errors of a pixel combine: ``"min"`` (the best source: a view that
#: does not see the point, occluded, is ignored) or ``"mean"`` (all sources that see the
#: point inside their image, the visibility mask of the warp).
OCCLUSION_MODES = ("min", "mean")
#: SSIM stabilisers for images in [0, 1] (``(0.01 L)^2`` and ``(0.03 L)^2`` with ``L = 1``).
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` (0 when the mask is empty, keeping the graph)."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor, window: int = 3) -> torch.Tensor:
    """Per-pixel structural dissimilarity ``(1 - SSIM) / 2`` in ``[0, 1]``, channel mean.

    Local means, variances and covariance over a ``window x window`` box (reflect padding at
    the image border), with :data:`SSIM_C1` / :data:`SSIM_C2`. Identical images give exactly 0
    up to float rounding.

    Args:
        x: ``(N, C, H, W)`` images in ``[0, 1]``.
        y: ``(N, C, H, W)`` images in ``[0, 1]``.
        window: odd box size (px), smaller than ``H`` and ``W``.

    Returns:
        ``(N, H, W)`` dissimilarity.

    Raises:
        ValueError: mismatched shapes or an even / too large ``window``.
    """
    check_shape(x, "x", ("N", "C", "H", "W"))
    check_shape(y, "y", tuple(x.shape))
    if window < 1 or window % 2 == 0 or window > min(x.shape[-2:]):
        raise ValueError(f"window must be odd and at most the image size, got {window}")
    r = window // 2

    def box(t: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(F.pad(t, (r, r, r, r), mode="reflect") if r else t, window, 1)

    mx, my = box(x), box(y)
    vx = box(x * x) - mx * mx
    vy = box(y * y) - my * my
    cxy = box(x * y) - mx * my
    num = (2 * mx * my + SSIM_C1) * (2 * cxy + SSIM_C2)
    den = (mx * mx + my * my + SSIM_C1) * (vx + vy + SSIM_C2)
    return ((1 - num / den) / 2).clamp(0.0, 1.0).mean(1)


class SSIMDissimilarity(nn.Module):
    """Module form of :func:`ssim_dissimilarity`.

    Args:
        window: odd box size (px).
    """

    def __init__(self, window: int = 3) -> None:
        super().__init__()
        self.window = int(window)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``(N, C, H, W)`` x2 -> ``(N, H, W)``."""
        return ssim_dissimilarity(x, y, self.window)


def image_gradients(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward differences along x and y, zero in the last column / row.

    Args:
        x: ``(N, C, H, W)``.

    Returns:
        ``gx`` and ``gy``, each ``(N, C, H, W)``: ``gx[..., v, u] = x[..., v, u + 1] -
        x[..., v, u]`` (0 at ``u = W - 1``), likewise ``gy`` along rows.
    """
    check_shape(x, "x", ("N", "C", "H", "W"))
    gx = F.pad(x[..., :, 1:] - x[..., :, :-1], (0, 1, 0, 0))
    gy = F.pad(x[..., 1:, :] - x[..., :-1, :], (0, 0, 0, 1))
    return gx, gy


def photometric_error(
    ref: torch.Tensor, warped: torch.Tensor, alpha: float = 0.85, gradient_weight: float = 0.5,
    window: int = 3,
) -> torch.Tensor:
    """Per-pixel robust image difference of the reference and one warped source.

    ``alpha (1 - SSIM) / 2 + (1 - alpha) mean_c |ref - warped| + gradient_weight mean_c
    (|gx_ref - gx_warped| + |gy_ref - gy_warped|)`` (:func:`ssim_dissimilarity`,
    :func:`image_gradients`). Zero for identical images; the gradient term keeps the match
    when the views differ by a brightness offset.

    Args:
        ref: ``(N, 3, H, W)`` reference images in ``[0, 1]``.
        warped: ``(N, 3, H, W)`` source images warped onto the reference grid.
        alpha: SSIM share, in ``[0, 1]``.
        gradient_weight: weight of the gradient L1 (>= 0).
        window: SSIM box size (px, odd).

    Returns:
        ``(N, H, W)`` error (dimensionless, image units).
    """
    check_shape(warped, "warped", tuple(ref.shape))
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if gradient_weight < 0:
        raise ValueError(f"gradient_weight must be >= 0, got {gradient_weight}")
    err = (1 - alpha) * (ref - warped).abs().mean(1)
    if alpha > 0:
        err = err + alpha * ssim_dissimilarity(ref, warped, window)
    if gradient_weight > 0:
        (rx, ry), (wx, wy) = image_gradients(ref), image_gradients(warped)
        err = err + gradient_weight * ((rx - wx).abs() + (ry - wy).abs()).mean(1)
    return err


def warp_sources(
    depth: torch.Tensor, src_images: torch.Tensor, ref: Camera, srcs: Camera,
    mask: torch.Tensor | None = None, fill: float | torch.Tensor = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every source image warped onto the reference grid at a per-pixel depth map.

    Args:
        depth: ``(B, H, W)`` reference depth (> 0 wherever ``mask`` is set, scene unit).
        src_images: ``(B, S, C, H_s, W_s)``.
        ref: reference cameras, batch shape ``(B,)``, image size ``(H, W)``.
        srcs: source cameras, batch shape ``(B, S)``, image size ``(H_s, W_s)``.
        mask: optional ``(B, H, W)`` bool, the pixels whose own depth is warped (default all).
        fill: the depth (> 0) warped at the other pixels, a float or a tensor broadcasting to
            ``(B, H, W)``.

    Returns:
        ``warped`` ``(B, S, C, H, W)`` and ``valid`` ``(B, S, H, W)`` bool (the point lies in
        front of the source camera and projects inside its image; outside ``mask``, the
        ``fill`` depth's point; see :func:`~cvptools.geometry.warping.warp_at_depth_map`).
    """
    check_shape(depth, "depth", ("B", ref.height, ref.width))
    check_shape(src_images, "src_images", ("B", "S", "C", srcs.height, srcs.width))
    check_batch(depth.shape[0], src_images.shape[0], "src_images")
    S = src_images.shape[1]
    if tuple(srcs.batch_shape) != (depth.shape[0], S):
        raise ValueError(f"srcs must have batch shape (B, S) = ({depth.shape[0]}, {S}), got "
                         f"{tuple(srcs.batch_shape)}")
    warped, valid = [], []
    for s in range(S):
        vol, ok = warp_at_depth_map(src_images[:, s], ref, srcs.view(s), depth, mask, fill)
        warped.append(vol)
        valid.append(ok)
    return torch.stack(warped, 1), torch.stack(valid, 1)


def _erode(mask: torch.Tensor, window: int) -> torch.Tensor:
    """``(N, H, W)`` bool mask shrunk by ``window // 2`` px (a pixel stays when its whole
    ``window x window`` neighbourhood inside the image is set)."""
    r = window // 2
    if r == 0:
        return mask
    inv = (~mask).to(torch.float32).unsqueeze(1)
    return F.max_pool2d(inv, window, 1, padding=r)[:, 0] == 0


def photometric_error_map(
    depth: torch.Tensor,
    images: torch.Tensor,
    cameras: Camera,
    mask: torch.Tensor | None = None,
    occlusion: str = "min",
    alpha: float = 0.85,
    gradient_weight: float = 0.5,
    window: int = 3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel photometric error of a reference depth map and where it is defined.

    Each source view ``s`` is warped at ``depth`` (:func:`warp_sources`) and compared with
    view 0 by :func:`photometric_error`. A source counts at a pixel when the warp is valid on
    the pixel's whole SSIM window (so border and out-of-view samples never enter). The
    sources then combine by ``occlusion`` (:data:`OCCLUSION_MODES`).

    Args:
        depth: ``(B, H, W)`` reference depth (> 0 wherever ``mask`` is set; scene unit).
        images: ``(B, V, 3, H, W)`` RGB in ``[0, 1]``, view 0 the reference.
        cameras: ``(B, V)`` cameras of image size ``(H, W)``.
        mask: optional ``(B, H, W)`` bool, reference pixels to evaluate (default all).
            Depths outside it are replaced by the mean depth before warping.
        occlusion: ``"min"`` or ``"mean"``.
        alpha / gradient_weight / window: see :func:`photometric_error`.

    Returns:
        ``error`` ``(B, H, W)`` (0 where undefined) and ``defined`` ``(B, H, W)`` bool (in
        ``mask`` and seen by at least one source).

    Raises:
        ValueError: on shapes, an unknown ``occlusion`` or a batch mismatch.
    """
    check_shape(images, "images", ("B", "V", 3, "H", "W"))
    B, V, _, H, W = images.shape
    if V < 2:
        raise ValueError(f"images must hold a reference and >= 1 source view, got V={V}")
    check_shape(depth, "depth", (B, H, W))
    if tuple(cameras.batch_shape) != (B, V) or cameras.image_size != (H, W):
        raise ValueError(f"cameras must have batch shape (B, V) = ({B}, {V}) and image size "
                         f"{(H, W)}, got {tuple(cameras.batch_shape)} and {cameras.image_size}")
    if occlusion not in OCCLUSION_MODES:
        raise ValueError(f"occlusion must be one of {OCCLUSION_MODES}, got {occlusion!r}")
    if mask is None:
        mask = torch.ones(B, H, W, dtype=torch.bool, device=depth.device)
        warp_mask, fill = None, 1.0
    else:
        if tuple(mask.shape) != (B, H, W):
            raise ValueError(f"mask must have shape {(B, H, W)}, got {tuple(mask.shape)}")
        mask = mask.bool()
        warp_mask, fill = mask, _masked_mean(depth.detach(), mask).clamp_min(1e-3)
    warped, valid = warp_sources(depth, images[:, 1:], cameras.view(0), cameras[:, 1:],
                                 warp_mask, fill)
    S = V - 1
    ref = images[:, :1].expand(-1, S, -1, -1, -1).reshape(B * S, 3, H, W)
    err = photometric_error(ref, warped.reshape(B * S, 3, H, W), alpha, gradient_weight,
                            window).view(B, S, H, W)
    valid = _erode(valid.reshape(B * S, H, W), window).view(B, S, H, W)
    if occlusion == "min":
        big = torch.full_like(err, torch.finfo(err.dtype).max)
        err_px = torch.where(valid, err, big).amin(1)
    else:
        err_px = (err * valid.to(err.dtype)).sum(1) / valid.sum(1).clamp_min(1).to(err.dtype)
    defined = mask & valid.any(1)
    return torch.where(defined, err_px, torch.zeros_like(err_px)), defined


def photometric_loss(
    depth: torch.Tensor,
    images: torch.Tensor,
    cameras: Camera,
    mask: torch.Tensor | None = None,
    occlusion: str = "min",
    alpha: float = 0.85,
    gradient_weight: float = 0.5,
    window: int = 3,
) -> torch.Tensor:
    """Mean of :func:`photometric_error_map` over the pixels where it is defined.

    Args:
        depth, images, cameras, mask, occlusion, alpha, gradient_weight, window: see
            :func:`photometric_error_map` (``depth`` ``(B, H, W)``, ``images``
            ``(B, V, 3, H, W)``, ``cameras`` ``(B, V)``).

    Returns:
        Scalar loss (0 when no pixel is defined), differentiable w.r.t. ``depth``,
        ``images`` and the camera tensors.
    """
    err, defined = photometric_error_map(depth, images, cameras, mask, occlusion, alpha,
                                         gradient_weight, window)
    return _masked_mean(err, defined)


class PhotometricLoss(nn.Module):
    """Module form of :func:`photometric_loss`.

    Args:
        occlusion: one of :data:`OCCLUSION_MODES`.
        alpha: SSIM share.
        gradient_weight: weight of the gradient L1.
        window: SSIM box size (px).
    """

    def __init__(self, occlusion: str = "min", alpha: float = 0.85,
                 gradient_weight: float = 0.5, window: int = 3) -> None:
        super().__init__()
        if occlusion not in OCCLUSION_MODES:
            raise ValueError(f"occlusion must be one of {OCCLUSION_MODES}, got {occlusion!r}")
        self.occlusion, self.alpha = occlusion, float(alpha)
        self.gradient_weight, self.window = float(gradient_weight), int(window)

    def forward(self, depth: torch.Tensor, images: torch.Tensor, cameras: Camera,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, H, W)`` depth, ``(B, V, 3, H, W)`` images, ``(B, V)`` cameras -> scalar."""
        return photometric_loss(depth, images, cameras, mask, self.occlusion, self.alpha,
                                self.gradient_weight, self.window)


def smoothness_loss(depth: torch.Tensor, image: torch.Tensor, order: int = 2,
                    edge_gamma: float = 10.0) -> torch.Tensor:
    """Edge-aware smoothness of a depth map.

    The depth is divided by its per-sample mean (so the loss does not depend on the scene
    unit or distance); its ``order``-th differences along x and y are weighted by
    ``exp(-edge_gamma mean_c |grad I|)`` (first image differences at the same pixels) and
    averaged. ``order=2`` leaves planes, slanted ones included, unpenalised.

    Args:
        depth: ``(B, H, W)`` depth (> 0).
        image: ``(B, 3, H, W)`` the reference image in ``[0, 1]``.
        order: 1 or 2.
        edge_gamma: edge sensitivity (>= 0; 0 = unweighted).

    Returns:
        Scalar loss.
    """
    check_shape(depth, "depth", ("B", "H", "W"))
    check_shape(image, "image", (depth.shape[0], "C", depth.shape[1], depth.shape[2]))
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order}")
    if edge_gamma < 0:
        raise ValueError(f"edge_gamma must be >= 0, got {edge_gamma}")
    d = depth / depth.mean(dim=(1, 2), keepdim=True).clamp_min(1e-12)
    dx = d[:, :, 1:] - d[:, :, :-1]
    dy = d[:, 1:, :] - d[:, :-1, :]
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1)
    if order == 2:
        dx, dy = dx[:, :, 1:] - dx[:, :, :-1], dy[:, 1:, :] - dy[:, :-1, :]
        ix = torch.maximum(ix[:, :, 1:], ix[:, :, :-1])
        iy = torch.maximum(iy[:, 1:, :], iy[:, :-1, :])
    wx, wy = torch.exp(-edge_gamma * ix), torch.exp(-edge_gamma * iy)
    return (dx.abs() * wx).mean() + (dy.abs() * wy).mean()


class SmoothnessLoss(nn.Module):
    """Module form of :func:`smoothness_loss`.

    Args:
        order: 1 or 2.
        edge_gamma: edge sensitivity.
    """

    def __init__(self, order: int = 2, edge_gamma: float = 10.0) -> None:
        super().__init__()
        self.order, self.edge_gamma = int(order), float(edge_gamma)

    def forward(self, depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """``(B, H, W)`` depth and ``(B, 3, H, W)`` image -> scalar."""
        return smoothness_loss(depth, image, self.order, self.edge_gamma)


def pseudo_label_loss(depth: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                      scale: torch.Tensor | None = None) -> torch.Tensor:
    """Mean ``|depth - target| / scale`` over the labelled pixels.

    Args:
        depth: ``(B, H, W)`` predicted depth (scene unit).
        target: ``(B, H, W)`` pseudo-label depth.
        mask: ``(B, H, W)`` bool or float, the labelled pixels.
        scale: optional ``(B,)`` positive unit per sample (e.g. the coarse plane spacing);
            default 1 (scene units).

    Returns:
        Scalar loss (0 without labelled pixels).
    """
    check_shape(depth, "depth", ("B", "H", "W"))
    check_shape(target, "target", tuple(depth.shape))
    if tuple(mask.shape) != tuple(depth.shape):
        raise ValueError(f"mask must have shape {tuple(depth.shape)}, got {tuple(mask.shape)}")
    err = (depth - target).abs()
    if scale is not None:
        check_shape(scale, "scale", (depth.shape[0],))
        err = err / scale.to(err.dtype)[:, None, None]
    m = mask.bool()
    return _masked_mean(torch.where(m, err, torch.zeros_like(err)), m)


class PseudoLabelLoss(nn.Module):
    """Module form of :func:`pseudo_label_loss`."""

    def forward(self, depth: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                scale: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, H, W)`` x3 (and ``(B,)`` scale) -> scalar."""
        return pseudo_label_loss(depth, target, mask, scale)


@dataclass(frozen=True)
class SelfSupWeights:
    """Weights and settings of :func:`selfsup_loss`.

    Attributes:
        photometric: weight of the photometric term.
        smoothness: weight of the smoothness term (level ``l`` uses ``smoothness / 2^l``).
        pseudo: weight of the pseudo-label term (used only when labels are given).
        occlusion: one of :data:`OCCLUSION_MODES`.
        alpha: SSIM share of the photometric error.
        gradient_weight: gradient-L1 weight of the photometric error.
        smoothness_order: 1 or 2.
        edge_gamma: edge sensitivity of the smoothness weights.
    """

    photometric: float = 1.0
    smoothness: float = 0.01
    pseudo: float = 0.05
    occlusion: str = "min"
    alpha: float = 0.85
    gradient_weight: float = 0.5
    smoothness_order: int = 2
    edge_gamma: float = 10.0


def _downsample_labels(target: torch.Tensor, mask: torch.Tensor, level: int
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels at level ``l``: the 2^l x 2^l block mean of labelled depths, labelled when the
    whole block is (no blending across unlabelled gaps)."""
    if level == 0:
        return target, mask.bool()
    k = 2**level
    m = mask.to(target.dtype).unsqueeze(1)
    s = F.avg_pool2d(target.unsqueeze(1) * m, k)[:, 0]
    c = F.avg_pool2d(m, k)[:, 0]
    full = c > 1 - 1e-6
    return torch.where(full, s / c.clamp_min(1e-12), torch.zeros_like(s)), full


def selfsup_loss(
    depths: list[torch.Tensor],
    images: torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    weights: SelfSupWeights = SelfSupWeights(),
    pseudo_depth: torch.Tensor | None = None,
    pseudo_mask: torch.Tensor | None = None,
    pseudo_scale: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The self-supervised loss over every pyramid level of a network output.

    Level ``l`` (``0`` = finest) compares ``depths[l]`` with the images halved ``l`` times
    (:func:`~cvptools.layers.pyramid.image_pyramid`) seen by the cameras scaled by ``2^-l``
    (:meth:`Camera.scale`, the half-pixel rule). The loss is the mean over levels of
    ``photometric * P_l + smoothness / 2^l * S_l (+ pseudo * L_l)``.

    Args:
        depths: per level ``(B, H / 2^l, W / 2^l)`` depth (``CVPOutput.depths``).
        images: ``(B, V, 3, H, W)`` RGB in ``[0, 1]``, view 0 the reference.
        intrinsics: ``(B, V, 3, 3)`` at ``(H, W)`` (px).
        extrinsics: ``(B, V, 4, 4)`` world-to-camera.
        weights: a :class:`SelfSupWeights`.
        pseudo_depth: optional ``(B, H, W)`` pseudo-label depth at full resolution.
        pseudo_mask: ``(B, H, W)`` bool, labelled pixels (with ``pseudo_depth``).
        pseudo_scale: optional ``(B,)`` unit of the pseudo-label error (scene units if None).

    Returns:
        ``(loss, terms)``: the scalar loss and the level means of each term as floats
        (``"photometric"``, ``"smoothness"`` and, with labels, ``"pseudo"``).
    """
    check_shape(images, "images", ("B", "V", 3, "H", "W"))
    B, V, _, H, W = images.shape
    check_shape(intrinsics, "intrinsics", (B, V, 3, 3))
    check_shape(extrinsics, "extrinsics", (B, V, 4, 4))
    levels = len(depths)
    if levels < 1:
        raise ValueError("depths must hold at least one level")
    if (pseudo_depth is None) != (pseudo_mask is None):
        raise ValueError("pseudo_depth and pseudo_mask must be given together")
    dtype = depths[0].dtype
    pyramid = image_pyramid(images.to(dtype), levels)
    cams = Camera(intrinsics.to(dtype), extrinsics.to(dtype), H, W)
    total = depths[0].new_zeros(())
    terms = {"photometric": 0.0, "smoothness": 0.0}
    if pseudo_depth is not None:
        terms["pseudo"] = 0.0
    for level, d in enumerate(depths):
        h, w = H >> level, W >> level
        check_shape(d, f"depths[{level}]", (B, h, w))
        cams_l = cams if level == 0 else cams.scale(0.5**level)
        x = pyramid[level]
        p = photometric_loss(d, x, cams_l, None, weights.occlusion, weights.alpha,
                             weights.gradient_weight)
        s = smoothness_loss(d, x[:, 0], weights.smoothness_order, weights.edge_gamma)
        lv = weights.photometric * p + weights.smoothness / 2**level * s
        terms["photometric"] += float(p.detach()) / levels
        terms["smoothness"] += float(s.detach()) / levels
        if pseudo_depth is not None:
            t, m = _downsample_labels(pseudo_depth.to(dtype), pseudo_mask, level)
            q = pseudo_label_loss(d, t, m, pseudo_scale)
            lv = lv + weights.pseudo * q
            terms["pseudo"] += float(q.detach()) / levels
        total = total + lv / levels
    return total, terms


class SelfSupervisedLoss(nn.Module):
    """Module form of :func:`selfsup_loss`.

    Args:
        weights: a :class:`SelfSupWeights`.
    """

    def __init__(self, weights: SelfSupWeights = SelfSupWeights()) -> None:
        super().__init__()
        self.weights = weights

    def forward(self, depths: list[torch.Tensor], images: torch.Tensor,
                intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                pseudo_depth: torch.Tensor | None = None,
                pseudo_mask: torch.Tensor | None = None,
                pseudo_scale: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, dict[str, float]]:
        """See :func:`selfsup_loss`."""
        return selfsup_loss(depths, images, intrinsics, extrinsics, self.weights,
                            pseudo_depth, pseudo_mask, pseudo_scale)
