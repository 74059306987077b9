"""DDP on CPU (gloo): two ranks match each other and a single process accumulating the same
micro-batches; ``torchrun -m cvptools.train`` works end to end."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from train_helpers import free_port, tiny_cfg, tiny_flags

from cvptools.training import TrainConfig, Trainer, load_checkpoint

pytestmark = pytest.mark.skipif(
    not (dist.is_available() and dist.is_gloo_available()),
    reason="torch.distributed with the gloo backend is not available in this build",
)

CFG = dict(batch_size=4, max_steps_per_epoch=3, train_scenes=12, val_scenes=2, epochs=1)
# float64: Adam divides by sqrt(v), so float32 reduction-order noise on near-zero gradients
# becomes lr-sized weight differences that depend on the CPU; in float64 they stay ~1e-12.
EXACT = dict(CFG, precision="fp64")
LAST_FEATURE_BIAS = "feature_net.layers.16.bias"


def _worker(rank: int, world: int, port: int, out: str, cfg: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    tr = Trainer(TrainConfig.from_dict(cfg), out, progress=False, quiet=True)
    res = tr.fit()
    torch.save({"state_dict": tr.net.state_dict(), "global_step": res.global_step},
               os.path.join(out, f"rank{rank}.pt"))


def test_two_gloo_ranks_equal_single_process_with_accumulation(tmp_path):
    cfg = tiny_cfg(**EXACT)
    mp.spawn(_worker, args=(2, free_port(), str(tmp_path / "ddp"), cfg.to_dict()), nprocs=2,
             join=True)
    r0 = torch.load(tmp_path / "ddp" / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "ddp" / "rank1.pt", weights_only=True)
    assert r0["global_step"] == r1["global_step"] == 3
    single = Trainer(cfg.replace(accumulate=2), tmp_path / "single", progress=False,
                     quiet=True)
    single.fit()
    params = [n for n, _ in single.net.named_parameters()]
    assert LAST_FEATURE_BIAS in params
    ref = single.net.state_dict()
    for n in params:
        # identical on both ranks (same averaged gradients, same Adam arithmetic)
        assert torch.equal(r0["state_dict"][n], r1["state_dict"][n]), n
        # equal to one process accumulating the same 2 micro-batches per step
        assert r0["state_dict"][n].dtype == torch.float64
        # The variance cost ignores a shift shared by all views' features, so the last feature
        # conv's bias only gets a cancelling sum of gradients, dominated by summation order
        # (thread count): Adam normalises that noise into steps up to lr. Only bounded here.
        atol = 3 * cfg.lr if n == LAST_FEATURE_BIAS else 1e-9
        torch.testing.assert_close(r0["state_dict"][n], ref[n], rtol=0, atol=atol,
                                   msg=lambda m, n=n: f"{n}: {m}")
    # the parameters really moved (3 Adam steps of lr 1e-3)
    init = type(single.net)(single.net.config).state_dict()
    assert any(not torch.allclose(init[n].double(), ref[n]) for n in params)
    # rank 0 wrote the checkpoint, with the DDP weights
    ck = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert ck["extra"]["world"] == 2
    for n in params:
        assert torch.equal(ck["state_dict"][n], r0["state_dict"][n])


@pytest.mark.skipif(shutil.which("torchrun") is None and not os.path.exists(
    os.path.join(os.path.dirname(sys.executable), "torchrun")), reason="torchrun not found")
def test_torchrun_entry_point(tmp_path):
    torchrun = shutil.which("torchrun") or os.path.join(os.path.dirname(sys.executable),
                                                        "torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [torchrun, "--nproc_per_node", "2", "--master_port", str(free_port()),
           "-m", "cvptools.train", "--out", str(tmp_path / "run"), "--no-progress",
           *tiny_flags(**CFG)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck["global_step"] == 3 and ck["extra"]["world"] == 2
    assert (tmp_path / "run" / "model.pt").is_file()
