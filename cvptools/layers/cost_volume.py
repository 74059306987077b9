"""The variance cost volume: every source view inside each block of rows (the whole volume,
or any window of it where it is read: :class:`VarianceRows`), or the views streamed one at a
time."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from cvptools._validation import check_batch, check_shape
from cvptools.geometry.camera import Camera
from cvptools.geometry.tracing import is_tracing
from cvptools.geometry.warping import check_hypotheses, grid_rays, ray_map, sample_along_rays

__all__ = [
    "variance_cost_volume", "VarianceCostVolume", "VarianceOptions", "VarianceRows",
    "WARP_CHUNK_SAMPLES", "source_views", "BlockRunner", "for_each_block",
]


#: With autograd off the volume is built in blocks of reference rows holding about this many
#: ``(b, m, h, w)`` samples: each block's warped features (~64 B a sample with 16 float32
#: channels) stay in the CPU cache while they are accumulated, so the sums are read and
#: written once per block and source view instead of several times.
WARP_CHUNK_SAMPLES = 2**16


@dataclass(frozen=True)
class VarianceOptions:
    """Variants of the variance cost that the released implementation uses (all off: the
    paper's masked variance). See docs/design.md sec. 4.1-4.2.

    Attributes:
        squared_reference_mean: the released code squares the reference volume in place
            before summing, so ``f_0^2`` also enters the mean term: cost
            ``(f_0^2 + sum_i f_i^2) / n - ((f_0^2 + sum_i f_i) / n)^2``, not clamped at 0.
        count_all_views: ``n = V`` everywhere and samples outside a source image keep what
            the zero-padded bilinear read gives (no validity mask).
        released_sampling: sample with ``align_corners=False`` on coordinates normalised by
            ``(W - 1) / 2`` (pixel ``x`` read at ``x W / (W - 1) - 0.5``).
        require_positive: refuse hypotheses <= 0 (``ValueError``); the released code carries
            on with them (such points sample nothing where they are behind the source camera).
    """

    squared_reference_mean: bool = False
    count_all_views: bool = False
    released_sampling: bool = False
    require_positive: bool = True


#: How independent blocks of work run: ``run_blocks(fn, starts)`` must call ``fn(start)``
#: once for every start and return when all have ended, in any order or at once (e.g.
#: :meth:`cvptools.engine.SingleThreadWorkers.map`).
BlockRunner = Callable[[Callable[[int], None], Sequence[int]], object]


def for_each_block(fn: Callable[[int], None], starts: Sequence[int],
                   run_blocks: BlockRunner | None = None) -> None:
    """``fn(start)`` for every start: through ``run_blocks`` where given and there is more
    than one block, else one after another in the calling thread. The blocks must be
    independent (each writes its own part of the result)."""
    if run_blocks is None or len(starts) == 1:
        for start in starts:
            fn(start)
    else:
        run_blocks(fn, starts)


def _rows_per_block(B: int, M: int, H: int, W: int) -> int:
    return max(1, min(H, WARP_CHUNK_SAMPLES // max(1, B * M * W)))


def source_views(
    src_features: torch.Tensor | Iterable[torch.Tensor], B: int, C: int, srcs: Camera
) -> Iterator[torch.Tensor]:
    """Yield the ``(B, C, H_s, W_s)`` features of each of the ``N`` source views of ``srcs``
    (batch shape ``(B, N)``) from a ``(B, N, C, H_s, W_s)`` tensor or an iterable of views,
    checking each iterated view's shape and their count (``ValueError``)."""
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
    options: VarianceOptions | None = None,
    run_blocks: BlockRunner | None = None,
) -> torch.Tensor:
    """The paper's variance cost over the reference and ``N`` source views.

    ``C = sum_i w_i f_i^2 / n - (sum_i w_i f_i / n)^2`` per feature channel, pixel and
    hypothesis, where ``f_0`` is the reference feature (always counted), ``f_i`` the features
    of source view ``i`` warped by :func:`~cvptools.geometry.sample_along_rays` (the sampling
    of :func:`~cvptools.geometry.warp_to_reference`), ``w_i`` its validity (1 where the sample
    falls inside the source image and in front of its camera, else 0) and
    ``n = 1 + sum_i w_i``: a pixel's cost averages over the views that see it. A pixel no
    source view sees gets cost 0 (up to the rounding of ``f^2 - f f``). ``options`` selects
    the released implementation's variants instead (:class:`VarianceOptions`).

    No ``(B, V, C, M, H, W)`` tensor exists. With autograd off the volume is built in blocks
    of reference rows (about :data:`WARP_CHUNK_SAMPLES` samples, small enough to stay in the
    CPU cache), in one of two orders:

    - ``src_features`` a tensor or a sequence of tensors (every view already in memory):
      each block takes every source view in turn, in block-sized sums, and writes its
      variance once; no volume-sized sums exist beside the result. This is
      :meth:`VarianceRows.volume`, and :class:`VarianceRows` gives any window of rows of it
      without the rest.
    - any other iterable (e.g. a generator computing each view's features when it is
      needed): the views are streamed, so only one source view's features need to exist
      at a time. A running sum and sum of squares ``(B, C, M, H, W)`` are kept (peak memory
      does not grow with ``N``), each view is accumulated into them block by block, and the
      last view finishes each block's variance.

    With autograd on, and while a graph exporter records
    (:func:`~cvptools.geometry.tracing.is_tracing`: one block keeps the graph small), the
    views are streamed over the whole volume as one block, computed out of place. All give
    the same values bit for bit (the same operations in the same order per element).

    Args:
        ref_features: ``(B, C, H, W)`` reference features.
        src_features: ``(B, N, C, H_s, W_s)`` source features, or an iterable of ``N``
            tensors ``(B, C, H_s, W_s)`` in the order of ``srcs`` (a sequence, e.g. a list,
            is taken to be in memory; any other iterable is streamed).
        ref: reference cameras ``(B,)`` of image size ``(H, W)`` (this level's intrinsics).
        srcs: source cameras ``(B, N)`` of image size ``(H_s, W_s)``.
        depth_hypotheses: ``(B, M)`` plane depths or ``(B, M, H, W)`` per-pixel depths.
        options: :class:`VarianceOptions` (default: the paper's variance).
        run_blocks: how the blocks of rows run (:data:`BlockRunner`, called with each
            block's first row, once for all views when ``src_features`` is in memory, else
            once per view; each block writes its own rows). None runs them one after another
            in the calling thread. The views stay in order, so the volume is the same.

    Returns:
        The cost volume ``(B, C, M, H, W)``: in ``channels_last_3d`` memory when every view
        is inside each block (the layout the fast regulariser reads), else contiguous.
    """
    var = _Variance(ref_features, src_features, ref, srcs, depth_hypotheses, options)
    opts, N = var.opts, var.N
    B, C, M, H, W = var.shape
    inplace = not torch.is_grad_enabled() and not is_tracing()
    if N == 0:  # the reference alone: variance 0 (or the released formula's f^2 - f^4)
        rf = var.ref_features.unsqueeze(2).expand(-1, -1, M, -1, -1)
        t = rf * rf if opts.squared_reference_mean else rf
        cost = rf * rf - t * t
        return cost if opts.squared_reference_mean else cost.clamp_min(0)
    if inplace and isinstance(src_features, (torch.Tensor, Sequence)):
        return VarianceRows._of(var, src_features, run_blocks).volume()
    rows = _rows_per_block(B, M, H, W) if inplace else H
    # Views streamed: running sums over the volume, preallocated and filled block by block
    # without autograd; with autograd, the first view's tensors (one block), updated in place
    # where autograd allows.
    sums = var.empty_sums(H, W) if inplace else (None, None, None)
    cols = (0, W)

    def view_block(r0: int, warp: tuple, first: bool, last: bool) -> None:
        nonlocal sums
        r1 = min(H, r0 + rows)
        if inplace:  # this block's rows of the sums
            var.accumulate(warp, (r0, r1), cols, first, last,
                           tuple(None if a is None else a[:, :, :, r0:r1] for a in sums), True)
        else:
            sums = var.accumulate(warp, (r0, r1), cols, first, last, sums, False)

    i = -1  # no enumerate(): its reused result tuple would keep the last view alive
    for feat in source_views(src_features, B, C, srcs):
        i += 1
        block = functools.partial(view_block, warp=var.view_warp(i, feat), first=i == 0,
                                  last=i == N - 1)
        del feat
        for_each_block(block, range(0, H, rows), run_blocks)  # disjoint rows of the sums
        del block
    return sums[1]


class _Variance:
    """The validated inputs of a variance cost volume and its one per-element rule
    (:meth:`accumulate`), shared by every order the volume is built in."""

    def __init__(self, ref_features: torch.Tensor,
                 src_features: torch.Tensor | Iterable[torch.Tensor], ref: Camera, srcs: Camera,
                 depth_hypotheses: torch.Tensor, options: VarianceOptions | None) -> None:
        self.opts = opts = VarianceOptions() if options is None else options
        check_shape(ref_features, "ref_features", ("B", "C", ref.height, ref.width))
        B, C, H, W = ref_features.shape
        if isinstance(src_features, torch.Tensor):
            check_shape(src_features, "src_features", ("B", "N", C, "H", "W"))
            check_batch(B, src_features.shape[0], "src_features")
            N = src_features.shape[1]
        else:
            N = srcs.batch_shape[1] if len(srcs.batch_shape) == 2 else "N"
        if tuple(srcs.batch_shape) != (B, N):
            raise ValueError(
                f"srcs must have batch shape ({B}, {N}), got {tuple(srcs.batch_shape)}")
        self.d_all = check_hypotheses(depth_hypotheses, B, H, W, positive=opts.require_positive)
        self.N, self.ref, self.srcs = N, ref, srcs
        self.shape = (B, C, self.d_all.shape[1], H, W)
        self.ref_features = ref_features  # as given: a VarianceRows may hold it a while
        self.u, self.v = ref.pixel_axes()  # the reference grid, for each block's rays

    def view_warp(self, i: int, feat: torch.Tensor) -> tuple:
        """Source view ``i``'s features (channels-last) and ray map (:func:`ray_map`)."""
        # grid_sample reads a pixel's channels from one cache line in channels_last: ~2.5x
        # faster on CPU, same values.
        feat = feat.contiguous(memory_format=torch.channels_last)
        return (feat, *ray_map(self.ref, self.srcs.view(i), self.d_all.dtype, normalized=True))

    def empty_sums(self, h: int, w: int) -> tuple:
        """Uninitialised ``(total, squares, count)`` of ``h x w`` pixels (no count when every
        view counts)."""
        B, C, M = self.shape[:3]
        dtype, dev = self.ref_features.dtype, self.ref_features.device
        shape = (B, C, M, h, w)
        return (torch.empty(shape, dtype=dtype, device=dev),
                torch.empty(shape, dtype=dtype, device=dev),
                None if self.opts.count_all_views
                else torch.empty((B, 1) + shape[2:], dtype=dtype, device=dev))

    def accumulate(self, warp: tuple, rows: tuple[int, int], cols: tuple[int, int],
                   first: bool, last: bool, sums: tuple, inplace: bool) -> tuple:
        """Add one source view (``warp``: :meth:`view_warp`) to the sums
        ``(total, squares, count)`` of pixels ``rows x cols``; the last view leaves the
        variance in ``squares``. Returns the sums (new tensors for the first view unless
        ``inplace``)."""
        opts, dtype, N = self.opts, self.ref_features.dtype, self.N
        (r0, r1), (c0, c1) = rows, cols
        feat, A, offset, to_grid = warp
        # This block's rays only: no view's rays for the whole grid are held.
        warped, valid = sample_along_rays(
            feat, grid_rays(A, self.u[c0:c1], self.v[r0:r1], to_grid), offset,
            self.d_all[:, :, r0:r1, c0:c1],
            align_corners=not opts.released_sampling,
            zero_outside=not opts.count_all_views,
        )
        seen = None if opts.count_all_views else valid.unsqueeze(1).to(dtype)
        t, q, c = sums
        if first:  # the reference is counted once, with the first view
            # Each block's rows contiguous (the sums' layout), not a copy of the whole map.
            rf = self.ref_features[:, :, None, r0:r1, c0:c1].contiguous()
            rsq = rf * rf
            # The released code squares the reference in place before summing.
            base = rsq if opts.squared_reference_mean else rf
            if inplace:
                torch.add(warped, base, out=t)
                torch.addcmul(rsq, warped, warped, out=q)
                if c is not None:
                    torch.add(seen, 1, out=c)
            else:
                t, q = warped + base, torch.addcmul(rsq, warped, warped)
                c = None if seen is None else seen + 1
            if last:
                mean, n = t, c
        elif not last:
            t.add_(warped)
            q.addcmul_(warped, warped)
            if c is not None:
                c.add_(seen)
        else:  # the last view's sums are finished in its own block buffers
            q.addcmul_(warped, warped)
            mean = warped.add_(t) if inplace else warped + t
            n = None if c is None else (seen.add_(c) if inplace else seen + c)
        if last:
            inv = (1.0 / (N + 1)) if n is None else n.reciprocal()
            if inplace:
                mean.mul_(inv)
                q.mul_(inv).addcmul_(mean, mean, value=-1)
                if not opts.squared_reference_mean:  # rounding below zero; the
                    q.clamp_min_(0)                  # released formula can be < 0
            else:
                mean = mean * inv
                q = torch.addcmul(q * inv, mean, mean, value=-1)
                q = q if opts.squared_reference_mean else q.clamp_min(0)
        return t, q, c


class VarianceRows:
    """A variance cost volume (:func:`variance_cost_volume`, every view in memory) that is
    computed where it is read: any window of rows and columns, without the rest.

    A consumer that reads the volume in chunks of rows (the fast regulariser's windows,
    :func:`~cvptools.engine.regularize_folded`) then never holds the whole ``(B, C, M, H, W)``
    volume; the source features stay referenced instead. Each pixel's value is that of
    :func:`variance_cost_volume` bit for bit: the same operations per element, in blocks of
    about :data:`WARP_CHUNK_SAMPLES` samples. Autograd must be off.

    Args:
        ref_features: ``(B, C, H, W)`` reference features.
        src_features: ``(B, N, C, H_s, W_s)`` source features or a sequence of ``N``
            ``(B, C, H_s, W_s)`` tensors (N >= 1), in the order of ``srcs``.
        ref: reference cameras ``(B,)`` of image size ``(H, W)``.
        srcs: source cameras ``(B, N)`` of image size ``(H_s, W_s)``.
        depth_hypotheses: ``(B, M)`` plane depths or ``(B, M, H, W)`` per-pixel depths.
        options: :class:`VarianceOptions` (default: the paper's variance).
        run_blocks: how :meth:`volume` runs its blocks of rows (:data:`BlockRunner`).

    Attributes:
        shape: ``(B, C, M, h, w)`` of this window (the whole volume unless made by
            :meth:`window`).
        dtype: the features' dtype, in which the volume is computed.
        device: their device.

    Raises:
        ValueError: shapes as :func:`variance_cost_volume`'s, no source view, or
            ``src_features`` neither a tensor nor a sequence.
        RuntimeError: autograd on, or a graph exporter recording.
    """

    def __init__(
        self,
        ref_features: torch.Tensor,
        src_features: torch.Tensor | Sequence[torch.Tensor],
        ref: Camera,
        srcs: Camera,
        depth_hypotheses: torch.Tensor,
        options: VarianceOptions | None = None,
        run_blocks: BlockRunner | None = None,
    ) -> None:
        if not isinstance(src_features, (torch.Tensor, Sequence)):
            raise ValueError("src_features must be a tensor or a sequence of tensors (every "
                             f"view in memory), got {type(src_features).__name__}")
        self._setup(_Variance(ref_features, src_features, ref, srcs, depth_hypotheses, options),
                    src_features, run_blocks)

    @classmethod
    def _of(cls, var: _Variance, src_features: torch.Tensor | Sequence[torch.Tensor],
            run_blocks: BlockRunner | None) -> VarianceRows:
        """From inputs :class:`_Variance` has checked already."""
        out = object.__new__(cls)
        out._setup(var, src_features, run_blocks)
        return out

    def _setup(self, var: _Variance, src_features: torch.Tensor | Sequence[torch.Tensor],
               run_blocks: BlockRunner | None) -> None:
        if torch.is_grad_enabled() or is_tracing():
            raise RuntimeError("VarianceRows computes without autograd: use "
                               "torch.no_grad() or variance_cost_volume")
        if var.N == 0:
            raise ValueError("VarianceRows needs at least one source view")
        B, C = var.shape[:2]
        self._var = var
        self._warps = [var.view_warp(i, f)
                       for i, f in enumerate(source_views(src_features, B, C, var.srcs))]
        self._origin = (0, 0)
        self.shape = tuple(var.shape)
        self.dtype, self.device = var.ref_features.dtype, var.ref_features.device
        self.run_blocks = run_blocks

    def window(self, rows: tuple[int, int], cols: tuple[int, int]) -> VarianceRows:
        """The window ``[rows[0], rows[1]) x [cols[0], cols[1])`` of this volume, as a
        :class:`VarianceRows` sharing its features (nothing is computed)."""
        H, W = self.shape[-2:]
        (r0, r1), (c0, c1) = rows, cols
        if not (0 <= r0 < r1 <= H and 0 <= c0 < c1 <= W):
            raise ValueError(f"window rows {rows} and cols {cols} must lie inside ({H}, {W})")
        out = object.__new__(VarianceRows)
        out.__dict__.update(self.__dict__)
        out._origin = (self._origin[0] + r0, self._origin[1] + c0)
        out.shape = self.shape[:3] + (r1 - r0, c1 - c0)
        return out

    def fill(self, out: torch.Tensor, r0: int, r1: int) -> torch.Tensor:
        """Write rows ``[r0, r1)`` of this window (all its columns) into ``out``
        ``(B, C, M, r1 - r0, w)`` (any dtype and layout; the values are converted as
        ``copy_`` does), in blocks of rows computed in the calling thread. Returns ``out``."""
        B, C, M, h, w = self.shape
        if not 0 <= r0 < r1 <= h:
            raise ValueError(f"rows [{r0}, {r1}) must lie inside the window's {h}")
        check_shape(out, "out", (B, C, M, r1 - r0, w))
        step = _rows_per_block(B, M, h, w)
        y, x = self._origin
        cols = (x, x + w)
        n = len(self._warps)
        for a in range(r0, r1, step):
            b = min(r1, a + step)
            sums = self._var.empty_sums(b - a, w)
            for i, warp in enumerate(self._warps):
                sums = self._var.accumulate(warp, (y + a, y + b), cols, i == 0, i == n - 1,
                                            sums, True)
            out.narrow(-2, a - r0, b - a).copy_(sums[1])
        return out

    def volume(self) -> torch.Tensor:
        """This window's whole volume ``(B, C, M, h, w)`` in ``channels_last_3d`` memory (the
        layout the fast regulariser reads), its blocks of rows run by ``run_blocks``; each
        block is transposed once, while it is in the cache."""
        B, C, M, h, w = self.shape
        out = torch.empty(self.shape, dtype=self.dtype, device=self.device,
                          memory_format=torch.channels_last_3d)
        rows = _rows_per_block(B, M, h, w)

        def rows_block(r0: int) -> None:
            r1 = min(h, r0 + rows)
            self.fill(out[:, :, :, r0:r1], r0, r1)

        for_each_block(rows_block, range(0, h, rows), run_blocks=self.run_blocks)
        return out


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
