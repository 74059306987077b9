"""The streamed variance cost volume against naive float64 references and exact identities."""

from __future__ import annotations

import pytest
import torch
from naive_reference import make_rig, naive_variance

from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import warp_to_reference
from cvptools.layers import VarianceCostVolume, variance_cost_volume


def _setup(seed=0, B=2, N=3, ref_size=(6, 8), src_size=(7, 9), C=4):
    cams = make_rig(seed, N + 1, [ref_size] + [src_size] * N, batch=B)
    ref, srcs = cams[0], Camera.stack(cams[1:], dim=1)
    g = torch.Generator().manual_seed(seed + 100)
    ref_f = torch.rand(B, C, *ref_size, generator=g, dtype=torch.float64)
    src_f = torch.rand(B, N, C, *src_size, generator=g, dtype=torch.float64)
    return cams, ref, srcs, ref_f, src_f


def _naive(cams, ref_f, src_f, hyp):
    B = ref_f.shape[0]
    N = src_f.shape[1]
    return torch.stack([
        naive_variance(ref_f[b], [src_f[b, i] for i in range(N)], cams[0], cams[1:], b, hyp[b])
        for b in range(B)
    ])


def _valid_fraction(cams, hyp):
    ref = cams[0]
    fr = []
    for src in cams[1:]:
        _, valid = warp_to_reference(
            torch.zeros(ref.batch_shape[0], 1, src.height, src.width, dtype=torch.float64),
            ref, src, hyp,
        )
        fr.append(valid.double().mean())
    return float(torch.stack(fr).mean())


def test_planes_match_naive_loops():
    cams, ref, srcs, ref_f, src_f = _setup()
    hyp = torch.tensor([[8.0, 9.0, 10.5, 12.0], [8.5, 9.5, 11.0, 13.0]], dtype=torch.float64)
    # The rig must exercise the masking: some but not all samples fall outside the sources.
    assert 0.2 < _valid_fraction(cams, hyp) < 0.95
    got = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    assert got.shape == (2, 4, 4, 6, 8)
    torch.testing.assert_close(got, _naive(cams, ref_f, src_f, hyp), rtol=0, atol=1e-6)


def test_per_pixel_hypotheses_match_naive_loops():
    cams, ref, srcs, ref_f, src_f = _setup(seed=3, N=2)
    g = torch.Generator().manual_seed(7)
    hyp = 8.0 + 4.0 * torch.rand(2, 5, 6, 8, generator=g, dtype=torch.float64)
    assert 0.2 < _valid_fraction(cams, hyp) < 0.95
    got = VarianceCostVolume()(ref_f, src_f, ref, srcs, hyp)
    torch.testing.assert_close(got, _naive(cams, ref_f, src_f, hyp), rtol=0, atol=1e-6)


def test_float32_close_to_float64():
    cams, ref, srcs, ref_f, src_f = _setup(seed=1)
    hyp = torch.tensor([[8.0, 10.0], [9.0, 11.0]], dtype=torch.float64)
    want = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    got = variance_cost_volume(ref_f.float(), src_f.float(), ref.to(torch.float32),
                               srcs.to(torch.float32), hyp.float())
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), want, rtol=0, atol=2e-5)


def _all_visible_setup(seed=5, N=3, C=3):
    """Sources with wide images so every reference sample lands inside every source."""
    B, H, W = 2, 5, 6
    cams = make_rig(seed, N + 1, [(H, W)] + [(40, 48)] * N, batch=B, spread=1.0)
    # Same focal as the reference but a large image around it: everything visible.
    for c in cams[1:]:
        c.intrinsics[:, 0, 2] = 23.5
        c.intrinsics[:, 1, 2] = 19.5
    ref, srcs = cams[0], Camera.stack(cams[1:], dim=1)
    g = torch.Generator().manual_seed(seed)
    ref_f = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    src_f = torch.randn(B, N, C, 40, 48, generator=g, dtype=torch.float64)
    hyp = torch.tensor([[8.0, 9.0, 11.0], [9.5, 10.0, 12.0]], dtype=torch.float64)
    return cams, ref, srcs, ref_f, src_f, hyp


def test_streaming_equals_two_pass_variance_when_all_valid():
    cams, ref, srcs, ref_f, src_f, hyp = _all_visible_setup()
    vols = [ref_f.unsqueeze(2).expand(-1, -1, hyp.shape[1], -1, -1)]
    for i in range(src_f.shape[1]):
        w, valid = warp_to_reference(src_f[:, i], ref, srcs.view(i), hyp)
        assert bool(valid.all())
        vols.append(w)
    two_pass = torch.stack(vols).var(dim=0, unbiased=False)
    got = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    torch.testing.assert_close(got, two_pass, rtol=0, atol=1e-10)


def test_duplicated_reference_view_follows_the_update_formula():
    """A source identical to the reference adds the sample ``ref`` to every valid set.

    With ``n`` samples of mean ``mu`` and variance ``var``, adding ``x`` gives
    ``n/(n+1) var + n/(n+1)^2 (x - mu)^2``.
    """
    B, C, H, W = 1, 3, 6, 8
    cams = make_rig(11, 3, [(H, W)] * 3, batch=B)
    # An exactly representable reference (identity pose, f = 8, integer-friendly centre) so the
    # duplicate samples the reference pixels themselves.
    K = torch.tensor([[[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]]], dtype=torch.float64)
    ref = Camera(K, torch.eye(4, dtype=torch.float64)[None], H, W)
    srcs = Camera.stack(cams[1:], dim=1)
    g = torch.Generator().manual_seed(2)
    ref_f = torch.rand(B, C, H, W, generator=g, dtype=torch.float64)
    src_f = torch.rand(B, 2, C, H, W, generator=g, dtype=torch.float64)
    hyp = torch.tensor([[8.0, 9.0, 10.0, 12.0]], dtype=torch.float64)

    old = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    n = torch.ones(B, 1, 4, H, W, dtype=torch.float64)
    total = ref_f.unsqueeze(2).expand(-1, -1, 4, -1, -1).clone()
    for i in range(2):
        w, valid = warp_to_reference(src_f[:, i], ref, srcs.view(i), hyp)
        n = n + valid.unsqueeze(1)
        total = total + w
    mu = total / n

    dup = Camera.stack([ref, *[srcs.view(i) for i in range(2)]], dim=1)
    new = variance_cost_volume(
        ref_f, torch.cat([ref_f.unsqueeze(1), src_f], 1), ref, dup, hyp
    )
    x = ref_f.unsqueeze(2)
    want = n / (n + 1) * old + n / (n + 1) ** 2 * (x - mu) ** 2
    _, dup_valid = warp_to_reference(ref_f, ref, ref, hyp)
    assert bool(dup_valid.all())
    assert float(n.min()) == 1 and float(n.max()) == 3  # mixed coverage of the other views
    torch.testing.assert_close(new, want, rtol=0, atol=1e-10)


@pytest.mark.parametrize("how", ["behind", "aside"])
def test_a_view_that_sees_nothing_is_excluded(how):
    cams, ref, srcs, ref_f, src_f = _setup(seed=4, N=2)
    hyp = torch.tensor([[8.0, 10.0, 12.0], [9.0, 10.0, 11.0]], dtype=torch.float64)
    E = ref.extrinsics.clone()
    if how == "behind":  # rotated 180 degrees about y: the scene is behind it
        E[:, :3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=E.dtype)) @ E[:, :3, :3]
        E[:, :3, 3] = E[:, :3, 3] * torch.tensor([-1.0, 1.0, -1.0], dtype=E.dtype)
    else:  # shifted far sideways: every projection lands left of the image
        E[:, 0, 3] += 1e3
    blind = Camera(srcs.intrinsics[:, 0], E, srcs.height, srcs.width)
    _, valid = warp_to_reference(src_f[:, 0], ref, blind, hyp)
    assert not bool(valid.any())
    with_blind = variance_cost_volume(
        ref_f,
        torch.cat([src_f, 5.0 + src_f[:, :1]], 1),
        ref,
        Camera.stack([srcs.view(0), srcs.view(1), blind], dim=1),
        hyp,
    )
    without = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
    torch.testing.assert_close(with_blind, without, rtol=0, atol=1e-12)


def test_no_view_sees_a_pixel_gives_zero_cost():
    cams, ref, srcs, ref_f, src_f = _setup(seed=4, N=1, B=1)
    E = srcs.extrinsics.clone()
    E[:, :, 0, 3] += 1e3
    blind = Camera(srcs.intrinsics, E, srcs.height, srcs.width)
    hyp = torch.tensor([[8.0, 10.0]], dtype=torch.float64)
    got = variance_cost_volume(ref_f, src_f, ref, blind, hyp)
    # E[f^2] - E[f]^2 of a single sample: zero up to the rounding of f^2.
    assert float(got.abs().max()) < 1e-12


def test_gradients_reach_both_feature_maps():
    cams, ref, srcs, ref_f, src_f = _setup(seed=2, B=1, N=2)
    ref_f.requires_grad_(True)
    src_f.requires_grad_(True)
    hyp = torch.tensor([[8.0, 10.0, 12.0]], dtype=torch.float64)
    variance_cost_volume(ref_f, src_f, ref, srcs, hyp).sum().backward()
    assert float(ref_f.grad.abs().sum()) > 0
    assert float(src_f.grad[:, 0].abs().sum()) > 0 and float(src_f.grad[:, 1].abs().sum()) > 0


def test_bad_inputs_name_the_argument():
    cams, ref, srcs, ref_f, src_f = _setup(B=2, N=3)
    hyp = torch.tensor([[8.0, 9.0], [8.0, 9.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="ref_features"):
        variance_cost_volume(ref_f[..., :-1], src_f, ref, srcs, hyp)
    with pytest.raises(ValueError, match="src_features"):
        variance_cost_volume(ref_f, src_f[:, :, :2], ref, srcs, hyp)
    with pytest.raises(ValueError, match="src_features"):
        variance_cost_volume(ref_f, src_f[:1], ref, srcs, hyp)
    with pytest.raises(ValueError, match="srcs"):
        variance_cost_volume(ref_f, src_f[:, :2], ref, srcs, hyp)
    with pytest.raises(ValueError, match="depth_hypotheses"):
        variance_cost_volume(ref_f, src_f, ref, srcs, -hyp)


@pytest.mark.parametrize("released", [False, True])
def test_blocks_run_in_any_order_or_on_workers_give_the_same_volume(monkeypatch, released):
    """``run_blocks`` gets every block start: once for all views when the views are in
    memory (a tensor or a list: each block takes every view), once per view when they are
    streamed from another iterable. Blocks run backwards, or on single-threaded workers,
    give the serial volume bit for bit; both orders of the loops give the same volume bit
    for bit (and the naive one)."""
    import cvptools.layers.cost_volume as cv
    from cvptools.engine.workers import SingleThreadWorkers, worker_support
    from cvptools.layers.cost_volume import VarianceOptions

    monkeypatch.setattr(cv, "WARP_CHUNK_SAMPLES", 2 * (2 * 4 * 8))  # 2 rows (B M W): 3 blocks
    cams, ref, srcs, ref_f, src_f = _setup(seed=5)
    hyp = torch.tensor([[8.0, 9.0, 10.5, 12.0], [8.5, 9.5, 11.0, 13.0]], dtype=torch.float64)
    opts = VarianceOptions(squared_reference_mean=True, count_all_views=True,
                           released_sampling=True) if released else None
    calls = []

    def backwards(fn, starts):
        calls.append(list(starts))
        for r0 in reversed(starts):
            fn(r0)

    def streamed():
        return (src_f[:, i] for i in range(src_f.shape[1]))

    ray_rows = []
    grid_rays = cv.grid_rays

    def spy_rays(A, u, v, to_grid=None):
        ray_rows.append(len(v))
        return grid_rays(A, u, v, to_grid)

    monkeypatch.setattr(cv, "grid_rays", spy_rays)
    with torch.no_grad():
        serial = variance_cost_volume(ref_f, src_f, ref, srcs, hyp, opts)
        assert ray_rows == [2] * 9  # each view's rays made per block, never the whole grid
        got = variance_cost_volume(ref_f, src_f, ref, srcs, hyp, opts, run_blocks=backwards)
        assert calls == [[0, 2, 4]]  # every view inside each block
        assert torch.equal(got, serial)
        calls.clear()
        as_list = variance_cost_volume(ref_f, list(src_f.unbind(1)), ref, srcs, hyp, opts,
                                       run_blocks=backwards)
        assert calls == [[0, 2, 4]]  # a sequence is in memory: the same order
        assert torch.equal(as_list, serial)
        calls.clear()
        by_view = variance_cost_volume(ref_f, streamed(), ref, srcs, hyp, opts)
        got = variance_cost_volume(ref_f, streamed(), ref, srcs, hyp, opts,
                                   run_blocks=backwards)
        assert calls == [[0, 2, 4]] * 3  # each of the 3 views, all its blocks
        # Every view inside each block: the regulariser's layout; streamed: contiguous.
        assert serial.is_contiguous(memory_format=torch.channels_last_3d)
        assert by_view.is_contiguous()
        assert torch.equal(by_view, serial)
        assert torch.equal(got, serial)
        if worker_support()[0]:
            with SingleThreadWorkers(2) as workers:
                for views in (src_f, streamed()):
                    on_workers = variance_cost_volume(ref_f, views, ref, srcs, hyp, opts,
                                                      run_blocks=workers.map)
                    assert torch.equal(on_workers, serial)
    if not released:
        torch.testing.assert_close(serial, _naive(cams, ref_f, src_f, hyp), rtol=0, atol=1e-6)
