"""Training loop: loss decreases, LR schedule, exact resume (epoch and mid-epoch), export."""

from __future__ import annotations

import csv
import os

import pytest
import torch
from torch.utils.data import Dataset
from train_helpers import differing, optimizer_equal, tiny_cfg

from cvptools.models.cvp import CVPMVSNet
from cvptools.training import PlaneSceneDataset, Trainer, load_checkpoint, train


def rows(out, kind):
    with open(out / "metrics.csv", newline="") as fh:
        return [r for r in csv.DictReader(fh) if r["kind"] == kind]


class Repeated(Dataset):
    """One fixed item repeated: every batch is the same."""

    def __init__(self, n=16, height=32, width=40):
        self.item = PlaneSceneDataset(1, height, width, 2)[0]
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {k: v.clone() for k, v in self.item.items()}


def test_steps_decrease_loss_on_fixed_batch(tmp_path):
    cfg = tiny_cfg(batch_size=2, lr=1e-3, max_steps_per_epoch=8)
    res = Trainer(cfg, tmp_path, train_set=Repeated(), progress=False, quiet=True).fit()
    assert res.global_step == 8 and res.interrupted is None
    losses = [float(r["loss"]) for r in rows(tmp_path, "train")]
    assert len(losses) == 8
    # the same batch every step: Adam must bring the loss well down
    assert losses[-1] < 0.8 * losses[0], losses
    assert sum(losses[-3:]) < sum(losses[:3])


def test_lr_schedule_follows_paper_milestones(tmp_path):
    cfg = tiny_cfg(epochs=22, batch_size=1, max_steps_per_epoch=1, val_scenes=0,
                   milestones=(10, 12, 14, 20), gamma=0.5, lr=1e-3)
    train(cfg, tmp_path, progress=False, quiet=True)
    lrs = {int(r["epoch"]): float(r["lr"]) for r in rows(tmp_path, "train")}
    # hand-written truth: lr halves after 10, 12, 14 and 20 completed epochs
    expect = {e: 1e-3 for e in range(10)}
    expect.update({10: 5e-4, 11: 5e-4, 12: 2.5e-4, 13: 2.5e-4})
    expect.update({e: 1.25e-4 for e in range(14, 20)})
    expect.update({20: 6.25e-5, 21: 6.25e-5})
    assert lrs == pytest.approx(expect, rel=1e-12)
    ck = load_checkpoint(tmp_path / "last.pt")
    assert ck["epoch"] == 22 and ck["step"] == 0
    assert ck["optimizer"]["param_groups"][0]["lr"] == pytest.approx(6.25e-5)


def test_resume_after_epoch_is_bit_exact(tmp_path):
    cfg = tiny_cfg(epochs=2, augment=True, max_steps_per_epoch=3)
    train(cfg, tmp_path / "a", progress=False, quiet=True)
    train(cfg.replace(epochs=1), tmp_path / "b", progress=False, quiet=True)
    mid = load_checkpoint(tmp_path / "b" / "last.pt")
    assert (mid["epoch"], mid["step"], mid["global_step"]) == (1, 0, 3)
    res = train(cfg, tmp_path / "b", resume="last", progress=False, quiet=True)
    assert res.epochs_done == 2 and res.global_step == 6
    A = load_checkpoint(tmp_path / "a" / "last.pt")
    B = load_checkpoint(tmp_path / "b" / "last.pt")
    assert differing(A["state_dict"], B["state_dict"]) == []
    assert optimizer_equal(A["optimizer"], B["optimizer"])
    assert A["scheduler"] == B["scheduler"]
    # the CSV of the resumed run has exactly the rows of the uninterrupted one
    for kind in ("train", "val"):
        ra, rb = rows(tmp_path / "a", kind), rows(tmp_path / "b", kind)
        assert [r["global_step"] for r in ra] == [r["global_step"] for r in rb]
        assert [r["loss"] for r in ra] == [r["loss"] for r in rb]
    # final export reads back with CVPMVSNet.load and equals the trained weights
    net = CVPMVSNet.load(tmp_path / "b" / "model.pt")
    assert differing(net.state_dict(), B["state_dict"]) == []
    assert net.config.precision == "fp32" and net.config.coarse_planes == 8


class StopAfter(Trainer):
    """Simulates a SIGTERM arriving during optimiser step ``k`` (counted from 1)."""

    def __init__(self, *a, stop_at, **kw):
        super().__init__(*a, **kw)
        self.stop_at, self.calls = stop_at, 0

    def _train_step(self, micro):
        self.calls += 1
        if self.calls == self.stop_at:
            self._stop = "SIGTERM"
        return super()._train_step(micro)


def test_resume_mid_epoch_is_bit_exact(tmp_path):
    cfg = tiny_cfg(epochs=2, max_steps_per_epoch=3, accumulate=2, batch_size=2,
                   val_scenes=1)
    train(cfg, tmp_path / "a", progress=False, quiet=True)
    res = StopAfter(cfg, tmp_path / "b", stop_at=5, progress=False, quiet=True).fit()
    assert res.interrupted == "SIGTERM" and res.global_step == 5 and res.model_path is None
    ck = load_checkpoint(tmp_path / "b" / "last.pt")
    assert (ck["epoch"], ck["step"]) == (1, 2)
    train(None, tmp_path / "b", resume="last", progress=False, quiet=True)
    A = load_checkpoint(tmp_path / "a" / "last.pt")
    B = load_checkpoint(tmp_path / "b" / "last.pt")
    assert differing(A["state_dict"], B["state_dict"]) == []
    assert optimizer_equal(A["optimizer"], B["optimizer"])


def test_fresh_run_refuses_existing_run_and_resume_checks_config(tmp_path):
    cfg = tiny_cfg(max_steps_per_epoch=1)
    train(cfg, tmp_path, progress=False, quiet=True)
    with pytest.raises(ValueError, match="already holds a run"):
        train(cfg, tmp_path, progress=False, quiet=True)
    with pytest.raises(ValueError, match="lr"):
        Trainer(None, tmp_path, resume="last", overrides={"lr": 0.5})
    # epochs may change on resume (extending a run)
    res = Trainer(None, tmp_path, resume="last", overrides={"epochs": 2}, progress=False,
                  quiet=True).fit()
    assert res.epochs_done == 2
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        Trainer(None, tmp_path / "nothing", resume="last")


def test_validation_metrics_of_perfect_and_biased_depth(tmp_path):
    """validate() against hand-computed metrics: a network replaced by a fixed offset."""
    cfg = tiny_cfg(thresholds=(1.0, 2.0, 4.0))
    tr = Trainer(cfg, tmp_path, progress=False, quiet=True)
    tr._setup()

    data = tr.val_data
    gts = [data[(0, i)]["depth"] for i in range(len(data))]
    offsets = torch.tensor([0.5, 1.5, 3.0, 10.0])  # per column band

    def fake_forward(model, b):
        d = b["depth"]
        W = d.shape[-1]
        off = offsets.repeat_interleave(W // 4)
        est = d + off
        out = type("O", (), {"depth": est, "depths": [est]})()
        return torch.tensor(0.0), out

    tr._forward_loss = fake_forward
    val = tr.validate()
    assert val["pixels"] == sum(int((g > 0).sum()) for g in gts)
    assert val["mae"] == pytest.approx(float(offsets.mean()), rel=1e-6)
    assert val["within_1"] == pytest.approx(0.25)
    assert val["within_2"] == pytest.approx(0.5)
    assert val["within_4"] == pytest.approx(0.75)


def test_dataloader_workers_do_not_change_the_result(tmp_path):
    cfg = tiny_cfg(epochs=1, max_steps_per_epoch=2, augment=True, val_scenes=0)
    train(cfg, tmp_path / "w0", progress=False, quiet=True)
    train(cfg.replace(num_workers=1), tmp_path / "w1", progress=False, quiet=True)
    a = load_checkpoint(tmp_path / "w0" / "last.pt")["state_dict"]
    b = load_checkpoint(tmp_path / "w1" / "last.pt")["state_dict"]
    assert differing(a, b) == []


def test_val_norm_stats_selects_validation_and_export_statistics(tmp_path):
    """val_norm_stats="volume" validates (and exports) with each cost volume's BatchNorm
    statistics and leaves the training steps bit-identical to the default run."""
    runs = {}
    for mode in ("running", "volume"):
        out = tmp_path / mode
        tr = Trainer(tiny_cfg(val_norm_stats=mode, max_steps_per_epoch=3), out,
                     progress=False, quiet=True)
        tr.fit()
        runs[mode] = (tr, out)
    (tr_r, out_r), (tr_v, out_v) = runs["running"], runs["volume"]
    assert not differing(tr_r.net.state_dict(), tr_v.net.state_dict())  # same training
    val_r, val_v = rows(out_r, "val")[0], rows(out_v, "val")[0]
    assert float(val_r["mae"]) != float(val_v["mae"])
    # The volume run's validation is the trained network evaluated with volume statistics.
    net = CVPMVSNet.load(out_v / "model.pt")
    assert net.config.norm_stats == "volume"
    assert CVPMVSNet.load(out_r / "model.pt").config.norm_stats == "running"
    assert tr_v.validate()["mae"] == pytest.approx(float(val_v["mae"]), rel=1e-6)
    with pytest.raises(ValueError, match="val_norm_stats"):
        tiny_cfg(val_norm_stats="batch")


def test_init_weights_fine_tunes_from_a_saved_network(tmp_path):
    """A fresh run with init_weights starts from the file's weights (a run's model.pt or the
    bundled ones) instead of its seed's random initialisation; a missing file is named."""
    first = Trainer(tiny_cfg(max_steps_per_epoch=2), tmp_path / "a", progress=False,
                    quiet=True)
    first.fit()
    saved = CVPMVSNet.load(tmp_path / "a" / "model.pt").state_dict()
    random_init = Trainer(tiny_cfg(), tmp_path / "r", progress=False, quiet=True)
    random_init._setup()
    tuned = Trainer(tiny_cfg(init_weights=str(tmp_path / "a" / "model.pt")), tmp_path / "b",
                    progress=False, quiet=True)
    tuned._setup()
    assert not differing(tuned.net.state_dict(), saved)
    assert differing(random_init.net.state_dict(), saved)
    bundled = Trainer(tiny_cfg(init_weights="bundled"), tmp_path / "c", progress=False,
                      quiet=True)
    bundled._setup()
    # every trained tensor; the per-level statistics calibrated for the bundled weights are
    # dropped (they do not fit the weights once training changes them)
    assert differing(bundled.net.state_dict(), CVPMVSNet.pretrained().state_dict()) == [
        "level_stats.mean", "level_stats.var"]
    assert bundled.net.level_stats.levels == 0
    missing = Trainer(tiny_cfg(init_weights=str(tmp_path / "nope.pt")), tmp_path / "d",
                      progress=False, quiet=True)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        missing._setup()


def test_train_norm_stats_level_fine_tunes_with_the_bundled_fixed_statistics(tmp_path):
    """train_norm_stats="level" keeps the init weights' per-level statistics and trains with
    them: they and the regulariser's running averages stay bit-identical while the weights
    move, validation uses them, and model.pt ships them with norm_stats="level"."""
    bundled = CVPMVSNet.pretrained()
    cfg = tiny_cfg(init_weights="bundled", train_norm_stats="level", val_norm_stats="level",
                   max_steps_per_epoch=2, lr=1e-4)
    tr = Trainer(cfg, tmp_path, progress=False, quiet=True)
    tr.fit()
    before, after = bundled.state_dict(), tr.net.state_dict()
    changed = differing(before, after)
    assert "regularizer.conv0.0.weight" in changed
    assert not [k for k in changed if "running" in k or k.startswith("level_stats.")]
    out = CVPMVSNet.load(tmp_path / "model.pt")
    assert out.config.norm_stats == "level" and out.level_stats.levels == 4
    torch.testing.assert_close(out.level_stats.mean, bundled.level_stats.mean, rtol=0, atol=0)
    val = rows(tmp_path, "val")[-1]
    assert tr.validate()["mae"] == pytest.approx(float(val["mae"]), rel=1e-6)
    with pytest.raises(ValueError, match="val_norm_stats='level' needs train_norm_stats"):
        tiny_cfg(val_norm_stats="level")
    with pytest.raises(ValueError, match="train_norm_stats='level' needs init_weights"):
        tiny_cfg(train_norm_stats="level")
    with pytest.raises(ValueError, match="train_norm_stats must be one of"):
        tiny_cfg(train_norm_stats="running")
    plain = tmp_path / "plain.pt"
    CVPMVSNet(bundled.config).save(plain)  # no calibrated statistics
    uncalibrated = Trainer(tiny_cfg(init_weights=str(plain), train_norm_stats="level"),
                           tmp_path / "u", progress=False, quiet=True)
    with pytest.raises(ValueError, match="plain.pt.*calibrated per-level statistics"):
        uncalibrated._setup()


def test_bf16_training_steps_have_finite_gradients(tmp_path):
    """The trainer's bf16 steps: none skipped, finite weights. (The 160x128 shapes whose
    oneDNN bf16 weight gradient is broken are tested against float64 in
    tests/layers/test_bf16_conv3d.py: bf16 is emulated on most CPUs, and 3 training steps at
    160x128 took minutes there.)"""
    cfg = tiny_cfg(batch_size=1, lr=1e-3, max_steps_per_epoch=2, val_scenes=0,
                   precision="bf16")
    tr = Trainer(cfg, tmp_path, train_set=Repeated(4, 32, 40), progress=False, quiet=True)
    res = tr.fit()
    assert res.global_step == 2
    assert tr.extra["skipped_steps"] == 0
    assert all(torch.isfinite(p).all() for p in tr.net.parameters())


def test_resume_at_the_end_of_the_first_epoch_gives_no_scheduler_warning(tmp_path):
    import warnings

    cfg = tiny_cfg(epochs=2, train_scenes=2, val_scenes=0)  # one step per epoch
    res = StopAfter(cfg, tmp_path, stop_at=1, progress=False, quiet=True).fit()
    ck = load_checkpoint(tmp_path / "last.pt")
    assert res.interrupted == "SIGTERM" and (ck["epoch"], ck["step"]) == (0, 1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = train(cfg, tmp_path, resume="last", progress=False, quiet=True)
    assert res.epochs_done == 2
    assert not [w for w in caught if "lr_scheduler.step()" in str(w.message)], \
        [str(w.message) for w in caught]


def test_fresh_run_starts_its_own_metrics_and_removes_dead_temporaries(tmp_path):
    import subprocess

    from cvptools._atomic import temp_path

    tmp_path.mkdir(exist_ok=True)
    # A run that died before its first checkpoint: a metrics.csv, a checkpoint temporary.
    (tmp_path / "metrics.csv").write_text("kind,epoch\ntrain,0\ntrain,0\n")
    proc = subprocess.Popen(["true"])
    proc.wait()
    stale = temp_path(tmp_path / "last.pt")
    stale = stale.with_name(stale.name.replace(f".{os.getpid()}-", f".{proc.pid}-"))
    stale.write_bytes(b"\0" * 1000)
    train(tiny_cfg(train_scenes=2, val_scenes=0), tmp_path, progress=False, quiet=True)
    assert not stale.exists()
    train_rows = rows(tmp_path, "train")
    assert [r["global_step"] for r in train_rows] == ["1"]
    assert tmp_path.joinpath("metrics.csv").read_text().splitlines()[0].startswith("time,kind,")
