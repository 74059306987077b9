"""The fast engine's regulariser paths (folded, row-streamed, per-volume statistics) compute
what the plain module computes."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from engine_nets import cost_rows, plain, regularizer

import cvptools.engine.regularizer as reg
from cvptools.engine import FastEngine, PlainEngine
from cvptools.engine import fastconv as fc
from cvptools.engine import workers as wk
from cvptools.engine.tiling import plan_split
from cvptools.layers import CostRegularization3D, FeatureNet, VarianceRows


@pytest.mark.parametrize("channels_last", [True, False])
def test_regularizer_fast_path_matches_plain(channels_last):
    net = regularizer()
    engine = FastEngine(channels_last=channels_last)
    x = torch.randn(2, 16, 6, 20, 24)
    want = plain(net, x)
    with torch.no_grad():
        assert engine.takes_fast_path(net)
        got = engine.regularize(net, x)
    assert got.shape == want.shape == (2, 6, 20, 24)
    scale = float(want.abs().max())
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * scale)


def test_regularizer_fast_path_is_as_accurate_as_plain():
    """Against a float64 truth, the fused path's float32 error matches the plain path's."""
    net = regularizer(4)
    x = torch.randn(1, 16, 8, 24, 28)
    truth = plain(regularizer(4, torch.float64), x.double())
    plain32 = plain(net, x).double()
    with torch.no_grad():
        fast = FastEngine().regularize(net, x).double()
    scale = float(truth.abs().max())
    err_plain = float((plain32 - truth).abs().max()) / scale
    err_fast = float((fast - truth).abs().max()) / scale
    assert err_fast < max(2 * err_plain, 1e-6), (err_fast, err_plain)


@pytest.mark.parametrize("shape", [(1, 4, 2, 6), (1, 4, 6, 10), (2, 6, 22, 14), (1, 8, 74, 20)])
@pytest.mark.parametrize("channels_last", [True, False])
def test_regularizer_row_streaming_equals_the_plain_network(shape, channels_last):
    """Streamed in chunks of 2 .. H rows (the last one shorter, or the whole volume in one),
    the float64 logits equal the plain modules' to rounding: the kept rows, the encoder's
    recomputed overlap, the zero rows at the volume's ends and the skip queues are exact."""
    net = regularizer(1, torch.float64)
    B, M, H, W = shape
    x = torch.randn(B, 16, M, H, W, dtype=torch.float64)
    want = plain(net, x)
    fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
    p = reg.folded_params(net, torch.float64, fmt)
    scale = float(want.abs().max())
    with torch.no_grad():
        for rows in sorted({2, 4, 6, 8, 16, H}):
            got = reg.regularize_streamed(net, p, x, rows, torch.float64, fmt)
            torch.testing.assert_close(got, want, rtol=0, atol=1e-12 * scale)


def _spy_streamed_rows(monkeypatch) -> list[int]:
    """The rows per chunk of each streamed regulariser run from now on, in order."""
    seen = []
    inner = reg.regularize_streamed

    def spy(net, p, cost, rows, dtype, fmt):
        seen.append(rows)
        return inner(net, p, cost, rows, dtype, fmt)

    monkeypatch.setattr(reg, "regularize_streamed", spy)
    return seen


def test_regularizer_streams_volumes_above_chunk_bytes(monkeypatch):
    """The engine's knob: ``chunk_bytes`` picks streaming and its rows per chunk (even, with
    the 6-row overlap), and float32 streaming matches the plain path."""
    net = regularizer(1)
    x = torch.randn(1, 16, 4, 52, 70)
    want = plain(net, x)
    seen = _spy_streamed_rows(monkeypatch)
    row = 4 * 70 * 16 * 4  # bytes of one row: M W, 16 float32 channels
    with torch.no_grad():
        whole = FastEngine(chunk_bytes=None).regularize(net, x)
        # 17 rows: 11 after the overlap, rounded down to 10
        streamed = FastEngine(chunk_bytes=17 * row, chunk_min_rows=2).regularize(net, x)
        FastEngine(chunk_bytes=52 * row, chunk_min_rows=2).regularize(net, x)  # it fits
        with torch.autocast("cpu", dtype=torch.bfloat16):
            # bf16: half the bytes a row, 22 rows after the overlap
            FastEngine(chunk_bytes=17 * row, chunk_min_rows=2).regularize(net, x)
    assert seen == [10, 28]
    scale = float(want.abs().max())
    torch.testing.assert_close(whole, want, rtol=0, atol=1e-5 * scale)
    torch.testing.assert_close(streamed, want, rtol=0, atol=1e-5 * scale)


def test_regularizer_streaming_keeps_buffers_within_chunk_bytes():
    """With the default budget a chunk's largest buffer (16 float32 channels at full
    resolution, the overlap included) stays within ``chunk_bytes`` where that leaves at least
    ``chunk_min_rows`` rows; elsewhere a chunk has exactly ``chunk_min_rows``."""
    engine = FastEngine()
    net = CostRegularization3D()
    floor = engine.chunk_min_rows
    for M, H, W in [(8, 480, 640), (8, 480, 338), (8, 240, 320)]:
        rows = reg.stream_rows(net, (1, 16, M, H, W), torch.float32, engine.chunk_bytes,
                               floor)
        assert rows is not None and rows >= floor and rows % 2 == 0
        assert (rows + 6) * M * W * 16 * 4 <= engine.chunk_bytes
        assert (rows + 8) * M * W * 16 * 4 > engine.chunk_bytes  # the most that fit
    # 1600 px wide: 8 MiB holds 4 rows after the overlap, so the floor decides (as for 48
    # hypotheses of 200 px: 7 rows).
    for shape in [(1, 16, 8, 1184, 1600), (1, 16, 48, 148, 200)]:
        assert reg.stream_rows(net, shape, torch.float32, engine.chunk_bytes, floor) == floor
    assert reg.stream_rows(net, (1, 16, 8, 1184, 1600), torch.float32, engine.chunk_bytes) == 4
    assert reg.stream_rows(net, (1, 16, 48, 30, 80), torch.float32, engine.chunk_bytes) is None
    # The floor as large as the volume: one chunk, so the whole volume.
    assert reg.stream_rows(net, (1, 16, 8, 16, 1600), torch.float32, 1, 16) is None
    assert reg.stream_rows(net, (1, 16, 8, 18, 1600), torch.float32, 1, 15) == 16
    with pytest.raises(ValueError, match="min_rows"):
        reg.stream_rows(net, (1, 16, 8, 18, 1600), torch.float32, 1, 0)


def test_engine_chunk_min_rows_reaches_the_streamed_regulariser(monkeypatch):
    """``FastEngine.chunk_min_rows`` sets the rows per chunk where ``chunk_bytes`` would give
    fewer, and the result still matches the whole volume."""
    net = regularizer(1)
    x = torch.randn(1, 16, 4, 52, 70)
    seen = _spy_streamed_rows(monkeypatch)
    row = 4 * 70 * 16 * 4
    with torch.no_grad():
        whole = FastEngine(chunk_bytes=None).regularize(net, x)
        got = FastEngine(chunk_bytes=row, chunk_min_rows=12).regularize(net, x)
        FastEngine(chunk_bytes=row, chunk_min_rows=7).regularize(net, x)
        FastEngine(chunk_bytes=row, chunk_min_rows=52).regularize(net, x)  # one chunk: whole
    assert seen == [12, 8]
    torch.testing.assert_close(got, whole, rtol=0, atol=1e-5 * float(whole.abs().max()))
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="chunk_min_rows"):
            FastEngine(chunk_min_rows=bad)


def test_regularizer_bf16_fast_path_close_to_plain_bf16():
    net = regularizer(3)
    x = torch.randn(1, 16, 4, 16, 20)
    fp32 = plain(net, x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf = plain(net, x)
        with torch.no_grad():
            fast = FastEngine().regularize(net, x)
    assert fast.dtype == bf.dtype == torch.bfloat16
    scale = float(fp32.abs().max())
    # bf16 keeps 8 bits: both within a few 1e-3 of fp32, and of each other.
    assert float((fast.float() - fp32).abs().max()) < 2e-2 * scale
    assert float((bf.float() - fp32).abs().max()) < 2e-2 * scale


def test_plain_path_whenever_autograd_or_training_is_on():
    net = regularizer()
    engine = FastEngine()
    assert not engine.takes_fast_path(net)  # grad mode is on here
    x = torch.randn(1, 16, 4, 8, 8, requires_grad=True)
    out = engine.regularize(net, x)
    assert out.requires_grad  # the plain module ran, with autograd
    with torch.no_grad():
        assert engine.takes_fast_path(net)
        assert not PlainEngine().takes_fast_path(net)
        net.train()
        assert not engine.takes_fast_path(net)
        net.eval()
        net.conv2[1].train()  # one BatchNorm in training mode: no folding
        assert not engine.takes_fast_path(net)
        assert engine.takes_fast_path(net, volume_stats=True) is False
        net.conv2[1].eval()
        net.forward = lambda c: c[:, 0]  # an instance forward: the module's own
        assert not engine.takes_fast_path(net)
        del net.forward
        assert engine.takes_fast_path(net)
    fnet = FeatureNet().eval()
    with torch.no_grad():
        assert engine.takes_fast_path(fnet)
    assert not engine.takes_fast_path(fnet)


def test_other_structures_run_the_plain_module():
    """A subclass with its own forward, or a block of another shape, is not the structure
    the fast paths implement: the engine calls the module."""

    class Doubled(CostRegularization3D):
        def forward(self, cost):
            return 2 * super().forward(cost)

    net = regularizer(2)
    doubled = Doubled().eval()
    doubled.load_state_dict(net.state_dict())
    x = torch.randn(1, 16, 4, 8, 8)
    with torch.no_grad():
        assert not FastEngine().takes_fast_path(doubled)
        torch.testing.assert_close(FastEngine().regularize(doubled, x), 2 * net(x))
        other = copy.deepcopy(net)
        other.conv2[0].padding = (2, 2, 2)
        other.conv2[0].dilation = (2, 2, 2)
        assert not FastEngine().takes_fast_path(other)
        torch.testing.assert_close(FastEngine().regularize(other, x), other(x))


def test_fast_paths_fall_back_without_onednn(monkeypatch):
    """With ``torch.backends.mkldnn.enabled`` off the fast paths use torch.nn.functional."""
    net = regularizer(5)
    fnet = FeatureNet(channels=(8, 8)).eval()
    x, img = torch.randn(1, 16, 4, 12, 16), torch.rand(2, 3, 12, 16)
    want, want_f = plain(net, x), plain(fnet, img)
    monkeypatch.setattr(torch.backends.mkldnn, "enabled", False)
    assert not fc.uses_onednn(x)
    with torch.no_grad():
        got, got_f = FastEngine().regularize(net, x), FastEngine().features(fnet, img)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * float(want.abs().max()))
    torch.testing.assert_close(got_f, want_f, rtol=0, atol=1e-5 * float(want_f.abs().max()))


def _volume_stats_truth(net, x):
    """Independent truth: float64 copies of the plain modules in training mode, one sample at
    a time (a training BatchNorm normalises with the batch's own mean and biased variance)."""
    ref = copy.deepcopy(net).double().train()
    with torch.no_grad():
        return torch.cat([ref(c[None].double()) for c in x])


@pytest.mark.parametrize("channels_last", [True, False])
def test_volume_stats_fast_path_matches_training_mode_batchnorm(channels_last):
    net = regularizer(5)
    engine = FastEngine(channels_last=channels_last)
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 16, 6, 20, 24, generator=g)
    x[1] = 3 * x[1] + 2  # other statistics: per-sample normalisation must differ from pooled
    before = {k: v.clone() for k, v in net.state_dict().items()}
    want = _volume_stats_truth(net, x)
    with torch.no_grad():
        assert engine.takes_fast_path(net, volume_stats=True)
        got = engine.regularize(net, x, volume_stats=True)
        slow = PlainEngine().regularize(net, x, volume_stats=True)
        running = engine.regularize(net, x)
    scale = float(want.abs().max())
    assert got.shape == (2, 6, 20, 24) and got.dtype == torch.float32
    torch.testing.assert_close(got.double(), want, rtol=0, atol=2e-5 * scale)
    torch.testing.assert_close(slow.double(), want, rtol=0, atol=2e-5 * scale)
    assert float((running.double() - want).abs().max()) > 1e-2 * scale  # the modes differ
    after = net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # running stats untouched
    assert not any(m.training for m in net.modules())
    assert {m.momentum for m in net.modules() if isinstance(m, torch.nn.BatchNorm3d)} == {0.1}


def test_volume_stats_bf16_close_to_float32():
    net = regularizer(6)
    x = torch.randn(1, 16, 6, 20, 24, generator=torch.Generator().manual_seed(6))
    engine = FastEngine()
    with torch.no_grad():
        want = engine.regularize(net, x, volume_stats=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = engine.regularize(net, x, volume_stats=True)
    assert got.dtype == torch.bfloat16
    scale = float(want.abs().max())
    err = (got.float() - want).abs()
    assert float(err.max()) < 0.05 * scale and float(err.mean()) < 0.01 * scale


@pytest.mark.parametrize("volume_stats", [True, False])
def test_fast_paths_refuse_odd_sizes(volume_stats):
    with torch.no_grad(), pytest.raises(ValueError, match="even"):
        FastEngine().regularize(regularizer(), torch.zeros(1, 16, 5, 8, 8), volume_stats)


@pytest.mark.parametrize("fmt", [torch.channels_last_3d, torch.contiguous_format])
def test_channel_stats_match_float64_var_mean(fmt, monkeypatch):
    monkeypatch.setattr(reg, "STATS_BLOCK", 1000)  # several blocks, the last one short
    g = torch.Generator().manual_seed(7)
    y = torch.rand(1, 5, 4, 30, 41, generator=g)
    y[:, 2] = 100 + 0.01 * y[:, 2]  # mean 10^4 spreads: naive E[x^2] - E[x]^2 would cancel
    y = y.contiguous(memory_format=fmt)
    var_t, mean_t = torch.var_mean(y.double(), dim=(0, 2, 3, 4), correction=0)
    mean, var = reg.channel_stats(y)
    assert mean.dtype == var.dtype == torch.float32
    torch.testing.assert_close(mean.double(), mean_t, rtol=1e-6, atol=0)
    torch.testing.assert_close(var.double(), var_t, rtol=1e-4, atol=0)


# ----------------------------------------------------------------------------- split
needs_workers = pytest.mark.skipif(not wk.worker_support()[0],
                                   reason=f"no single-threaded workers: {wk.worker_support()[1]}")


def _span(n: int, parts: int, halo: int) -> int:
    """Pixels along one axis of ``parts`` equal even cores, each grown by ``halo`` to even
    offsets and clipped: counted pixel by pixel."""
    core = 2 * math.ceil(math.ceil(n / parts) / 2)
    total = 0
    for start in range(0, n, core):
        lo = max(0, start - halo) // 2 * 2
        hi = min(n, 2 * math.ceil((min(n, start + core) + halo) / 2))
        total += sum(1 for _ in range(lo, hi))
    return total


def test_plan_split_picks_the_grid_with_the_fewest_pixels():
    """Against a brute force over every ``ny x nx`` factorisation: the windows' cores
    partition the image, offsets are aligned, each halo covers its side, and the overhead is
    the halos' share."""
    for H, W, pieces, halo in [(480, 640, 2, 18), (480, 640, 4, 18), (1184, 1600, 6, 18),
                               (640, 100, 4, 18), (60, 80, 2, 18), (30, 30, 9, 2)]:
        ys, xs, share = plan_split(H, W, pieces, halo, align=2)
        assert len(ys) * len(xs) == pieces
        for wins, n in ((ys, H), (xs, W)):
            assert [w[2] for w in wins] == [0] + [w[3] for w in wins[:-1]] and wins[-1][3] == n
            for lo, hi, start, end in wins:
                assert lo % 2 == 0 and (hi % 2 == 0 or hi == n)
                assert lo <= max(0, start - halo) and hi >= min(n, end + halo)
        area = sum(w[1] - w[0] for w in ys) * sum(w[1] - w[0] for w in xs)
        assert share == pytest.approx(area / (H * W) - 1)
        best = min(_span(H, ny, halo) * _span(W, pieces // ny, halo)
                   for ny in range(1, pieces + 1) if pieces % ny == 0)
        assert area == best
    assert plan_split(480, 640, 2, 18, 2)[2] == pytest.approx(2 * 18 / 640)  # 1 x 2 columns
    ys, xs, share = plan_split(480, 640, 1, 18, 2)
    assert ys == [(0, 480, 0, 480)] and xs == [(0, 640, 0, 640)] and share == 0
    # No grid of 9 even windows fits 4 x 4 pixels: one whole window.
    assert plan_split(4, 4, 9, 2, 2) == ([(0, 4, 0, 4)], [(0, 4, 0, 4)], 0.0)
    with pytest.raises(ValueError, match="pieces"):
        plan_split(8, 8, 0, 2)


def test_split_windows_follow_the_halo_bound():
    net = CostRegularization3D()
    assert reg.split_windows(net, (1, 16, 8, 480, 640), 2, 0.12) == [
        ((0, 480, 0, 480), (0, 338, 0, 320)), ((0, 480, 0, 480), (302, 640, 320, 640))]
    assert reg.split_windows(net, (1, 16, 8, 480, 640), 2, 0.05) is None  # 5.6% of halos
    assert reg.split_windows(net, (1, 16, 8, 480, 640), 2, None) is None
    assert reg.split_windows(net, (1, 16, 8, 480, 640), 1, 1.0) is None
    assert reg.split_windows(net, (1, 16, 96, 60, 80), 2, 0.12) is None  # 45% of halos
    assert len(reg.split_windows(net, (1, 16, 8, 240, 320), 2, 0.12)) == 2  # 11%


@needs_workers
@pytest.mark.parametrize("workers", [2, 3])
@pytest.mark.parametrize("chunk_rows", [None, 8])
def test_regularizer_split_over_workers_equals_the_plain_network(workers, chunk_rows):
    """Windows with the receptive radius as halo reproduce the whole volume's float64 logits
    (whole windows, or each streamed in chunks); a halo 4 px short does not."""
    net = regularizer(5, torch.float64)
    x = torch.randn(1, 16, 4, 46, 84, dtype=torch.float64)
    want = plain(net, x)
    scale = float(want.abs().max())
    chunk = None if chunk_rows is None else (chunk_rows + 6) * 4 * 84 * 16 * 8
    windows_seen = []
    inner = reg.split_windows

    def spy(*args):
        out = inner(*args)
        windows_seen.append(out)
        return out

    engine = FastEngine(split_halo_share=10.0, chunk_bytes=chunk, chunk_min_rows=2)
    with torch.no_grad(), wk.SingleThreadWorkers(workers) as pool:
        try:
            reg.split_windows = spy
            got = engine.regularize(net, x, workers=pool)
        finally:
            reg.split_windows = inner
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12 * scale)
        assert windows_seen and len(windows_seen[0]) == workers
        # The same split with a halo too small for the network changes the logits.
        short = copy.deepcopy(net)
        short.RECEPTIVE_RADIUS = net.RECEPTIVE_RADIUS - 4
        wrong = reg.regularize_folded(short, x, chunk_bytes=chunk, workers=pool,
                                      split_halo_share=10.0)
    assert float((wrong - want).abs().max()) > 1e-6 * scale


@needs_workers
@pytest.mark.parametrize("channels_last", [True, False])
def test_regularizer_reads_a_channels_last_3d_cost_as_a_contiguous_one(channels_last):
    """The cost volume comes in ``channels_last_3d`` memory when every view is inside each
    block (:func:`~cvptools.layers.variance_cost_volume`): whole, row-streamed and split over
    workers, the logits equal those of the same values in contiguous memory bit for bit."""
    net = regularizer(6)
    x = torch.randn(1, 16, 4, 46, 84)
    x_cl = x.contiguous(memory_format=torch.channels_last_3d)
    assert x_cl.stride() != x.stride()
    runs = [FastEngine(channels_last=channels_last),
            FastEngine(channels_last=channels_last, chunk_bytes=(8 + 6) * 4 * 84 * 16 * 4,
                       chunk_min_rows=2),
            FastEngine(channels_last=channels_last, split_halo_share=10.0,
                       chunk_bytes=(8 + 6) * 4 * 84 * 16 * 4, chunk_min_rows=2)]
    want = plain(net, x)
    scale = float(want.abs().max())
    with torch.no_grad(), wk.SingleThreadWorkers(2) as pool:
        for engine in runs:
            got = engine.regularize(net, x, workers=pool)
            assert torch.equal(engine.regularize(net, x_cl, workers=pool), got)
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * scale)


def test_split_halo_share_is_checked():
    for bad in (-0.1, "0.1", True):
        with pytest.raises(ValueError, match="split_halo_share"):
            FastEngine(split_halo_share=bad)
    FastEngine(split_halo_share=None)
    FastEngine(split_halo_share=0)


@needs_workers
@pytest.mark.parametrize("chunk_rows", [None, 8])
def test_regularizer_reads_variance_rows_where_it_needs_them(monkeypatch, chunk_rows):
    """A :class:`~cvptools.layers.VarianceRows` split over workers: each window computes its
    own rows (whole, or chunk by chunk with the rows a chunk shares with the one before it
    copied, not computed again) and the whole volume is never made; the logits are the
    volume's bit for bit. Unsplit, its whole volume is made once, on its runner."""
    net = regularizer(7)
    with torch.no_grad():
        rows, vol = cost_rows(46, 84)
    chunk = None if chunk_rows is None else (chunk_rows + 6) * 4 * 84 * 16 * 4
    filled, volumes = [], []
    fill, volume = VarianceRows.fill, VarianceRows.volume

    def spy_fill(self, out, r0, r1):
        filled.append(r1 - r0)
        return fill(self, out, r0, r1)

    def spy_volume(self):
        volumes.append(self.shape)
        return volume(self)

    monkeypatch.setattr(VarianceRows, "fill", spy_fill)
    monkeypatch.setattr(VarianceRows, "volume", spy_volume)
    split = FastEngine(split_halo_share=10.0, chunk_bytes=chunk, chunk_min_rows=2)
    whole = FastEngine(chunk_bytes=chunk, chunk_min_rows=2)
    windows = reg.split_windows(net, vol.shape, 2, 10.0)
    with torch.no_grad(), wk.SingleThreadWorkers(2) as pool:
        assert split.takes_cost_rows(net)
        want = split.regularize(net, vol, workers=pool)
        assert torch.equal(split.regularize(net, rows, workers=pool), want)
        assert not volumes
        assert sum(filled) == sum(y1 - y0 for (y0, y1, _, _), _ in windows)
        assert len(filled) > len(windows) if chunk_rows else len(filled) == len(windows)
        filled.clear()
        assert torch.equal(whole.regularize(net, rows, workers=pool),
                           whole.regularize(net, vol, workers=pool))
        assert volumes == [vol.shape]
        torch.testing.assert_close(want, plain(net, vol), rtol=0,
                                   atol=1e-5 * float(want.abs().max()))


def test_only_folded_fast_paths_take_cost_rows():
    """Per-volume statistics, training mode, autograd and the plain engine make the whole
    volume of a :class:`~cvptools.layers.VarianceRows` first, with the same logits."""
    net = regularizer(8)
    with torch.no_grad():
        rows, vol = cost_rows(20, 24)
        assert FastEngine().takes_cost_rows(net)
        assert FastEngine().takes_cost_rows(net, fixed_stats=True)
        assert not FastEngine().takes_cost_rows(net, volume_stats=True)
        assert not PlainEngine().takes_cost_rows(net)
        assert torch.equal(PlainEngine().regularize(net, rows), plain(net, vol))
        assert torch.equal(FastEngine().regularize(net, rows, volume_stats=True),
                           FastEngine().regularize(net, vol, volume_stats=True))
        with pytest.raises(ValueError, match="cost"):
            FastEngine().regularize(net, rows.window((0, 19), (0, 24)))  # odd height
    with torch.enable_grad():
        assert not FastEngine().takes_cost_rows(net)
    assert not FastEngine().takes_cost_rows(net.train())
