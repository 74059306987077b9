"""Self-supervised adaptation (cvptools.training.adapt): it helps, and it resumes exactly."""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
from pathlib import Path

import pytest
import torch

from cvptools.models.cvp import BUNDLED_WEIGHTS, CVPMVSNet
from cvptools.pipeline.fuse import consistency_check
from cvptools.training.adapt import AdaptConfig, Adapter, adapt, pseudo_labels_for_view

sys.path.insert(0, str(Path(__file__).parent))
from adapt_helpers import view0_metrics, write_plane_scene  # noqa: E402


@pytest.fixture()
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_adaptation_lowers_photometric_loss_and_gt_error(tmp_path, one_thread):
    """The bundled weights' depth of this plane is ~5 mm too far (MAE ~7.8 mm at 64x80); five
    self-supervised steps on the scene's own images bring it down (GT only in the check)."""
    root = tmp_path / "plane"
    sample = write_plane_scene(root)
    photo0, mae0 = view0_metrics(BUNDLED_WEIGHTS, root, sample)
    cfg = AdaptConfig(scenes=(str(root),), steps=5, height=64, width=80, lr=1e-4,
                      smoothness=0.05, checkpoint_every=0)
    res = adapt(cfg, tmp_path / "adapted.pt", progress=False, quiet=True)
    assert res.interrupted is None and res.global_step == 5
    photo1, mae1 = view0_metrics(tmp_path / "adapted.pt", root, sample)
    assert mae0 > 5.0
    assert photo1 < photo0
    assert mae1 < 0.75 * mae0, (mae0, mae1)


def _stop_after(monkeypatch, n: int) -> None:
    """SIGTERM to this process right after optimiser step ``n`` (handled by the adapter)."""
    real = Adapter._step

    def step(self):
        out = real(self)
        if self.global_step + 1 == n:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(Adapter, "_step", step)


def test_sigterm_then_resume_gives_the_same_weights(tmp_path, monkeypatch, one_thread):
    root = tmp_path / "plane"
    write_plane_scene(root, height=32, width=40)
    cfg = AdaptConfig(scenes=(str(root),), steps=1, pseudo_steps=1, height=32, width=40,
                      checkpoint_every=0, min_views=1, label_sources=2)
    full = adapt(cfg, tmp_path / "full.pt", consistency_check=consistency_check,
                 progress=False, quiet=True)
    assert full.interrupted is None and full.global_step == 2
    assert full.labelled is not None and full.labelled > 0.05

    _stop_after(monkeypatch, 1)
    part = adapt(cfg, tmp_path / "part.pt", consistency_check=consistency_check,
                 progress=False, quiet=True)
    assert part.interrupted == "SIGTERM" and part.global_step == 1
    assert not (tmp_path / "part.pt").exists()
    monkeypatch.undo()
    done = adapt(None, tmp_path / "part.pt", resume="last", consistency_check=consistency_check,
                 progress=False, quiet=True)
    assert done.interrupted is None and done.global_step == 2
    a = torch.load(tmp_path / "full.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "part.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # the written weights load with the source's own (inference) config
    net = CVPMVSNet.load(tmp_path / "part.pt")
    # the source's config, with each volume's own statistics instead of its per-level ones
    # (calibrated for the source weights only)
    src = CVPMVSNet.load(BUNDLED_WEIGHTS).config
    want = src if src.norm_stats != "level" else dataclasses.replace(src, norm_stats="volume")
    assert net.config == want and net.level_stats.levels == 0
    assert not all(torch.equal(v, net.state_dict()[k])
                   for k, v in CVPMVSNet.load(BUNDLED_WEIGHTS).state_dict().items())


def test_refusals(tmp_path):
    root = tmp_path / "plane"
    write_plane_scene(root, height=32, width=40)
    cfg = AdaptConfig(scenes=(str(root),), steps=1, pseudo_steps=1, height=32, width=40)
    with pytest.raises(ValueError, match="consistency_check"):
        Adapter(cfg, tmp_path / "a.pt")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        Adapter(None, tmp_path / "a.pt", resume="last")
    (tmp_path / "a.run").mkdir()
    (tmp_path / "a.run" / "last.pt").write_bytes(b"x")
    with pytest.raises(ValueError, match="already holds a run"):
        Adapter(cfg.replace(pseudo_steps=0), tmp_path / "a.pt")
    with pytest.raises(ValueError, match="height x width"):
        AdaptConfig(scenes=("x",), height=30, width=40)
    with pytest.raises(ValueError, match="steps"):
        AdaptConfig(scenes=("x",), steps=-1)
    with pytest.raises(ValueError, match="scenes"):
        AdaptConfig()


def test_pseudo_labels_keep_consistent_depths():
    """A second camera identical to the reference sees the same depth map: every pixel
    agrees and is labelled with its own depth; a source 5% farther agrees nowhere."""
    from cvptools.geometry.camera import Camera
    from cvptools.training.datasets import PlaneSceneDataset

    s = PlaneSceneDataset(1, 32, 40, 2)[0]
    cam = Camera(s["intrinsics"][0][None].double(), s["extrinsics"][0][None].double(), 32, 40)
    gt = s["depth"].double()
    target, mask = pseudo_labels_for_view(cam, gt, [(cam, gt)], consistency_check, 1.0, 0.01,
                                          1)
    assert mask.float().mean() > 0.9
    assert float((target - gt)[mask].abs().max()) < 1e-9 * float(gt.max())
    _, mask_off = pseudo_labels_for_view(cam, gt, [(cam, gt * 1.05)], consistency_check, 1.0,
                                         0.01, 1)
    assert not bool(mask_off.any())
    _, mask_two = pseudo_labels_for_view(cam, gt, [(cam, gt), (cam, gt * 1.05)],
                                         consistency_check, 1.0, 0.01, 2)
    assert not bool(mask_two.any())  # min_views=2: one agreeing view is not enough
