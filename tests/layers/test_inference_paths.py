"""The inference-only paths (fused oneDNN convs, folded BatchNorm, tiling, sliced warping)
compute what the plain layers compute."""

from __future__ import annotations

import copy

import pytest
import torch
from naive_reference import make_rig, randomise_batchnorm

import cvptools.layers.cost_volume as cost_volume_module
from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import warp_to_reference
from cvptools.layers import CostRegularization3D, FeatureNet, variance_cost_volume
from cvptools.layers import _fastconv as fc
from cvptools.layers._fastconv import plan_tiles, windows


def _regularizer(seed=0, dtype=torch.float32):
    torch.manual_seed(seed)
    return randomise_batchnorm(CostRegularization3D().to(dtype).eval(), seed)


def _plain(net, x):
    net.fast_inference = False
    try:
        with torch.no_grad():
            return net(x)
    finally:
        net.fast_inference = True


@pytest.mark.parametrize("channels_last", [True, False])
def test_regularizer_fast_path_matches_plain(channels_last):
    net = _regularizer()
    net.channels_last = channels_last
    x = torch.randn(2, 16, 6, 20, 24)
    want = _plain(net, x)
    with torch.no_grad():
        assert net._can_run_fast()
        got = net(x)
    assert got.shape == want.shape == (2, 6, 20, 24)
    scale = float(want.abs().max())
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * scale)


def test_regularizer_fast_path_is_as_accurate_as_plain():
    """Against a float64 truth, the fused path's float32 error matches the plain path's."""
    net = _regularizer(4)
    x = torch.randn(1, 16, 8, 24, 28)
    truth = _plain(_regularizer(4, torch.float64), x.double())
    plain = _plain(net, x).double()
    with torch.no_grad():
        fast = net(x).double()
    scale = float(truth.abs().max())
    err_plain = float((plain - truth).abs().max()) / scale
    err_fast = float((fast - truth).abs().max()) / scale
    assert err_fast < max(2 * err_plain, 1e-6), (err_fast, err_plain)


@pytest.mark.parametrize("shape", [(1, 4, 2, 6), (1, 4, 6, 10), (2, 6, 22, 14), (1, 8, 74, 20)])
@pytest.mark.parametrize("channels_last", [True, False])
def test_regularizer_row_streaming_equals_the_plain_network(shape, channels_last):
    """Streamed in chunks of 2 .. H rows (the last one shorter, or the whole volume in one),
    the float64 logits equal the plain modules' to rounding: the kept rows, the encoder's
    recomputed overlap, the zero rows at the volume's ends and the skip queues are exact."""
    net = _regularizer(1, torch.float64)
    net.channels_last = channels_last
    B, M, H, W = shape
    x = torch.randn(B, 16, M, H, W, dtype=torch.float64)
    want = _plain(net, x)
    fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
    p = net._folded(torch.float64, fmt)
    scale = float(want.abs().max())
    with torch.no_grad():
        for rows in sorted({2, 4, 6, 8, 16, H}):
            got = net._stream(p, x, rows, torch.float64, fmt)
            torch.testing.assert_close(got, want, rtol=0, atol=1e-12 * scale)


def test_regularizer_streams_volumes_above_chunk_bytes(monkeypatch):
    """The public switch: ``chunk_bytes`` picks streaming and its rows per chunk (even, with
    the 6-row overlap), and float32 streaming matches the plain path."""
    net = _regularizer(1)
    x = torch.randn(1, 16, 4, 52, 70)
    want = _plain(net, x)
    seen = []
    inner = CostRegularization3D._stream

    def spy(p, cost, rows, dtype, fmt):
        seen.append(rows)
        return inner(p, cost, rows, dtype, fmt)

    monkeypatch.setattr(CostRegularization3D, "_stream", staticmethod(spy))
    with torch.no_grad():
        row = 4 * 70 * 16 * 4  # bytes of one row: M W, 16 float32 channels
        net.chunk_bytes = None
        whole = net(x)
        net.chunk_bytes = 17 * row  # 17 rows: 11 after the overlap, rounded down to 10
        streamed = net(x)
        net.chunk_bytes = 52 * row  # the whole volume fits: no streaming
        net(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            net.chunk_bytes = 17 * row  # bf16: half the bytes a row, 22 rows after the overlap
            net(x)
    assert seen == [10, 28]
    scale = float(want.abs().max())
    torch.testing.assert_close(whole, want, rtol=0, atol=1e-5 * scale)
    torch.testing.assert_close(streamed, want, rtol=0, atol=1e-5 * scale)


def test_regularizer_streaming_keeps_buffers_below_the_mmap_threshold():
    """With the default budget a chunk's largest buffer (16 float32 channels at full
    resolution, the overlap included) stays below tune_cpu_allocator's 16 MiB threshold."""
    from cvptools.runtime import DEFAULT_MMAP_THRESHOLD

    net = CostRegularization3D()
    p = net._folded(torch.float32, torch.channels_last_3d)
    for M, H, W in [(8, 480, 640), (8, 1184, 1600), (8, 240, 320), (48, 148, 200)]:
        rows = net._stream_rows((1, 16, M, H, W), p, torch.float32, net.chunk_bytes)
        assert rows is not None and rows >= 2
        assert (rows + 6) * M * W * 16 * 4 < DEFAULT_MMAP_THRESHOLD
    assert net._stream_rows((1, 16, 48, 60, 80), p, torch.float32, net.chunk_bytes) is None


def test_tile_planner():
    # 640x480, 8 hypotheses, 2^21 voxels: two halves with 18 px halos.
    assert plan_tiles(480, 640, 8, 2**21, 18, 2) == (480, 320)
    assert plan_tiles(240, 320, 8, 2**21, 18, 2) is None
    assert plan_tiles(240, 320, 8, None, 18, 2) is None
    ch, cw = plan_tiles(1184, 1600, 8, 2**21, 18, 2)
    for lo, hi, s, e in windows(1184, ch, 18, 2):
        assert lo % 2 == 0 and hi % 2 == 0 and lo <= max(0, s - 18) and hi >= min(1184, e + 18)
    wins = [(y1 - y0) * (x1 - x0) for y0, y1, _, _ in windows(1184, ch, 18, 2)
            for x0, x1, _, _ in windows(1600, cw, 18, 2)]
    assert max(wins) * 8 <= 2**21


def _plan_every_row_count(h, w, depth, budget, halo, align):
    """The planner's rule evaluated at every row count ``ny`` (no skipping, no cache)."""
    up = lambda v: -(-v // align) * align  # noqa: E731
    best, best_cost = None, float("inf")
    for ny in range(1, h // align + 1):
        ch = up(-(-h // ny))
        wy = min(h, ch + 2 * halo + 2 * align)
        cw_max = (budget // (depth * wy) - 2 * halo - 2 * align) // align * align
        if cw_max < align:
            continue
        cw = w if cw_max >= w else up(-(-w // -(-w // cw_max)))
        cost = (sum(hi - lo for lo, hi, _, _ in windows(h, ch, halo, align))
                * sum(hi - lo for lo, hi, _, _ in windows(w, cw, halo, align)))
        if cost < best_cost:
            best, best_cost = (ch, cw), cost
    return best


@pytest.mark.parametrize("h,w,depth,budget,halo,align", [
    (480, 640, 1, 2**16, 9, 1), (123, 457, 8, 2**14, 18, 2), (1184, 1600, 8, 2**21, 18, 2),
    (61, 80, 48, 2**15, 5, 2), (600, 800, 16, 2**18, 12, 1)])
def test_tile_planner_skips_only_repeated_plans(h, w, depth, budget, halo, align):
    """Skipping row counts that give the same core height, and caching, change no plan."""
    want = _plan_every_row_count(h, w, depth, budget, halo, align)
    assert plan_tiles(h, w, depth, budget, halo, align) == want
    assert plan_tiles(h, w, depth, budget, halo, align) == want  # cached


@pytest.mark.parametrize("pos", [(24, 24), (25, 23)])
def test_receptive_field_radius_is_tight(pos):
    """Input pixels that influence one output pixel lie within RECEPTIVE_RADIUS of it."""
    net = _regularizer(2, torch.float64)
    net.fast_inference = False
    x = torch.randn(1, 16, 4, 50, 50, dtype=torch.float64, requires_grad=True)
    net(x)[0, :, pos[0], pos[1]].sum().backward()
    hit = x.grad.abs().sum((0, 1, 2)) > 0
    ys, xs = torch.nonzero(hit, as_tuple=True)
    radius = int(max((ys - pos[0]).abs().max(), (xs - pos[1]).abs().max()))
    assert radius <= CostRegularization3D.RECEPTIVE_RADIUS
    assert radius >= CostRegularization3D.RECEPTIVE_RADIUS - 1  # the bound is tight


def test_regularizer_bf16_fast_path_close_to_plain_bf16():
    net = _regularizer(3)
    x = torch.randn(1, 16, 4, 16, 20)
    fp32 = _plain(net, x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        plain = _plain(net, x)
        with torch.no_grad():
            fast = net(x)
    assert fast.dtype == plain.dtype == torch.bfloat16
    scale = float(fp32.abs().max())
    # bf16 keeps 8 bits: both within a few 1e-3 of fp32, and of each other.
    assert float((fast.float() - fp32).abs().max()) < 2e-2 * scale
    assert float((plain.float() - fp32).abs().max()) < 2e-2 * scale


def test_plain_path_whenever_autograd_or_training_is_on():
    net = _regularizer()
    assert net._can_run_fast() is False  # grad mode is on here
    with torch.no_grad():
        assert net._can_run_fast()
        net.train()
        assert not net._can_run_fast()
    fnet = FeatureNet().eval()
    with torch.no_grad():
        assert fnet._can_run_fast()
    assert not fnet._can_run_fast()


def test_feature_net_fast_tiled_and_chunked_paths_match_plain():
    torch.manual_seed(0)
    net = FeatureNet().eval()
    x = torch.rand(3, 3, 40, 52)
    net.fast_inference = False
    with torch.no_grad():
        want = net(x)
    net.fast_inference = True
    scale = float(want.abs().max())
    with torch.no_grad():
        for tile in (None, 3 * 40 * 52, 2 * 40 * 52, 40 * 52 // 2, 600):
            net.tile_pixels = tile
            got = net(x)
            assert got.is_contiguous() and got.dtype == torch.float32
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * scale)
    assert windows(40, 12, 9) == [(0, 21, 0, 12), (3, 33, 12, 24), (15, 40, 24, 36),
                                  (27, 40, 36, 40)]


def _cost_setup():
    cams = make_rig(6, 4, [(6, 8)] + [(7, 9)] * 3, batch=2)
    ref, srcs = cams[0], Camera.stack(cams[1:], dim=1)
    g = torch.Generator().manual_seed(1)
    ref_f = torch.rand(2, 3, 6, 8, generator=g, dtype=torch.float64)
    src_f = torch.rand(2, 3, 3, 7, 9, generator=g, dtype=torch.float64)
    hyp = 8 + 4 * torch.rand(2, 5, 6, 8, generator=g, dtype=torch.float64)
    return ref, srcs, ref_f, src_f, hyp


@pytest.mark.parametrize("chunk", [1, 2 * 5 * 8 * 2, 2 * 5 * 8 * 4 + 7, 10**6])
def test_blocked_lazy_cost_volume_matches_autograd_path(monkeypatch, chunk):
    """The inference path (row blocks, rays premultiplied by the grid normalisation,
    far-outside grid points for invalid samples, variance finished per block) equals the
    autograd path to float64 rounding, and the same bits whatever the block size: blocks of
    1, 2 and 4 rows (the last one short) and the whole image."""
    ref, srcs, ref_f, src_f, hyp = _cost_setup()
    whole = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)  # autograd on
    whole_planes = variance_cost_volume(ref_f, src_f, ref, srcs, hyp[:, :, 0, 0])
    _, valid = warp_to_reference(src_f[:, 1], ref, srcs.view(1), hyp)
    assert 0.2 < float(valid.double().mean()) < 0.95  # samples fall outside: masking matters
    with torch.no_grad():
        one_block = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    monkeypatch.setattr(cost_volume_module, "WARP_CHUNK_SAMPLES", chunk)
    with torch.no_grad():
        blocked = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
        lazy = variance_cost_volume(ref_f, (src_f[:, i] for i in range(3)), ref, srcs, hyp)
        planes = variance_cost_volume(ref_f, list(src_f.unbind(1)), ref, srcs, hyp[:, :, 0, 0])
        one = variance_cost_volume(ref_f, src_f[:, :1], ref, srcs[:, :1], hyp)
    assert torch.equal(blocked, one_block) and torch.equal(lazy, one_block)
    close = dict(rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(blocked, whole, **close)
    torch.testing.assert_close(planes, whole_planes, **close)
    one_grad = variance_cost_volume(ref_f, src_f[:, :1], ref, srcs[:, :1], hyp)
    torch.testing.assert_close(one, one_grad, **close)


def test_blocked_cost_volume_float32_matches_autograd_path():
    """In float32 (the network's dtype) the normalised projection agrees with the autograd
    path's pixel-space projection to float32 rounding, masks included."""
    ref, srcs, ref_f, src_f, hyp = _cost_setup()
    ref, srcs = ref.to(torch.float32), srcs.to(torch.float32)
    ref_f, src_f, hyp = ref_f.float(), src_f.float(), hyp.float()
    want = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    with torch.no_grad():
        got = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    torch.testing.assert_close(got, want.detach(), rtol=1e-5, atol=1e-6)


def test_blocked_cost_volume_single_row_source_images():
    """A source image one pixel high cannot push invalid samples outside it (every grid
    point samples its one row): the inference path masks them instead."""
    cams = make_rig(6, 4, [(6, 8), (1, 9)], batch=1)
    ref, srcs = cams[0], Camera.stack(cams[1:], dim=1)
    g = torch.Generator().manual_seed(2)
    ref_f = torch.rand(1, 3, 6, 8, generator=g, dtype=torch.float64)
    src_f = torch.rand(1, 1, 3, 1, 9, generator=g, dtype=torch.float64)
    hyp = 8 + 4 * torch.rand(1, 5, 6, 8, generator=g, dtype=torch.float64)
    want = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    with torch.no_grad():
        got = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    assert torch.equal(got, want)


def test_lazy_sources_are_checked():
    ref, srcs, ref_f, src_f, hyp = _cost_setup()
    with pytest.raises(ValueError, match="holds 2 views"):
        variance_cost_volume(ref_f, [src_f[:, 0], src_f[:, 1]], ref, srcs, hyp)
    with pytest.raises(ValueError, match="more than"):
        variance_cost_volume(ref_f, list(src_f.unbind(1)) * 2, ref, srcs, hyp)
    with pytest.raises(ValueError, match=r"src_features\[1\]"):
        variance_cost_volume(ref_f, [src_f[:, 0], src_f[:, 1, :2], src_f[:, 2]], ref, srcs, hyp)
    with pytest.raises(ValueError, match="srcs"):
        variance_cost_volume(ref_f, list(src_f.unbind(1)), ref, srcs.view(0), hyp)


def test_fast_paths_fall_back_without_onednn(monkeypatch):
    net = _regularizer(5)
    fnet = FeatureNet(channels=(8, 8)).eval()
    x, img = torch.randn(1, 16, 4, 12, 16), torch.rand(2, 3, 12, 16)
    want, want_f = _plain(net, x), None
    fnet.fast_inference = False
    with torch.no_grad():
        want_f = fnet(img)
    fnet.fast_inference = True
    monkeypatch.setattr(torch.backends.mkldnn, "enabled", False)
    assert not fc._use_onednn(x)
    with torch.no_grad():
        got, got_f = net(x), fnet(img)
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
    net = _regularizer(5)
    net.channels_last = channels_last
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 16, 6, 20, 24, generator=g)
    x[1] = 3 * x[1] + 2  # other statistics: per-sample normalisation must differ from pooled
    before = {k: v.clone() for k, v in net.state_dict().items()}
    want = _volume_stats_truth(net, x)
    with torch.no_grad():
        assert net._can_run_fast()
        got = net.forward_volume_stats(x)
        net.fast_inference = False
        slow = net.forward_volume_stats(x)
        net.fast_inference = True
        running = net(x)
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
    net = _regularizer(6)
    x = torch.randn(1, 16, 6, 20, 24, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        want = net.forward_volume_stats(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = net.forward_volume_stats(x)
    assert got.dtype == torch.bfloat16
    scale = float(want.abs().max())
    err = (got.float() - want).abs()
    assert float(err.max()) < 0.05 * scale and float(err.mean()) < 0.01 * scale


def test_volume_stats_refuse_odd_sizes():
    with pytest.raises(ValueError, match="even"):
        _regularizer().forward_volume_stats(torch.zeros(1, 16, 5, 8, 8))


@pytest.mark.parametrize("fmt", [torch.channels_last_3d, torch.contiguous_format])
def test_channel_stats_match_float64_var_mean(fmt, monkeypatch):
    from cvptools.layers import regularization as reg

    monkeypatch.setattr(reg, "_STATS_BLOCK", 1000)  # several blocks, the last one short
    g = torch.Generator().manual_seed(7)
    y = torch.rand(1, 5, 4, 30, 41, generator=g)
    y[:, 2] = 100 + 0.01 * y[:, 2]  # mean 10^4 spreads: naive E[x^2] - E[x]^2 would cancel
    y = y.contiguous(memory_format=fmt)
    var_t, mean_t = torch.var_mean(y.double(), dim=(0, 2, 3, 4), correction=0)
    mean, var = reg._channel_stats(y)
    assert mean.dtype == var.dtype == torch.float32
    torch.testing.assert_close(mean.double(), mean_t, rtol=1e-6, atol=0)
    torch.testing.assert_close(var.double(), var_t, rtol=1e-4, atol=0)


def test_feature_net_returns_the_requested_memory_format():
    torch.manual_seed(0)
    net = FeatureNet().eval()
    x = torch.rand(2, 3, 40, 52)
    with torch.no_grad():
        want = net(x)
        for tile in (None, 600):  # untiled and tiled inference paths
            net.tile_pixels = tile
            got = net(x, memory_format=torch.channels_last)
            assert got.is_contiguous(memory_format=torch.channels_last)
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * float(want.abs().max()))
    plain = net.train()(x, memory_format=torch.channels_last)  # autograd / training path
    assert plain.is_contiguous(memory_format=torch.channels_last)



@pytest.mark.parametrize("fmt, shape", [
    (torch.contiguous_format, (2, 3, 4, 5, 6)),
    (torch.channels_last, (2, 3, 5, 7)),
    (torch.channels_last_3d, (2, 3, 4, 5, 6)),
])
def test_empty_mapped_buffers_have_the_layout_asked_for(monkeypatch, fmt, shape):
    monkeypatch.setattr(fc, "DIRECT_MAP_BYTES", 0)  # every buffer mapped
    t = fc.empty_mapped(shape, torch.float32, "cpu", fmt)
    assert t.shape == shape and t.dtype == torch.float32
    assert t.is_contiguous(memory_format=fmt)
    t.copy_(torch.arange(t.numel(), dtype=torch.float32).view(shape))
    assert float(t.sum()) == t.numel() * (t.numel() - 1) / 2


def test_direct_mapped_buffers_give_the_same_inference(monkeypatch):
    """Feature maps and cost volumes in their own memory maps: the same bits."""
    torch.manual_seed(0)
    net = FeatureNet().eval()
    x = torch.rand(2, 3, 40, 52)
    ref, srcs, ref_f, src_f, hyp = _cost_setup()
    with torch.no_grad():
        net.tile_pixels = 600
        want_f = net(x, memory_format=torch.channels_last)
        want_v = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
        monkeypatch.setattr(fc, "DIRECT_MAP_BYTES", 0)
        got_f = net(x, memory_format=torch.channels_last)
        got_v = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    assert torch.equal(got_f, want_f) and torch.equal(got_v, want_v)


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
