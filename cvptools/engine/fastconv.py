"""Fused oneDNN convolutions, BatchNorm folding and the banded one-output 3D convolution.

The fast engine's building blocks, each computing what the plain ``torch.nn.functional`` op
computes (equal up to float rounding):

- a convolution followed by its activation runs as one oneDNN primitive
  (``torch.ops.mkldnn._convolution_pointwise``, the op PyTorch's own CPU compiler emits) for
  float32 / bfloat16 CPU tensors, because ``F.conv3d`` sends batch-1 volumes with
  ``C * D * H <= 20480`` to a slow reference kernel (~10x slower). Other dtypes and devices,
  bfloat16 where this CPU lacks oneDNN's bf16 kernels, or ``torch.backends.mkldnn.enabled =
  False``, take ``F.conv2d`` / ``F.conv3d``. The choice depends only on the tensor and the
  process-wide probe below; a failure of the oneDNN op during a call raises;
- eval-mode BatchNorm is a per-channel affine map, folded into the preceding conv;
- :func:`probe_onednn` checks once per process that the private ops exist and compute the
  right thing, in float32 and in bfloat16 (its result is cached and immutable);
  :func:`cvptools.engine.resolve_engine` consults it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from cvptools.engine import rowstream as rs

__all__ = [
    "BANDED_DEPTH_CHUNK",
    "BANDED_SLAB_BYTES",
    "OneDNNProbe",
    "autocast_dtype",
    "can_fold",
    "conv",
    "conv_transpose3d",
    "fold_batchnorm",
    "probe_onednn",
    "single_output_conv3d",
    "uses_onednn",
]

_POINTWISE = "_convolution_pointwise"
_TRANSPOSE_POINTWISE = "_convolution_transpose_pointwise"


@dataclass(frozen=True)
class OneDNNProbe:
    """Outcome of :func:`probe_onednn`.

    Attributes:
        ok: the fused ops exist and matched ``torch.nn.functional`` in float32.
        op: the op that failed (``""`` when ``ok``).
        reason: why it failed (``""`` when ``ok``).
        bfloat16: the ops also work in bfloat16 (oneDNN's bf16 kernels need AVX-512 or
            AVX-NE-CONVERT); where not, bfloat16 convolutions take ``torch.nn.functional``.
        bfloat16_reason: why bfloat16 failed (``""`` when it works).
    """

    ok: bool
    op: str = ""
    reason: str = ""
    bfloat16: bool = False
    bfloat16_reason: str = ""


def _probe_cases(dtype: torch.dtype) -> list[tuple[str, Callable, Callable]]:
    """(op name, fused call, plain call) on tiny ``dtype`` inputs."""
    g = torch.Generator().manual_seed(0)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g).to(dtype)

    x2, w2, b2 = rand(1, 3, 5, 6), rand(4, 3, 3, 3), rand(4)
    x3, w3, wt = rand(1, 3, 4, 5, 6), rand(4, 3, 3, 3, 3), rand(3, 2, 3, 3, 3)
    mk = torch.ops.mkldnn
    return [
        (_POINTWISE,
         lambda: getattr(mk, _POINTWISE)(
             x2, w2, b2, [1, 1], [1, 1], [1, 1], 1, "leaky_relu", [0.1], ""),
         lambda: F.leaky_relu(F.conv2d(x2, w2, b2, 1, 1), 0.1)),
        (_POINTWISE,
         lambda: getattr(mk, _POINTWISE)(
             x3, w3, None, [1, 1, 1], [1, 1, 1], [1, 1, 1], 1, "relu", [], ""),
         lambda: F.conv3d(x3, w3, None, 1, 1).relu()),
        (_TRANSPOSE_POINTWISE,
         lambda: getattr(mk, _TRANSPOSE_POINTWISE)(
             x3, wt, None, [1, 1, 1], [1, 1, 1], [2, 2, 2], [1, 1, 1], 1, "relu", [], ""),
         lambda: F.conv_transpose3d(x3, wt, None, 2, 1, 1).relu()),
    ]


def _check(dtype: torch.dtype, tol: float) -> tuple[str, str]:
    """("", "") when every probe case of ``dtype`` works, else (op, reason)."""
    with torch.no_grad(), torch.autocast("cpu", enabled=False):
        for name, fused, plain in _probe_cases(dtype):
            op = f"torch.ops.mkldnn.{name}"
            try:
                got, want = fused(), plain()
            except (RuntimeError, NotImplementedError, TypeError) as e:
                return op, f"{type(e).__name__}: {e}"
            if got.shape != want.shape or got.dtype != dtype:
                return op, (f"gave {tuple(got.shape)} {got.dtype}, expected "
                            f"{tuple(want.shape)} {dtype}")
            err = float((got.float() - want.float()).abs().max())
            if not err <= tol * (1 + float(want.float().abs().max())):
                return op, f"differs from torch.nn.functional by {err:.3g}"
    return "", ""


@functools.cache  # one probe per process; the result is immutable
def probe_onednn() -> OneDNNProbe:
    """Whether the fused oneDNN conv / transposed-conv ops work in this process.

    Runs a tiny 2D conv + LeakyReLU, 3D conv + ReLU and stride-2 3D transposed conv + ReLU
    through ``torch.ops.mkldnn`` in float32 and in bfloat16 and compares them with
    ``torch.nn.functional`` (autocast and autograd off). Cached: the first call decides for
    the whole process.

    Returns:
        An :class:`OneDNNProbe`; ``ok`` False names the op and the reason.
    """
    if not torch.backends.mkldnn.is_available():
        return OneDNNProbe(False, "torch.ops.mkldnn", "this PyTorch build has no oneDNN")
    for name in (_POINTWISE, _TRANSPOSE_POINTWISE):
        if not hasattr(torch.ops.mkldnn, name):
            return OneDNNProbe(False, f"torch.ops.mkldnn.{name}",
                               "missing from this PyTorch build")
    op, reason = _check(torch.float32, 1e-4)
    if op:
        return OneDNNProbe(False, op, reason)
    op, reason = _check(torch.bfloat16, 5e-2)
    return OneDNNProbe(True, bfloat16=not op, bfloat16_reason=f"{op}: {reason}" if op else "")


def uses_onednn(x: torch.Tensor) -> bool:
    """Whether :func:`conv` runs ``x`` through the fused oneDNN op: a CPU tensor with
    ``torch.backends.mkldnn.enabled``, float32 (or bfloat16 where :func:`probe_onednn` saw
    the bfloat16 kernels work)."""
    if x.device.type != "cpu" or not torch.backends.mkldnn.enabled:
        return False
    if x.dtype == torch.float32:
        return probe_onednn().ok
    return x.dtype == torch.bfloat16 and probe_onednn().bfloat16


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
    """``act(conv(x, weight, bias))`` for 2D or 3D weights.

    Args:
        x: ``(N, C, H, W)`` or ``(B, C, D, H, W)``.
        weight: ``(C_out, C, k, k)`` or ``(C_out, C, k, k, k)``.
        bias: ``(C_out,)`` or None.
        stride: the same along every spatial dimension.
        padding: one int, or one per spatial dimension.
        act: None, ``"relu"`` or ``"leaky_relu"`` (with ``slope``).
        slope: negative slope of ``"leaky_relu"``.

    Returns:
        ``(N, C_out, H', W')`` / ``(B, C_out, D', H', W')`` in ``x``'s dtype.
    """
    nd = weight.dim() - 2
    pad = [padding] * nd if isinstance(padding, int) else [int(p) for p in padding]
    if uses_onednn(x):
        a, scalars = _attr(act, slope)
        return getattr(torch.ops.mkldnn, _POINTWISE)(
            x, weight, bias, pad, [stride] * nd, [1] * nd, 1, a, scalars, ""
        )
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
    """``act(conv_transpose3d(x, weight, bias, ...))``.

    Args:
        x: ``(B, C_in, D, H, W)``.
        weight: ``(C_in, C_out, k, k, k)``.
        bias: ``(C_out,)`` or None.
        stride: the same along every spatial dimension.
        padding: the same along every spatial dimension.
        output_padding: the same along every spatial dimension.
        act: None or ``"relu"``.

    Returns:
        ``(B, C_out, D', H', W')``.
    """
    if uses_onednn(x):
        a, scalars = _attr(act, 0.0)
        return getattr(torch.ops.mkldnn, _TRANSPOSE_POINTWISE)(
            x, weight, bias, [padding] * 3, [output_padding] * 3, [stride] * 3, [1] * 3, 1,
            a, scalars, "",
        )
    y = F.conv_transpose3d(x, weight, bias, stride, padding, output_padding)
    return _activate(y, act, 0.0)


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
    """``conv3d(x, weight, bias, padding=1)[:, 0]`` for a one-output 3x3x3 kernel.

    oneDNN's float32 kernels vectorise over output channels, so one output channel runs at
    12-17 GFLOP/s (the regulariser's last layer). Here depth is folded into channels: output
    slices ``[d0, d1)`` are one 2D conv over the input slices ``[d0 - 1, d1 + 1)``
    (``n_in C`` channels, ``channels_last``) with a banded ``(n_out, n_in C, 3, 3)`` kernel,
    slice ``i`` feeding output ``o`` through depth tap ``i - o + 1``. That is
    ``(n_out + 2) / 3`` times the work at the 2D kernels' rate. Other dtypes (bf16 runs well
    as it is) and shapes take :func:`conv`.

    Args:
        x: ``(B, C, D, H, W)``, or a list of row parts ``(B, C, D, h_i, W)`` concatenated
            along ``H`` (copied into the slabs directly).
        weight: ``(1, C, 3, 3, 3)``.
        bias: ``(1,)`` or None.
        pad_rows: False leaves the rows ``H`` unpadded.

    Returns:
        ``(B, D, H, W)`` (``(B, D, H - 2, W)`` when ``pad_rows`` is False).
    """
    parts = [x] if isinstance(x, torch.Tensor) else list(x)
    first = parts[0]
    B, C, D, _, W = first.shape
    H = rs.rows_of(parts)
    pad = 1 if pad_rows else 0
    if not (
        first.dtype == torch.float32 and uses_onednn(first)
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
        # input rows o - pad .. o + 2 - pad): small slab copies, reused from the heap.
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
    out_dim: int = 0, mean: torch.Tensor | None = None, var: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv weight and bias with an eval-mode BatchNorm after it folded in.

    ``bn(conv(x)) = conv'(x)`` with ``w' = w s``, ``b' = (b - mean) s + beta``,
    ``s = gamma / sqrt(var + eps)``.

    Args:
        weight: the conv weight, output channels along ``out_dim``.
        bias: ``(C_out,)`` or None.
        bn: a BatchNorm with running statistics (:func:`can_fold`), or any BatchNorm when
            ``mean`` and ``var`` are given.
        out_dim: the weight's output-channel dimension (1 for transposed convs).
        mean, var: ``(C_out,)`` statistics to fold instead of ``bn``'s running ones.

    Returns:
        ``(weight', bias')``, ``bias'`` of shape ``(C_out,)``.
    """
    if (mean is None) != (var is None):
        raise ValueError("mean and var must be given together")
    if mean is None:
        mean, var = bn.running_mean, bn.running_var
    mean, var = mean.to(weight.dtype), var.to(weight.dtype)
    scale = torch.rsqrt(var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shape = [1] * weight.dim()
    shape[out_dim] = -1
    b = torch.zeros_like(mean) if bias is None else bias
    shift = (b - mean) * scale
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
    except (TypeError, RuntimeError):  # torch < 2.4: no device argument
        pass
    return x.dtype
