"""CVPMVSNet: parameter count, view counts, batches, input checks, gradients, bf16, I/O."""

from __future__ import annotations

import warnings

import pytest
import torch
from cvp_scenes import calibrate, plane_sample

from cvptools.engine.workers import worker_support
from cvptools.losses import multilevel_depth_loss
from cvptools.models import CVPConfig, CVPMVSNet
from cvptools.models.config import BF16_FLOAT32_LEVELS

TINY = dict(levels=2, coarse_planes=8, feature_channels=(4, 4))


def _args(s):
    return [s[k] for k in ("images", "intrinsics", "extrinsics", "depth_min", "depth_max")]


def test_parameter_count():
    net = CVPMVSNet()
    assert sum(p.numel() for p in net.parameters()) == 551_585
    assert sum(p.numel() for p in net.regularizer.parameters()) == 429_713


@pytest.mark.parametrize("views", [2, 3, 5, 10])
def test_view_counts(views):
    torch.manual_seed(0)
    net = CVPMVSNet(CVPConfig(**TINY)).eval()
    s = plane_sample(views=views, height=16, width=20)
    with torch.no_grad():
        out = net(*_args(s))
    assert out.depth.shape == out.confidence.shape == (1, 16, 20)
    assert [tuple(d.shape) for d in out.depths] == [(1, 16, 20), (1, 8, 10)]
    assert out.hypotheses[0].shape == (1, 8, 16, 20) and out.hypotheses[1].shape == (1, 8)
    assert out.search_ranges[1] is None and out.upsampled[1] is None
    assert bool(torch.isfinite(out.depth).all())
    assert bool(((out.confidence >= 0) & (out.confidence <= 1 + 1e-6)).all())
    # The coarse estimate is a convex combination of the planes.
    planes = out.hypotheses[1]
    assert float(out.depths[1].min()) >= float(planes.min()) - 1e-4
    assert float(out.depths[1].max()) <= float(planes.max()) + 1e-4
    if views >= 3:
        # The variance is symmetric in the source views: their order must not matter.
        perm = [0, *range(views - 1, 0, -1)]
        s2 = {k: (v[:, perm] if k in ("images", "intrinsics", "extrinsics") else v)
              for k, v in s.items()}
        with torch.no_grad():
            out2 = net(*_args(s2))
        torch.testing.assert_close(out2.depth, out.depth, rtol=1e-5, atol=1e-4)


def test_batch_with_per_sample_depth_ranges():
    torch.manual_seed(0)
    net = CVPMVSNet(CVPConfig(**TINY)).eval()
    a = plane_sample(views=3, height=16, width=20)
    b = plane_sample(views=3, height=16, width=20, baseline=2.0, jitter=0.3, seed=4)
    b["depth_min"], b["depth_max"] = torch.tensor([5.0]), torch.tensor([21.0])
    batch = {k: torch.cat([a[k], b[k]]) for k in a}
    with torch.no_grad():
        out = net(*_args(batch))
        alone = [net(*_args(x)) for x in (a, b)]
    M = 8
    want = torch.tensor([[7.0 + m * 6.0 / M for m in range(M)],
                         [5.0 + m * 16.0 / M for m in range(M)]])
    torch.testing.assert_close(out.hypotheses[-1], want, rtol=0, atol=1e-5)
    for i in range(2):
        torch.testing.assert_close(out.depth[i], alone[i].depth[0], rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(out.confidence[i], alone[i].confidence[0], rtol=0, atol=1e-5)


def _bad(s, key, value):
    t = dict(s)
    t[key] = value
    return _args(t)


def test_bad_inputs_name_the_argument():
    net = CVPMVSNet(CVPConfig(**TINY)).eval()
    s = plane_sample(views=3, height=16, width=20)
    cases = [
        ("images", s["images"][:, :, :2], "images"),
        ("images", s["images"][:, :1], "reference"),
        ("images", s["images"][0], "images"),
        ("intrinsics", s["intrinsics"][:, :2], "intrinsics"),
        ("extrinsics", s["extrinsics"][..., :3, :], "extrinsics"),
        ("depth_min", torch.tensor([7.0, 7.0]), "depth_min"),
        ("depth_min", torch.tensor([-1.0]), "depth_min"),
        ("depth_min", torch.tensor([7]), "depth_min"),
        ("depth_max", torch.tensor([float("nan")]), "depth_max"),
        ("depth_max", torch.tensor([6.0]), "depth_max"),
        ("depth_max", torch.tensor(13.0), "depth_max"),
        ("images", s["images"][:0], r"B >= 1"),
        ("images", s["images"] * 255, r"images must be RGB in \[0, 1\].*divide by 255"),
        ("extrinsics", s["extrinsics"] * torch.tensor([0.0, 0, 0, 1])[:, None],
         r"extrinsics \(batch 0, view 0\): rotation block"),
        ("intrinsics", s["intrinsics"] * torch.tensor([-1.0, 1, 1])[:, None],
         r"intrinsics \(batch 0, view 0\): focal length fx"),
    ]
    for key, value, word in cases:
        with pytest.raises(ValueError, match=word):
            net(*_bad(s, key, value))


def test_non_divisible_size_names_the_crop():
    net = CVPMVSNet(CVPConfig(**TINY)).eval()
    s = plane_sample(views=3, height=30, width=42)
    with pytest.raises(ValueError, match="crop to 40x28"):
        net(*_args(s))
    assert CVPConfig().resolve_levels(480, 640) == 4
    assert CVPConfig().resolve_levels(1184, 1600) == 5


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=8))  # full-width layers
    s = plane_sample(views=3, height=16, width=20)
    out = net(*_args(s))
    multilevel_depth_loss(out.depths, s["depth"]).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        if name == "regularizer.prob0.bias":
            # Softmax over hypotheses is invariant to a constant logit shift: zero gradient.
            assert float(p.grad.abs().max()) < 1e-6
        else:
            assert float(p.grad.abs().max()) > 0, name


@pytest.mark.parametrize("levels", [2, 3])
def test_bf16_runs_and_stays_close_to_fp32(levels):
    cfg = dict(levels=levels, coarse_planes=16 if levels == 2 else 8)
    s = plane_sample(views=3, height=32, width=40)
    net = calibrate(CVPMVSNet(CVPConfig(**cfg)), _args(s))
    bf = CVPMVSNet(CVPConfig(**cfg, precision="bf16")).eval()
    bf.load_state_dict(net.state_dict())
    with torch.no_grad():
        a, b = net(*_args(s)), bf(*_args(s))
    assert b.depth.dtype == torch.float32
    # The coarsest BF16_FLOAT32_LEVELS levels (at most levels - 1) run in float32.
    n32 = min(BF16_FLOAT32_LEVELS, levels - 1)
    for level in range(levels - n32, levels):
        assert torch.equal(a.depths[level], b.depths[level])
    spacing = a.search_ranges[0].span / net.config.residual_hypotheses
    rel = ((b.depth - a.depth).abs() / spacing).flatten()
    # Measured (calibrated random weights): median 0.028 / 0.034, 90th percentile 0.08 / 0.11
    # of the finest hypothesis spacing for 2 / 3 levels; a median of 0 would mean no bf16.
    assert 1e-3 < float(rel.median()) < 0.1
    assert float(rel.quantile(0.9)) < 0.3


def test_emulated_bf16_warns_once_per_forward(monkeypatch):
    from cvptools.engine import precision as P

    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"avx2"}))  # no native bf16
    s = plane_sample(views=3, height=32, width=40)
    net = calibrate(CVPMVSNet(CVPConfig(levels=3, coarse_planes=8)), _args(s))
    bf = CVPMVSNet(CVPConfig(levels=3, coarse_planes=8, precision="bf16")).eval()
    bf.load_state_dict(net.state_dict())
    with warnings.catch_warnings(record=True) as caught, torch.no_grad():
        warnings.simplefilter("always")
        bf(*_args(s))
    slow = [w for w in caught if "emulated" in str(w.message)]
    # Two bf16 levels, each with features and a regulariser: still one warning.
    assert len(slow) == 1 and slow[0].category is RuntimeWarning
    assert slow[0].filename.endswith("cvp.py")


def test_config_round_trip_and_validation():
    cfg = CVPConfig(levels=3, coarse_planes=32, feature_channels=[8, 8], precision="bf16")
    d = cfg.to_dict()
    assert d["feature_channels"] == [8, 8]
    back = CVPConfig.from_dict(d)
    assert back == cfg and back.feature_channels == (8, 8)
    for bad in (dict(levels=0), dict(coarse_planes=7), dict(residual_hypotheses=0),
                dict(pixel_radius=0.0), dict(precision="fp16")):
        with pytest.raises(ValueError):
            CVPConfig(**bad)
    with pytest.raises(ValueError, match="unknown"):
        CVPConfig.from_dict({"nope": 1})


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    net = CVPMVSNet(CVPConfig(**TINY)).eval()
    path = tmp_path / "model.pt"
    net.save(path, epoch=3)
    back = CVPMVSNet.load(path).eval()
    assert back.config == net.config
    s = plane_sample(views=3, height=16, width=20)
    with torch.no_grad():
        torch.testing.assert_close(back(*_args(s)).depth, net(*_args(s)).depth, rtol=0, atol=0)
    with pytest.raises(FileNotFoundError):
        CVPMVSNet.load(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        CVPMVSNet.load(tmp_path / "junk.pt")


@pytest.mark.skipif(not worker_support()[0], reason=f"no workers: {worker_support()[1]}")
def test_a_forward_on_workers_equals_the_forward_without(monkeypatch):
    """Feature tiles, cost-volume rows, selection blocks and regulariser windows all on the
    single-threaded workers (the split forced at this small size): the same depth and
    confidence as with no workers."""
    import cvptools.engine.regularizer as reg
    import cvptools.models.cvp as cvp
    from cvptools.engine import FastEngine

    s = plane_sample(views=4, height=48, width=64)
    torch.manual_seed(0)
    net = CVPMVSNet(CVPConfig(levels=2, coarse_planes=8, upsampling="select")).eval()
    engine = {}
    monkeypatch.setattr(cvp, "resolve_engine", lambda name, device: engine["now"])
    splits = []
    inner = reg.split_windows

    def spy(*args):
        splits.append(inner(*args))
        return splits[-1]

    monkeypatch.setattr(reg, "split_windows", spy)
    with torch.no_grad():
        engine["now"] = FastEngine(workers=None, tile_pixels=600)
        want = net(*_args(s))
        assert splits and all(w is None for w in splits)
        engine["now"] = FastEngine(workers=2, tile_pixels=600, split_halo_share=10.0)
        got = net(*_args(s))
    assert len(splits[-1]) == 2  # the finest level's volume ran as two windows
    torch.testing.assert_close(got.depth, want.depth, rtol=0, atol=1e-4)
    torch.testing.assert_close(got.confidence, want.confidence, rtol=0, atol=1e-5)
