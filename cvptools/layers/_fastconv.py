"""Inference-only helpers of the layers: fused oneDNN convolutions, BatchNorm folding, tiling.

Nothing here is used when autograd is recording: training runs the plain modules. The
inference paths compute the same function (equal up to float rounding):

- a convolution followed by its activation runs as one oneDNN primitive
  (``torch.ops.mkldnn._convolution_pointwise``, the op PyTorch's own CPU compiler emits) on
  CPU, because ``F.conv3d`` sends batch-1 volumes with ``C * D * H <= 20480`` to a slow
  reference kernel (~10x slower); elsewhere (or if the op is missing) it falls back to
  ``F.conv2d`` / ``F.conv3d``;
- eval-mode BatchNorm is a per-channel affine map, folded into the preceding conv;
- spatial tiling with a halo at least the receptive-field radius gives exactly the untiled
  result (convolutions are local; tiles touching the image border see the same zero padding).
"""

from __future__ import annotations

import functools
import math
import mmap
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cvptools.layers import _rowstream as rs
from cvptools.runtime import _trim_heap

__all__: list[str] = []

_POINTWISE_BROKEN = False  # set when the fused op is missing or failed once


def _use_onednn(x: torch.Tensor) -> bool:
    return (
        not _POINTWISE_BROKEN
        and x.device.type == "cpu"
        and x.dtype in (torch.float32, torch.bfloat16)
        and torch.backends.mkldnn.is_available()
        and torch.backends.mkldnn.enabled
        and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
    )


def _attr(act: str | None, slope: float) -> tuple[str, list]:
    if act is None:
        return "none", []
    return act, ([slope] if act == "leaky_relu" else [])


def _activate(y: torch.Tensor, act: str | None, slope: float) -> torch.Tensor:
    if act == "relu":
        return y.relu_()
    if act == "leaky_relu":
        return F.leaky_relu_(y, slope)
    return y


def conv(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: int = 1,
    padding: int | tuple[int, ...] = 1,
    act: str | None = None,
    slope: float = 0.0,
) -> torch.Tensor:
    """``act(conv(x, weight, bias))`` for 2D or 3D weights (``act``: None, relu, leaky_relu);
    ``padding`` one int or one per spatial dimension."""
    global _POINTWISE_BROKEN
    nd = weight.dim() - 2
    pad = [padding] * nd if isinstance(padding, int) else [int(p) for p in padding]
    if _use_onednn(x):
        a, scalars = _attr(act, slope)
        try:
            return torch.ops.mkldnn._convolution_pointwise(
                x, weight, bias, pad, [stride] * nd, [1] * nd, 1, a, scalars, ""
            )
        except (RuntimeError, NotImplementedError):
            _POINTWISE_BROKEN = True
    y = (F.conv2d if nd == 2 else F.conv3d)(x, weight, bias, stride, tuple(pad))
    return _activate(y, act, slope)


def conv_transpose3d(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: int,
    padding: int,
    output_padding: int,
    act: str | None = None,
) -> torch.Tensor:
    """``act(conv_transpose3d(x, ...))``; ``weight`` is ``(Cin, Cout, k, k, k)``."""
    global _POINTWISE_BROKEN
    if _use_onednn(x) and hasattr(torch.ops.mkldnn, "_convolution_transpose_pointwise"):
        a, scalars = _attr(act, 0.0)
        try:
            return torch.ops.mkldnn._convolution_transpose_pointwise(
                x, weight, bias, [padding] * 3, [output_padding] * 3, [stride] * 3, [1] * 3, 1,
                a, scalars, "",
            )
        except (RuntimeError, NotImplementedError):
            _POINTWISE_BROKEN = True
    y = F.conv_transpose3d(x, weight, bias, stride, padding, output_padding)
    return _activate(y, act, 0.0)


#: Inference buffers of at least this many bytes get their own anonymous memory map.
DIRECT_MAP_BYTES = 64 << 20

_PHYSICAL_ORDER = {  # logical dims in memory order, per layout
    (4, torch.channels_last): (0, 2, 3, 1),
    (5, torch.channels_last_3d): (0, 2, 3, 4, 1),
}


def empty_mapped(
    shape: tuple[int, ...], dtype: torch.dtype, device: torch.device | str,
    memory_format: torch.memory_format = torch.contiguous_format,
) -> torch.Tensor:
    """``torch.empty(shape, ...)``; on CPU, when large, backed by its own anonymous ``mmap``.

    With ``tune_cpu_allocator(mmap_threshold=None)`` malloc recycles every freed block from
    the heap, and a buffer of hundreds of MiB there leaves a hole that later, smaller tensors
    fragment (peak RSS 3.5-4.0 GiB at 1600x1184 instead of ~3.05). Mapped directly, it goes
    back to the system as soon as the last tensor viewing it is freed, whatever the allocator
    settings, for one page fault per 4 KiB on first touch. The heap's free pages are given
    back first (:func:`cvptools.runtime._trim_heap`), so the mapping does not pile on top of
    memory the heap holds idle.
    """
    shape = tuple(int(s) for s in shape)
    order = _PHYSICAL_ORDER.get((len(shape), memory_format), tuple(range(len(shape))))
    n = math.prod(shape) * torch.empty(0, dtype=dtype).element_size()
    if torch.device(device).type != "cpu" or n < DIRECT_MAP_BYTES:
        return torch.empty(shape, dtype=dtype, device=device, memory_format=memory_format)
    _trim_heap()
    flat = torch.frombuffer(mmap.mmap(-1, n), dtype=dtype)
    physical = flat.view([shape[d] for d in order])
    return physical.permute(*[order.index(d) for d in range(len(shape))])


#: Output depth slices per 2D conv of :func:`single_output_conv3d`.
BANDED_DEPTH_CHUNK = 8
#: Bytes of input per 2D conv of :func:`single_output_conv3d` (rows are blocked to fit).
BANDED_SLAB_BYTES = 8 << 20


def single_output_conv3d(
    x: torch.Tensor | Sequence[torch.Tensor],
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    pad_rows: bool = True,
) -> torch.Tensor:
    """``conv3d(x, weight, bias, padding=1)[:, 0]`` for a one-output 3x3x3 kernel: ``(B, D, H, W)``
    (``(B, D, H - 2, W)`` with no padding along the rows ``H`` when ``pad_rows`` is False).
    ``x`` may be given as a list of row parts (``(B, C, D, h_i, W)``, concatenated along
    ``H``): they are copied into the slabs below directly.

    oneDNN's float32 kernels vectorise over output channels, so one output channel runs at
    12-17 GFLOP/s (the regulariser's last layer: ~0.12 s of a 640x480 forward, ~1.5 s at
    1600x1184). Here depth is folded into channels: output slices ``[d0, d1)`` are one 2D
    conv over the input slices ``[d0 - 1, d1 + 1)`` (``n_in C`` channels, ``channels_last``)
    with a banded ``(n_out, n_in C, 3, 3)`` kernel, slice ``i`` feeding output ``o`` through
    depth tap ``i - o + 1``. That is ``(n_out + 2) / 3`` times the work at the 2D kernels'
    rate. Other dtypes (bf16 runs well as it is) and shapes take :func:`conv`.
    """
    parts = [x] if isinstance(x, torch.Tensor) else list(x)
    first = parts[0]
    B, C, D, _, W = first.shape
    H = rs.rows_of(parts)
    pad = 1 if pad_rows else 0
    if not (
        first.dtype == torch.float32 and _use_onednn(first)
        and tuple(weight.shape) == (1, C, 3, 3, 3)
    ):
        whole = rs.join_rows(parts, rs.memory_format_of(first))
        return conv(whole, weight, bias, padding=(1, pad, 1))[:, 0]
    Ho = H - 2 + 2 * pad
    out = torch.empty(B, D, Ho, W, dtype=first.dtype, device=first.device)
    w = weight[0].to(first.dtype)  # (C, 3, 3, 3): channel, depth tap, row, column
    for d0 in range(0, D, BANDED_DEPTH_CHUNK):
        d1 = min(D, d0 + BANDED_DEPTH_CHUNK)
        s0, s1 = max(0, d0 - 1), min(D, d1 + 1)
        n_out, n_in = d1 - d0, s1 - s0
        band = torch.zeros(n_out, n_in, C, 3, 3, dtype=w.dtype, device=w.device)
        for o in range(n_out):
            for tap in range(3):
                i = d0 + o - 1 + tap - s0
                if 0 <= i < n_in:
                    band[o, i] = w[:, tap]
        band = band.view(n_out, n_in * C, 3, 3).contiguous(memory_format=torch.channels_last)
        b = None if bias is None else bias.to(w.dtype).expand(n_out).contiguous()
        # Row blocks of ~BANDED_SLAB_BYTES with the rows around them (output row o reads
        # input rows o - pad .. o + 2 - pad): the slab copies stay small enough for the heap
        # to recycle them (no page faults, see cvptools.runtime).
        rows = max(1, BANDED_SLAB_BYTES // (B * W * n_in * C * first.element_size()) - 2)
        for r0 in range(0, Ho, rows):
            r1 = min(Ho, r0 + rows)
            h0, h1 = max(0, r0 - pad), min(H, r1 + 2 - pad)
            slab = torch.empty(B, h1 - h0, W, n_in, C, dtype=w.dtype, device=w.device)
            pos = 0  # one copy per part, as (B, rows, W, D, C)
            for piece in rs.narrow_rows(parts, h0, h1 - h0):
                k = piece.shape[3]
                slab[:, pos:pos + k].copy_(piece[:, :, s0:s1].permute(0, 3, 4, 2, 1))
                pos += k
            y = conv(slab.view(B, h1 - h0, W, n_in * C).permute(0, 3, 1, 2), band, b,
                     padding=(pad, 1))
            out[:, d0:d1, r0:r1] = y[:, :, r0 - h0:r1 - h0]  # y's row j is output row h0 + j
            del slab, y
    return out


def fold_batchnorm(
    weight: torch.Tensor, bias: torch.Tensor | None, bn: nn.modules.batchnorm._BatchNorm,
    out_dim: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv weight and bias with an eval-mode BatchNorm after it folded in.

    ``bn(conv(x)) = conv'(x)`` with ``w' = w s``, ``b' = (b - mean) s + beta``,
    ``s = gamma / sqrt(var + eps)``, ``out_dim`` the weight's output-channel dimension.
    """
    scale = torch.rsqrt(bn.running_var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shape = [1] * weight.dim()
    shape[out_dim] = -1
    b = torch.zeros_like(bn.running_mean) if bias is None else bias
    shift = (b - bn.running_mean) * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    return weight * scale.view(shape), shift


def can_fold(bn: nn.Module) -> bool:
    """Whether ``bn`` is an eval-mode BatchNorm with running statistics."""
    return (
        isinstance(bn, nn.modules.batchnorm._BatchNorm)
        and not bn.training
        and bn.running_mean is not None
        and bn.running_var is not None
    )


def autocast_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype convolutions would run in under the active autocast (else ``x.dtype``)."""
    dev = x.device.type
    try:
        if torch.is_autocast_enabled(dev):
            return torch.get_autocast_dtype(dev)
    except (TypeError, RuntimeError):  # older torch: no device argument
        pass
    return x.dtype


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
        hi = min(n, -(-(end + halo) // align) * align)
        out.append((lo, hi, start, end))
    return out


@functools.lru_cache(maxsize=256)  # pure; called per view and level with the same sizes
def plan_tiles(
    height: int, width: int, depth: int, budget: int | None, halo: int, align: int = 1
) -> tuple[int, int] | None:
    """Core tile size ``(h, w)`` so each window holds ``<= budget`` voxels (``depth`` deep).

    Among row counts ``ny`` (each with the fewest columns that fit), picks the plan that
    processes the fewest voxels (cores plus halos). ``None`` when the whole input fits the
    budget (no tiling) or tiling is disabled (``budget`` None).
    """
    if budget is None or depth * height * width <= budget:
        return None

    def up(v: int) -> int:
        return -(-v // align) * align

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
