"""Released checkpoints: the key table, strict loading errors, format detection, conversion CLI."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cvptools.models import CVPConfig, CVPMVSNet
from cvptools.models.legacy import LegacyOptions
from cvptools.models.released import (
    RELEASED_KEY_MAP,
    convert_released_checkpoint,
    from_released_checkpoint,
    load_any_checkpoint,
    read_released_checkpoint,
    released_to_cvptools,
)

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / ".." / "shared" / "fixtures" / "official_cvp"
CKPT = FIXTURES / "checkpoint_random_seed0.ckpt"
needs_fixtures = pytest.mark.skipif(
    not CKPT.is_file(), reason=f"released-implementation fixtures not found at {FIXTURES}"
)


def _released_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict in the released naming, built by hand from docs/design.md section 2/4."""
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}
    chans = [3, 64, 64, 64, 32, 32, 32, 16, 16, 16]
    for i, name in enumerate(["conv0aa"] + [f"conv0b{c}" for c in "abcdefgh"]):
        sd[f"featurePyramid.{name}.0.weight"] = torch.randn(chans[i + 1], chans[i], 3, 3,
                                                            generator=g) * 0.1
        sd[f"featurePyramid.{name}.0.bias"] = torch.randn(chans[i + 1], generator=g) * 0.01

    def bn(prefix, c):
        sd[f"{prefix}.weight"] = 1 + 0.1 * torch.randn(c, generator=g)
        sd[f"{prefix}.bias"] = 0.1 * torch.randn(c, generator=g)
        sd[f"{prefix}.running_mean"] = 0.1 * torch.randn(c, generator=g)
        sd[f"{prefix}.running_var"] = 1 + 0.1 * torch.rand(c, generator=g)
        sd[f"{prefix}.num_batches_tracked"] = torch.tensor(7)

    blocks = [("conv0", 16, 16), ("conv0a", 16, 16), ("conv1", 16, 32), ("conv2", 32, 32),
              ("conv2a", 32, 32), ("conv3", 32, 64), ("conv4", 64, 64), ("conv4a", 64, 64)]
    for name, cin, cout in blocks:
        sd[f"cost_reg_refine.{name}.conv.weight"] = torch.randn(cout, cin, 3, 3, 3,
                                                                generator=g) * 0.05
        bn(f"cost_reg_refine.{name}.bn", cout)
    for name, cin, cout in [("conv5", 64, 32), ("conv6", 32, 16)]:
        sd[f"cost_reg_refine.{name}.0.weight"] = torch.randn(cin, cout, 3, 3, 3,
                                                             generator=g) * 0.05
        bn(f"cost_reg_refine.{name}.1", cout)
    sd["cost_reg_refine.prob0.weight"] = torch.randn(1, 16, 3, 3, 3, generator=g) * 0.05
    sd["cost_reg_refine.prob0.bias"] = torch.zeros(1)
    return sd


def _save(path: Path, model: dict, **extra) -> Path:
    torch.save({"epoch": 3, "model": model, **extra}, path)
    return path


def _small_inputs():
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[40.0, 0, 19.5], [0, 40.0, 15.5], [0, 0, 1]]).expand(1, 3, 3, 3).clone()
    E = torch.eye(4).expand(1, 3, 4, 4).clone()
    E[0, 1, 0, 3], E[0, 2, 1, 3] = -0.8, 0.6
    return {
        "images": torch.rand(1, 3, 3, 32, 40, generator=g),
        "intrinsics": K,
        "extrinsics": E,
        "depth_min": torch.tensor([6.0]),
        "depth_max": torch.tensor([14.0]),
    }


def test_key_table_is_a_bijection_onto_the_network():
    # Every trained tensor; the per-level BatchNorm statistics are cvptools' own calibration.
    ours = [k for k in CVPMVSNet().state_dict() if not k.startswith("level_stats.")]
    assert len(RELEASED_KEY_MAP) == 80
    assert sorted(RELEASED_KEY_MAP.values()) == sorted(ours)
    assert sorted(RELEASED_KEY_MAP) == sorted(_released_state())
    # Spot checks against the documented table.
    assert RELEASED_KEY_MAP["featurePyramid.conv0aa.0.weight"] == "feature_net.layers.0.weight"
    assert RELEASED_KEY_MAP["featurePyramid.conv0bh.0.bias"] == "feature_net.layers.16.bias"
    assert RELEASED_KEY_MAP["cost_reg_refine.conv4a.bn.running_var"] == (
        "regularizer.conv4a.1.running_var"
    )
    assert RELEASED_KEY_MAP["cost_reg_refine.conv6.0.weight"] == "regularizer.conv6.0.weight"
    assert RELEASED_KEY_MAP["cost_reg_refine.prob0.bias"] == "regularizer.prob0.bias"


@needs_fixtures
def test_fixture_checkpoint_loads_every_tensor_unchanged():
    raw = torch.load(CKPT, weights_only=True)["model"]
    net = CVPMVSNet.from_released_checkpoint(CKPT, levels=2)
    assert not net.training
    assert net.config.legacy == LegacyOptions.all() and net.config.coarse_planes == 48
    sd = net.state_dict()
    for key, value in raw.items():
        assert torch.equal(sd[RELEASED_KEY_MAP[key]], value), key
    z = np.load(FIXTURES / "outputs_160x128_3views_2levels.npz")
    for key in raw:
        assert np.array_equal(sd[RELEASED_KEY_MAP[key]].numpy(), z[f"w/{key}"]), key
    paper = CVPMVSNet.from_released_checkpoint(CKPT, legacy=False)
    assert paper.config.legacy is None


def test_missing_misshapen_and_unknown_keys_name_the_key(tmp_path):
    good = _released_state()
    missing = dict(good)
    del missing["cost_reg_refine.conv2a.bn.running_mean"]
    key = r"'cost_reg_refine\.conv2a\.bn\.running_mean'"
    with pytest.raises(ValueError, match=r"missing key " + key):
        from_released_checkpoint(_save(tmp_path / "missing.ckpt", missing))
    bad_shape = dict(good)
    bad_shape["featurePyramid.conv0bc.0.weight"] = torch.zeros(32, 64, 5, 5)
    with pytest.raises(ValueError, match=r"'featurePyramid\.conv0bc\.0\.weight' has shape"):
        from_released_checkpoint(_save(tmp_path / "shape.ckpt", bad_shape))
    unknown = dict(good)
    unknown["cost_reg_refine.conv7.conv.weight"] = torch.zeros(1)
    with pytest.raises(ValueError, match=r"unknown key 'cost_reg_refine\.conv7\.conv\.weight'"):
        from_released_checkpoint(_save(tmp_path / "unknown.ckpt", unknown))
    with pytest.raises(ValueError, match="unknown key 'feature_net.layers.0.weight'"):
        released_to_cvptools(CVPMVSNet().state_dict())


def test_released_format_variants_and_errors(tmp_path):
    sd = _released_state()
    # DataParallel prefixes and a present optimizer are accepted.
    wrapped = {f"module.{k}": v for k, v in sd.items()}
    opt = {"state": {}, "param_groups": [{"lr": 1e-3, "params": [0, 1]}]}
    a = from_released_checkpoint(_save(tmp_path / "dp.ckpt", wrapped, optimizer=opt))
    b = from_released_checkpoint(_save(tmp_path / "plain.ckpt", sd))
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k])
    assert read_released_checkpoint(tmp_path / "plain.ckpt")[1] == 3
    with pytest.raises(FileNotFoundError):
        from_released_checkpoint(tmp_path / "nope.ckpt")
    torch.save({"weights": sd}, tmp_path / "other.ckpt")
    with pytest.raises(ValueError, match="not a released CVP-MVSNet checkpoint"):
        from_released_checkpoint(tmp_path / "other.ckpt")
    with pytest.raises(ValueError, match="neither a cvptools checkpoint"):
        load_any_checkpoint(tmp_path / "other.ckpt")
    (tmp_path / "junk.ckpt").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_any_checkpoint(tmp_path / "junk.ckpt")


def test_load_any_checkpoint_detects_the_format(tmp_path):
    released = _save(tmp_path / "r.ckpt", _released_state())
    net = load_any_checkpoint(released, legacy=None, levels=2)
    assert net.config.legacy == LegacyOptions.all() and not net.training
    assert load_any_checkpoint(released, legacy=False).config.legacy is None
    ours = tmp_path / "ours.pt"
    CVPMVSNet(CVPConfig(levels=2, coarse_planes=16)).save(ours)
    loaded = load_any_checkpoint(ours, legacy=None)
    assert loaded.config.legacy is None and loaded.config.coarse_planes == 16
    forced = load_any_checkpoint(ours, legacy=True)
    assert forced.config.legacy == LegacyOptions.all() and forced.config.coarse_planes == 16
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, forced.state_dict()[k])


def test_convert_function_round_trip(tmp_path):
    src = _save(tmp_path / "r.ckpt", _released_state(1))
    dst = tmp_path / "out" / "ours.pt"
    convert_released_checkpoint(src, dst, levels=2)
    payload = torch.load(dst, weights_only=True)
    assert set(payload) >= {"config", "state_dict"} and payload["epoch"] == 3
    with pytest.raises(ValueError, match="overwrite the input"):
        convert_released_checkpoint(src, src)


def test_convert_checkpoint_cli_round_trip(tmp_path):
    src = _save(tmp_path / "released.ckpt", _released_state(2))
    dst = tmp_path / "ours.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "cvptools", "convert-checkpoint", str(src), str(dst),
           "--levels", "2"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "551,585 parameters" in res.stdout and "legacy" in res.stdout
    assert not list(tmp_path.glob(".ours.tmp-*"))  # atomic: no temporary left behind
    converted = CVPMVSNet.load(dst).eval()
    direct = from_released_checkpoint(src, levels=2)
    assert converted.config == direct.config
    inp = _small_inputs()
    with torch.no_grad():
        a, b = converted(**inp), direct(**inp)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.confidence, b.confidence)



def test_convert_checkpoint_cli_options(tmp_path, capsys):
    from cvptools.cli import main

    src = _save(tmp_path / "released.ckpt", _released_state(2))
    dst = tmp_path / "ours.pt"
    args = ["convert-checkpoint", str(src), str(dst)]
    assert main(args + ["--levels", "3", "--coarse-planes", "32"]) == 0
    cfg = CVPMVSNet.load(dst).config
    assert (cfg.levels, cfg.coarse_planes, cfg.legacy) == (3, 32, LegacyOptions.all())
    # An existing output is refused without --force; --no-legacy stores paper numerics.
    assert main(args) == 2 and "--force" in capsys.readouterr().err
    assert main(args + ["--no-legacy", "--force"]) == 0
    assert CVPMVSNet.load(dst).config.legacy is None
    assert main(args + ["--force", "--levels", "zero"]) == 2
    assert "--levels" in capsys.readouterr().err
    assert main(["convert-checkpoint", str(tmp_path / "none.ckpt"), str(dst)]) == 2
