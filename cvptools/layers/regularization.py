"""The multi-scale 3D CNN that turns a cost volume into one logit per hypothesis."""

from __future__ import annotations

import torch
from torch import nn

from cvptools._validation import check_shape
from cvptools.layers import _fastconv as fc
from cvptools.layers import _rowstream as rs
from cvptools.layers._bf16_conv3d import Conv3d, ConvTranspose3d

__all__ = ["ConvBnReLU3d", "CostRegularization3D", "per_sample_batch_stats"]


#: Voxels per block in :func:`_channel_stats` (cache-sized).
_STATS_BLOCK = 2**12


def _channel_stats(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and biased variance of ``(B, C, ...)`` over all but dim 1.

    ``torch.var_mean`` over a ``channels_last_3d`` volume runs at ~1 GB/s on CPU; this sums
    cache-sized blocks of the ``(voxels, C)`` view around a subsample mean (no cancellation
    when the mean is large against the spread), each block in its own dtype (4096 rows: a
    float32 block sum is accurate to ~1e-9 of the spread) and the blocks in float64: ~10x
    faster than ``var_mean`` and as accurate.
    """
    C = y.shape[1]
    z = y.movedim(1, -1).reshape(-1, C)  # a view for channels-last layouts
    n = z.shape[0]
    c = z[:: max(1, n // 4096)].mean(0)
    s1 = torch.zeros(C, dtype=torch.float64, device=y.device)
    s2 = torch.zeros(C, dtype=torch.float64, device=y.device)
    for r0 in range(0, n, _STATS_BLOCK):
        zc = z[r0:r0 + _STATS_BLOCK] - c
        s1 += zc.sum(0)
        s2 += (zc * zc).sum(0)
    m = s1 / n
    var = (s2 / n - m * m).clamp_min(0)
    return (m + c).to(y.dtype), var.to(y.dtype)


def per_sample_batch_stats(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``module`` applied to each sample of ``x`` with its BatchNorm layers normalising by that
    sample's own statistics (training-mode BatchNorm with momentum 0: running averages
    neither used nor changed). Only the BatchNorm layers switch mode, and their mode, momentum
    and batch counters are restored afterwards.

    Args:
        module: any module whose BatchNorm layers should use per-sample statistics.
        x: ``(B, ...)`` input; ``module`` sees ``(1, ...)`` slices.

    Returns:
        The per-sample outputs concatenated along dim 0.
    """
    norms = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [(m.training, m.momentum, None if m.num_batches_tracked is None
              else m.num_batches_tracked.clone()) for m in norms]
    try:
        for m in norms:
            m.train()
            m.momentum = 0.0
        return torch.cat([module(c.unsqueeze(0)) for c in x])
    finally:
        for m, (training, momentum, tracked) in zip(norms, saved):
            m.train(training)
            m.momentum = momentum
            if tracked is not None:
                m.num_batches_tracked.copy_(tracked)


class ConvBnReLU3d(nn.Sequential):
    """``Conv3d`` (no bias) + ``BatchNorm3d`` + ``ReLU``; 3x3x3, padding 1.

    The convolution is a :class:`torch.nn.Conv3d` whose weight gradient stays correct under
    CPU bfloat16 autocast (torch 2.13's oneDNN kernel returns NaN / garbage for some shapes).
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__(
            Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class _DeconvBnReLU3d(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__(
            ConvTranspose3d(
                in_channels, out_channels, 3, stride=stride, padding=1,
                output_padding=stride - 1, bias=False,
            ),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class CostRegularization3D(nn.Module):
    """The released CVP-MVSNet regulariser (DESIGN.md sec. 2), shared by all pyramid levels.

    An encoder-decoder with one stride-2 stage and two skip connections; the output is one
    logit per hypothesis (softmax over hypotheses gives the probability volume). With the
    default ``base=16`` it has the released 429,713 parameters.

    Args:
        in_channels: cost-volume channels ``C`` (the feature dimension, 16).
        base: width of the first stage (16); stages use ``base``, ``2 base``, ``4 base``.

    Shape:
        ``(B, C, M, H, W)`` -> logits ``(B, M, H, W)``; ``M``, ``H``, ``W`` must be even.

    Inference (eval mode with autograd off, ``fast_inference`` True) takes a faster path that
    computes the same function up to float rounding: BatchNorm folded into the convs, each
    conv fused with its ReLU (oneDNN on CPU), ``channels_last_3d`` layout, the stride-1
    transposed conv as a plain conv, and volumes above ``chunk_bytes`` streamed
    through the network in chunks of rows (:mod:`cvptools.layers._rowstream`): each layer
    keeps the few input rows it still needs and convolves them with the next chunk, so no
    work is repeated (overlapping tiles would recompute a halo of 18 px, the receptive-field
    radius rounded up) and every buffer is a chunk, recycled by the heap instead of faulted
    in. Training always runs the plain modules.

    Attributes:
        fast_inference: use the inference path when possible (class default True).
        channels_last: run the inference path in ``channels_last_3d`` layout (True).
        chunk_bytes: most bytes of a full-resolution buffer in the inference path (a chunk
            of rows with its 6-row overlap, at the widest full-resolution channel count and
            the compute dtype). Larger volumes are streamed in chunks of (even) rows; the
            default, 15 MiB, keeps every buffer below 16 MiB, the mmap threshold of
            :func:`cvptools.runtime.tune_cpu_allocator`. ``None`` runs whole volumes.
    """

    #: Receptive-field radius of the network in H and W (px at the input resolution): an
    #: output pixel depends on input pixels at most this far away.
    RECEPTIVE_RADIUS = 17
    fast_inference: bool = True
    channels_last: bool = True
    chunk_bytes: int | None = 15 << 20

    def __init__(self, in_channels: int = 16, base: int = 16) -> None:
        super().__init__()
        b1, b2, b4 = base, 2 * base, 4 * base
        self.conv0 = ConvBnReLU3d(in_channels, b1)
        self.conv0a = ConvBnReLU3d(b1, b1)
        self.conv1 = ConvBnReLU3d(b1, b2, stride=2)
        self.conv2 = ConvBnReLU3d(b2, b2)
        self.conv2a = ConvBnReLU3d(b2, b2)
        self.conv3 = ConvBnReLU3d(b2, b4)
        self.conv4 = ConvBnReLU3d(b4, b4)
        self.conv4a = ConvBnReLU3d(b4, b4)
        self.conv5 = _DeconvBnReLU3d(b4, b2, stride=1)
        self.conv6 = _DeconvBnReLU3d(b2, b1, stride=2)
        self.prob0 = Conv3d(b1, 1, 3, padding=1)
        self.in_channels = in_channels

    def _check_cost(self, cost: torch.Tensor) -> None:
        check_shape(cost, "cost", ("B", self.in_channels, "M", "H", "W"))
        M, H, W = cost.shape[-3:]
        if M % 2 or H % 2 or W % 2:
            raise ValueError(
                f"cost volume needs even hypotheses, height and width for the stride-2 stage, "
                f"got M={M}, H={H}, W={W}"
            )

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        """Logits ``(B, M, H, W)`` of a cost volume ``(B, C, M, H, W)``."""
        self._check_cost(cost)
        if self._can_run_fast():
            return self._forward_fast(cost)
        c0 = self.conv0a(self.conv0(cost))
        c2 = self.conv2a(self.conv2(self.conv1(c0)))
        x = self.conv4a(self.conv4(self.conv3(c2)))
        # In-place skip additions save memory in inference, but autograd needs the ReLU outputs.
        inplace = not torch.is_grad_enabled()
        x = self.conv5(x)
        x = x.add_(c2) if inplace else x + c2
        del c2
        x = self.conv6(x)
        x = x.add_(c0) if inplace else x + c0
        del c0
        return self.prob0(x).squeeze(1)

    # ------------------------------------------------------------------ inference path
    def _blocks(self) -> list[tuple[str, nn.Module]]:
        return [(n, getattr(self, n)) for n in (
            "conv0", "conv0a", "conv1", "conv2", "conv2a", "conv3", "conv4", "conv4a", "conv5",
            "conv6",
        )]

    def _can_run_fast(self) -> bool:
        if not self.fast_inference or self.training or torch.is_grad_enabled():
            return False
        return all(
            isinstance(b, nn.Sequential) and len(b) == 3 and fc.can_fold(b[1])
            and isinstance(b[2], nn.ReLU)
            for _, b in self._blocks()
        )

    def _layers(self) -> list[tuple]:
        """Per block ``(name, weight, bias, stride, transposed, bn)``, stride-1 transposed
        convs rewritten as convs (the flipped, transposed kernel)."""
        out = []
        for name, (conv, bn, _) in self._blocks():
            w, transposed = conv.weight, isinstance(conv, nn.ConvTranspose3d)
            if transposed and conv.stride == (1, 1, 1):
                w, transposed = w.transpose(0, 1).flip(2, 3, 4), False
            out.append((name, w, conv.bias, conv.stride[0], transposed, bn))
        return out

    def _prob0(self, dtype: torch.dtype, fmt: torch.memory_format) -> tuple:
        return (self.prob0.weight.to(dtype).contiguous(memory_format=fmt),
                None if self.prob0.bias is None else self.prob0.bias.to(dtype))

    def _folded(self, dtype: torch.dtype, fmt: torch.memory_format) -> dict:
        """Per block ``(weight, bias, stride, transposed)`` with BatchNorm folded in."""
        p = {}
        for name, w, bias, stride, transposed, bn in self._layers():
            w, b = fc.fold_batchnorm(w, bias, bn, out_dim=1 if transposed else 0)
            p[name] = (w.to(dtype).contiguous(memory_format=fmt), b.to(dtype), stride, transposed)
        p["prob0"] = self._prob0(dtype, fmt)
        return p

    @staticmethod
    def _wire(block, inputs: list[torch.Tensor], prob0: tuple) -> torch.Tensor:
        """The network's wiring around ``block(name, y)``: logits of ``inputs.pop()`` (taken
        from the list so it is freed after conv0)."""
        c0 = block("conv0a", block("conv0", inputs.pop()))
        c2 = block("conv2a", block("conv2", block("conv1", c0)))
        y = block("conv4a", block("conv4", block("conv3", c2)))
        y = block("conv5", y).add_(c2)
        del c2
        y = block("conv6", y).add_(c0)
        del c0
        return fc.single_output_conv3d(y, *prob0)

    def forward_volume_stats(self, cost: torch.Tensor) -> torch.Tensor:
        """Inference logits with every BatchNorm using each sample's own statistics.

        Each BatchNorm normalises with the mean and biased variance of its input over
        ``(M, H, W)`` of one sample, as a training-mode BatchNorm does for a batch of one
        (running averages neither used nor updated): the ``norm_stats="volume"`` mode of
        :class:`~cvptools.models.CVPConfig`. With autograd on, in training mode, with
        ``fast_inference`` False or a changed structure, the plain modules run so
        (:func:`per_sample_batch_stats`); otherwise each conv is a oneDNN primitive in
        ``channels_last_3d`` layout followed by one in-place affine + ReLU from the volume's
        statistics (float32 statistics under bf16 autocast). Statistics need the whole
        volume, so there is no tiling: memory is that of the untiled network.

        Args:
            cost: ``(B, C, M, H, W)`` with even ``M``, ``H``, ``W``.

        Returns:
            ``(B, M, H, W)`` logits (the autocast dtype, or ``cost``'s).
        """
        self._check_cost(cost)
        if not self._can_run_fast():
            return per_sample_batch_stats(self, cost)
        dtype = fc.autocast_dtype(cost)
        fmt = torch.channels_last_3d if self.channels_last else torch.contiguous_format
        # A conv bias before a batch-statistics BatchNorm cancels: weights only.
        p = {name: (w.to(dtype).contiguous(memory_format=fmt), stride, transposed, bn)
             for name, w, _, stride, transposed, bn in self._layers()}
        p["prob0"] = self._prob0(dtype, fmt)
        return torch.cat([
            self._run_volume_stats(p, [c.unsqueeze(0).to(dtype).contiguous(memory_format=fmt)])
            for c in cost
        ])

    @classmethod
    def _run_volume_stats(cls, p: dict, inputs: list[torch.Tensor]) -> torch.Tensor:
        def block(name: str, y: torch.Tensor) -> torch.Tensor:
            w, stride, transposed, bn = p[name]
            if transposed:
                y = fc.conv_transpose3d(y, w, None, stride=stride, padding=1,
                                        output_padding=stride - 1)
            else:
                y = fc.conv(y, w, None, stride=stride)
            z = y if y.dtype in (torch.float32, torch.float64) else y.float()
            mean, var = _channel_stats(z)
            scale = torch.rsqrt(var + bn.eps)
            if bn.weight is not None:
                scale = scale * bn.weight.to(scale.dtype)
            shift = -mean * scale
            if bn.bias is not None:
                shift = shift + bn.bias.to(scale.dtype)
            shape = (1, -1, 1, 1, 1)
            z = z.mul_(scale.view(shape)).add_(shift.view(shape)).relu_()
            return z if z.dtype == y.dtype else z.to(y.dtype)

        return cls._wire(block, inputs, p["prob0"])

    @classmethod
    def _run_fast(cls, p: dict, inputs: list[torch.Tensor]) -> torch.Tensor:
        return cls._wire(lambda name, y: _folded_block(p[name], y), inputs, p["prob0"])

    @staticmethod
    def _stream(p: dict, cost: torch.Tensor, rows: int, dtype: torch.dtype,
                fmt: torch.memory_format) -> torch.Tensor:
        """The wiring of :meth:`_wire` over chunks of ``rows`` (even) rows of ``cost``:
        logits ``(B, M, H, W)``.

        The half-resolution layers are streamed (:class:`~cvptools.layers._rowstream.RowConv`:
        each keeps the rows it still needs). The full-resolution 16-channel layers cost little
        per voxel against copying their input, so the encoder (conv0, conv0a) instead
        recomputes a 2-row overlap between chunks (3 rows of conv0, 1 of conv0a), and prob0
        reads the kept rows and the new ones in place.
        """
        def stream(name: str):
            _, _, stride, transposed = p[name]
            if transposed:  # stride 2 (stride-1 ones are convs, see _layers)
                return rs.RowConvTranspose(lambda x: _folded_block(p[name], x))
            return rs.RowConv(lambda x: _folded_block(p[name], x, row_padding=0), stride)

        def conv(name: str, x: torch.Tensor) -> torch.Tensor:  # no padding along the rows
            return _folded_block(p[name], x, row_padding=0)

        half = {name: stream(name) for name in (
            "conv2", "conv2a", "conv3", "conv4", "conv4a", "conv5", "conv6")}
        prob0 = rs.RowConv(
            lambda parts: fc.single_output_conv3d(parts, *p["prob0"], pad_rows=False),
            joined=False,
        )
        skip0, skip2 = rs.RowQueue(), rs.RowQueue()
        B, C, M, H, W = cost.shape
        out = torch.empty(B, M, H, W, dtype=dtype, device=cost.device)
        done = 0
        for r0 in range(0, H, rows):
            r1 = min(H, r0 + rows)
            last = r1 == H
            # conv0a rows [r0 - 1, r1 + 1), exactly what conv1 reads for half rows
            # [r0 / 2, r1 / 2); rows outside the volume are zeros (the padding).
            x = _row_window(cost, r0 - 3, r1 + 3, dtype, fmt)
            y = _zero_outside(conv("conv0", x), r0 - 2, H)
            del x
            c0 = _zero_outside(conv("conv0a", y), r0 - 1, H)
            del y
            skip0.put(c0.narrow(-2, 1, r1 - r0))
            c2 = half["conv2a"].push(half["conv2"].push(conv("conv1", c0), last), last)
            del c0
            skip2.put(c2)
            y = half["conv4a"].push(half["conv4"].push(half["conv3"].push(c2, last), last), last)
            del c2
            y = skip2.add_to(half["conv5"].push(y, last))
            y = skip0.add_to(half["conv6"].push(y, last))
            z = prob0.push(y, last)
            del y
            if z is not None:
                out[..., done:done + z.shape[-2], :] = z
                done += z.shape[-2]
        if done != H or len(skip0) or len(skip2):  # a wiring error, never bad input
            raise RuntimeError(f"row streaming produced {done} of {H} rows")
        return out

    def _forward_fast(self, cost: torch.Tensor) -> torch.Tensor:
        dtype = fc.autocast_dtype(cost)
        fmt = torch.channels_last_3d if self.channels_last else torch.contiguous_format
        p = self._folded(dtype, fmt)
        budget = self.chunk_bytes
        rows = None if budget is None else self._stream_rows(cost.shape, p, dtype, budget)
        if rows is None:
            return self._run_fast(p, [cost.to(dtype).contiguous(memory_format=fmt)]).contiguous()
        return self._stream(p, cost, rows, dtype, fmt)

    @staticmethod
    def _stream_rows(
        shape: torch.Size, p: dict, dtype: torch.dtype, budget: int
    ) -> int | None:
        """Rows per streamed chunk (even, >= 2) so a full-resolution chunk buffer with its
        6-row overlap holds <= ``budget`` bytes; None when the whole volume fits."""
        B, C, M, H, W = shape
        channels = max(C, p["conv0"][0].shape[0])
        row_bytes = B * M * W * channels * torch.empty(0, dtype=dtype).element_size()
        if H * row_bytes <= budget:
            return None
        return max(2, (budget // row_bytes - 6) // 2 * 2)


def _folded_block(entry: tuple, x: torch.Tensor, row_padding: int = 1) -> torch.Tensor:
    """One folded block of :meth:`CostRegularization3D._folded` (``(weight, bias, stride,
    transposed)``) with its ReLU; ``row_padding`` 0 leaves the rows (dim -2) of a conv
    unpadded, for the streamed path (transposed convs always pad 1, output padding
    ``stride - 1``)."""
    w, b, stride, transposed = entry
    if transposed:
        return fc.conv_transpose3d(x, w, b, stride=stride, padding=1,
                                   output_padding=stride - 1, act="relu")
    return fc.conv(x, w, b, stride=stride, padding=(1, row_padding, 1), act="relu")


def _row_window(
    cost: torch.Tensor, lo: int, hi: int, dtype: torch.dtype, fmt: torch.memory_format
) -> torch.Tensor:
    """Rows ``[lo, hi)`` of ``(B, C, M, H, W)`` as a new ``dtype`` tensor in layout ``fmt``,
    rows outside ``[0, H)`` zero (one copy)."""
    H = cost.shape[-2]
    shape = list(cost.shape)
    shape[-2] = hi - lo
    x = torch.empty(shape, dtype=dtype, device=cost.device, memory_format=fmt)
    a, b = max(lo, 0), min(hi, H)
    x.narrow(-2, a - lo, b - a).copy_(cost.narrow(-2, a, b - a))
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
