"""Row-streamed convolutions for inference: a network runs over a volume in chunks of rows.

A 3x3(x3) convolution with zero padding needs one input row above and one below each output
row. Instead of overlapping tiles, which recompute a halo as wide as the network's receptive
field, a streamed layer keeps the last input rows it has not used up (two for a stride-1
conv) and convolves them together with the next rows it is given, with no padding along the
rows. Explicit zero rows stand in for the padding above the first and below the last row, so
the result equals the whole-volume convolution up to float rounding, with no work done twice.

Every buffer is a chunk of rows, so each allocation stays small and peak memory does not
grow with the image.

The row dimension is ``-2`` (``H`` of ``(N, C, H, W)`` or ``(B, C, D, H, W)``). A node takes
rows in order with ``push`` and returns the output rows it can complete (or ``None``);
``final=True`` marks the last rows of the input, after which the node has returned all of its
output rows and starts afresh.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

__all__ = [
    "ROW", "RowConv", "RowConvTranspose", "RowQueue", "join_rows", "memory_format_of",
    "narrow_rows", "rows_of", "zero_rows",
]

ROW = -2  # the streamed dimension


def rows_of(x: torch.Tensor | Sequence[torch.Tensor] | None) -> int:
    """Rows of a tensor, or of row parts taken together (0 for None)."""
    if x is None:
        return 0
    if isinstance(x, torch.Tensor):
        return x.shape[ROW]
    return sum(p.shape[ROW] for p in x)


def memory_format_of(x: torch.Tensor) -> torch.memory_format:
    """The channels-last layout ``x`` is dense in, else ``torch.contiguous_format``."""
    if x.dim() == 5 and x.is_contiguous(memory_format=torch.channels_last_3d):
        return torch.channels_last_3d
    if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format


def zero_rows(like: torch.Tensor, n: int, fmt: torch.memory_format) -> torch.Tensor:
    """``n`` rows of zeros shaped like ``like``'s rows, in layout ``fmt``."""
    shape = list(like.shape)
    shape[ROW] = n
    return torch.zeros(shape, dtype=like.dtype, device=like.device).contiguous(memory_format=fmt)


def join_rows(parts: Sequence[torch.Tensor], fmt: torch.memory_format) -> torch.Tensor:
    """Row parts as one dense tensor in layout ``fmt`` (a lone dense part is not copied)."""
    out = parts[0] if len(parts) == 1 else torch.cat(list(parts), ROW)
    return out.contiguous(memory_format=fmt)


def narrow_rows(parts: Sequence[torch.Tensor], start: int, length: int) -> list[torch.Tensor]:
    """Rows ``[start, start + length)`` of row parts taken together, as views."""
    out, pos = [], 0
    for p in parts:
        n = p.shape[ROW]
        lo, hi = max(start, pos), min(start + length, pos + n)
        if lo < hi:
            out.append(p.narrow(ROW, lo - pos, hi - lo))
        pos += n
    return out


class RowConv:
    """A streamed convolution with kernel 3 and padding 1 along the rows.

    Args:
        op: the convolution with **no** row padding (other padding as the layer's): ``op(x)``
            maps ``n`` input rows to ``(n - 3) // stride + 1`` output rows.
        stride: 1 or 2 along the rows (output row ``r`` reads input rows
            ``stride r - 1 .. stride r + 1``).
        joined: give ``op`` one dense tensor (the kept rows and the new ones are copied
            together); False gives it the list of row parts, for an ``op`` that copies its
            input anyway.
    """

    def __init__(
        self, op: Callable, stride: int = 1, joined: bool = True
    ) -> None:
        if stride not in (1, 2):
            raise ValueError(f"stride must be 1 or 2, got {stride}")
        self.op, self.stride, self.joined = op, stride, joined
        self._reset()

    def _reset(self) -> None:
        self._pending: list[torch.Tensor] = []  # input rows not used up yet
        self._fmt: torch.memory_format | None = None  # the layout of the first rows pushed

    def push(self, x: torch.Tensor | None, final: bool = False) -> torch.Tensor | None:
        """Output rows completed by input rows ``x`` (the next ones in order)."""
        parts = list(self._pending)
        if rows_of(x):
            if self._fmt is None:  # the zero row above the first input row
                self._fmt = memory_format_of(x)
                parts.append(zero_rows(x, 1, self._fmt))
            parts.append(x)
        if not parts:
            if final:
                self._reset()
            return None
        if final:  # ... and the one below the last
            parts.append(zero_rows(parts[-1], 1, self._fmt))
        n = rows_of(parts)
        if n < 3:  # not a whole output row yet (never when final: >= 1 input row + 2 zeros)
            self._pending = parts
            return None
        y = self.op(join_rows(parts, self._fmt) if self.joined else parts)
        used = self.stride * rows_of(y)
        if final:
            self._reset()
        else:
            self._pending = narrow_rows(parts, used, n - used)
        return y


class RowConvTranspose:
    """A streamed transposed convolution with kernel 3, stride 2, padding 1 and output
    padding 1 along the rows (input row ``i`` makes output rows ``2i`` and ``2i + 1``, and
    row ``2i + 1`` also reads input row ``i + 1``).

    Args:
        op: the transposed convolution with padding 1 and output padding 1 along the rows
            (as the layer): ``n`` input rows to ``2 n`` output rows.
    """

    def __init__(self, op: Callable[[torch.Tensor], torch.Tensor]) -> None:
        self.op = op
        self._reset()

    def _reset(self) -> None:
        self._pending: list[torch.Tensor] = []
        self._fmt: torch.memory_format | None = None
        self._started = False

    def push(self, x: torch.Tensor | None, final: bool = False) -> torch.Tensor | None:
        """Output rows completed by input rows ``x`` (the next ones in order)."""
        parts = list(self._pending)
        if rows_of(x):
            if self._fmt is None:
                self._fmt = memory_format_of(x)
            parts.append(x)
        n = rows_of(parts)
        if n == 0 or (n < 2 and not final):
            self._pending = parts
            if final:
                self._reset()
            return None
        # Output rows 2e .. 2e + 2n of input rows e .. e + n: the last one still lacks input
        # row e + n unless this is the end; after a chunk the first one repeats the last one
        # given (the kept input row is convolved again).
        y = self.op(join_rows(parts, self._fmt))
        lo = 1 if self._started else 0
        hi = 2 * n if final else 2 * n - 1
        y = y.narrow(ROW, lo, hi - lo)
        self._started = True
        if final:
            self._reset()
        else:
            self._pending = narrow_rows(parts, n - 1, 1)
        return y


class RowQueue:
    """Rows kept for a skip connection until the layer that adds them catches up."""

    def __init__(self) -> None:
        self._parts: list[torch.Tensor] = []

    def put(self, x: torch.Tensor | None) -> None:
        """Append rows (views are kept, not copied)."""
        if rows_of(x):
            self._parts.append(x)

    def add_to(self, y: torch.Tensor | None) -> torch.Tensor | None:
        """``y += `` the next ``rows_of(y)`` rows, in place and piece by piece (no copy);
        ``None`` passes through."""
        n = rows_of(y)
        if not n:
            return y
        if n > len(self):
            raise RuntimeError("RowQueue.add_to: rows requested before they were put")
        pieces = narrow_rows(self._parts, 0, n)
        self._parts = narrow_rows(self._parts, n, len(self) - n)
        pos = 0
        for p in pieces:
            k = p.shape[ROW]
            y.narrow(ROW, pos, k).add_(p)
            pos += k
        return y

    def __len__(self) -> int:
        return rows_of(self._parts)
