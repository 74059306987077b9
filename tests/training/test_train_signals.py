"""SIGTERM / SIGINT during a training subprocess leave a valid, exactly resumable checkpoint."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from train_helpers import differing, tiny_cfg, tiny_flags

from cvptools.training import load_checkpoint, train

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _cmd(out, *extra):
    return [sys.executable, "-m", "cvptools.train", "--out", str(out), "--no-progress",
            *tiny_flags(epochs=50, max_steps_per_epoch=3), *extra]


def _wait_rows(csv_path, n, proc, timeout=120.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail(f"training exited early ({proc.returncode}): {proc.stderr.read()}")
        if csv_path.is_file() and csv_path.read_text().count(",train,") >= n:
            return
        time.sleep(0.05)
    pytest.fail("no training progress")


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_writes_resumable_checkpoint(tmp_path, sig, code):
    out = tmp_path / "run"
    proc = subprocess.Popen(_cmd(out), env=ENV, stderr=subprocess.PIPE, text=True)
    try:
        _wait_rows(out / "metrics.csv", 4, proc)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert "resume with --resume" in err
    ck = load_checkpoint(out / "last.pt")
    done = ck["global_step"]
    assert done >= 4 and ck["epoch"] * 3 + ck["step"] == done
    if sig == signal.SIGINT:
        return
    # resume until the end of the next epoch and compare with an uninterrupted run
    epochs = ck["epoch"] + 1
    r = subprocess.run([*_cmd(out), "--resume", "--epochs", str(epochs)], env=ENV,
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    ref = tmp_path / "ref"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the subprocesses: same reduction order, same bits
    try:
        train(tiny_cfg(epochs=epochs, max_steps_per_epoch=3), ref, progress=False, quiet=True)
    finally:
        torch.set_num_threads(threads)
    a = torch.load(out / "model.pt", weights_only=True)["state_dict"]
    b = torch.load(ref / "model.pt", weights_only=True)["state_dict"]
    assert differing(a, b) == []


def test_sigterm_while_rendering_the_cache_stops_between_scenes(tmp_path, monkeypatch):
    """A signal during the (long) synthetic-scene rendering stops after the current scene,
    keeps what was rendered, and trains nothing."""
    from cvptools.training import datasets as tds

    rendered = []
    real = tds.SyntheticDataset._render

    def render_then_signal(self, seed):
        rendered.append(seed)
        if len(rendered) == 1:
            os.kill(os.getpid(), signal.SIGTERM)  # handled by the trainer: sets the stop flag
        return real(self, seed)

    monkeypatch.setattr(tds.SyntheticDataset, "_render", render_then_signal)
    cfg = tiny_cfg(dataset="synthetic", train_scenes=3, val_scenes=1, scene_views=2,
                   height=32, width=40)
    res = train(cfg, tmp_path / "run", progress=False, quiet=True)
    assert res.interrupted == "SIGTERM" and res.global_step == 0 and res.model_path is None
    assert len(rendered) == 1  # not the two other training scenes nor the validation scene
    cached = list((tmp_path / "run" / "cache").rglob("scene_*.pt"))
    assert len(cached) == 1
    assert not (tmp_path / "run" / "last.pt").exists()
