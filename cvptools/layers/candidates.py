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
from cvptools.geometry.tracing import is_tracing
from cvptools.geometry.warping import grid_rays, ray_map, reference_rays, sample_along_rays
from cvptools.layers.cost_volume import BlockRunner, for_each_block, source_views

__all__ = ["select_depth_candidates", "DepthCandidateSelection"]

#: Scoring works on chunks of about this many ``(candidate, pixel)`` samples (bounds the
#: temporary ``(B, C, K, P)`` warped features; small enough to stay in the CPU cache).
SCORE_CHUNK_SAMPLES = 2**16
#: With every pixel scored (``score_all``), blocks of rows of about this many
#: ``(candidate, pixel)`` samples (64 MiB of warped 16-channel float32 features).
EVERY_PIXEL_CHUNK_SAMPLES = 2**20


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
    best_views: int = 2,
    score_all: bool | None = None,
    run_blocks: BlockRunner | None = None,
) -> torch.Tensor:
    """Replace the upsampled depth at coarse depth discontinuities by the best-matching candidate.

    At a fine pixel whose coarse ``(2 radius + 1)^2`` neighbourhood spans more than
    ``discontinuity * span`` in depth, the candidates are its upsampled depth and the depths of
    those coarse neighbours. A candidate's score at a pixel is the channel mean of the squared
    difference between the reference feature and each source view's feature warped there at
    the candidate depth, averaged over the ``best_views`` source views that match best (a
    pixel next to a foreground object is occluded in some views; the variance over all views
    would blame the background depth for them), then averaged over a ``box x box`` window.
    A view that does not see the sample (outside its image or behind it) does not count; a
    candidate seen by fewer than ``best_views`` views at a pixel of the window is never
    chosen. The upsampled depth's score is multiplied by ``keep_weight`` (< 1 keeps it unless
    a neighbour matches clearly better) and the lowest score wins. Elsewhere the upsampled
    depth is returned unchanged. Scores are computed only at the flagged pixels and their
    window, so the cost follows the length of the discontinuities, not the image size
    (``score_all``: every pixel is scored and the choice kept at the flagged ones, the same
    result at a cost that follows the image size, with shapes that do not depend on the
    depths, as a graph exporter needs). Not differentiable in the choice (an argmin); the
    chosen depth carries its gradient.

    ``coarse`` may have the size of ``upsampled`` (factor 1): one propagation pass at the
    same level, moving each boundary by up to ``radius`` pixels towards the better match.

    Args:
        upsampled: ``(B, H, W)`` upsampled coarser depth (e.g. :func:`upsample_depth`).
        coarse: ``(B, h, w)`` the coarser depth, ``H = f h``, ``W = f w`` for an integer ``f``.
        ref_features: ``(B, C, H, W)`` reference features of this level.
        src_features: ``(B, N, C, H_s, W_s)`` source features, or a sequence of ``N`` tensors
            ``(B, C, H_s, W_s)`` (each is read once).
        ref: reference cameras ``(B,)`` of image size ``(H, W)``.
        srcs: source cameras ``(B, N)`` of image size ``(H_s, W_s)``.
        span: ``(B, H, W)`` residual search span at ``upsampled`` (scene unit).
        radius: coarse neighbourhood radius (px at the coarse level), >= 1.
        box: odd window (px) averaging each candidate's score, >= 1.
        keep_weight: factor on the upsampled depth's score, > 0.
        discontinuity: neighbourhood depth spread, in units of ``span``, above which a pixel
            is re-chosen, >= 0.
        best_views: number of best-matching source views averaged, >= 1 (at most ``N`` are
            used).
        score_all: score every pixel instead of gathering the flagged ones; None: while a
            graph exporter records (:func:`~cvptools.geometry.tracing.is_tracing`).
        run_blocks: how the blocks of gathered pixels are scored
            (:data:`~cvptools.layers.cost_volume.BlockRunner`, called once with the indices
            of every source view's blocks; each block writes its own scores). None scores
            them one after another in the calling thread. The result is the same. (Not used
            with ``score_all``.)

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
    check_shape(ref_features, "ref_features", (B, "C", H, W))
    if not (isinstance(radius, int) and radius >= 1):
        raise ValueError(f"radius must be an int >= 1, got {radius!r}")
    if not (isinstance(box, int) and box >= 1 and box % 2):
        raise ValueError(f"box must be an odd int >= 1, got {box!r}")
    if not keep_weight > 0:
        raise ValueError(f"keep_weight must be > 0, got {keep_weight}")
    if not discontinuity >= 0:
        raise ValueError(f"discontinuity must be >= 0, got {discontinuity}")
    if not (isinstance(best_views, int) and best_views >= 1):
        raise ValueError(f"best_views must be an int >= 1, got {best_views!r}")
    views = _views(src_features, srcs, ref_features.shape[1])
    factor, k, HW = H // h, 2 * radius + 1, H * W
    with torch.no_grad():  # the choice is an argmin: no gradient through the scores
        # spread of each coarse k x k neighbourhood (edges replicated), at the fine pixels
        padded = F.pad(coarse[:, None], (radius,) * 4, mode="replicate")
        spread = (F.max_pool2d(padded, k, 1) + F.max_pool2d(-padded, k, 1))[:, 0]
        if factor > 1:
            spread = F.interpolate(spread[:, None], scale_factor=factor, mode="nearest")[:, 0]
        edge = spread > discontinuity * span
    if is_tracing() if score_all is None else score_all:
        return _select_every_pixel(upsampled, coarse, ref_features, views, ref, srcs, edge,
                                   radius, box, keep_weight, best_views)
    with torch.no_grad():
        if not bool(edge.any()):
            return upsampled
        scored = edge
        if box > 1:  # the window of every flagged pixel
            scored = F.max_pool2d(edge[:, None].float(), box, 1, box // 2)[:, 0] > 0
        # Everything below works on gathered pixels: the scored ones (P per sample) and the
        # flagged ones (E), as sorted flat indices padded with HW.
        at = _flat_indices(scored.reshape(B, HW))  # (B, P)
        at_c = at.clamp_max(HW - 1)
        nb = _neighbour_indices(at_c, W, factor, h, w, radius)  # (B, k^2, P)
        cands = torch.cat([upsampled.reshape(B, 1, HW).gather(2, at_c[:, None]),
                           coarse.reshape(B, 1, h * w).expand(-1, k * k, -1)
                           .gather(2, nb)], 1)  # (B, K, P)
        cost = _best_views_cost(ref_features, views, ref, srcs, cands, at_c, best_views,
                                run_blocks)
        flagged = _flat_indices(edge.reshape(B, HW))  # (B, E)
        flagged_c = flagged.clamp_max(HW - 1)
        if box > 1:  # (with box 1 the flagged pixels are the scored ones)
            cost = _box_mean(cost, at, flagged_c, H, W, box)
        cost[:, 0] *= keep_weight
        choice = cost.argmin(1)  # (B, E)
        # the chosen candidate's source: the upsampled map or a coarse pixel
        nb_e = _neighbour_indices(flagged_c, W, factor, h, w, radius)  # (B, k^2, E)
        coarse_at = nb_e.gather(1, (choice - 1).clamp_min(0)[:, None])[:, 0]
    # gathered with gradient: the chosen depth carries it
    best = torch.where(choice == 0, upsampled.reshape(B, HW).gather(1, flagged_c),
                       coarse.reshape(B, h * w).gather(1, coarse_at))
    flat = torch.cat([upsampled.reshape(B, HW), upsampled.new_zeros(B, 1)], 1)
    return flat.scatter(1, flagged, best.to(flat.dtype))[:, :HW].reshape(B, H, W)


def _select_every_pixel(
    upsampled: torch.Tensor,
    coarse: torch.Tensor,
    ref_features: torch.Tensor,
    views: list[torch.Tensor],
    ref: Camera,
    srcs: Camera,
    edge: torch.Tensor,
    radius: int,
    box: int,
    keep_weight: float,
    best_views: int,
) -> torch.Tensor:
    """:func:`select_depth_candidates` with every pixel scored: the candidates as
    ``(B, K, H, W)`` maps (shifted slices of the replicate-padded coarse depth), scores from
    whole-image warps, the box mean from shifted slices. The same choice at the flagged
    pixels ``edge`` ``(B, H, W)``, without gathers or shapes that depend on values."""
    B, H, W = upsampled.shape
    h, w = coarse.shape[-2:]
    factor, k = H // h, 2 * radius + 1
    # the coarse k x k neighbours in row-major order (replicate padding = clamped indices)
    padded = F.pad(coarse[:, None], (radius,) * 4, mode="replicate")[:, 0]
    nb = torch.stack([padded[:, dy:dy + h, dx:dx + w] for dy in range(k) for dx in range(k)], 1)
    if factor > 1:
        nb = F.interpolate(nb, scale_factor=factor, mode="nearest")
    cands = torch.cat([upsampled[:, None], nb.to(upsampled.dtype)], 1)  # (B, K, H, W)
    with torch.no_grad():
        cost = _every_pixel_cost(ref_features, views, ref, srcs, cands.detach(), best_views)
        if box > 1:  # mean over the window inside the image, in float64 as _box_mean
            r = box // 2
            padded_cost = F.pad(cost.double(), (r,) * 4)
            inside = F.pad(cost.new_ones(1, 1, H, W, dtype=torch.float64), (r,) * 4)
            total, count = 0.0, 0.0
            for dy in range(box):
                for dx in range(box):
                    total = total + padded_cost[:, :, dy:dy + H, dx:dx + W]
                    count = count + inside[:, :, dy:dy + H, dx:dx + W]
            cost = (total / count).to(cost.dtype)
        cost = torch.cat([cost[:, :1] * keep_weight, cost[:, 1:]], 1)
        choice = cost.argmin(1, keepdim=True)  # (B, 1, H, W)
    best = cands.gather(1, choice)[:, 0]  # with gradient: the chosen depth carries it
    return torch.where(edge, best, upsampled)


def _every_pixel_cost(
    ref_features: torch.Tensor,
    views: list[torch.Tensor],
    ref: Camera,
    srcs: Camera,
    depth: torch.Tensor,
    best_views: int,
) -> torch.Tensor:
    """``(B, K, H, W)`` float32 scores of :func:`_best_views_cost` for candidate depths
    ``depth`` ``(B, K, H, W)`` at every reference pixel, in blocks of rows of about
    :data:`EVERY_PIXEL_CHUNK_SAMPLES` samples."""
    B, K, H, W = depth.shape
    ref_f = ref_features.float()
    rows = max(1, min(H, EVERY_PIXEL_CHUNK_SAMPLES // max(1, B * K * W)))
    per_view = []
    u, v = ref.pixel_axes()
    for i, feat in enumerate(views):
        A, b, to_grid = ray_map(ref, srcs.view(i), depth.dtype, normalized=True)
        blocks = []
        for r0 in range(0, H, rows):
            r1 = min(H, r0 + rows)
            warped, valid = sample_along_rays(feat, grid_rays(A, u, v[r0:r1], to_grid), b,
                                              depth[:, :, r0:r1])
            score = (warped.float() - ref_f[:, :, None, r0:r1]).square().mean(1)
            blocks.append(score.masked_fill(~valid, float("inf")))
        per_view.append(torch.cat(blocks, 2) if len(blocks) > 1 else blocks[0])
    kept = min(best_views, len(views))
    return torch.stack(per_view, 1).topk(kept, dim=1, largest=False).values.mean(1)


def _flat_indices(mask: torch.Tensor) -> torch.Tensor:
    """``(B, P)`` ascending flat indices of the True entries of ``mask`` ``(B, N)`` per row,
    ``P`` the largest count, shorter rows padded with ``N``."""
    B, N = mask.shape
    nz = mask.nonzero()  # (T, 2), row-major
    counts = mask.sum(1)
    out = torch.full((B, int(counts.max())), N, dtype=torch.long, device=mask.device)
    starts = torch.cumsum(counts, 0) - counts
    out[nz[:, 0], torch.arange(nz.shape[0], device=mask.device) - starts[nz[:, 0]]] = nz[:, 1]
    return out


def _neighbour_indices(q: torch.Tensor, W: int, factor: int, h: int, w: int,
                       radius: int) -> torch.Tensor:
    """``(B, k^2, P)`` flat coarse indices of the ``k x k`` neighbours (row-major, clamped to
    the image like replicate padding) of the fine pixels with flat indices ``q`` ``(B, P)``."""
    B, P = q.shape
    d = torch.arange(-radius, radius + 1, device=q.device)
    cy = (q // W) // factor
    cx = (q % W) // factor
    ny = (cy[:, None, None] + d[None, :, None, None]).clamp(0, h - 1)
    nx = (cx[:, None, None] + d[None, None, :, None]).clamp(0, w - 1)
    return (ny * w + nx).reshape(B, -1, P)


def _box_mean(cost: torch.Tensor, at: torch.Tensor, flagged: torch.Tensor, H: int, W: int,
              box: int) -> torch.Tensor:
    """``(B, K, E)``: per flagged pixel the mean of ``cost`` ``(B, K, P)`` (given at the
    sorted flat pixels ``at`` ``(B, P)``) over its ``box x box`` window inside the image, all
    of whose pixels are among ``at``."""
    B, K, _ = cost.shape
    E = flagged.shape[1]
    r = box // 2
    d = torch.arange(-r, r + 1, device=at.device)
    y = flagged // W
    x = flagged % W
    wy = y[:, :, None, None] + d[None, None, :, None]  # (B, E, box, 1)
    wx = x[:, :, None, None] + d[None, None, None, :]  # (B, E, 1, box)
    inside = ((wy >= 0) & (wy < H) & (wx >= 0) & (wx < W)).reshape(B, E * box * box)
    q = (wy.clamp(0, H - 1) * W + wx.clamp(0, W - 1)).reshape(B, E * box * box)
    j = torch.searchsorted(at, q).clamp_max(at.shape[1] - 1)
    vals = cost.gather(2, j[:, None].expand(-1, K, -1)).view(B, K, E, box * box)
    vals = vals.double().masked_fill_(~inside.view(B, 1, E, box * box), 0.0)
    count = inside.view(B, E, box * box).sum(-1)
    return (vals.sum(-1) / count[:, None]).to(cost.dtype)


def _views(src_features, srcs: Camera, C: int) -> list[torch.Tensor]:
    """The ``N`` source feature maps ``(B, C, H_s, W_s)``, checked against ``srcs``."""
    if len(srcs.batch_shape) != 2:
        raise ValueError(f"srcs must have batch shape (B, N), got {tuple(srcs.batch_shape)}")
    B, N = srcs.batch_shape
    if isinstance(src_features, torch.Tensor):
        check_shape(src_features, "src_features", (B, N, C, srcs.height, srcs.width))
    return list(source_views(src_features, B, C, srcs))  # checks a sequence's views


def _best_views_cost(
    ref_features: torch.Tensor,
    views: list[torch.Tensor],
    ref: Camera,
    srcs: Camera,
    depth: torch.Tensor,
    at: torch.Tensor,
    best_views: int,
    run_blocks: BlockRunner | None = None,
) -> torch.Tensor:
    """``(B, K, P)`` float32 scores of the candidate depths ``depth`` ``(B, K, P)`` at the
    reference pixels of flat indices ``at`` ``(B, P)`` (+inf: seen by too few views).

    The pixels are one row of ``P`` per sample, so the warping works on ``(B, K, 1, P)``
    depths along the gathered reference rays; ``run_blocks`` as in
    :func:`select_depth_candidates`.
    """
    B, C = ref_features.shape[:2]
    K, P = depth.shape[1:]
    ref_f = ref_features.reshape(B, C, -1).gather(2, at[:, None].expand(-1, C, -1)).float()
    per_view = torch.empty(B, len(views), K, P, device=depth.device)
    chunk = max(1, SCORE_CHUNK_SAMPLES // max(1, B * K))

    rays = [reference_rays(ref, srcs.view(i), depth.dtype, at, normalized=True)
            for i in range(len(views))]
    # Every view's blocks at once: one wait for the workers, and blocks enough to share.
    blocks = [(i, p0) for i in range(len(views)) for p0 in range(0, P, chunk)]

    def block(k: int) -> None:
        i, p0 = blocks[k]
        p1 = min(P, p0 + chunk)  # the gathered pixels as one row: (B, K, 1, p) depths
        r, b = rays[i]
        warped, valid = sample_along_rays(views[i], r[:, None, p0:p1], b,
                                          depth[:, :, None, p0:p1])
        warped = warped[:, :, :, 0].float()  # (B, C, K, p)
        score = (warped - ref_f[:, :, None, p0:p1]).square_().mean(1)
        per_view[:, i, :, p0:p1] = score.masked_fill_(~valid[:, :, 0], float("inf"))

    for_each_block(block, range(len(blocks)), run_blocks)  # disjoint scores
    kept = min(best_views, len(views))
    return per_view.topk(kept, dim=1, largest=False).values.mean(1)  # (B, K, P)


class DepthCandidateSelection(nn.Module):
    """Module form of :func:`select_depth_candidates` with its settings as attributes.

    Args:
        radius: coarse neighbourhood radius (2: 25 neighbours).
        box: cost averaging window (3).
        keep_weight: factor on the upsampled depth's cost (0.8).
        discontinuity: spread threshold in units of the search span (1.0).
        best_views: source views averaged in each score (2).
    """

    def __init__(self, radius: int = 2, box: int = 3, keep_weight: float = 0.8,
                 discontinuity: float = 1.0, best_views: int = 2) -> None:
        super().__init__()
        self.radius, self.box = radius, box
        self.keep_weight, self.discontinuity = keep_weight, discontinuity
        self.best_views = best_views

    def forward(self, upsampled, coarse, ref_features, src_features, ref, srcs, span):
        """See :func:`select_depth_candidates`; returns ``(B, H, W)``."""
        return select_depth_candidates(
            upsampled, coarse, ref_features, src_features, ref, srcs, span,
            self.radius, self.box, self.keep_weight, self.discontinuity, self.best_views,
        )
