"""Discontinuity-aware upsampling: pick each boundary pixel's depth among coarse neighbours.

Coarse-to-fine networks refine each pixel only within a small search range around the
upsampled coarser depth. Where the coarse level blurred an object boundary (foreground
fattened onto the background), the true depth lies outside that range and no finer level can
recover it, yet a coarse pixel a few pixels away usually holds it. This layer offers those
neighbours as candidates and keeps, per pixel, the one the features match best.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cvptools._validation import check_shape
from cvptools.geometry.camera import Camera
from cvptools.layers.cost_volume import variance_cost_volume

__all__ = ["select_depth_candidates", "DepthCandidateSelection"]

#: Candidates scored per cost-volume call (bounds the temporary ``(B, C, k, H, W)`` volume).
CANDIDATES_PER_CALL = 4


def select_depth_candidates(
    upsampled: torch.Tensor,
    coarse: torch.Tensor,
    ref_features: torch.Tensor,
    src_features: torch.Tensor | Sequence[torch.Tensor],
    ref: Camera,
    srcs: Camera,
    span: torch.Tensor,
    radius: int = 2,
    box: int = 3,
    keep_weight: float = 0.8,
    discontinuity: float = 1.0,
) -> torch.Tensor:
    """Replace the upsampled depth at coarse depth discontinuities by the best-matching candidate.

    At a fine pixel whose coarse ``(2 radius + 1)^2`` neighbourhood spans more than
    ``discontinuity * span`` in depth, the candidates are its upsampled depth and the depths of
    those coarse neighbours. Each candidate is scored by the channel mean of the variance cost
    (:func:`~cvptools.layers.variance_cost_volume`) of this level's features, averaged over a
    ``box x box`` window; the upsampled depth's score is multiplied by ``keep_weight`` (< 1
    keeps it unless a neighbour matches clearly better). The lowest score wins. Elsewhere the
    upsampled depth is returned unchanged. Not differentiable in the choice (an argmin); the
    chosen depth carries its gradient.

    Args:
        upsampled: ``(B, H, W)`` upsampled coarser depth (e.g. :func:`upsample_depth`).
        coarse: ``(B, h, w)`` the coarser depth, ``H = f h``, ``W = f w`` for an integer ``f``.
        ref_features: ``(B, C, H, W)`` reference features of this level.
        src_features: ``(B, N, C, H, W)`` source features, or a sequence of ``N`` tensors
            ``(B, C, H, W)`` (each is read once per group of :data:`CANDIDATES_PER_CALL`).
        ref: reference cameras ``(B,)`` of image size ``(H, W)``.
        srcs: source cameras ``(B, N)``.
        span: ``(B, H, W)`` residual search span at ``upsampled`` (scene unit).
        radius: coarse neighbourhood radius (px at the coarse level), >= 1.
        box: odd window (px) averaging each candidate's cost, >= 1.
        keep_weight: factor on the upsampled depth's cost, > 0.
        discontinuity: neighbourhood depth spread, in units of ``span``, above which a pixel
            is re-chosen, >= 0.

    Returns:
        ``(B, H, W)`` depth.

    Example:
        >>> up = upsample_depth(coarse)
        >>> _, rng = residual(up, ref_l, srcs_l)
        >>> up = select_depth_candidates(up, coarse, f[:, 0], f[:, 1:], ref_l, srcs_l, rng.span)
    """
    check_shape(coarse, "coarse", ("B", "h", "w"))
    B, h, w = coarse.shape
    check_shape(upsampled, "upsampled", (B, "H", "W"))
    H, W = upsampled.shape[-2:]
    if H % h or W % w or H // h != W // w:
        raise ValueError(f"upsampled {H}x{W} must be an integer multiple of coarse {h}x{w}")
    check_shape(span, "span", (B, H, W))
    if not (isinstance(radius, int) and radius >= 1):
        raise ValueError(f"radius must be an int >= 1, got {radius!r}")
    if not (isinstance(box, int) and box >= 1 and box % 2):
        raise ValueError(f"box must be an odd int >= 1, got {box!r}")
    if not keep_weight > 0:
        raise ValueError(f"keep_weight must be > 0, got {keep_weight}")
    if not discontinuity >= 0:
        raise ValueError(f"discontinuity must be >= 0, got {discontinuity}")
    factor, k = H // h, 2 * radius + 1
    padded = F.pad(coarse[:, None], (radius,) * 4, mode="replicate")
    neighbours = F.unfold(padded, k).view(B, k * k, h, w)
    spread = neighbours.amax(1) - neighbours.amin(1)
    edge = F.interpolate(spread[:, None], scale_factor=factor, mode="nearest")[:, 0]
    edge = edge > discontinuity * span
    if not bool(edge.any()):
        return upsampled
    candidates = torch.cat(
        [upsampled[:, None], F.interpolate(neighbours, scale_factor=factor, mode="nearest")], 1
    )  # (B, 1 + k^2, H, W)
    if not isinstance(src_features, torch.Tensor):
        src_features = list(src_features)
    with torch.no_grad():  # the choice is an argmin: no gradient through the scores
        costs = []
        for g in range(0, candidates.shape[1], CANDIDATES_PER_CALL):
            group = candidates[:, g:g + CANDIDATES_PER_CALL].detach()
            costs.append(
                variance_cost_volume(ref_features, src_features, ref, srcs, group).mean(1)
            )
        cost = torch.cat(costs, 1)
        if box > 1:
            cost = F.avg_pool2d(cost, box, 1, box // 2, count_include_pad=False)
        cost[:, 0] *= keep_weight
        choice = cost.argmin(1, keepdim=True)
    best = candidates.gather(1, choice)[:, 0]
    return torch.where(edge, best, upsampled)


class DepthCandidateSelection(nn.Module):
    """Module form of :func:`select_depth_candidates` with its settings as attributes.

    Args:
        radius: coarse neighbourhood radius (2: 25 neighbours).
        box: cost averaging window (3).
        keep_weight: factor on the upsampled depth's cost (0.8).
        discontinuity: spread threshold in units of the search span (1.0).
    """

    def __init__(self, radius: int = 2, box: int = 3, keep_weight: float = 0.8,
                 discontinuity: float = 1.0) -> None:
        super().__init__()
        self.radius, self.box = radius, box
        self.keep_weight, self.discontinuity = keep_weight, discontinuity

    def forward(self, upsampled, coarse, ref_features, src_features, ref, srcs, span):
        """See :func:`select_depth_candidates`; returns ``(B, H, W)``."""
        return select_depth_candidates(
            upsampled, coarse, ref_features, src_features, ref, srcs, span,
            self.radius, self.box, self.keep_weight, self.discontinuity,
        )
