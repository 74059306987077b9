"""Training data: seeded sampler, augmentation, analytic plane scenes, metrics sums, config."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from train_helpers import tiny_cfg

from cvptools.geometry.camera import Camera
from cvptools.training import GlobalBatchSampler, PlaneSceneDataset, photometric_augment
from cvptools.training.config import TrainConfig, add_config_arguments, config_from_args
from cvptools.training.datasets import EpochDataset
from cvptools.training.metrics import depth_error_sums


def test_sampler_is_pure_function_of_seed_and_epoch():
    a = GlobalBatchSampler(20, 4, seed=3, epoch=5)
    b = GlobalBatchSampler(20, 4, seed=3, epoch=5)
    c = GlobalBatchSampler(20, 4, seed=3, epoch=6)
    la, lb, lc = list(a), list(b), list(c)
    assert la == lb and la != lc
    flat = [i for mb in la for (_, i) in mb]
    assert sorted(flat) == list(range(20)) and len(la) == 5
    assert all(e == 5 for mb in la for (e, _) in mb)
    # resuming at step 2 yields exactly the tail
    assert list(GlobalBatchSampler(20, 4, 3, 5, start_step=2)) == la[2:]
    assert len(GlobalBatchSampler(20, 4, 3, 5, max_steps=3)) == 3


def test_sampler_ranks_partition_the_single_process_micro_batches():
    single = list(GlobalBatchSampler(24, 8, 1, 0, accumulate=4))
    r0 = list(GlobalBatchSampler(24, 8, 1, 0, rank=0, world=2, accumulate=2))
    r1 = list(GlobalBatchSampler(24, 8, 1, 0, rank=1, world=2, accumulate=2))
    steps = len(single) // 4
    for s in range(steps):
        assert single[4 * s:4 * s + 4] == r0[2 * s:2 * s + 2] + r1[2 * s:2 * s + 2]
    with pytest.raises(ValueError, match="divisible"):
        GlobalBatchSampler(24, 6, 1, 0, world=4)
    with pytest.raises(ValueError, match="fewer than one batch"):
        GlobalBatchSampler(3, 4, 1, 0)


def test_photometric_augment_is_seeded_bounded_and_per_view():
    img = torch.rand(3, 3, 8, 10)
    a = photometric_augment(img, np.random.default_rng(1))
    b = photometric_augment(img, np.random.default_rng(1))
    c = photometric_augment(img, np.random.default_rng(2))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.min() >= 0 and a.max() <= 1 and a.shape == img.shape
    # zero-strength jitter is the identity (up to the tiny clamp)
    z = photometric_augment(img, np.random.default_rng(1), 0.0, 0.0, 0.0)
    assert torch.allclose(z, img.clamp_min(1e-6), atol=1e-6)
    # views get different factors: per-view mean shifts differ
    shifts = (a - img).mean(dim=(1, 2, 3))
    assert len(set(shifts.tolist())) == 3

    ds = EpochDataset(PlaneSceneDataset(4, 16, 20, 2), seed=7, augment=True)
    s1, s2, s3 = ds[(0, 1)], ds[(0, 1)], ds[(1, 1)]
    assert torch.equal(s1["images"], s2["images"]) and not torch.equal(s1["images"],
                                                                       s3["images"])
    assert torch.equal(s1["depth"], s3["depth"])  # geometry untouched


def test_plane_scenes_are_photo_consistent_at_gt_depth():
    """Source pixels at the GT depth's reprojection have the reference colours."""
    s = PlaneSceneDataset(1, 48, 64, 3)[0]
    cams = Camera(s["intrinsics"][None].double(), s["extrinsics"][None].double(), 48, 64)
    depth = s["depth"].double()
    assert bool(s["mask"].all()) and s["depth_min"] < depth.min() < depth.max() < s["depth_max"]
    pts = cams.view(0).unproject(depth[None])[0].reshape(-1, 3)
    ref = s["images"][0].double()
    for v in (1, 2):
        pix, z = cams.view(v).project(pts[None])
        u, w = pix[0, :, 0], pix[0, :, 1]
        inside = (u > 1) & (u < 62) & (w > 1) & (w < 46)
        grid = torch.stack([2 * u / 63 - 1, 2 * w / 47 - 1], -1)[None, None]
        warped = torch.nn.functional.grid_sample(
            s["images"][v][None].double(), grid, align_corners=True)[0, :, 0]
        err = (warped - ref.reshape(3, -1)).abs()[:, inside].mean()
        assert inside.float().mean() > 0.5
        assert err < 0.03, err  # bilinear interpolation of a smooth texture
        # a wrong depth (10% farther) is clearly inconsistent
        pix2, _ = cams.view(v).project(
            cams.view(0).unproject(1.1 * depth[None])[0].reshape(1, -1, 3))
        grid2 = torch.stack([2 * pix2[0, :, 0] / 63 - 1, 2 * pix2[0, :, 1] / 47 - 1], -1)
        warped2 = torch.nn.functional.grid_sample(
            s["images"][v][None].double(), grid2[None, None], align_corners=True)[0, :, 0]
        assert (warped2 - ref.reshape(3, -1)).abs()[:, inside].mean() > 3 * err


def test_depth_error_sums_by_hand():
    gt = torch.tensor([[[10.0, 10.0, 10.0, 0.0]]])
    est = torch.tensor([[[10.5, 8.0, float("nan"), 3.0]]])
    valid = gt > 0
    s = depth_error_sums(est, gt, valid, (1.0, 2.0))
    # 3 valid pixels; errors 0.5, 2.0, NaN (counts in no threshold, not in the sum)
    assert s.tolist() == [3.0, 2.5, 1.0, 2.0]


def test_config_json_round_trip_and_cli_overrides(tmp_path):
    import argparse

    cfg = tiny_cfg(milestones=(3, 5), thresholds=(0.5, 1.0), augment=True)
    cfg.save(tmp_path / "c.json")
    d = json.loads((tmp_path / "c.json").read_text())
    assert d["milestones"] == [3, 5] and d["augment"] is True
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    args = p.parse_args(["--out", "x", "--config", str(tmp_path / "c.json"), "--lr", "0.01",
                         "--augment", "false", "--milestones", "1,2"])
    got = config_from_args(args)
    assert got == cfg.replace(lr=0.01, augment=False, milestones=(1, 2))
    (tmp_path / "bad.json").write_text('{"lr": 0.1,\n "nope": 1}')
    with pytest.raises(ValueError, match="bad.json.*nope"):
        config_from_args(p.parse_args(["--out", "x", "--config", str(tmp_path / "bad.json")]))
    (tmp_path / "broken.json").write_text('{"lr": 0.1,\n oops}')
    with pytest.raises(ValueError, match="broken.json:2"):
        config_from_args(p.parse_args(["--out", "x", "--config",
                                       str(tmp_path / "broken.json")]))
    with pytest.raises(ValueError, match="divisible by 2\\^levels"):
        TrainConfig(height=30)
    with pytest.raises(ValueError, match="coarse_planes"):
        TrainConfig(coarse_planes=7)
    with pytest.raises(ValueError, match="data_root"):
        TrainConfig(dataset="dtu")
