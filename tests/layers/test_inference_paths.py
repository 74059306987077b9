"""The layers' own inference paths (the blocked, lazily warped cost volume) compute what their
autograd paths compute; the regulariser's receptive field. The fast engine's paths are tested
in tests/engine."""

from __future__ import annotations

import pytest
import torch
from naive_reference import make_rig
from nets import randomise_batchnorm

import cvptools.layers.cost_volume as cost_volume_module
from cvptools.geometry.camera import Camera
from cvptools.geometry.warping import warp_to_reference
from cvptools.layers import CostRegularization3D, VarianceRows, variance_cost_volume
from cvptools.layers.cost_volume import VarianceOptions


def _regularizer(seed=0, dtype=torch.float32):
    torch.manual_seed(seed)
    return randomise_batchnorm(CostRegularization3D().to(dtype).eval(), seed)


@pytest.mark.parametrize("pos", [(24, 24), (25, 23)])
def test_receptive_field_radius_is_tight(pos):
    """Input pixels that influence one output pixel lie within RECEPTIVE_RADIUS of it."""
    net = _regularizer(2, torch.float64)
    x = torch.randn(1, 16, 4, 50, 50, dtype=torch.float64, requires_grad=True)
    net(x)[0, :, pos[0], pos[1]].sum().backward()
    hit = x.grad.abs().sum((0, 1, 2)) > 0
    ys, xs = torch.nonzero(hit, as_tuple=True)
    radius = int(max((ys - pos[0]).abs().max(), (xs - pos[1]).abs().max()))
    assert radius <= CostRegularization3D.RECEPTIVE_RADIUS
    assert radius >= CostRegularization3D.RECEPTIVE_RADIUS - 1  # the bound is tight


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


def _rows_setup(dtype=torch.float32):
    cams = make_rig(8, 4, [(10, 12)] + [(9, 11)] * 3, batch=2)
    ref, srcs = cams[0].to(dtype), Camera.stack(cams[1:], dim=1).to(dtype)
    g = torch.Generator().manual_seed(3)
    ref_f = torch.rand(2, 3, 10, 12, generator=g, dtype=dtype)
    src_f = torch.rand(2, 3, 3, 9, 11, generator=g, dtype=dtype)
    hyp = 8 + 4 * torch.rand(2, 4, 10, 12, generator=g, dtype=dtype)
    return ref, srcs, ref_f, src_f, hyp


@pytest.mark.parametrize("options", [
    VarianceOptions(),
    VarianceOptions(squared_reference_mean=True, count_all_views=True, released_sampling=True),
])
def test_variance_rows_windows_are_the_volume_bit_for_bit(monkeypatch, options):
    """Any window of a :class:`VarianceRows`, filled a few rows at a time, in blocks of 2
    rows, into float32 or bfloat16, holds exactly the whole volume's values there (float32,
    the network's dtype: the same operations per element, whatever the block)."""
    ref, srcs, ref_f, src_f, hyp = _rows_setup()
    with torch.no_grad():
        want = variance_cost_volume(ref_f, src_f, ref, srcs, hyp, options)
        _, valid = warp_to_reference(src_f[:, 0], ref, srcs.view(0), hyp)
        assert 0.2 < float(valid.float().mean()) < 0.95  # masking matters
        monkeypatch.setattr(cost_volume_module, "WARP_CHUNK_SAMPLES", 2 * 4 * 12 * 2)
        rows = VarianceRows(ref_f, list(src_f.unbind(1)), ref, srcs, hyp, options)
        assert rows.shape == tuple(want.shape) and rows.dtype == want.dtype
        assert torch.equal(rows.volume(), want)
        assert torch.equal(VarianceRows(ref_f, src_f, ref, srcs, hyp, options).volume(), want)
        for (r0, r1), (c0, c1) in [((0, 10), (0, 12)), ((3, 10), (5, 11)), ((1, 2), (0, 1))]:
            w = rows.window((r0, r1), (c0, c1))
            assert w.shape == (2, 3, 4, r1 - r0, c1 - c0)
            h = r1 - r0
            for dtype in (torch.float32, torch.bfloat16):
                out = torch.full(w.shape, float("nan"), dtype=dtype)
                for a in range(0, h, 3):  # 3 rows a call: blocks of 2 and 1
                    w.fill(out[:, :, :, a:min(h, a + 3)], a, min(h, a + 3))
                assert torch.equal(out, want[..., r0:r1, c0:c1].to(dtype))
            assert torch.equal(w.volume(), want[..., r0:r1, c0:c1])
            inner = w.window((0, h), (0, c1 - c0))  # a window of a window
            assert torch.equal(inner.volume(), want[..., r0:r1, c0:c1])


def test_variance_rows_blocks_run_on_the_runner(monkeypatch):
    ref, srcs, ref_f, src_f, hyp = _rows_setup()
    monkeypatch.setattr(cost_volume_module, "WARP_CHUNK_SAMPLES", 2 * 4 * 12 * 2)
    starts = []

    def runner(fn, blocks):
        starts.extend(blocks)
        for b in blocks:
            fn(b)

    with torch.no_grad():
        want = variance_cost_volume(ref_f, src_f, ref, srcs, hyp)
        got = VarianceRows(ref_f, src_f, ref, srcs, hyp, run_blocks=runner).volume()
    assert torch.equal(got, want) and starts == [0, 2, 4, 6, 8]  # blocks of 2 rows


def test_variance_rows_refuse_what_they_cannot_compute():
    ref, srcs, ref_f, src_f, hyp = _rows_setup()
    with pytest.raises(RuntimeError, match="without autograd"):
        VarianceRows(ref_f, src_f, ref, srcs, hyp)
    with torch.no_grad():
        with pytest.raises(ValueError, match="sequence"):
            VarianceRows(ref_f, (f for f in src_f.unbind(1)), ref, srcs, hyp)
        with pytest.raises(ValueError, match="ref_features"):
            VarianceRows(ref_f[:, :, 1:], src_f, ref, srcs, hyp)
        with pytest.raises(ValueError, match="at least one source"):
            VarianceRows(ref_f, src_f[:, :0], ref, srcs[:, :0], hyp)
        rows = VarianceRows(ref_f, src_f, ref, srcs, hyp)
        for bad in (((0, 11), (0, 12)), ((4, 4), (0, 12)), ((0, 10), (-1, 12))):
            with pytest.raises(ValueError, match="window"):
                rows.window(*bad)
        with pytest.raises(ValueError, match="rows"):
            rows.fill(torch.empty(2, 3, 4, 1, 12), 10, 11)
        with pytest.raises(ValueError, match="out"):
            rows.fill(torch.empty(2, 3, 4, 2, 11), 0, 2)
