"""Fast CPU inference of :class:`~cvptools.layers.CostRegularization3D`.

Three executions of the module's one definition (its ``BLOCKS`` and ``TOPOLOGY``, run by
:meth:`~cvptools.layers.CostRegularization3D.run`), each computing what the module's forward
computes up to float rounding:

- **folded** (:func:`regularize_folded`): eval-mode BatchNorm folded into each conv, every
  conv fused with its ReLU (:func:`~cvptools.engine.fastconv.conv`), ``channels_last_3d``
  layout, the stride-1 transposed conv as a plain conv (its flipped, transposed kernel), the
  one-output head as :func:`~cvptools.engine.fastconv.single_output_conv3d`;
- **row-streamed** (:func:`regularize_streamed`): the folded blocks over chunks of rows
  (:mod:`cvptools.engine.rowstream`), for volumes above the chunk budget: each layer after
  the stride-2 stage keeps the input rows it still needs and convolves them with the next
  chunk, so no work is repeated and every buffer is a chunk;
- **split** (``regularize_folded(..., workers=)``): either of the two above on windows of
  the volume, one per single-threaded worker (:mod:`cvptools.engine.workers`), each with a
  halo of the network's receptive radius, so the windows are independent and a core shared
  with another process slows only its own window;
- **per-volume statistics** (:func:`regularize_volume_stats`): every BatchNorm normalises
  with the statistics of its input over one sample's volume, as a training-mode BatchNorm on
  a batch of one (the running averages neither used nor changed).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from cvptools._int_checks import check_int
from cvptools.engine import fastconv as fc
from cvptools.engine import rowstream as rs
from cvptools.engine import tiling
from cvptools.engine.workers import SingleThreadWorkers
from cvptools.layers.cost_volume import VarianceRows
from cvptools.layers.regularization import BatchNormStats, CostRegularization3D

__all__ = [
    "STATS_BLOCK",
    "can_run_fast",
    "channel_stats",
    "folded_params",
    "regularize_folded",
    "regularize_streamed",
    "regularize_volume_stats",
    "split_windows",
    "stream_rows",
]

#: Voxels per block in :func:`channel_stats` (cache-sized).
STATS_BLOCK = 2**12

_Ref = CostRegularization3D  # the structure the fast paths implement


def can_run_fast(net: nn.Module, volume_stats: bool = False, fixed_stats: bool = False) -> bool:
    """Whether the fast paths apply: autograd off, ``net`` a :class:`CostRegularization3D`
    in eval mode with its own forward, definition and the expected block structure (3x3x3
    convs, padding 1, the strides of ``BLOCKS``, BatchNorm with running statistics unless
    ``volume_stats`` or ``fixed_stats`` (statistics given by the caller), ReLU; a one-output
    3x3x3 head)."""
    if torch.is_grad_enabled() or not isinstance(net, _Ref) or net.training:
        return False
    cls = type(net)
    if (cls.forward is not _Ref.forward or "forward" in vars(net)
            or (cls.BLOCKS, cls.TOPOLOGY, cls.HEAD) != (_Ref.BLOCKS, _Ref.TOPOLOGY, _Ref.HEAD)):
        return False
    for spec in _Ref.BLOCKS:
        block = getattr(net, spec.name, None)
        if not (isinstance(block, nn.Sequential) and len(block) == 3):
            return False
        conv, bn, act = block
        kind = nn.ConvTranspose3d if spec.transposed else nn.Conv3d
        s = spec.stride
        if not (
            isinstance(conv, kind) and _is_3x3x3(conv, s)
            and (not spec.transposed or conv.output_padding == (s - 1,) * 3)
            and isinstance(act, nn.ReLU)
            and (fc.can_fold(bn) if not (volume_stats or fixed_stats)
                 else isinstance(bn, nn.modules.batchnorm._BatchNorm) and not bn.training)
        ):
            return False
    head = getattr(net, _Ref.HEAD, None)
    return isinstance(head, nn.Conv3d) and head.out_channels == 1 and _is_3x3x3(head, 1)


def _is_3x3x3(conv: nn.Module, stride: int) -> bool:
    return (
        conv.kernel_size == (3, 3, 3) and conv.padding == (1, 1, 1)
        and conv.stride == (stride,) * 3 and conv.dilation == (1, 1, 1) and conv.groups == 1
        and conv.padding_mode == "zeros"
    )


def _blocks(net: CostRegularization3D) -> dict[str, tuple]:
    """Per block ``(weight, bias, stride, transposed, bn)``, stride-1 transposed convs
    rewritten as convs (the flipped, transposed kernel)."""
    out = {}
    for spec in net.BLOCKS:
        conv, bn, _ = getattr(net, spec.name)
        w, transposed = conv.weight, spec.transposed
        if transposed and spec.stride == 1:
            w, transposed = w.transpose(0, 1).flip(2, 3, 4), False
        out[spec.name] = (w, conv.bias, spec.stride, transposed, bn)
    return out


def _head(net: CostRegularization3D, dtype: torch.dtype, fmt: torch.memory_format) -> tuple:
    head = getattr(net, net.HEAD)
    return (head.weight.to(dtype).contiguous(memory_format=fmt),
            None if head.bias is None else head.bias.to(dtype))


def folded_params(
    net: CostRegularization3D, dtype: torch.dtype, fmt: torch.memory_format,
    stats: BatchNormStats | None = None,
) -> dict[str, tuple]:
    """Per block ``(weight, bias, stride, transposed)`` with BatchNorm folded in (its running
    statistics, or those of ``stats``), and the head's ``(weight, bias)`` under ``net.HEAD``,
    in ``dtype`` and layout ``fmt``."""
    p: dict[str, tuple] = {}
    for name, (w, bias, stride, transposed, bn) in _blocks(net).items():
        mean, var = (None, None) if stats is None else stats[name]
        w, b = fc.fold_batchnorm(w, bias, bn, out_dim=1 if transposed else 0, mean=mean, var=var)
        p[name] = (w.to(dtype).contiguous(memory_format=fmt), b.to(dtype), stride, transposed)
    p[net.HEAD] = _head(net, dtype, fmt)
    return p


def _folded_block(entry: tuple, x: torch.Tensor, row_padding: int = 1) -> torch.Tensor:
    """One block of :func:`folded_params` with its ReLU; ``row_padding`` 0 leaves the rows
    (dim -2) of a conv unpadded (transposed convs always pad 1, output padding
    ``stride - 1``)."""
    w, b, stride, transposed = entry
    if transposed:
        return fc.conv_transpose3d(x, w, b, stride=stride, padding=1,
                                   output_padding=stride - 1, act="relu")
    return fc.conv(x, w, b, stride=stride, padding=(1, row_padding, 1), act="relu")


class _InPlaceSkips:
    """keep / add of a whole-volume run: the tensor itself, added in place."""

    def keep(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return x

    def add(self, x: torch.Tensor, kept: torch.Tensor) -> torch.Tensor:
        return x.add_(kept)


class _FoldedOps(_InPlaceSkips):
    def __init__(self, p: dict[str, tuple], head: str) -> None:
        self.p, self.head_name = p, head

    def block(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return _folded_block(self.p[name], x)

    def head(self, x: torch.Tensor) -> torch.Tensor:
        return fc.single_output_conv3d(x, *self.p[self.head_name])


def _layout(channels_last: bool) -> torch.memory_format:
    return torch.channels_last_3d if channels_last else torch.contiguous_format


def regularize_folded(
    net: CostRegularization3D, cost: torch.Tensor | VarianceRows, channels_last: bool = True,
    chunk_bytes: int | None = None, stats: BatchNormStats | None = None,
    workers: SingleThreadWorkers | None = None, split_halo_share: float | None = None,
    min_chunk_rows: int = 2,
) -> torch.Tensor:
    """Eval-mode logits of ``net`` (:func:`can_run_fast`) with BatchNorm folded.

    Args:
        net: the regulariser.
        cost: ``(B, C, M, H, W)`` with even ``M, H, W``: a tensor, or a
            :class:`~cvptools.layers.VarianceRows`, whose values each split window computes
            where it reads them (its rows chunk by chunk when streamed), so the whole volume
            never exists; unsplit, its whole volume is made first (its own ``run_blocks``).
        channels_last: compute in ``channels_last_3d`` layout.
        chunk_bytes: volumes whose full-resolution buffer (at the widest full-resolution
            channel count, the compute dtype) exceeds this are row-streamed
            (:func:`regularize_streamed`); None runs whole volumes.
        stats: fixed BatchNorm statistics to fold instead of the running ones
            (``net(cost, stats)``).
        workers: with ``split_halo_share``, split the volume into one window of rows or
            columns per worker (:func:`split_windows`), each run (whole or streamed, with
            ``chunk_bytes / workers.n`` a chunk) on whichever worker is free.
        split_halo_share: split only when the windows' halos add at most this share of the
            voxels; None never splits.
        min_chunk_rows: streamed chunks hold at least this many rows, whatever
            ``chunk_bytes`` (:func:`stream_rows`).

    Returns:
        ``(B, M, H, W)`` logits in the autocast dtype (else ``cost``'s), contiguous; the same
        split or not.
    """
    dtype = fc.autocast_dtype(cost)
    fmt = _layout(channels_last)
    p = folded_params(net, dtype, fmt, stats)
    pieces = split_windows(net, cost.shape, workers.n if workers else 1, split_halo_share)
    budget = chunk_bytes if chunk_bytes is None or pieces is None else chunk_bytes // workers.n
    if pieces is None and isinstance(cost, VarianceRows):
        cost = cost.volume()  # its blocks on its own runner, not in this thread alone

    def run(x: torch.Tensor | VarianceRows) -> torch.Tensor:
        rows = (None if budget is None
                else stream_rows(net, x.shape, dtype, budget, min_chunk_rows))
        if rows is None:
            ops = _FoldedOps(p, net.HEAD)
            x = (x.to(dtype).contiguous(memory_format=fmt) if isinstance(x, torch.Tensor)
                 else _row_window(x, 0, x.shape[-2], dtype, fmt))
            return net.run(ops, [x]).contiguous()
        return regularize_streamed(net, p, x, rows, dtype, fmt)

    if pieces is None:
        return run(cost)
    B, _, M, H, W = cost.shape
    out = torch.empty(B, M, H, W, dtype=dtype, device=cost.device)

    def piece(window: tuple[tuple[int, int, int, int], tuple[int, int, int, int]]) -> None:
        (y0, y1, ya, yb), (x0, x1, xa, xb) = window
        z = run(cost[..., y0:y1, x0:x1] if isinstance(cost, torch.Tensor)
                else cost.window((y0, y1), (x0, x1)))
        out[..., ya:yb, xa:xb] = z[..., ya - y0:yb - y0, xa - x0:xb - x0]

    workers.map(piece, pieces)
    return out


def split_windows(
    net: CostRegularization3D, shape: torch.Size | tuple[int, ...], pieces: int,
    max_halo_share: float | None,
) -> list[tuple[tuple[int, int, int, int], tuple[int, int, int, int]]] | None:
    """Windows that split a cost volume into ``pieces`` independent parts.

    Each window extends its core by the network's receptive radius (rounded up to even) with
    even offsets, so its logits equal the whole volume's in the core
    (:func:`~cvptools.engine.tiling.plan_split`, the grid processing the fewest voxels).

    Args:
        net: the regulariser (its receptive radius).
        shape: the cost volume's ``(B, C, M, H, W)``.
        pieces: the number of windows.
        max_halo_share: the most extra voxels the halos may add, as a share of the volume's;
            None never splits.

    Returns:
        ``((y0, y1, y_start, y_end), (x0, x1, x_start, x_end))`` per window (rows and
        columns of the window, then of its core), or None: no split (``pieces < 2``,
        ``max_halo_share`` None, or halos above it).
    """
    if pieces < 2 or max_halo_share is None:
        return None
    H, W = shape[-2:]
    halo = net.RECEPTIVE_RADIUS + net.RECEPTIVE_RADIUS % 2
    ys, xs, share = tiling.plan_split(H, W, pieces, halo, align=2)
    if share > max_halo_share or len(ys) * len(xs) < 2:
        return None
    return [(ty, tx) for ty in ys for tx in xs]


# ----------------------------------------------------------------------------- streaming
def _stream_plan(net: CostRegularization3D) -> tuple[tuple[str, ...], str]:
    """The full-resolution blocks before the first stride-2 conv, and that conv."""
    prefix = []
    for spec in net.BLOCKS:
        if spec.stride == 2 and not spec.transposed:
            return tuple(prefix), spec.name
        prefix.append(spec.name)
    raise RuntimeError("the regulariser has no stride-2 conv to stream around")


def stream_rows(
    net: CostRegularization3D, shape: torch.Size | tuple[int, ...], dtype: torch.dtype,
    budget: int,
    min_rows: int = 2,
) -> int | None:
    """Rows per streamed chunk (even, >= 2) so that a full-resolution chunk buffer (the
    widest full-resolution channel count, with the encoder's overlap rows) holds
    ``<= budget`` bytes, but at least ``min_rows`` (rounded up to even): each chunk
    recomputes the encoder's overlap rows, so fewer rows cost more time than they save
    memory.

    Args:
        net: the regulariser (its widths and encoder depth).
        shape: the cost volume's ``(B, C, M, H, W)``.
        dtype: the compute dtype.
        budget: bytes.
        min_rows: the fewest rows a chunk (>= 1).

    Returns:
        The rows, or None when the whole volume fits the budget or takes at most one chunk
        of ``min_rows``.

    Raises:
        ValueError: ``min_rows < 1``.
    """
    min_rows = check_int(min_rows, "min_rows")
    B, C, M, H, W = shape
    prefix, _ = _stream_plan(net)
    channels = max([C] + [getattr(net, n)[0].weight.shape[0] for n in prefix])
    row_bytes = B * M * W * channels * torch.empty(0, dtype=dtype).element_size()
    if H * row_bytes <= budget:
        return None
    overlap = 2 * (len(prefix) + 1)
    rows = max(min_rows + min_rows % 2, (budget // row_bytes - overlap) // 2 * 2)
    return None if rows >= H else rows


class _StreamOps:
    """:class:`~cvptools.layers.regularization.RegularizerOps` of one chunk of rows.

    The half-resolution blocks after the stride-2 conv are streamed nodes (each keeps the
    rows it still needs across chunks). The full-resolution encoder before it costs little
    per voxel against copying its input, so it instead recomputes an overlap: a chunk of rows
    ``[r0, r1)`` enters with ``E = len(prefix) + 1`` extra rows on each side, each encoder
    block (unpadded along the rows) consumes one, and the stride-2 conv reads exactly rows
    ``[r0 - 1, r1 + 1)``. The head reads the kept rows and the new ones in place.
    """

    def __init__(self, net: CostRegularization3D, p: dict[str, tuple], out: torch.Tensor):
        self.p, self.out, self.H = p, out, out.shape[-2]
        self.prefix, self.down = _stream_plan(net)
        self.extra = len(self.prefix) + 1
        self.nodes: dict[str, Any] = {}
        for spec in net.BLOCKS:
            if spec.name in self.prefix or spec.name == self.down:
                continue
            entry = p[spec.name]
            if entry[3]:  # transposed (stride 2: stride-1 ones are convs, see _blocks)
                self.nodes[spec.name] = rs.RowConvTranspose(
                    lambda x, e=entry: _folded_block(e, x))
            else:
                self.nodes[spec.name] = rs.RowConv(
                    lambda x, e=entry: _folded_block(e, x, row_padding=0), entry[2])
        w, b = p[net.HEAD]
        self.head_node = rs.RowConv(
            lambda parts: fc.single_output_conv3d(parts, w, b, pad_rows=False), joined=False)
        self.queues: dict[str, rs.RowQueue] = {}
        self.done = 0
        self.start(0, 0, False)

    def start(self, r0: int, r1: int, last: bool) -> None:
        """Begin the chunk of rows ``[r0, r1)`` (``last``: the volume's final rows)."""
        self.r0, self.r1, self.last = r0, r1, last
        self.overlap = self.extra  # extra rows on each side of the current tensor

    def block(self, name: str, x: torch.Tensor | None) -> torch.Tensor | None:
        if name in self.prefix:
            y = _folded_block(self.p[name], x, row_padding=0)
            self.overlap -= 1
            return _zero_outside(y, self.r0 - self.overlap, self.H)
        if name == self.down:
            self.overlap = 0
            return _folded_block(self.p[name], x, row_padding=0)
        return self.nodes[name].push(x, self.last)

    def keep(self, name: str, x: torch.Tensor | None) -> rs.RowQueue:
        q = self.queues.setdefault(name, rs.RowQueue())
        if x is not None and self.overlap:
            x = x.narrow(-2, self.overlap, self.r1 - self.r0)
        q.put(x)
        return q

    def add(self, x: torch.Tensor | None, kept: rs.RowQueue) -> torch.Tensor | None:
        return kept.add_to(x)

    def head(self, x: torch.Tensor | None) -> None:
        z = self.head_node.push(x, self.last)
        if z is not None:
            self.out[..., self.done:self.done + z.shape[-2], :] = z
            self.done += z.shape[-2]


def regularize_streamed(
    net: CostRegularization3D, p: dict[str, tuple], cost: torch.Tensor | VarianceRows,
    rows: int, dtype: torch.dtype, fmt: torch.memory_format,
) -> torch.Tensor:
    """``net``'s topology over chunks of ``rows`` (even) rows of ``cost``.

    Args:
        net: the regulariser (:func:`can_run_fast`).
        p: its :func:`folded_params` in ``dtype`` and ``fmt``.
        cost: ``(B, C, M, H, W)`` with even ``M, H, W``: a tensor, or a
            :class:`~cvptools.layers.VarianceRows` whose rows each chunk computes (the rows
            it shares with the previous chunk copied from that chunk).
        rows: rows per chunk (even, >= 2; the last chunk may be shorter).
        dtype: the compute dtype.
        fmt: the compute layout.

    Returns:
        ``(B, M, H, W)`` logits in ``dtype``.
    """
    B, C, M, H, W = cost.shape
    out = torch.empty(B, M, H, W, dtype=dtype, device=cost.device)
    ops = _StreamOps(net, p, out)
    shared = None  # the previous chunk's rows that the next one reads again
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        ops.start(r0, r1, r1 == H)
        e = ops.extra
        x = _row_window(cost, r0 - e, r1 + e, dtype, fmt, shared)
        if r1 < H and not isinstance(cost, torch.Tensor):
            shared = (r1 - e, x.narrow(-2, x.shape[-2] - 2 * e, 2 * e).clone())
        net.run(ops, [x])
        del x
    if ops.done != H or any(len(q) for q in ops.queues.values()):  # a wiring error
        raise RuntimeError(f"row streaming produced {ops.done} of {H} rows")
    return out


def _row_window(
    cost: torch.Tensor | VarianceRows, lo: int, hi: int, dtype: torch.dtype,
    fmt: torch.memory_format, shared: tuple[int, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Rows ``[lo, hi)`` of ``(B, C, M, H, W)`` as a new ``dtype`` tensor in layout ``fmt``,
    rows outside ``[0, H)`` zero: one copy of a tensor's rows, or a
    :class:`~cvptools.layers.VarianceRows`' rows computed, except those in ``shared``
    (``(first row, rows)`` already computed)."""
    H = cost.shape[-2]
    shape = list(cost.shape)
    shape[-2] = hi - lo
    x = torch.empty(shape, dtype=dtype, device=cost.device, memory_format=fmt)
    a, b = max(lo, 0), min(hi, H)
    if isinstance(cost, torch.Tensor):
        x.narrow(-2, a - lo, b - a).copy_(cost.narrow(-2, a, b - a))
        return _zero_outside(x, lo, H)
    if shared is not None:
        s0, part = shared
        n = min(b, s0 + part.shape[-2]) - a
        if s0 <= a and n > 0:
            x.narrow(-2, a - lo, n).copy_(part.narrow(-2, a - s0, n))
            a += n
    if a < b:
        cost.fill(x.narrow(-2, a - lo, b - a), a, b)
    return _zero_outside(x, lo, H)


def _zero_outside(y: torch.Tensor, start: int, H: int) -> torch.Tensor:
    """Zero the rows of ``y`` (its row 0 being row ``start``) outside ``[0, H)``, in place."""
    n = y.shape[-2]
    top, bottom = min(n, max(0, -start)), min(n, max(0, start + n - H))
    if top:
        y.narrow(-2, 0, top).zero_()
    if bottom:
        y.narrow(-2, n - bottom, bottom).zero_()
    return y


# ----------------------------------------------------------------------------- volume stats
def channel_stats(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and biased variance of ``(B, C, ...)`` over all but dim 1.

    ``torch.var_mean`` over a ``channels_last_3d`` volume runs at ~1 GB/s on CPU; this sums
    cache-sized blocks (:data:`STATS_BLOCK` rows) of the ``(voxels, C)`` view around a
    subsample mean (no cancellation when the mean is large against the spread), each block in
    its own dtype (a float32 block sum is accurate to ~1e-9 of the spread) and the blocks in
    float64: ~10x faster than ``var_mean`` and as accurate.

    Returns:
        ``(mean, var)``, each ``(C,)`` in ``y``'s dtype.
    """
    C = y.shape[1]
    z = y.movedim(1, -1).reshape(-1, C)  # a view for channels-last layouts
    n = z.shape[0]
    c = z[:: max(1, n // 4096)].mean(0)
    s1 = torch.zeros(C, dtype=torch.float64, device=y.device)
    s2 = torch.zeros(C, dtype=torch.float64, device=y.device)
    for r0 in range(0, n, STATS_BLOCK):
        zc = z[r0:r0 + STATS_BLOCK] - c
        s1 += zc.sum(0)
        s2 += (zc * zc).sum(0)
    m = s1 / n
    var = (s2 / n - m * m).clamp_min(0)
    return (m + c).to(y.dtype), var.to(y.dtype)


class _VolumeStatsOps(_InPlaceSkips):
    """Each conv a oneDNN primitive, then one in-place affine + ReLU from its output's own
    statistics (float32 statistics for bfloat16 outputs)."""

    def __init__(self, p: dict[str, tuple], head: tuple) -> None:
        self.p, self.head_params = p, head

    def block(self, name: str, y: torch.Tensor) -> torch.Tensor:
        w, stride, transposed, bn = self.p[name]
        if transposed:
            y = fc.conv_transpose3d(y, w, None, stride=stride, padding=1,
                                    output_padding=stride - 1)
        else:
            y = fc.conv(y, w, None, stride=stride)
        z = y if y.dtype in (torch.float32, torch.float64) else y.float()
        mean, var = channel_stats(z)
        scale = torch.rsqrt(var + bn.eps)
        if bn.weight is not None:
            scale = scale * bn.weight.to(scale.dtype)
        shift = -mean * scale
        if bn.bias is not None:
            shift = shift + bn.bias.to(scale.dtype)
        shape = (1, -1, 1, 1, 1)
        z = z.mul_(scale.view(shape)).add_(shift.view(shape)).relu_()
        return z if z.dtype == y.dtype else z.to(y.dtype)

    def head(self, x: torch.Tensor) -> torch.Tensor:
        return fc.single_output_conv3d(x, *self.head_params)


def regularize_volume_stats(
    net: CostRegularization3D, cost: torch.Tensor, channels_last: bool = True
) -> torch.Tensor:
    """Eval-mode logits with every BatchNorm normalising by each sample's own statistics.

    Each BatchNorm uses the mean and biased variance of its input over ``(M, H, W)`` of one
    sample. Statistics need the whole volume, so nothing is streamed: memory is that of the
    untiled network, one sample at a time.

    Args:
        net: the regulariser (:func:`can_run_fast` with ``volume_stats=True``).
        cost: ``(B, C, M, H, W)`` with even ``M, H, W``.
        channels_last: compute in ``channels_last_3d`` layout.

    Returns:
        ``(B, M, H, W)`` logits in the autocast dtype (else ``cost``'s).
    """
    dtype = fc.autocast_dtype(cost)
    fmt = _layout(channels_last)
    # A conv bias before a batch-statistics BatchNorm cancels: weights only.
    p = {name: (w.to(dtype).contiguous(memory_format=fmt), stride, transposed, bn)
         for name, (w, _, stride, transposed, bn) in _blocks(net).items()}
    ops = _VolumeStatsOps(p, _head(net, dtype, fmt))
    return torch.cat([
        net.run(ops, [c.unsqueeze(0).to(dtype).contiguous(memory_format=fmt)]) for c in cost
    ])
