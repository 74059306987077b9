"""Checkpoints: round trip, damaged files give a clear error and never replace a good one."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from train_helpers import tiny_cfg

from cvptools.training import Trainer, load_checkpoint, save_checkpoint, train
from cvptools.training.checkpoint import capture_rng, restore_rng


@pytest.fixture
def run_dir(tmp_path):
    train(tiny_cfg(epochs=2, max_steps_per_epoch=1), tmp_path / "run", progress=False,
          quiet=True)
    return tmp_path / "run"


def test_rng_states_round_trip():
    state = capture_rng()
    a = (random.random(), np.random.random(), torch.rand(3))  # noqa: NPY002
    restore_rng(state)
    b = (random.random(), np.random.random(), torch.rand(3))  # noqa: NPY002
    assert a[0] == b[0] and a[1] == b[1] and torch.equal(a[2], b[2])


def test_truncated_and_garbage_checkpoints_raise_naming_the_file(run_dir, tmp_path):
    good = (run_dir / "last.pt").read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="truncated.pt.*corrupted or truncated"):
        load_checkpoint(bad)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="junk.pt"):
        load_checkpoint(junk)
    weights_only = tmp_path / "weights.pt"
    torch.save({"config": {}, "state_dict": {"w": torch.zeros(1)}}, weights_only)
    with pytest.raises(ValueError, match="weights.pt.*not a cvptools training checkpoint"):
        load_checkpoint(weights_only)


def test_resume_from_damaged_last_keeps_files_and_names_them(run_dir):
    last = run_dir / "last.pt"
    epoch1 = (run_dir / "epoch_001.pt").read_bytes()
    damaged = last.read_bytes()[:1000]
    last.write_bytes(damaged)
    with pytest.raises(ValueError, match="last.pt"):
        Trainer(None, run_dir, resume="last")
    assert last.read_bytes() == damaged  # nothing rewritten
    assert (run_dir / "epoch_001.pt").read_bytes() == epoch1
    # the previous epoch checkpoint still resumes
    res = Trainer(None, run_dir, resume=str(run_dir / "epoch_001.pt"), progress=False,
                  quiet=True).fit()
    assert res.epochs_done == 2
    assert load_checkpoint(last)["epoch"] == 2


def test_failed_write_leaves_previous_checkpoint_untouched(run_dir, monkeypatch):
    last = run_dir / "last.pt"
    before = last.read_bytes()
    payload = load_checkpoint(last)
    real_save = torch.save

    def truncating_save(obj, f, *a, **kw):  # a disk that silently loses half the bytes
        real_save(obj, f, *a, **kw)
        f.flush()
        f.truncate(f.tell() // 2)

    monkeypatch.setattr(torch, "save", truncating_save)
    with pytest.raises(ValueError, match="corrupted or truncated"):
        save_checkpoint({k: v for k, v in payload.items() if k not in ("format", "version")},
                        last)
    monkeypatch.undo()
    assert last.read_bytes() == before
    leftovers = [p.name for p in run_dir.iterdir() if p.name.startswith(".last.tmp")]
    assert leftovers == []


def test_checkpoint_contents(run_dir):
    ck = load_checkpoint(run_dir / "last.pt")
    assert ck["epoch"] == 2 and ck["step"] == 0 and ck["global_step"] == 2
    assert set(ck["rng"]) == {"python", "numpy", "torch", "cuda"}
    assert ck["train_config"]["coarse_planes"] == 8
    assert (run_dir / "config.json").is_file() and (run_dir / "best.pt").is_file()
