"""``cvptools train`` and ``python -m cvptools.train``: same flags, outputs, user errors."""

from __future__ import annotations

import csv
import json

from train_helpers import tiny_flags

from cvptools.cli import build_parser as cli_parser
from cvptools.models.cvp import CVPMVSNet
from cvptools.train import build_parser as module_parser
from cvptools.train import main as module_main
from cvptools.training.config import TrainConfig


def _options(parser):
    return sorted(s for a in parser._actions for s in a.option_strings)


def test_both_entry_points_accept_the_same_flags():
    sub = next(a for a in cli_parser()._actions if getattr(a, "choices", None)
               and "train" in a.choices).choices["train"]
    assert _options(sub) == _options(module_parser())
    fields = {"--" + f.replace("_", "-") for f in TrainConfig().to_dict()}
    assert fields <= set(_options(sub))
    for a in sub._actions:  # every flag documents itself
        assert a.help, a.option_strings


def test_cli_run_writes_every_output(tmp_path, capsys):
    from cvptools.cli import main

    out = tmp_path / "run"
    rc = main(["train", "--out", str(out), "--no-progress",
               *tiny_flags(epochs=2, max_steps_per_epoch=2, thresholds=(0.5, 8.0))])
    assert rc == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["epochs"] == 2 and cfg["thresholds"] == [0.5, 8.0]
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["kind"] for r in rows] == ["train", "train", "val"] * 2
    val = rows[2]
    assert float(val["within_0.5"]) <= float(val["within_8"]) <= 1.0
    assert float(val["mae"]) > 0 and int(val["pixels"]) == 2 * 32 * 40
    for name in ("last.pt", "best.pt", "epoch_001.pt", "epoch_002.pt", "model.pt"):
        assert (out / name).is_file(), name
    assert list((out / "tb").glob("events.out.tfevents.*"))
    net = CVPMVSNet.load(out / "model.pt")
    assert net.config.levels == 2 and net.config.residual_hypotheses == 4
    err = capsys.readouterr().err
    assert "epoch 2/2" in err and "val mae" in err


def test_user_errors_are_one_line(tmp_path, capsys):
    rc = module_main(["--out", str(tmp_path / "a"), *tiny_flags(precision="amp")])
    assert rc == 2 and "needs CUDA" in capsys.readouterr().err
    rc = module_main(["--out", str(tmp_path / "b"), *tiny_flags(batch_size=3, accumulate=2)])
    assert rc == 2 and "divisible" in capsys.readouterr().err
    rc = module_main(["--out", str(tmp_path / "c"), "--resume"])
    assert rc == 2 and "no checkpoint" in capsys.readouterr().err
    rc = module_main(["--out", str(tmp_path / "d"), "--dataset", "dtu"])
    assert rc == 2 and "data_root" in capsys.readouterr().err


def test_config_errors_name_the_flags_given(tmp_path, capsys):
    rc = module_main(["--out", str(tmp_path / "a"), *tiny_flags(num_views=1)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "--num-views must be >= 2" in err, err
    # A field from a --config file keeps its name: no flag was given for it.
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"num_views": 1}))
    i = tiny_flags().index("--num-views")
    flags = tiny_flags()[:i] + tiny_flags()[i + 2:]
    rc = module_main(["--out", str(tmp_path / "b"), "--config", str(cfg), *flags])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("cvptools train: error: num_views must be >= 2"), err
