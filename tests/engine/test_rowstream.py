"""Row-streamed convolutions equal the whole-input convolution, for any chunking."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from cvptools.engine import rowstream as rs


def _chunks(x: torch.Tensor, sizes: list[int]) -> list[torch.Tensor]:
    out, pos = [], 0
    for n in sizes:
        out.append(x[..., pos:pos + n, :])
        pos += n
    assert pos == x.shape[-2]
    return out


def _stream(node, chunks):
    """Push the chunks (the last one final); join what comes out."""
    outs = []
    for i, c in enumerate(chunks):
        y = node.push(c, final=i == len(chunks) - 1)
        if y is not None:
            outs.append(y)
    return torch.cat(outs, -2)


SPLITS = [[9], [1] * 9, [2, 3, 4], [4, 1, 1, 3], [1, 8], [0, 5, 0, 4]]


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("sizes", SPLITS)
def test_row_conv_equals_the_padded_conv(stride, sizes):
    g = torch.Generator().manual_seed(stride)
    x = torch.randn(2, 3, 9, 7, generator=g, dtype=torch.float64)
    w = torch.randn(4, 3, 3, 3, generator=g, dtype=torch.float64)
    want = F.conv2d(x, w, stride=stride, padding=1)
    node = rs.RowConv(lambda t: F.conv2d(t, w, stride=stride, padding=(0, 1)), stride)
    got = _stream(node, _chunks(x, sizes))
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    # The node starts afresh after the final rows: a second volume streams the same.
    torch.testing.assert_close(_stream(node, _chunks(x, sizes)), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("sizes", SPLITS)
def test_row_conv_with_row_parts(sizes):
    """``joined=False`` hands the op the kept and new rows as parts that together are the
    padded window."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(1, 2, 9, 5, generator=g, dtype=torch.float64)
    w = torch.randn(1, 2, 3, 3, generator=g, dtype=torch.float64)
    calls = []

    def op(parts):
        calls.append(len(parts))
        return F.conv2d(torch.cat(parts, -2), w, padding=(0, 1))

    got = _stream(rs.RowConv(op, joined=False), _chunks(x, sizes))
    torch.testing.assert_close(got, F.conv2d(x, w, padding=1), rtol=0, atol=1e-12)
    assert max(calls) >= 2


@pytest.mark.parametrize("sizes", [[5], [1] * 5, [2, 3], [1, 4], [3, 0, 2]])
def test_row_conv_transpose_equals_the_transposed_conv(sizes):
    g = torch.Generator().manual_seed(4)
    x = torch.randn(2, 3, 5, 4, generator=g, dtype=torch.float64)
    w = torch.randn(3, 2, 3, 3, generator=g, dtype=torch.float64)

    def op(t):
        return F.conv_transpose2d(t, w, stride=2, padding=1, output_padding=1)

    want = op(x)
    got = _stream(rs.RowConvTranspose(op), _chunks(x, sizes))
    assert got.shape == want.shape == (2, 2, 10, 8)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def test_row_conv_keeps_the_channels_last_layout():
    x = torch.randn(1, 4, 6, 5).contiguous(memory_format=torch.channels_last)
    layouts = []

    def op(t):
        layouts.append(t.is_contiguous(memory_format=torch.channels_last))
        return F.conv2d(t, torch.ones(2, 4, 3, 3), padding=(0, 1))

    _stream(rs.RowConv(op), _chunks(x, [2, 2, 2]))
    assert layouts and all(layouts)


def test_row_queue_adds_rows_in_order_across_parts():
    q = rs.RowQueue()
    src = torch.arange(10.0).view(1, 1, 10, 1)
    for a, b in [(0, 3), (3, 4), (4, 10)]:
        q.put(src[..., a:b, :])
    assert len(q) == 10
    first = q.add_to(torch.zeros(1, 1, 5, 1))
    second = q.add_to(torch.full((1, 1, 5, 1), 100.0))
    torch.testing.assert_close(first.flatten(), torch.arange(5.0))
    torch.testing.assert_close(second.flatten(), torch.arange(5.0, 10.0) + 100)
    assert len(q) == 0 and q.add_to(None) is None
    with pytest.raises(RuntimeError, match="before they were put"):
        q.add_to(torch.zeros(1, 1, 1, 1))


def test_row_conv_rejects_other_strides():
    with pytest.raises(ValueError, match="stride"):
        rs.RowConv(lambda t: t, stride=3)
