"""The variance cost volume, streamed one source view at a time."""

from __future__ import annotations

import torch
from torch import nn

from cvptools._validation import check_batch, check_shape
from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import warp_to_reference

__all__ = ["variance_cost_volume", "VarianceCostVolume"]


def variance_cost_volume(
    ref_features: torch.Tensor,
    src_features: torch.Tensor,
    ref: Camera,
    srcs: Camera,
    depth_hypotheses: torch.Tensor,
) -> torch.Tensor:
    """The paper's variance cost over the reference and ``N`` source views.

    ``C = sum_i w_i f_i^2 / n - (sum_i w_i f_i / n)^2`` per feature channel, pixel and
    hypothesis, where ``f_0`` is the reference feature (always counted), ``f_i`` the warped
    features of source view ``i``, ``w_i`` its validity (1 where the sample falls inside the
    source image and in front of its camera, else 0) and ``n = 1 + sum_i w_i``: a pixel's cost
    averages over the views that see it. A pixel no source view sees gets cost 0.

    Source views are streamed: only a running sum and sum of squares ``(B, C, M, H, W)`` are
    kept, so peak memory does not grow with ``N`` and no ``(B, V, C, M, H, W)`` tensor exists.

    Args:
        ref_features: ``(B, C, H, W)`` reference features.
        src_features: ``(B, N, C, H_s, W_s)`` source features.
        ref: reference cameras ``(B,)`` of image size ``(H, W)`` (this level's intrinsics).
        srcs: source cameras ``(B, N)`` of image size ``(H_s, W_s)``.
        depth_hypotheses: ``(B, M)`` plane depths or ``(B, M, H, W)`` per-pixel depths.

    Returns:
        The cost volume ``(B, C, M, H, W)``.
    """
    check_shape(ref_features, "ref_features", ("B", "C", ref.height, ref.width))
    check_shape(src_features, "src_features", ("B", "N", ref_features.shape[1], "H", "W"))
    B, N = src_features.shape[:2]
    check_batch(ref_features.shape[0], B, "src_features")
    if tuple(srcs.batch_shape) != (B, N):
        raise ValueError(f"srcs must have batch shape ({B}, {N}), got {tuple(srcs.batch_shape)}")
    M = depth_hypotheses.shape[1]
    H, W = ref.image_size
    ref_vol = ref_features.unsqueeze(2)  # (B, C, 1, H, W), broadcast over hypotheses
    total = ref_vol.expand(-1, -1, M, -1, -1).clone()
    total_sq = (ref_vol * ref_vol).expand(-1, -1, M, -1, -1).clone()
    count = torch.ones(B, 1, M, H, W, dtype=ref_features.dtype, device=ref_features.device)
    for i in range(N):
        warped, valid = warp_to_reference(src_features[:, i], ref, srcs.view(i), depth_hypotheses)
        # In place: peak memory stays at the two accumulators plus one warped volume.
        total.add_(warped)
        total_sq.addcmul_(warped, warped)
        count.add_(valid.unsqueeze(1))
        del warped, valid
    mean = total.div_(count)
    # E[f^2] - E[f]^2; clamp the rounding error that can make it slightly negative.
    return total_sq.div_(count).addcmul_(mean, mean, value=-1).clamp_min_(0)


class VarianceCostVolume(nn.Module):
    """Module form of :func:`variance_cost_volume` (no parameters)."""

    def forward(
        self,
        ref_features: torch.Tensor,
        src_features: torch.Tensor,
        ref: Camera,
        srcs: Camera,
        depth_hypotheses: torch.Tensor,
    ) -> torch.Tensor:
        """See :func:`variance_cost_volume`; returns ``(B, C, M, H, W)``."""
        return variance_cost_volume(ref_features, src_features, ref, srcs, depth_hypotheses)
