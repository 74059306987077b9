"""The variance cost volume, streamed one source view at a time."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import normalize_pixel_coordinates
from torch import nn

from cvptools._validation import check_batch, check_shape
from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import (
    _check_hypotheses,
    _inside_source,
    _normalized_reference_rays,
    _project_rays,
    _project_to_grid,
    _reference_rays,
    warp_to_reference,
)
from cvptools.layers._fastconv import empty_mapped

__all__ = ["variance_cost_volume", "VarianceCostVolume", "WARP_CHUNK_SAMPLES"]


#: Inference (autograd off) builds the volume in blocks of reference rows holding about this
#: many ``(b, m, h, w)`` samples: each block's warped features (~64 B a sample with 16 float32
#: channels) stay in the CPU cache while they are accumulated, so the volume-sized running sums
#: are read and written once per source view instead of several times.
WARP_CHUNK_SAMPLES = 2**16


def _rows_per_block(B: int, M: int, H: int, W: int) -> int:
    return max(1, min(H, WARP_CHUNK_SAMPLES // max(1, B * M * W)))


def _variance_no_grad(
    ref_features: torch.Tensor,
    src_features: Iterator[torch.Tensor],
    ref: Camera,
    srcs: Camera,
    depth_hypotheses: torch.Tensor,
) -> torch.Tensor:
    """Inference form of :func:`variance_cost_volume`, equal to it up to float rounding
    (tested: 1e-12 relative in float64, 1e-5 in float32).

    The arithmetic of :func:`~cvptools.geometry.warp_to_reference` plus the running sums,
    reordered: per source view, blocks of reference rows are projected, sampled and
    accumulated while they are in the cache, and the last view turns each block into its
    variance at once. The rays are premultiplied by the pixel-to-grid normalisation, so a
    block projects straight to ``grid_sample`` coordinates and the inside test is
    ``max(|x|, |y|) <= 1`` (5 tensor ops a block instead of 17, ~1 ms less per 2**16
    samples). Invalid samples get a grid point far outside the image, so ``grid_sample``
    returns exact zeros and no volume-sized mask product is needed.
    """
    B, C, H, W = ref_features.shape
    ref_features = ref_features.contiguous()  # once, not per block, whatever its layout
    N = srcs.batch_shape[1]
    M = depth_hypotheses.shape[1]
    d_all = _check_hypotheses(depth_hypotheses, B, H, W)  # (B, M, H, W), planes broadcast
    dtype = ref_features.dtype
    dev = ref_features.device
    total = empty_mapped((B, C, M, H, W), dtype, dev)
    out = empty_mapped((B, C, M, H, W), dtype, dev)
    count = empty_mapped((B, 1, M, H, W), dtype, dev)
    rows = _rows_per_block(B, M, H, W)
    i = -1
    for feat in src_features:
        i += 1
        # grid_sample reads a pixel's channels from one cache line in channels_last:
        # ~2.5x faster on CPU, same values.
        feat = feat.contiguous(memory_format=torch.channels_last)
        src = srcs.view(i)
        Hs, Ws = src.image_size
        far_outside = Ws > 1 and Hs > 1  # else every grid point samples the one row/column
        if far_outside:  # project straight to grid_sample's normalised coordinates
            rays, b = _normalized_reference_rays(ref, src, d_all.dtype)
        else:
            rays, b = _reference_rays(ref, src, d_all.dtype)
        for r0 in range(0, H, rows):
            r1 = min(H, r0 + rows)
            if far_outside:
                norm, valid = _project_to_grid(d_all[:, :, r0:r1], rays[:, r0:r1], b)
                norm = norm.masked_fill_(~valid.unsqueeze(-1), _OUTSIDE).to(feat.dtype)
            else:
                pix, front = _project_rays(d_all[:, :, r0:r1], rays[:, r0:r1], b)
                valid = _inside_source(pix, front, Hs, Ws)
                norm = normalize_pixel_coordinates(pix, Hs, Ws).to(feat.dtype)
                del pix, front
            warped = F.grid_sample(
                feat, norm.reshape(B, -1, W, 2), mode="bilinear", padding_mode="zeros",
                align_corners=True,
            ).view(B, C, M, r1 - r0, W)
            del norm
            seen = valid.unsqueeze(1).to(dtype)
            if not far_outside:
                warped = warped * seen
            t, q, c = (a[:, :, :, r0:r1] for a in (total, out, count))
            last = i == N - 1
            if i == 0:  # the reference is counted once, with the first view
                rf = ref_features[:, :, None, r0:r1]
                torch.add(warped, rf, out=t)
                torch.addcmul(rf * rf, warped, warped, out=q)
                del rf
                torch.add(seen, 1, out=c)
                if last:
                    mean, inv = t, c.reciprocal()
            elif not last:
                t.add_(warped)
                q.addcmul_(warped, warped)
                c.add_(seen)
            else:  # the sums are finished in the block's own buffers: total is not written
                q.addcmul_(warped, warped)
                mean, inv = warped.add_(t), seen.add_(c).reciprocal_()
            if last:  # E[f^2] - E[f]^2, clamping rounding below zero
                mean.mul_(inv)
                q.mul_(inv).addcmul_(mean, mean, value=-1).clamp_min_(0)
                del mean, inv
            del warped, seen, valid
        del feat
    return out


#: Normalised grid coordinate of invalid samples: all four bilinear taps fall outside any
#: image of width or height >= 2, so zero padding makes the sample exactly 0.
_OUTSIDE = -4.0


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
    off, each view is warped and accumulated in blocks of reference rows (about
    :data:`WARP_CHUNK_SAMPLES` samples, small enough to stay in the CPU cache) and the last
    view finishes each block's variance at once: the same values up to float rounding (the
    projection goes straight to normalised grid coordinates), with the temporary memory
    bounded by one block and ~3x less time at 640x480.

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
    if not torch.is_grad_enabled() and N != 0:
        return _variance_no_grad(
            ref_features, _source_views(src_features, B, C, srcs), ref, srcs, depth_hypotheses
        )
    M = depth_hypotheses.shape[1]
    H, W = ref.image_size
    ref_vol = ref_features.unsqueeze(2)  # (B, C, 1, H, W), broadcast over hypotheses
    total = ref_vol.expand(-1, -1, M, -1, -1).clone()
    total_sq = (ref_vol * ref_vol).expand(-1, -1, M, -1, -1).clone()
    count = torch.ones(B, 1, M, H, W, dtype=ref_features.dtype, device=ref_features.device)
    i = -1  # no enumerate(): its reused result tuple would keep the last view alive
    for feat in _source_views(src_features, B, C, srcs):
        i += 1
        warped, valid = warp_to_reference(feat, ref, srcs.view(i), depth_hypotheses)
        # In place: peak memory stays at the two accumulators plus one warped volume.
        total.add_(warped)
        total_sq.addcmul_(warped, warped)
        count.add_(valid.unsqueeze(1))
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
