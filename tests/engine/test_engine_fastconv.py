"""The fast engine's convolutions: the banded one-output conv3d, the oneDNN probe."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from cvptools.engine import OneDNNProbe, probe_onednn
from cvptools.engine import fastconv as fc


@pytest.mark.parametrize("depth", [2, 7, 8, 9, 17, 48])
@pytest.mark.parametrize("with_bias", [True, False])
def test_single_output_conv3d_equals_conv3d(depth, with_bias, monkeypatch):
    """The banded 2D form of the regulariser's last layer equals a float64 conv3d: one
    chunk, a chunk plus one slice, several chunks (first and last clipped at the volume's
    ends), in row blocks with halos, in channels_last_3d and contiguous inputs."""
    monkeypatch.setattr(fc, "BANDED_DEPTH_CHUNK", 4)
    monkeypatch.setattr(fc, "BANDED_SLAB_BYTES", 2 * 10 * 6 * 16 * 4 * 3)  # 1-3 row blocks
    g = torch.Generator().manual_seed(depth)
    x = torch.randn(2, 16, depth, 6, 10, generator=g)
    w = torch.randn(1, 16, 3, 3, 3, generator=g)
    b = torch.randn(1, generator=g) if with_bias else None
    for pad_rows in (True, False):
        want = torch.nn.functional.conv3d(
            x.double(), w.double(), None if b is None else b.double(),
            padding=(1, int(pad_rows), 1),
        )[:, 0]
        tol = 1e-5 * float(want.abs().max())
        for layout in (torch.channels_last_3d, torch.contiguous_format):
            xl = x.contiguous(memory_format=layout)
            got = fc.single_output_conv3d(xl, w, b, pad_rows=pad_rows)
            assert got.shape == (2, depth, 6 if pad_rows else 4, 10)
            assert got.dtype == torch.float32
            torch.testing.assert_close(got.double(), want, rtol=0, atol=tol)
            # Row parts (as the streamed regulariser gives them) read in place.
            parts = [xl[..., :1, :], xl[..., 1:4, :], xl[..., 4:, :]]
            got = fc.single_output_conv3d(parts, w, b, pad_rows=pad_rows)
            torch.testing.assert_close(got.double(), want, rtol=0, atol=tol)


def test_single_output_conv3d_falls_back_for_other_dtypes_and_shapes():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 4, 5, 6, 7, generator=g, dtype=torch.float64)
    w = torch.randn(1, 4, 3, 3, 3, generator=g, dtype=torch.float64)
    want = torch.nn.functional.conv3d(x, w, None, padding=1)[:, 0]
    torch.testing.assert_close(fc.single_output_conv3d(x, w, None), want)
    unpadded = torch.nn.functional.conv3d(x, w, None, padding=(1, 0, 1))[:, 0]
    parts = [x[..., :2, :], x[..., 2:, :]]
    torch.testing.assert_close(fc.single_output_conv3d(parts, w, None, pad_rows=False), unpadded)
    w2 = torch.randn(2, 4, 3, 3, 3, generator=g)  # two outputs: not this function's shape
    want2 = torch.nn.functional.conv3d(x.float(), w2, None, padding=1)[:, 0]
    torch.testing.assert_close(fc.single_output_conv3d(x.float(), w2, None), want2)


@pytest.mark.parametrize("act", [None, "relu", "leaky_relu"])
def test_fused_conv_matches_functional(act):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(1, 3, 4, 6, 5, generator=g)
    w, b = torch.randn(4, 3, 3, 3, 3, generator=g), torch.randn(4, generator=g)
    want = torch.nn.functional.conv3d(x, w, b, 2, (1, 0, 1))
    if act == "relu":
        want = want.relu()
    elif act == "leaky_relu":
        want = torch.nn.functional.leaky_relu(want, 0.2)
    got = fc.conv(x, w, b, stride=2, padding=(1, 0, 1), act=act, slope=0.2)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    wt = torch.randn(3, 2, 3, 3, 3, generator=g)
    want_t = torch.nn.functional.conv_transpose3d(x, wt, None, 2, 1, 1).relu()
    got_t = fc.conv_transpose3d(x, wt, None, 2, 1, 1, act="relu")
    torch.testing.assert_close(got_t, want_t, rtol=1e-5, atol=1e-5)


def test_probe_is_cached_and_immutable():
    first = probe_onednn()
    assert probe_onednn() is first
    assert isinstance(first, OneDNNProbe)
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.ok = not first.ok
    if first.ok:
        assert first.op == first.reason == ""
    assert first.bfloat16 == (first.bfloat16_reason == "")


def test_onednn_use_follows_the_tensor_and_the_probe():
    """The path depends only on the tensor (device, dtype), torch's own oneDNN switch and the
    process-wide probe: float64 takes torch.nn.functional, bfloat16 the fused op only where
    the probe saw its kernels work."""
    probe = probe_onednn()
    assert fc.uses_onednn(torch.zeros(1)) == probe.ok
    assert fc.uses_onednn(torch.zeros(1, dtype=torch.bfloat16)) == (probe.ok and probe.bfloat16)
    assert not fc.uses_onednn(torch.zeros(1, dtype=torch.float64))
    assert not fc.uses_onednn(torch.zeros(1, device="meta"))
