"""Training losses of CVP-MVSNet."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from cvptools._validation import check_shape

__all__ = ["depth_pyramid", "multilevel_depth_loss", "DEPTH_EDGE_TOLERANCE"]

#: A 2x2 GT block is kept only when its depths agree within this fraction of their mean.
DEPTH_EDGE_TOLERANCE = 0.01


def depth_pyramid(
    depth: torch.Tensor, mask: torch.Tensor | None, levels: int
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Ground-truth depth and mask per level, consistent with the image pyramid.

    Level ``l + 1`` pixel ``(u, v)`` sits at the centre of the 2x2 block ``2u..2u+1,
    2v..2v+1`` of level ``l`` (the half-pixel rule), so its depth is the block's mean. A block
    is valid only when all four depths are valid and agree within
    :data:`DEPTH_EDGE_TOLERANCE` of their mean (averaging across a depth edge would invent a
    surface that is not there).

    Args:
        depth: ``(B, H, W)`` GT depth; 0 or non-finite = invalid.
        mask: optional ``(B, H, W)`` bool of valid pixels (combined with the depth test).
        levels: number of levels.

    Returns:
        List over levels (finest first) of ``(depth (B, H_l, W_l), mask (B, H_l, W_l))``.
    """
    check_shape(depth, "depth", ("B", "H", "W"))
    valid = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.shape != depth.shape:
            got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
            raise ValueError(f"mask must be a tensor of shape {tuple(depth.shape)}, got {got}")
        valid = valid & mask.bool()
    d = torch.where(valid, depth, torch.zeros_like(depth))
    out = [(d, valid)]
    for _ in range(levels - 1):
        d, valid = out[-1]
        x = d.unsqueeze(1)
        v = valid.unsqueeze(1).to(d.dtype)
        mean = F.avg_pool2d(x, 2)
        all_valid = F.avg_pool2d(v, 2) > 0.999
        hi = F.max_pool2d(torch.where(v > 0, x, torch.full_like(x, -torch.inf)), 2)
        lo = -F.max_pool2d(torch.where(v > 0, -x, torch.full_like(x, -torch.inf)), 2)
        flat = (hi - lo) <= DEPTH_EDGE_TOLERANCE * mean.abs()
        ok = (all_valid & flat).squeeze(1)
        out.append((torch.where(ok, mean.squeeze(1), torch.zeros_like(mean.squeeze(1))), ok))
    return out


def multilevel_depth_loss(
    depths: Sequence[torch.Tensor],
    gt_depth: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The paper's loss: per level the mean L1 error over valid GT pixels, summed over levels.

    Args:
        depths: estimated depths per level, finest first, ``(B, H / 2^l, W / 2^l)`` (as in
            :attr:`cvptools.models.CVPOutput.depths`).
        gt_depth: ``(B, H, W)`` GT depth at input resolution (0 / non-finite = invalid).
        mask: optional ``(B, H, W)`` bool of pixels to supervise.

    Returns:
        Scalar loss (scene unit). Levels without any valid pixel contribute 0.
    """
    if not depths:
        raise ValueError("depths must hold at least one level")
    gts = depth_pyramid(gt_depth, mask, len(depths))
    total = depths[0].new_zeros(())
    for level, (est, (gt, valid)) in enumerate(zip(depths, gts)):
        if est.shape != gt.shape:
            raise ValueError(
                f"depths[{level}] has shape {tuple(est.shape)}, expected {tuple(gt.shape)}"
            )
        n = valid.sum()
        err = torch.where(valid, (est - gt).abs(), torch.zeros_like(est)).sum()
        total = total + err / n.clamp_min(1)
    return total
