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
from cvptools.layers import CostRegularization3D, variance_cost_volume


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
