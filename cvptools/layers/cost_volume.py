"""The variance cost volume, streamed one source view at a time."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import normalize_pixel_coordinates
from torch import nn

from cvptools._validation import check_batch, check_shape
from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import project_reference_rays, warp_to_reference

__all__ = ["variance_cost_volume", "VarianceCostVolume", "WARP_CHUNK_SAMPLES"]


#: Inference (autograd off) warps about this many ``(b, m, h, w)`` samples at a time
#: (~90 B of temporaries each with 16 channels; each slice also pays a per-pixel setup).
WARP_CHUNK_SAMPLES = 2**19


def _warp_no_grad(
    src_features: torch.Tensor, ref: Camera, src: Camera, depth_hypotheses: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~cvptools.geometry.warp_to_reference` with the validity mask applied in place.

    Bit-identical to it (tested) with one volume-sized temporary fewer; inference only.
    """
    B, _, Hs, Ws = src_features.shape
    H, W = ref.image_size
    pix, front = project_reference_rays(ref, src, depth_hypotheses)
    M = pix.shape[1]
    u, v = pix[..., 0], pix[..., 1]
    valid = front & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    norm = normalize_pixel_coordinates(pix, Hs, Ws).to(src_features.dtype)
    del pix, u, v, front
    sampled = F.grid_sample(
        src_features, norm.reshape(B, M * H, W, 2), mode="bilinear", padding_mode="zeros",
        align_corners=True,
    )
    del norm
    # A float mask (as warp_to_reference multiplies by): mul_ by a bool tensor is ~2x slower.
    return sampled.view(B, -1, M, H, W).mul_(valid.unsqueeze(1).to(sampled.dtype)), valid


def _source_views(
    src_features: torch.Tensor | Iterable[torch.Tensor], B: int, C: int, srcs: Camera
) -> Iterator[torch.Tensor]:
    """Yield the ``(B, C, H_s, W_s)`` features of each source view, checking each one."""
    N = srcs.batch_shape[1]
    if isinstance(src_features, torch.Tensor):
        for i in range(N):
            yield src_features[:, i]
        return
    n = 0
    for f in src_features:
        if n >= N:
            raise ValueError(f"src_features holds more than the {N} views of srcs")
        check_shape(f, f"src_features[{n}]", (B, C, srcs.height, srcs.width))
        yield f
        del f  # before the next view's features are made
        n += 1
    if n != N:
        raise ValueError(f"src_features holds {n} views, srcs has {N}")


def variance_cost_volume(
    ref_features: torch.Tensor,
    src_features: torch.Tensor | Iterable[torch.Tensor],
    ref: Camera,
    srcs: Camera,
    depth_hypotheses: torch.Tensor,
) -> torch.Tensor:
    """The paper's variance cost over the reference and ``N`` source views.

    ``C = sum_i w_i f_i^2 / n - (sum_i w_i f_i / n)^2`` per feature channel, pixel and
    hypothesis, where ``f_0`` is the reference feature (always counted), ``f_i`` the warped
    features of source view ``i``, ``w_i`` its validity (1 where the sample falls inside the
    source image and in front of its camera, else 0) and ``n = 1 + sum_i w_i``: a pixel's cost
    averages over the views that see it. A pixel no source view sees gets cost 0 (up to the
    rounding of ``f^2 - f f``).

    Source views are streamed: only a running sum and sum of squares ``(B, C, M, H, W)`` are
    kept, so peak memory does not grow with ``N`` and no ``(B, V, C, M, H, W)`` tensor exists.
    ``src_features`` may be an iterable (e.g. a generator computing each view's features when
    it is needed), so only one source view's features need to exist at a time. With autograd
    off, each view is warped in equal slices of hypotheses (about :data:`WARP_CHUNK_SAMPLES`
    samples), which bounds the temporary memory and gives bit-identical results.

    Args:
        ref_features: ``(B, C, H, W)`` reference features.
        src_features: ``(B, N, C, H_s, W_s)`` source features, or an iterable of ``N``
            tensors ``(B, C, H_s, W_s)`` in the order of ``srcs``.
        ref: reference cameras ``(B,)`` of image size ``(H, W)`` (this level's intrinsics).
        srcs: source cameras ``(B, N)`` of image size ``(H_s, W_s)``.
        depth_hypotheses: ``(B, M)`` plane depths or ``(B, M, H, W)`` per-pixel depths.

    Returns:
        The cost volume ``(B, C, M, H, W)``.
    """
    check_shape(ref_features, "ref_features", ("B", "C", ref.height, ref.width))
    B, C = ref_features.shape[:2]
    if isinstance(src_features, torch.Tensor):
        check_shape(src_features, "src_features", ("B", "N", C, "H", "W"))
        check_batch(B, src_features.shape[0], "src_features")
        N = src_features.shape[1]
    else:
        N = srcs.batch_shape[1] if len(srcs.batch_shape) == 2 else "N"
    if tuple(srcs.batch_shape) != (B, N):
        raise ValueError(f"srcs must have batch shape ({B}, {N}), got {tuple(srcs.batch_shape)}")
    M = depth_hypotheses.shape[1]
    H, W = ref.image_size
    ref_vol = ref_features.unsqueeze(2)  # (B, C, 1, H, W), broadcast over hypotheses
    total = ref_vol.expand(-1, -1, M, -1, -1).clone()
    total_sq = (ref_vol * ref_vol).expand(-1, -1, M, -1, -1).clone()
    count = torch.ones(B, 1, M, H, W, dtype=ref_features.dtype, device=ref_features.device)
    # Autograd keeps every warped volume anyway: slicing only pays off without it.
    step = M
    if not torch.is_grad_enabled():  # equal slices of at most WARP_CHUNK_SAMPLES samples
        slices = -(-M * B * H * W // WARP_CHUNK_SAMPLES)
        step = -(-M // slices)
    i = -1  # no enumerate(): its reused result tuple would keep the last view alive
    for feat in _source_views(src_features, B, C, srcs):
        i += 1
        if not torch.is_grad_enabled():
            # grid_sample reads a pixel's channels from one cache line in channels_last:
            # ~2.5x faster on CPU, same values (the output stays contiguous).
            feat = feat.contiguous(memory_format=torch.channels_last)
        src = srcs.view(i)
        for m0 in range(0, M, step):
            m1 = min(M, m0 + step)
            hyp = depth_hypotheses if (m0, m1) == (0, M) else depth_hypotheses[:, m0:m1]
            warp = warp_to_reference if torch.is_grad_enabled() else _warp_no_grad
            warped, valid = warp(feat, ref, src, hyp)
            # In place: peak memory stays at the two accumulators plus one warped slice.
            if (m0, m1) == (0, M):
                total.add_(warped)
                total_sq.addcmul_(warped, warped)
                count.add_(valid.unsqueeze(1))
            else:
                total[:, :, m0:m1].add_(warped)
                total_sq[:, :, m0:m1].addcmul_(warped, warped)
                count[:, :, m0:m1].add_(valid.unsqueeze(1))
            del warped, valid
        del feat
    mean = total.div_(count)
    # E[f^2] - E[f]^2; clamp the rounding error that can make it slightly negative.
    return total_sq.div_(count).addcmul_(mean, mean, value=-1).clamp_min_(0)


class VarianceCostVolume(nn.Module):
    """Module form of :func:`variance_cost_volume` (no parameters)."""

    def forward(
        self,
        ref_features: torch.Tensor,
        src_features: torch.Tensor | Iterable[torch.Tensor],
        ref: Camera,
        srcs: Camera,
        depth_hypotheses: torch.Tensor,
    ) -> torch.Tensor:
        """See :func:`variance_cost_volume`; returns ``(B, C, M, H, W)``."""
        return variance_cost_volume(ref_features, src_features, ref, srcs, depth_hypotheses)
