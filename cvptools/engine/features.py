"""Fast CPU inference of :class:`~cvptools.layers.FeatureNet`.

Each conv fused with its LeakyReLU (:func:`~cvptools.engine.fastconv.conv`) in
``channels_last`` layout, at most ``tile_pixels`` pixels per conv call: images one after
another, large images in spatial tiles with a halo of one pixel per conv, which reproduces
the untiled result exactly (:mod:`cvptools.engine.tiling`). A tile's window shrinks by a pixel
per conv on its sides inside the image (each conv computes only the pixels the next one
reads): along the rows always, along the columns where both sides are inside (a column
narrowed off a ``channels_last`` tensor would need a copy). The tiles may run on
single-threaded workers (:mod:`cvptools.engine.workers`), each taking the next tile when free.
"""

from __future__ import annotations

import torch
from torch import nn

from cvptools._validation import check_shape
from cvptools.engine import fastconv as fc
from cvptools.engine import tiling
from cvptools.engine.workers import SingleThreadWorkers
from cvptools.layers.pyramid import FeatureNet

__all__ = ["can_run_fast", "fast_features"]


def can_run_fast(net: nn.Module) -> bool:
    """Whether the fast path applies: autograd off, ``net`` a :class:`FeatureNet` in eval mode
    with its own forward and layers of (3x3 conv, stride 1, padding 1, LeakyReLU) pairs."""
    if torch.is_grad_enabled() or not isinstance(net, FeatureNet) or net.training:
        return False
    if type(net).forward is not FeatureNet.forward or "forward" in vars(net):
        return False
    mods = list(net.layers)
    if not mods or len(mods) % 2:
        return False
    return all(
        isinstance(conv, nn.Conv2d) and isinstance(act, nn.LeakyReLU)
        and conv.kernel_size == (3, 3) and conv.padding == (1, 1)
        and conv.stride == (1, 1) and conv.dilation == (1, 1) and conv.groups == 1
        and conv.padding_mode == "zeros"
        for conv, act in zip(mods[::2], mods[1::2])
    )


def fast_features(
    net: FeatureNet,
    images: torch.Tensor,
    memory_format: torch.memory_format = torch.contiguous_format,
    tile_pixels: int | None = 2**16,
    channels_last: bool = True,
    workers: SingleThreadWorkers | None = None,
) -> torch.Tensor:
    """Features of ``net`` (:func:`can_run_fast`) on ``images``.

    Args:
        net: the feature network.
        images: ``(N, C, H, W)``.
        memory_format: layout of the result.
        tile_pixels: most pixels per conv call (a tile's window including its halo); None
            runs the whole batch at once.
        channels_last: compute in ``channels_last`` layout.
        workers: run the tiles (or, for images that fit ``tile_pixels`` whole, groups of
            images) on these single-threaded workers, each tile in whichever is free; None
            runs them one after another in the calling thread on torch's threads. The
            result is the same.

    Returns:
        ``(N, F, H, W)`` in ``memory_format``, in the autocast dtype (else ``images``').
    """
    check_shape(images, "images", ("N", "C", "H", "W"))
    N, _, H, W = images.shape
    dtype = fc.autocast_dtype(images)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    mods = list(net.layers)
    params = [
        (c.weight.to(dtype).contiguous(memory_format=fmt),
         None if c.bias is None else c.bias.to(dtype), a.negative_slope)
        for c, a in zip(mods[::2], mods[1::2])
    ]

    def run(x: torch.Tensor, top: bool = True, bottom: bool = True, left: bool = True,
            right: bool = True) -> tuple[torch.Tensor, int, int]:
        """The features of the window ``x``; ``top`` ... ``right``: which of its sides are
        the image's (zero padding there). Returns them and the rows and columns of ``x``
        their first row and column lie at (0 where nothing shrank)."""
        x = x.to(dtype).contiguous(memory_format=fmt)
        # Rows: pad where a side is the image's, then drop the (wrong) row the padding gave
        # the other side: a view, as rows are outermost in channels_last. Columns shrink only
        # when both sides are inside; else both keep the padding and the halo absorbs it.
        pad_rows, pad_cols = int(top or bottom), int(left or right)
        dy = dx = 0
        for w, b, slope in params:
            x = fc.conv(x, w, b, padding=(pad_rows, pad_cols), act="leaky_relu", slope=slope)
            if pad_rows and not (top and bottom):
                x = x.narrow(2, int(not top), x.shape[2] - 1)
            dy += not top
            dx += not pad_cols
        return x, dy, dx

    if workers is None and (tile_pixels is None or N * H * W <= tile_pixels):
        return run(images)[0].contiguous(memory_format=memory_format)
    out = torch.empty(N, params[-1][0].shape[0], H, W, dtype=dtype, device=images.device,
                      memory_format=memory_format)
    halo = len(params)  # one pixel per 3x3 conv
    budget = N * H * W if tile_pixels is None else tile_pixels
    tile = None if N * H * W <= budget else tiling.plan_tiles(H, W, 1, budget, halo)
    if tile is None:  # whole images, as many per call as fit
        step = max(1, budget // (H * W))
        if workers is not None:  # at least one group per worker
            step = min(step, -(-N // workers.n))
        pieces = [(n, n + step, 0, H, 0, H, 0, W, 0, W) for n in range(0, N, step)]
    else:
        pieces = [(n, n + 1, *ty, *tx) for n in range(N)
                  for ty in tiling.windows(H, tile[0], halo)
                  for tx in tiling.windows(W, tile[1], halo)]

    def piece(p: tuple[int, ...]) -> None:
        n0, n1, y0, y1, ys, ye, x0, x1, xs, xe = p
        f, dy, dx = run(images[n0:n1, :, y0:y1, x0:x1], y0 == 0, y1 == H, x0 == 0, x1 == W)
        y0, x0 = y0 + dy, x0 + dx
        out[n0:n1, :, ys:ye, xs:xe] = f[..., ys - y0:ye - y0, xs - x0:xe - x0]

    if workers is None:
        for p in pieces:
            piece(p)
    else:
        workers.map(piece, pieces)
    return out
