"""The fast engine's feature network (fused, tiled) computes what the plain module computes;
the tile planner."""

from __future__ import annotations

import pytest
import torch

from cvptools.engine import FastEngine, PlainEngine
from cvptools.engine.tiling import plan_tiles, windows
from cvptools.layers import FeatureNet


def test_feature_net_fast_tiled_and_chunked_paths_match_plain():
    torch.manual_seed(0)
    net = FeatureNet().eval()
    x = torch.rand(3, 3, 40, 52)
    with torch.no_grad():
        want = net(x)
    scale = float(want.abs().max())
    with torch.no_grad():
        for tile in (None, 3 * 40 * 52, 2 * 40 * 52, 40 * 52 // 2, 600):
            got = FastEngine(tile_pixels=tile).features(net, x)
            assert got.is_contiguous() and got.dtype == torch.float32
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * scale)
    assert windows(40, 12, 9) == [(0, 21, 0, 12), (3, 33, 12, 24), (15, 40, 24, 36),
                                  (27, 40, 36, 40)]


def test_feature_net_returns_the_requested_memory_format():
    torch.manual_seed(0)
    net = FeatureNet().eval()
    x = torch.rand(2, 3, 40, 52)
    cl = torch.channels_last
    with torch.no_grad():
        want = net(x)
        for tile in (None, 600):  # untiled and tiled inference paths
            got = FastEngine(tile_pixels=tile).features(net, x, memory_format=cl)
            assert got.is_contiguous(memory_format=cl)
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * float(want.abs().max()))
        assert PlainEngine().features(net, x, memory_format=cl).is_contiguous(memory_format=cl)
    plain = FastEngine().features(net.train(), x, memory_format=cl)  # autograd / training
    assert plain.is_contiguous(memory_format=cl) and plain.requires_grad


def test_feature_net_bf16_autocast_dtype():
    """Under autocast the fast path computes (and returns) the autocast dtype, as the plain
    module does; outside it the images' dtype."""
    torch.manual_seed(0)
    net = FeatureNet(channels=(8, 8)).eval()
    x = torch.rand(1, 3, 24, 20)
    with torch.no_grad():
        want = net(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = FastEngine().features(net, x)
            ref = net(x)
        assert FastEngine().features(net, x.double()).dtype == torch.float64
    assert got.dtype == ref.dtype == torch.bfloat16
    assert float((got.float() - want).abs().max()) < 3e-2 * float(want.abs().max())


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


def test_features_beside_a_volume_use_their_own_tiles(monkeypatch):
    """``beside_volume=True`` tiles by ``beside_volume_tile_pixels`` (same values); the
    default call by ``tile_pixels``; both knobs are validated."""
    import cvptools.engine.features as features_module

    budgets = []
    inner = features_module.tiling.plan_tiles

    def spy(h, w, d, budget, halo, align=1):
        budgets.append(budget)
        return inner(h, w, d, budget, halo, align)

    monkeypatch.setattr(features_module.tiling, "plan_tiles", spy)
    torch.manual_seed(0)
    net = FeatureNet().eval()
    x = torch.rand(1, 3, 40, 52)
    engine = FastEngine(tile_pixels=1000, beside_volume_tile_pixels=600)
    with torch.no_grad():
        want = net(x)
        got = engine.features(net, x, beside_volume=True)
        assert budgets == [600]
        engine.features(net, x)
        assert budgets == [600, 1000]
        assert PlainEngine().features(net, x, beside_volume=True).shape == want.shape
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * float(want.abs().max()))
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="beside_volume_tile_pixels"):
            FastEngine(beside_volume_tile_pixels=bad)


def test_tile_windows_shrink_by_a_pixel_per_conv_inside_the_image(monkeypatch):
    """Each conv of a tile computes only what the next one reads: its output covers the
    tile's core plus one pixel per remaining conv on every side inside the image (rows
    always, plus the one padded row a window with one side on the image's edge drops;
    columns where both sides are inside, else the whole window), counted here pixel by
    pixel, and the features still equal the untiled ones bit for bit."""
    import cvptools.engine.features as features_module

    torch.manual_seed(0)
    net = FeatureNet(channels=(4, 4, 4)).eval()
    H, W, tile = 60, 70, 24 * 24
    x = torch.rand(1, 3, H, W)
    calls = []
    inner = features_module.fc.conv

    def spy(x, w, *a, **k):
        y = inner(x, w, *a, **k)
        calls.append(y.shape[-2] * y.shape[-1])
        return y

    with torch.no_grad():
        want = FastEngine(tile_pixels=None, workers=None).features(net, x)
        monkeypatch.setattr(features_module.fc, "conv", spy)
        got = FastEngine(tile_pixels=tile, workers=None).features(net, x)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    L = 3
    ch, cw = plan_tiles(H, W, 1, tile, L)
    expected = 0
    rows, cols = windows(H, ch, L), windows(W, cw, L)
    interior_cols = 0
    for y0, y1, ys, ye in rows:
        for x0, x1, xs, xe in cols:
            inside = 0 < x0 and x1 < W
            interior_cols += inside
            for k in range(1, L + 1):  # conv k: its output, with L - k convs still to come
                r = min(H, ye + L - k) - max(0, ys - (L - k))
                r += (y0 == 0) != (y1 == H)  # the padded row on the side inside, dropped
                c = min(W, xe + L - k) - max(0, xs - (L - k)) if inside else x1 - x0
                expected += r * c
    assert interior_cols and len(rows) > 2  # both shrinking cases occur
    assert sum(calls) == expected
