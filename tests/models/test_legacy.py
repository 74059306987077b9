"""Legacy (released-implementation) numerics: fixture reproduction and every switch on its own.

Truths: the released implementation's own outputs (``shared/fixtures/official_cvp``), closed
forms (rectified stereo disparities, the squared-reference variance written out by hand) and
brute-force loops.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cvptools.geometry.camera import Camera, scale_intrinsics
from cvptools.geometry.warping import warp_to_reference
from cvptools.layers.cost_volume import variance_cost_volume
from cvptools.layers.pyramid import image_pyramid
from cvptools.layers.regression import window_confidence
from cvptools.models import CVPConfig, CVPMVSNet, legacy_config
from cvptools.models.legacy import (
    TRAINING_INTERVAL,
    LegacyOptions,
    coarse_planes,
    level_cameras,
    scalar_depth_interval,
    scalar_residual_hypotheses,
    truncated_window_confidence,
)

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "official_cvp"
CKPT = FIXTURES / "checkpoint_random_seed0.ckpt"
FILES = {
    "160x128": ("outputs_160x128_3views_2levels.npz", 2),
    "320x256": ("outputs_320x256_5views_3levels.npz", 3),
}
needs_fixtures = pytest.mark.skipif(
    not CKPT.is_file(), reason=f"released-implementation fixtures not found at {FIXTURES}"
)


# ------------------------------------------------------------------------------ fixtures
def _inputs(z) -> dict[str, torch.Tensor]:
    def t(k):
        return torch.from_numpy(np.asarray(z[k]))

    return {
        "images": torch.cat([t("in/ref_img")[:, None], t("in/src_imgs")], 1),
        "intrinsics": torch.cat([t("in/ref_in")[:, None], t("in/src_in")], 1),
        "extrinsics": torch.cat([t("in/ref_ex")[:, None], t("in/src_ex")], 1),
        "depth_min": t("in/depth_min").float(),
        "depth_max": t("in/depth_max").float(),
    }


def _arr(z, key) -> torch.Tensor:
    return torch.from_numpy(np.asarray(z[key]))


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max() / b.double().abs().max())


_RUNS: dict[str, tuple] = {}


def _fixture_run(name: str):
    """(npz, inputs, net, output) of the legacy network on a fixture file, cached."""
    if name not in _RUNS:
        fname, levels = FILES[name]
        z = np.load(FIXTURES / fname)
        net = CVPMVSNet.from_released_checkpoint(CKPT, levels=levels)
        inp = _inputs(z)
        with torch.no_grad():
            out = net(**inp)
        _RUNS[name] = (z, inp, net, out)
    return _RUNS[name]


@needs_fixtures
@pytest.mark.parametrize("name", list(FILES))
def test_released_outputs_reproduced_per_level(name):
    z, _, net, out = _fixture_run(name)
    levels = FILES[name][1]
    assert not net.training and net.config.legacy == LegacyOptions.all()
    for lvl in range(levels):
        ref_hyp = _arr(z, f"int/hypos_L{lvl}")
        assert out.hypotheses[lvl].shape == ref_hyp.shape
        assert (out.hypotheses[lvl] - ref_hyp).abs().max() < 1e-3, lvl
        assert (out.depths[lvl] - _arr(z, f"out/depth_L{lvl}")).abs().max() < 1e-3, lvl
        assert _rel(out.logits[lvl], _arr(z, f"int/cost_reg_L{lvl}")) < 1e-4, lvl
        interval = float(z[f"int/interval_L{lvl}"])
        if lvl == levels - 1:  # coarse planes: (d_max - d_min) / 47, both ends included
            assert out.hypotheses[lvl][0, 0] == 425.0 and out.hypotheses[lvl][0, -1] == 1065.0
            spacing = float(out.hypotheses[lvl][0, 1] - out.hypotheses[lvl][0, 0])
        else:
            up = _arr(z, f"int/depth_up_L{lvl}")
            assert (out.upsampled[lvl] - up).abs().max() < 1e-3, lvl
            spacing = float(out.search_ranges[lvl].span.double().mean()) / 8
        # The fixture's spacing is hypos[1] - hypos[0] in float32 (2^-14 resolution here).
        assert abs(spacing - interval) < 2e-4, (lvl, spacing, interval)
    conf = out.confidence
    assert _rel(conf, _arr(z, "out/prob_confidence")) < 1e-4


@needs_fixtures
@pytest.mark.parametrize("name", list(FILES))
def test_released_intrinsics_and_exact_residual_hypotheses(name):
    """Per-level intrinsics K[:2] / 2^l, and D_up + k Δ bit-exact from the fixture's D_up."""
    z, inp, _, _ = _fixture_run(name)
    levels = FILES[name][1]
    H, W = inp["images"].shape[-2:]
    cams = Camera(inp["intrinsics"], inp["extrinsics"], H, W)
    ref_ms, src_ms = _arr(z, "int/ref_in_multiscales"), _arr(z, "int/src_in_multiscales")
    for lvl in range(levels):
        c = level_cameras(cams, lvl, legacy_scaling=True)
        assert torch.equal(c.intrinsics[:, 0], ref_ms[:, lvl])
        assert torch.equal(c.intrinsics[:, 1:], src_ms[:, :, lvl])
        if lvl:  # the package rule differs by the half-pixel term (s - 1) / 2
            ours = level_cameras(cams, lvl, legacy_scaling=False).intrinsics[0, 0]
            s = 0.5**lvl
            assert torch.allclose(ours[0, 2] - ref_ms[0, lvl, 0, 2], torch.tensor(0.5 * (s - 1)))
    for lvl in range(levels - 1):
        c = level_cameras(cams, lvl, legacy_scaling=True)
        up = _arr(z, f"int/depth_up_L{lvl}")
        delta = scalar_depth_interval(up, c.view(0), c.view(1), pixel_step=1.0)
        assert delta.dtype == torch.float64
        # Reported spacing = float32 difference of two hypotheses: within one ulp (2^-14).
        assert abs(float(delta) - float(z[f"int/interval_L{lvl}"])) <= 2.0**-14 * 1.01
        hyp, _ = scalar_residual_hypotheses(up, delta, 8)
        assert torch.equal(hyp, _arr(z, f"int/hypos_L{lvl}")), lvl


@needs_fixtures
def test_released_features_and_isolated_levels():
    """Reference features per level, and each level's logits from the fixture's hypotheses."""
    z, inp, net, _ = _fixture_run("160x128")
    pyr = image_pyramid(inp["images"], 2)
    H, W = inp["images"].shape[-2:]
    cams = Camera(inp["intrinsics"], inp["extrinsics"], H, W)
    opts = net.config.legacy
    with torch.no_grad():
        for lvl in range(2):
            f = net.feature_net(pyr[lvl][0])
            assert (f[:1] - _arr(z, f"int/ref_features_L{lvl}")).abs().max() < 1e-6
            c = level_cameras(cams, lvl, True)
            cost = variance_cost_volume(
                f[None, 0], f[None, 1:], c.view(0), c[:, 1:], _arr(z, f"int/hypos_L{lvl}"),
                opts.variance_options(),
            )
            logits = net.regularizer(cost)
            assert _rel(logits, _arr(z, f"int/cost_reg_L{lvl}")) < 1e-5, lvl


@needs_fixtures
def test_paper_mode_differs_from_the_release_on_the_fixture():
    z, inp, net, out = _fixture_run("160x128")
    paper = CVPMVSNet(dataclasses.replace(net.config, legacy=None)).eval()
    paper.load_state_dict(net.state_dict())
    with torch.no_grad():
        ours = paper(**inp)
    # Planes exclude d_max: 425 + k 640 / 48.
    assert torch.allclose(ours.hypotheses[1][0], 425 + torch.arange(48) * (640 / 48))
    assert (ours.depth - _arr(z, "out/depth_L0")).abs().max() > 1.0


# ---------------------------------------------------------------------------- small scenes
def _rig(views: int, height: int, width: int, seed: int = 0):
    """Ring rig around the reference (float32), all looking at a point 10 units ahead."""
    g = torch.Generator().manual_seed(seed)
    Ks, Es = [], []
    for i in range(views):
        ang = 2 * math.pi * i / max(views - 1, 1) + 0.4
        r = 0.0 if i == 0 else 2.0 + 0.5 * float(torch.rand(1, generator=g))
        c = torch.tensor([r * math.cos(ang), r * math.sin(ang), -10.0], dtype=torch.float64)
        z = -c / c.norm()
        x = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), z)
        x = x / x.norm()
        y = torch.linalg.cross(z, x)
        E = torch.eye(4, dtype=torch.float64)
        E[:3, :3] = torch.stack([x, y, z])
        E[:3, 3] = -E[:3, :3] @ c
        f = float(width)
        Ks.append(torch.tensor([[f, 0, width / 2 - 0.3], [0, f, height / 2 + 0.2], [0, 0, 1]]))
        Es.append(E.float())
    return torch.stack(Ks), torch.stack(Es)


def _scene(views=3, height=32, width=40, batch=1, seed=0):
    K, E = _rig(views, height, width, seed)
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(batch * views, 3, height // 4, width // 4, generator=g)
    imgs = F.interpolate(noise, size=(height, width), mode="bilinear", align_corners=False)
    return {
        "images": imgs.view(batch, views, 3, height, width),
        "intrinsics": K.expand(batch, -1, -1, -1).clone(),
        "extrinsics": E.expand(batch, -1, -1, -1).clone(),
        "depth_min": torch.full((batch,), 7.0),
        "depth_max": torch.full((batch,), 14.0),
    }


class _Peaked(nn.Module):
    """Regulariser stand-in: logits -m (probability falling off from hypothesis 0)."""

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        M = cost.shape[2]
        ramp = -torch.arange(M, dtype=cost.dtype, device=cost.device)[None, :, None, None]
        return ramp + 1e-3 * cost.mean(1)


class _Matching(nn.Module):
    """Regulariser stand-in: low mean cost = high logit (winner-take-most matching), so the
    depth responds to every change of the cost volume (random 3D CNNs hardly do)."""

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        c = cost.mean(1)
        return -8.0 * c / c.mean().clamp_min(1e-12)


def _net(legacy, regularizer=None, **cfg) -> CVPMVSNet:
    torch.manual_seed(0)
    base = {"levels": 2, "coarse_planes": 8, "residual_hypotheses": 8}
    base.update(cfg)
    net = CVPMVSNet(CVPConfig(legacy=legacy, **base), regularizer=regularizer)
    with torch.no_grad():  # random BN statistics so the regulariser is not near-constant
        for m in net.modules():
            if isinstance(m, nn.BatchNorm3d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return net.eval()


def _run(net, inp):
    with torch.no_grad():
        return net(**inp)


def test_all_switches_off_is_the_default_network():
    inp = _scene()
    default = _run(_net(None), inp)
    off = _run(_net(LegacyOptions()), inp)
    for a, b in zip(default.depths + default.confidences, off.depths + off.confidences):
        assert torch.allclose(a, b, rtol=0, atol=1e-5)
    for a, b in zip(default.logits, off.logits):
        assert torch.allclose(a, b, rtol=0, atol=1e-6)


SWITCH_CASES = [(s, {s: True}) for s in LegacyOptions.switches()] + [
    ("fixed_interval", {"fixed_interval": TRAINING_INTERVAL / 20})
]


@pytest.mark.parametrize("name,kw", SWITCH_CASES, ids=[c[0] for c in SWITCH_CASES])
def test_each_switch_alone_changes_the_output(name, kw):
    inp = _scene()
    reg = _Peaked() if name == "confidence_window" else _Matching()
    base = _run(_net(LegacyOptions(), reg), inp)
    alone = _run(_net(LegacyOptions(**kw), reg), inp)
    if name == "confidence_window":  # depth is untouched, only the window at the ends
        assert torch.equal(alone.depth, base.depth)
        assert (alone.confidence - base.confidence).abs().max() > 1e-2
    else:
        assert (alone.depth - base.depth).abs().max() > 1e-2, name


def test_all_switches_match_legacy_true_and_config_round_trip():
    cfg = CVPConfig(levels=2, coarse_planes=8, legacy=True)
    assert cfg.legacy == LegacyOptions.all()
    assert CVPConfig(legacy=False).legacy is None
    d = json.loads(json.dumps(cfg.to_dict()))
    assert CVPConfig.from_dict(d) == cfg
    assert legacy_config(levels=3).legacy == LegacyOptions.all()
    assert legacy_config(levels=3).coarse_planes == 48
    fixed = LegacyOptions.all(fixed_interval=TRAINING_INTERVAL)
    assert CVPConfig.from_dict(CVPConfig(legacy=fixed).to_dict()).legacy == fixed
    with pytest.raises(ValueError, match="bogus"):
        CVPConfig(legacy={"bogus": True})
    with pytest.raises(ValueError, match="fixed_interval"):
        LegacyOptions(fixed_interval=-1.0)
    with pytest.raises(ValueError, match="variance"):
        LegacyOptions(variance="yes")


# ------------------------------------------------------------- each difference, by itself
def _same_camera_pair(height=6, width=8, B=1):
    K = torch.tensor([[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]]).expand(B, 2, 3, 3)
    E = torch.eye(4).expand(B, 2, 4, 4)
    cams = Camera(K.clone(), E.clone(), height, width)
    return cams.view(0), cams[:, 1:]


def test_variance_squares_the_reference_in_the_mean_term():
    ref, srcs = _same_camera_pair()
    g = torch.Generator().manual_seed(1)
    r = torch.rand(1, 4, 6, 8, generator=g)
    s = torch.rand(1, 2, 4, 6, 8, generator=g)
    srcs2 = Camera.stack([srcs.view(0), srcs.view(0)], 1)
    planes = torch.tensor([[3.0, 5.0]])
    # Identical cameras: every view samples pixel p at p, so warped = source features.
    legacy = variance_cost_volume(
        r, s, ref, srcs2, planes, LegacyOptions(variance=True).variance_options()
    )
    paper = variance_cost_volume(r, s, ref, srcs2, planes, LegacyOptions().variance_options())
    V = 3
    s1 = r**2 + s.sum(1)
    s2 = r**2 + (s**2).sum(1)
    want_legacy = s2 / V - (s1 / V) ** 2
    mean = (r + s.sum(1)) / V
    want_paper = (r**2 + (s**2).sum(1)) / V - mean**2
    for m in range(2):
        assert torch.allclose(legacy[:, :, m], want_legacy, atol=1e-6)
        assert torch.allclose(paper[:, :, m], want_paper, atol=1e-6)
    assert (legacy - paper).abs().max() > 1e-2


def test_count_all_views_counts_samples_outside_the_source_image():
    ref, srcs = _same_camera_pair()
    K = srcs.intrinsics.clone()
    K[..., 0, 2] += 100.0  # the source sees every reference pixel 100 px to the right
    far = Camera(K, srcs.extrinsics, 6, 8)
    r = torch.full((1, 1, 6, 8), 0.3)
    s = torch.ones(1, 1, 1, 6, 8)
    planes = torch.tensor([[4.0, 6.0]])
    paper = variance_cost_volume(r, s, ref, far, planes, LegacyOptions().variance_options())
    counted = variance_cost_volume(
        r, s, ref, far, planes, LegacyOptions(count_all_views=True).variance_options()
    )
    assert torch.allclose(paper, torch.zeros_like(paper))  # only the reference: variance 0
    # Both views counted, the outside sample reads 0: (0.09 + 0) / 2 - (0.3 / 2)^2.
    assert torch.allclose(counted, torch.full_like(counted, 0.09 / 2 - 0.15**2))


def test_sampling_reads_pixel_x_at_x_w_over_w_minus_1_minus_half():
    H, W = 6, 8
    ref, srcs = _same_camera_pair(H, W)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32),
                          torch.arange(W, dtype=torch.float32), indexing="ij")
    feat = torch.stack([u, v])[None]  # features = their own coordinates
    planes = torch.tensor([[5.0]])
    paper, _ = warp_to_reference(feat, ref, srcs.view(0), planes, align_corners=True)
    legacy, valid = warp_to_reference(feat, ref, srcs.view(0), planes, align_corners=False)
    assert torch.allclose(paper[0, :, 0], feat[0], atol=1e-5)
    xu, yv = u * W / (W - 1) - 0.5, v * H / (H - 1) - 0.5
    inside = (xu >= 0) & (xu <= W - 1) & (yv >= 0) & (yv <= H - 1)
    assert torch.equal(valid[0, 0], inside)
    assert torch.allclose(legacy[0, 0, 0][inside], xu[inside], atol=1e-5)
    assert torch.allclose(legacy[0, 1, 0][inside], yv[inside], atol=1e-5)
    assert inside.sum() < inside.numel()  # the outermost column/row reads past the image


def test_intrinsics_scaling_drops_the_half_pixel_term():
    K = torch.tensor([[[100.0, 0, 79.5], [0, 90.0, 63.5], [0, 0, 1]]])
    cams = Camera(K, torch.eye(4)[None], 128, 160)
    for lvl in (1, 2, 3):
        legacy = level_cameras(cams, lvl, True)
        paper = level_cameras(cams, lvl, False)
        s = 0.5**lvl
        assert legacy.image_size == paper.image_size == (128 >> lvl, 160 >> lvl)
        assert torch.allclose(legacy.intrinsics[0, :2], K[0, :2] * s)
        assert torch.allclose(paper.intrinsics, scale_intrinsics(K, s))
        assert torch.allclose(paper.intrinsics[0, 0, 2], torch.tensor(s * (79.5 + 0.5) - 0.5))


def test_plane_set_includes_both_ends_and_uses_batch_element_0():
    lo = torch.tensor([2.0, 10.0])
    hi = torch.tensor([6.0, 30.0])
    legacy = coarse_planes(lo, hi, 5, legacy=True)
    paper = coarse_planes(lo, hi, 5, legacy=False)
    assert torch.allclose(legacy, torch.tensor([[2.0, 3, 4, 5, 6], [2, 3, 4, 5, 6]]))
    assert torch.allclose(paper, torch.tensor([[2.0, 2.8, 3.6, 4.4, 5.2], [10, 14, 18, 22, 26]]))


def _rectified(f=50.0, baselines=(0.5, 1.5), H=8, W=12):
    """Reference at the origin, sources translated along +x (world-to-camera t = -b x)."""
    K = torch.tensor([[f, 0, 5.5], [0, f, 3.5], [0, 0, 1]], dtype=torch.float64)
    Es = [torch.eye(4, dtype=torch.float64)]
    for b in baselines:
        E = torch.eye(4, dtype=torch.float64)
        E[0, 3] = -b
        Es.append(E)
    V = len(Es)
    cams = Camera(K.expand(1, V, 3, 3).clone(), torch.stack(Es)[None], H, W)
    return cams.view(0), cams[:, 1:]


def test_scalar_interval_is_the_mean_one_pixel_step_in_source_view_1():
    f, b = 50.0, 0.5
    ref, srcs = _rectified(f, (b, 1.5))
    depth = torch.linspace(4.0, 9.0, 8 * 12, dtype=torch.float64).view(1, 8, 12)
    fb = f * b
    # Towards larger depth the disparity fb / d drops by one pixel.
    want = (fb / (fb / depth - 1) - depth).mean()
    got = scalar_depth_interval(depth, ref, srcs.view(0), pixel_step=1.0)
    assert torch.allclose(got, want[None], rtol=1e-10)
    half = scalar_depth_interval(depth, ref, srcs.view(0), pixel_step=0.5)
    assert torch.allclose(half, (fb / (fb / depth - 0.5) - depth).mean()[None], rtol=1e-10)
    # One scalar for all pixels: D_up + k Δ, k = -4 .. 3.
    hyp, rng = scalar_residual_hypotheses(depth.float(), got, 8)
    k = torch.arange(-4, 4, dtype=torch.float64)[None, :, None, None]
    assert torch.allclose(hyp.double(), depth[:, None] + k * got.item(), atol=1e-5)
    assert torch.allclose(rng.span.double() / 8, got.expand(1, 8, 12), atol=1e-5)


def test_scalar_interval_in_the_network_uses_source_view_1_only():
    inp = _scene(views=3)
    out = _run(_net(LegacyOptions(scalar_interval=True)), inp)
    span = out.search_ranges[0].span.double()
    assert torch.allclose(span, span.mean().expand_as(span), rtol=1e-5)  # one value
    cams = Camera(inp["intrinsics"], inp["extrinsics"], 32, 40)
    up = out.upsampled[0]
    # Step 2 r / M = 0.5 px with unit_pixel_step off.
    view1 = scalar_depth_interval(up, cams.view(0), cams.view(1), pixel_step=0.5)
    view2 = scalar_depth_interval(up, cams.view(0), cams.view(2), pixel_step=0.5)
    assert torch.allclose(span.mean() / 8, view1, rtol=1e-5)
    assert not torch.allclose(span.mean() / 8, view2, rtol=1e-2)


def test_unit_pixel_step_doubles_the_per_pixel_spacing():
    """Per-pixel hypotheses 1 px apart (radius M/2 = 4 px) instead of 0.5 px (radius 2)."""
    from cvptools.layers.hypotheses import ResidualHypotheses

    f, b, d = 200.0, 0.5, 4.0  # disparity 25 px
    ref, srcs = _rectified(f, (b,))
    depth = torch.full((1, 8, 12), d, dtype=torch.float64)
    fb = f * b
    for radius in (2.0, 4.0):
        hyp, _ = ResidualHypotheses(8, radius)(depth, ref, srcs)
        span = fb / (fb / d - radius) - fb / (fb / d + radius)
        k = torch.arange(-4, 4, dtype=torch.float64)
        assert torch.allclose(hyp[0, :, 0, 0], d + k * span / 8, rtol=1e-9)
    inp = _scene()
    unit = _run(_net(LegacyOptions(unit_pixel_step=True)), inp).search_ranges[0].span
    half = _run(_net(LegacyOptions()), inp).search_ranges[0].span
    ratio = (unit / half).median()
    assert 1.9 < float(ratio) < 3.0  # 2 (d^2 - 4) / (d^2 - 16) for disparity d


def test_unclamped_upsampling_keeps_the_bicubic_overshoot():
    inp = _scene()
    depth_coarse = torch.ones(1, 8, 10) * 9.0
    depth_coarse[:, :, 5:] = 11.0  # a step edge: bicubic overshoots on both sides
    from cvptools.layers.hypotheses import upsample_depth

    raw = F.interpolate(depth_coarse[:, None], scale_factor=2, mode="bicubic",
                        align_corners=False)[:, 0]
    assert raw.max() > 11.0 and raw.min() < 9.0
    clamped = upsample_depth(depth_coarse)
    assert clamped.max() <= 11.0 and clamped.min() >= 9.0
    out = _run(_net(LegacyOptions(unclamped_upsampling=True)), inp)
    coarse = out.depths[1]
    up = F.interpolate(coarse[:, None], scale_factor=2, mode="bicubic", align_corners=False)[:, 0]
    assert torch.equal(out.upsampled[0], up)


def test_truncated_window_matches_a_brute_force_sum():
    g = torch.Generator().manual_seed(3)
    M = 8
    logits = torch.randn(2, M, 5, 6, generator=g) * 4
    logits[0, :, 0, 0] = -torch.arange(M) * 3.0  # mass at index 0
    logits[0, :, 0, 1] = torch.arange(M) * 3.0  # mass at index M-1
    prob = torch.softmax(logits, 1)
    got = truncated_window_confidence(prob, 4)
    k = (prob * torch.arange(M)[None, :, None, None]).sum(1)
    want = torch.zeros_like(k)
    for bi in range(2):
        for y in range(5):
            for x in range(6):
                f0 = math.floor(float(k[bi, y, x]))
                want[bi, y, x] = sum(
                    float(prob[bi, j, y, x]) for j in range(f0 - 1, f0 + 3) if 0 <= j < M
                )
    assert torch.allclose(got, want, atol=1e-6)
    shifted = window_confidence(prob, 4)
    inner = (k >= 1) & (k < M - 3)
    assert torch.allclose(got[inner], shifted[inner], atol=1e-6)
    assert (got[0, 0, :2] - shifted[0, 0, :2]).abs().min() > 1e-6


def test_non_positive_hypotheses_do_not_stop_legacy_inference():
    """A spacing too wide for the depth pushes D_up - 4 Δ below 0; the release carries on."""
    inp = _scene()
    out = _run(_net(LegacyOptions.all(fixed_interval=5.0), _Matching()), inp)
    assert float(out.hypotheses[0].min()) <= 0
    assert all(bool(torch.isfinite(t).all()) for t in out.depths + out.confidences)
