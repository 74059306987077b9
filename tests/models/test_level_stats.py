"""``norm_stats="level"``: per-level BatchNorm statistics, their calibration and storage."""

from __future__ import annotations

import pytest
import torch

from cvptools.engine import FastEngine, PlainEngine
from cvptools.layers import CostRegularization3D, LevelNormStats
from cvptools.models import CVPConfig, CVPMVSNet, calibrate_level_stats
from cvptools.models.calibration import pool_statistics
from tests.models.cvp_scenes import calibrate, plane_sample

CFG = dict(levels=2, coarse_planes=8, residual_hypotheses=4, feature_channels=(8, 8, 16))


def _args(s):
    return [s["images"], s["intrinsics"], s["extrinsics"], s["depth_min"], s["depth_max"]]


@pytest.fixture(scope="module")
def scene():
    return plane_sample(views=3, height=32, width=40)


@pytest.fixture()
def net(scene):
    n = CVPMVSNet(CVPConfig(**CFG))
    return calibrate(n, _args(scene))


def test_pool_statistics_equals_the_statistics_of_the_union():
    g = torch.Generator().manual_seed(0)
    parts = [torch.randn(n, 3, generator=g, dtype=torch.float64) * s + o
             for n, s, o in ((50, 1.0, 0.0), (20, 3.0, 2.0), (7, 0.5, -1.0))]
    records = [(p.mean(0), p.var(0, unbiased=False), p.shape[0]) for p in parts]
    mean, var = pool_statistics(records)
    union = torch.cat(parts)
    torch.testing.assert_close(mean, union.mean(0))
    torch.testing.assert_close(var, union.var(0, unbiased=False))
    with pytest.raises(ValueError, match="empty"):
        pool_statistics([])


@pytest.mark.parametrize("engine", ["plain", "fast"])
def test_calibrated_on_one_scene_equals_volume_stats_on_it(net, scene, engine):
    """Statistics calibrated on a single scene are that scene's own per-volume statistics,
    so norm_stats="level" reproduces norm_stats="volume" on it, level by level."""
    stats = calibrate_level_stats(net, [_args(scene)])
    assert len(stats) == 2 and net.level_stats.levels == 2
    volume = net.with_config(norm_stats="volume", engine=engine).eval()
    level = net.with_config(norm_stats="level", engine=engine).eval()
    with torch.no_grad():
        a, b = volume(*_args(scene)), level(*_args(scene))
    for la, lb in zip(a.logits, b.logits):
        torch.testing.assert_close(la, lb, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(a.depth, b.depth, rtol=1e-5, atol=1e-5)


def test_level_stats_differ_per_level_and_from_running(net, scene):
    stats = calibrate_level_stats(net, [_args(scene)])
    coarse, fine = stats
    assert not torch.allclose(coarse["conv0"][0], fine["conv0"][0])
    running = net.with_config(norm_stats="running").eval()
    level = net.with_config(norm_stats="level").eval()
    with torch.no_grad():
        d_run, d_lvl = running(*_args(scene)).logits[0], level(*_args(scene)).logits[0]
    assert (d_run - d_lvl).abs().max() > 1e-3


def test_fast_engine_folds_level_stats_like_the_plain_module(net):
    reg = net.regularizer
    g = torch.Generator().manual_seed(3)
    stats = {name: (torch.randn(getattr(reg, name)[1].num_features, generator=g),
                    torch.rand(getattr(reg, name)[1].num_features, generator=g) + 0.5)
             for name in reg.BLOCK_NAMES}
    cost = torch.rand(1, 16, 8, 8, 10, generator=g)
    with torch.no_grad():
        want = PlainEngine().regularize(reg, cost, stats=stats)
        whole = FastEngine(chunk_bytes=None).regularize(reg, cost, stats=stats)
        streamed = FastEngine(chunk_bytes=1, chunk_min_rows=2).regularize(reg, cost, stats=stats)
        own = reg(cost)
    torch.testing.assert_close(whole, want, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(streamed, want, rtol=1e-4, atol=1e-4)
    assert (own - want).abs().max() > 1e-3  # the given statistics were used
    with pytest.raises(ValueError, match="exclude"):
        PlainEngine().regularize(reg, cost, volume_stats=True, stats=stats)


def test_plain_module_with_stats_is_batchnorm_with_those_statistics(net):
    """The definition: each block's BatchNorm computes (x - mean) / sqrt(var + eps)."""
    reg = net.regularizer
    g = torch.Generator().manual_seed(4)
    stats = {}
    for name in reg.BLOCK_NAMES:
        bn = getattr(reg, name)[1]
        stats[name] = (torch.randn(bn.num_features, generator=g),
                       torch.rand(bn.num_features, generator=g) + 0.5)
    copy = CostRegularization3D(16).eval()
    copy.load_state_dict(reg.state_dict())
    for name, (m, v) in stats.items():  # the same statistics as running ones
        getattr(copy, name)[1].running_mean.copy_(m)
        getattr(copy, name)[1].running_var.copy_(v)
    cost = torch.rand(1, 16, 4, 8, 10, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(reg(cost, stats), copy(cost), rtol=1e-5, atol=1e-5)
    bad = dict(stats)
    bad["conv0"] = (stats["conv0"][0][:3], stats["conv0"][1])
    with pytest.raises(ValueError, match="conv0"):
        reg(cost, bad)
    with pytest.raises(ValueError, match="conv6"):
        reg(cost, {k: v for k, v in stats.items() if k != "conv6"})


def test_level_stats_travel_with_save_load_and_state_dict(net, scene, tmp_path):
    calibrate_level_stats(net, [_args(scene)])
    path = tmp_path / "w.pt"
    net.with_config(norm_stats="level").save(path)
    back = CVPMVSNet.load(path)
    assert back.config.norm_stats == "level" and back.level_stats.levels == 2
    torch.testing.assert_close(back.level_stats.mean, net.level_stats.mean)
    copy = CVPMVSNet(CVPConfig(**CFG, norm_stats="level"))
    copy.load_state_dict(net.state_dict())
    torch.testing.assert_close(copy.level_stats.var, net.level_stats.var)
    with torch.no_grad():
        torch.testing.assert_close(back.eval()(*_args(scene)).depth,
                                   copy.eval()(*_args(scene)).depth)


def test_weights_without_level_stats_still_load(net):
    state = {k: v for k, v in net.state_dict().items() if not k.startswith("level_stats.")}
    fresh = CVPMVSNet(CVPConfig(**CFG))
    fresh.load_state_dict(state, strict=True)
    assert fresh.level_stats.levels == 0


def test_uncalibrated_level_mode_is_a_clear_error(net, scene):
    level = net.with_config(norm_stats="level").eval()
    with pytest.raises(ValueError, match="calibrate_level_stats"):
        with torch.no_grad():
            level(*_args(scene))
    level.train()  # training uses batch statistics: no calibration needed
    level(*_args(scene))


def test_train_level_stats_trains_with_the_fixed_statistics_inference_folds(net, scene):
    """With train_level_stats a training-mode forward normalises the regulariser with the
    calibrated per-level statistics: its logits equal those of inference with
    norm_stats="level" (the feature network has no BatchNorm), the running averages stay,
    and the loss reaches the regulariser's convolutions. Without it, training normalises
    with the batch's statistics, which differ."""
    # Statistics of this very scene would equal the batch's: shift them.
    stats = calibrate_level_stats(net, [_args(scene)])
    net.level_stats.set_levels([{n: (m - 0.2 * v.sqrt(), v * 2.0) for n, (m, v) in t.items()}
                                for t in stats])
    running = {k: v.clone() for k, v in net.regularizer.state_dict().items() if "running" in k}
    level = net.with_config(norm_stats="level", engine="plain")
    with torch.no_grad():
        want = level.eval()(*_args(scene))
    level.train()
    level.train_level_stats = True
    assert level.with_config(engine="auto").train_level_stats  # carried over
    got = level(*_args(scene))
    for la, lb in zip(want.logits, got.logits):  # float32 rounding of two code paths
        torch.testing.assert_close(lb, la, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got.depth, want.depth, rtol=1e-5, atol=1e-5)
    sum(d.sum() for d in got.depths).backward()  # as the training loss reads them
    assert level.regularizer.conv0[0].weight.grad.abs().sum() > 0
    for k, v in level.regularizer.state_dict().items():
        if "running" in k:
            assert torch.equal(v, running[k]), k
    level.train_level_stats = False
    with torch.no_grad():
        batch = level(*_args(scene))
    assert (batch.logits[0] - want.logits[0]).abs().max() > 1e-2
    empty = CVPMVSNet(CVPConfig(**CFG)).train()
    empty.train_level_stats = True
    with pytest.raises(ValueError, match="train_level_stats"):
        empty(*_args(scene))


def test_levels_beyond_the_calibrated_ones_use_the_last(net):
    table = LevelNormStats(net.regularizer)
    mk = [{n: (torch.full((c,), float(i)), torch.ones(c)) for n, c in table.block_channels}
          for i in range(2)]
    table.set_levels(mk)
    assert table.level(5)["conv3"][0][0] == 1.0 and table.level(0)["conv3"][0][0] == 0.0
    bad = [{n: (torch.zeros(c), -torch.ones(c)) for n, c in table.block_channels}]
    with pytest.raises(ValueError, match="variances"):
        table.set_levels(bad)
    with pytest.raises(ValueError, match="at least one"):
        table.set_levels([])


def test_bundled_weights_run_the_folded_streamable_path(monkeypatch, scene):
    """As shipped, every cost volume goes through the BatchNorm-folded path (which streams
    large volumes), never the whole-volume per-volume-statistics one."""
    from cvptools.engine import regularizer as reg
    from cvptools.engine.fastconv import probe_onednn

    if not probe_onednn().ok:
        pytest.skip(f"no fast engine here: {probe_onednn().reason}")
    net = CVPMVSNet.pretrained()
    assert net.config.norm_stats == "level" and net.level_stats.levels >= 3
    calls = []
    real = reg.regularize_folded

    def folded(net_, cost, channels_last=True, chunk_bytes=None, stats=None, *args):
        calls.append(stats is not None)
        return real(net_, cost, channels_last, chunk_bytes, stats, *args)

    monkeypatch.setattr(reg, "regularize_folded", folded)
    monkeypatch.setattr(reg, "regularize_volume_stats",
                        lambda *a, **k: pytest.fail("whole-volume statistics path taken"))
    s = plane_sample(views=3, height=64, width=80)
    with torch.no_grad():
        out = net.with_config(levels=2)(*_args(s))
    assert calls == [True, True]
    assert torch.isfinite(out.depth).all()
