"""Spatial windows with a halo: the fast engine's feature-network tiles and the
regulariser's split over workers.

Convolutions are local: a tile computed with a halo at least the receptive-field radius of
the network gives exactly the untiled result in its core (tiles touching the image border see
the same zero padding).
"""

from __future__ import annotations

import functools
import math

__all__ = ["plan_split", "plan_tiles", "windows"]


def _round_up(v: int, align: int) -> int:
    return -(-v // align) * align


def windows(n: int, core: int, halo: int, align: int = 1) -> list[tuple[int, int, int, int]]:
    """Tiles of ``range(n)``: ``(lo, hi, start, end)`` = input window and its exact core.

    Cores ``[start, end)`` of size ``core`` partition ``0 .. n``; the window extends each by
    ``halo`` (clipped to the image) with ``lo`` and ``hi`` multiples of ``align`` (stride-2
    stages need even offsets to sample the same grid as the whole image).
    """
    out = []
    for start in range(0, n, core):
        end = min(start + core, n)
        lo = max(0, (start - halo) // align * align)
        hi = min(n, _round_up(end + halo, align))
        out.append((lo, hi, start, end))
    return out


@functools.lru_cache(maxsize=256)  # pure; called per view and level with the same sizes
def plan_tiles(
    height: int, width: int, depth: int, budget: int | None, halo: int, align: int = 1
) -> tuple[int, int] | None:
    """Core tile size ``(h, w)`` so each window holds ``<= budget`` voxels (``depth`` deep).

    Among row counts ``ny`` (each with the fewest columns that fit), picks the plan that
    processes the fewest voxels (cores plus halos).

    Returns:
        ``(h, w)``, or None when the whole input fits the budget (no tiling) or tiling is
        disabled (``budget`` None).
    """
    if budget is None or depth * height * width <= budget:
        return None

    up = functools.partial(_round_up, align=align)

    best, best_cost, last_ch = None, math.inf, None
    for ny in range(1, height // align + 1):
        ch = up(-(-height // ny))
        if ch == last_ch:  # the same plan as the previous ny (only ~2 sqrt(height) differ)
            continue
        last_ch = ch
        wy = min(height, ch + 2 * halo + 2 * align)
        cw_max = (budget // (depth * wy) - 2 * halo - 2 * align) // align * align
        if cw_max >= width:
            cw = width
        elif cw_max >= align:
            cw = up(-(-width // -(-width // cw_max)))
        else:
            continue
        ys, xs = windows(height, ch, halo, align), windows(width, cw, halo, align)
        cost = sum(hi - lo for lo, hi, _, _ in ys) * sum(hi - lo for lo, hi, _, _ in xs)
        if cost < best_cost:
            best, best_cost = (ch, cw), cost
        if ch <= align:
            break
    if best is None:  # the budget is below any window: halo-sized cores (memory first)
        best = (min(height, up(max(halo, 1))), min(width, up(max(halo, 1))))
    return best


def plan_split(
    height: int, width: int, pieces: int, halo: int, align: int = 1
) -> tuple[list[tuple[int, int, int, int]], list[tuple[int, int, int, int]], float]:
    """The grid of ``pieces`` windows (``ny * nx == pieces``) that processes the fewest pixels.

    Args:
        height, width: the input's size.
        pieces: the number of windows, >= 1.
        halo: pixels added to each side of a core (clipped to the input).
        align: window offsets are multiples of this.

    Returns:
        ``(ys, xs, overhead)``: the row and column windows of :func:`windows` (the pieces are
        their product) and the share of extra pixels the halos add; one whole window and
        0 when ``pieces`` is 1 or no grid of that many windows fits the input.

    Raises:
        ValueError: ``pieces < 1``.
    """
    if pieces < 1:
        raise ValueError(f"pieces must be >= 1, got {pieces}")

    best = None
    for ny in range(1, pieces + 1):
        if pieces % ny:
            continue
        nx = pieces // ny
        ch, cw = _round_up(-(-height // ny), align), _round_up(-(-width // nx), align)
        ys, xs = windows(height, ch, halo, align), windows(width, cw, halo, align)
        if len(ys) != ny or len(xs) != nx:
            continue
        area = sum(hi - lo for lo, hi, _, _ in ys) * sum(hi - lo for lo, hi, _, _ in xs)
        if best is None or area < best[2]:
            best = (ys, xs, area)
    if best is None:
        ys, xs = windows(height, height, halo, align), windows(width, width, halo, align)
        return ys, xs, 0.0
    ys, xs, area = best
    return ys, xs, area / (height * width) - 1.0
