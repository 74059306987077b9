"""Soft-argmax depth regression and the confidence of the estimate."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cvptools._validation import check_shape

__all__ = ["soft_argmax_depth", "window_confidence", "DepthRegression"]


def _per_pixel(hypotheses: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    if hypotheses.dim() == 2:
        check_shape(hypotheses, "hypotheses", (logits.shape[0], logits.shape[1]))
        return hypotheses[:, :, None, None]
    check_shape(hypotheses, "hypotheses", tuple(logits.shape))
    return hypotheses


def window_confidence(probability: torch.Tensor, window: int = 4) -> torch.Tensor:
    """Probability mass of the ``window`` hypotheses around the expected hypothesis index.

    With expected index ``k = sum_m m P_m``, the window (for ``window = 4``) covers indices
    ``floor(k) - 1 .. floor(k) + 2`` (the two hypotheses either side of the estimate),
    shifted to stay inside ``0 .. M-1``.

    Args:
        probability: ``(B, M, H, W)``, summing to 1 over ``M``.
        window: number of hypotheses summed (<= M).

    Returns:
        ``(B, H, W)`` confidence in ``[0, 1]``.
    """
    check_shape(probability, "probability", ("B", "M", "H", "W"))
    M = probability.shape[1]
    window = min(window, M)
    idx = torch.arange(M, device=probability.device, dtype=probability.dtype)
    k = (probability * idx[None, :, None, None]).sum(1)
    start = (torch.floor(k) - (window // 2 - 1)).long().clamp(0, M - window)
    # Window sums of every start index, then pick each pixel's start.
    sums = F.avg_pool3d(probability.unsqueeze(1), (window, 1, 1), stride=1).squeeze(1) * window
    return sums.gather(1, start.unsqueeze(1)).squeeze(1)


def soft_argmax_depth(
    logits: torch.Tensor, hypotheses: torch.Tensor, window: int = 4
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Soft-argmax depth over absolute planes or per-pixel (residual) hypotheses.

    ``P = softmax(logits)`` over hypotheses and ``depth = sum_m d_m P_m``. For residual
    hypotheses ``d_m = D_up + r_m`` this equals ``D_up + sum_m r_m P_m`` (paper step 5).

    Args:
        logits: regulariser output ``(B, M, H, W)``.
        hypotheses: ``(B, M)`` plane depths or ``(B, M, H, W)`` per-pixel depths.
        window: hypotheses summed for the confidence (see :func:`window_confidence`).

    Returns:
        ``depth`` ``(B, H, W)``, ``confidence`` ``(B, H, W)`` and ``probability``
        ``(B, M, H, W)``; depth and probability in the dtype of ``logits`` promoted to float32
        at least (so a bf16 network still regresses in float32).
    """
    check_shape(logits, "logits", ("B", "M", "H", "W"))
    dtype = torch.promote_types(logits.dtype, torch.float32)
    prob = torch.softmax(logits.to(dtype), dim=1)
    d = _per_pixel(hypotheses.to(dtype), prob)
    depth = (prob * d).sum(1)
    return depth, window_confidence(prob, window), prob


class DepthRegression(nn.Module):
    """Module form of :func:`soft_argmax_depth`.

    Args:
        confidence_window: hypotheses summed for the confidence (4 as released).
    """

    def __init__(self, confidence_window: int = 4) -> None:
        super().__init__()
        self.confidence_window = int(confidence_window)

    def forward(
        self, logits: torch.Tensor, hypotheses: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(depth (B, H, W), confidence (B, H, W), probability (B, M, H, W))``."""
        return soft_argmax_depth(logits, hypotheses, self.confidence_window)
