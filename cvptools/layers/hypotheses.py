"""Depth hypotheses: coarse fronto-parallel planes and per-pixel residual hypotheses."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cvptools._validation import check_shape
from cvptools.geometry.camera import Camera
from cvptools.geometry.epipolar import SearchRange, residual_search_range

__all__ = ["plane_hypotheses", "residual_hypotheses", "ResidualHypotheses", "upsample_depth"]


def plane_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, num: int) -> torch.Tensor:
    """The paper's coarse planes ``d_m = d_min + m (d_max - d_min) / M``, ``m = 0 .. M-1``.

    Args:
        depth_min: ``(B,)`` near depth.
        depth_max: ``(B,)`` far depth.
        num: number of planes ``M``.

    Returns:
        ``(B, M)`` plane depths (``d_max`` itself is not included).
    """
    check_shape(depth_min, "depth_min", ("B",))
    check_shape(depth_max, "depth_max", (depth_min.shape[0],))
    m = torch.arange(num, device=depth_min.device, dtype=depth_min.dtype)
    return depth_min[:, None] + m[None, :] * ((depth_max - depth_min) / num)[:, None]


def residual_hypotheses(depth: torch.Tensor, span: torch.Tensor, num: int) -> torch.Tensor:
    """Per-pixel hypotheses ``d_p + m s_p / M`` for ``m = -M/2 .. M/2 - 1``.

    Args:
        depth: ``(B, H, W)`` upsampled depth ``d_p``.
        span: ``(B, H, W)`` search range ``s_p`` (same unit).
        num: number of hypotheses ``M`` (even).

    Returns:
        ``(B, M, H, W)``.
    """
    if num % 2:
        raise ValueError(f"the number of residual hypotheses must be even, got {num}")
    m = torch.arange(-num // 2, num // 2, device=depth.device, dtype=depth.dtype)
    return depth.unsqueeze(1) + m[None, :, None, None] * (span / num).unsqueeze(1)


class ResidualHypotheses(nn.Module):
    """From an upsampled depth to per-pixel residual hypotheses (paper step 5-6).

    The search range ``s_p`` is the span of :func:`residual_search_range` (``±pixel_radius``
    px along the epipolar lines, reduced over source views); hypotheses are
    ``d_p + m s_p / M``, ``m = -M/2 .. M/2 - 1``. The range is computed without gradient
    (it is a sampling plan); gradients flow through ``d_p``.

    The span is capped at ``d_p``: where the far bound runs off towards infinity (disparity
    barely above ``pixel_radius``: tiny baselines, pixels near the epipole) the symmetric
    hypotheses would otherwise reach zero or negative depth. Capped pixels get the range
    ``[d_p / 2, 3 d_p / 2]`` (so every hypothesis is >= ``d_p / 2``); ordinary pixels, whose
    span is a small fraction of the depth, are unaffected.

    Args:
        num_hypotheses: ``M`` (8 in the paper).
        pixel_radius: ``r`` in source pixels (2 in the paper).
        reduction: how source views are combined (``"mean"``, ``"min"``, ``"max"``).
    """

    def __init__(
        self, num_hypotheses: int = 8, pixel_radius: float = 2.0, reduction: str = "mean"
    ) -> None:
        super().__init__()
        if num_hypotheses < 2 or num_hypotheses % 2:
            raise ValueError(f"num_hypotheses must be even and >= 2, got {num_hypotheses}")
        self.num_hypotheses = int(num_hypotheses)
        self.pixel_radius = float(pixel_radius)
        self.reduction = reduction

    def forward(
        self, depth: torch.Tensor, ref: Camera, srcs: Camera
    ) -> tuple[torch.Tensor, SearchRange]:
        """Hypotheses ``(B, M, H, W)`` and the :class:`SearchRange` they came from.

        Args:
            depth: ``(B, H, W)`` upsampled depth at this level.
            ref: reference cameras ``(B,)`` at this level.
            srcs: source cameras ``(B, N)`` at this level.
        """
        with torch.no_grad():
            rng = residual_search_range(
                depth.detach(), ref, srcs, self.pixel_radius, self.reduction
            )
            d = depth.detach()
            wide = rng.span > d  # no branch on its values: the same graph for every input
            rng = SearchRange(
                torch.where(wide, 0.5 * d, rng.lower),
                torch.where(wide, 1.5 * d, rng.upper),
                rng.valid,
            )
        return residual_hypotheses(depth, rng.span, self.num_hypotheses), rng


def upsample_depth(depth: torch.Tensor, factor: int = 2, clamp: bool = True) -> torch.Tensor:
    """Bicubic upsampling of a depth map (``align_corners=False``, the half-pixel rule).

    Bicubic can overshoot at discontinuities; by default results are clamped to the input's
    per-image ``[min, max]`` so no depth leaves the range the coarser level produced.

    Args:
        depth: ``(B, H, W)``.
        factor: integer scale (2 between pyramid levels).
        clamp: clamp the overshoot (``False``: the released implementation's plain bicubic).

    Returns:
        ``(B, factor H, factor W)``.
    """
    check_shape(depth, "depth", ("B", "H", "W"))
    up = F.interpolate(
        depth.unsqueeze(1), scale_factor=factor, mode="bicubic", align_corners=False
    ).squeeze(1)
    if not clamp:
        return up
    lo = depth.flatten(1).amin(1)[:, None, None]
    hi = depth.flatten(1).amax(1)[:, None, None]
    return torch.maximum(torch.minimum(up, hi), lo)
