"""DTU evaluation of a folder of reconstructions: which file name is read for a scan.

Hand-made clouds with known offsets: the GT is a 4 mm square grid (0.5 mm step, nothing
removed by the 0.2 mm reduction) and each candidate file is the GT shifted along z by its own
amount, so the accuracy (= the shift) tells which file was evaluated.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.io import savemat

from cvptools.cli import main
from cvptools.data.ply import write_ply
from cvptools.pipeline.evaluate import DTU_PATTERNS, evaluate_dtu

SHIFT = {"scan1.ply": 0.1, "mvsnet001_l3.ply": 0.3}


def _grid() -> np.ndarray:
    g = np.arange(0.0, 4.0 + 1e-9, 0.5)
    X, Y = np.meshgrid(g, g, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)


@pytest.fixture
def dtu_root(tmp_path) -> Path:
    """DTU evaluation data of scan 1: the grid as stl, everything observed and above plane."""
    root = tmp_path / "dtu"
    write_ply(root / "Points" / "stl" / "stl001_total.ply", _grid())
    (root / "ObsMask").mkdir(parents=True)
    savemat(root / "ObsMask" / "ObsMask1_10.mat",
            {"ObsMask": np.ones((15, 15, 15), np.uint8),
             "BB": np.array([[-5.0, -5, -5], [9.0, 9, 9]]), "Res": np.array([[1.0]])})
    savemat(root / "ObsMask" / "Plane1.mat", {"P": np.array([[0.0], [0.0], [0.0], [1.0]])})
    return root


def _recon(folder: Path, *names: str) -> Path:
    for name in names:
        write_ply(folder / name, _grid() + [0.0, 0.0, SHIFT[name]])
    return folder


def test_default_reads_what_reconstruct_writes_then_the_dtu_name(dtu_root, tmp_path):
    assert DTU_PATTERNS[0].format(scan=1) == "scan1.ply"  # = cvptools reconstruct's OUT/scan1.ply
    only_ours = _recon(tmp_path / "a", "scan1.ply")
    r = evaluate_dtu(only_ours, dtu_root, [1])
    assert r["scans"][1]["accuracy"] == pytest.approx(0.1)
    assert r["scans"][1]["num_recon"] == len(_grid())
    only_dtu = _recon(tmp_path / "b", "mvsnet001_l3.ply")
    assert evaluate_dtu(only_dtu, dtu_root, [1])["scans"][1]["accuracy"] == pytest.approx(0.3)
    both = _recon(tmp_path / "c", "scan1.ply", "mvsnet001_l3.ply")
    assert evaluate_dtu(both, dtu_root, [1])["scans"][1]["accuracy"] == pytest.approx(0.1)
    # One explicit pattern: only that name.
    r = evaluate_dtu(both, dtu_root, [1], pattern="mvsnet{scan:03d}_l3.ply")
    assert r["scans"][1]["accuracy"] == pytest.approx(0.3)
    with pytest.raises(FileNotFoundError, match="mvsnet001_l3.ply"):
        evaluate_dtu(only_ours, dtu_root, [1], pattern="mvsnet{scan:03d}_l3.ply")


def test_missing_reconstruction_and_bad_patterns(dtu_root, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"scan 1 \(tried scan1.ply, mvsnet001_l3.ply"):
        evaluate_dtu(tmp_path / "empty", dtu_root, [1])
    with pytest.raises(ValueError, match="pattern"):
        evaluate_dtu(tmp_path / "empty", dtu_root, [1], pattern="{}.ply")
    with pytest.raises(ValueError, match="pattern"):
        evaluate_dtu(tmp_path / "empty", dtu_root, [1], pattern=[])


def test_cli_default_pattern_reads_reconstruct_output(dtu_root, tmp_path, capsys):
    out = _recon(tmp_path / "out", "scan1.ply")
    args = ["evaluate", "--dtu-root", str(dtu_root), "--recon-dir", str(out), "--scans", "1",
            "--json", str(tmp_path / "dtu.json")]
    assert main(args) == 0
    assert "scan1" in capsys.readouterr().out
    saved = json.loads((tmp_path / "dtu.json").read_text())["dtu"]
    assert saved["scans"]["1"]["accuracy"] == pytest.approx(0.1)
    # The DTU name stays available through --pattern.
    _recon(out, "mvsnet001_l3.ply")
    assert main(args + ["--pattern", "mvsnet{scan:03d}_l3.ply"]) == 0
    saved = json.loads((tmp_path / "dtu.json").read_text())["dtu"]
    assert saved["scans"]["1"]["accuracy"] == pytest.approx(0.3)


def test_missing_reconstruction_names_the_argument_and_the_cli_its_flag(dtu_root, tmp_path,
                                                                         capsys):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError) as info:
        evaluate_dtu(tmp_path / "empty", dtu_root, [1])
    assert "pattern=" in str(info.value) and "--" not in str(info.value)
    assert main(["evaluate", "--dtu-root", str(dtu_root), "--recon-dir",
                 str(tmp_path / "empty"), "--scans", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--pattern)" in err and "pattern=" not in err, err


def test_progress_bar_counts_the_stages_and_leaves_the_metrics_alone(dtu_root, tmp_path,
                                                                     capsys):
    rec = _recon(tmp_path / "rec", "scan1.ply")
    quiet = evaluate_dtu(rec, dtu_root, [1])
    capsys.readouterr()
    shown = evaluate_dtu(rec, dtu_root, [1], progress=True)
    err = capsys.readouterr().err
    # reduce, accuracy, completeness: the bar ends full and stays on screen.
    assert "evaluate scan1.ply" in err and "3/3" in err
    assert shown == quiet
    assert shown["scans"][1]["accuracy"] == pytest.approx(SHIFT["scan1.ply"])


def test_cli_scene_of_a_dtu_scan_names_the_dtu_flags(tmp_path, capsys):
    rec = _recon(tmp_path / "rec", "scan1.ply")
    scan = tmp_path / "dtu_test" / "scan1"
    (scan / "images").mkdir(parents=True)
    assert main(["evaluate", "--ply", str(rec / "scan1.ply"), "--scene", str(scan)]) == 2
    err = capsys.readouterr().err
    assert "--dtu-root" in err and "--scans 1" in err and "stl001_total.ply" in err
    assert main(["evaluate", "--ply", str(rec / "scan1.ply"), "--scene", str(tmp_path)]) == 2
    assert "--gt GT.ply" in capsys.readouterr().err


def test_cli_quiet_and_json_path(dtu_root, tmp_path, capsys):
    rec = _recon(tmp_path / "rec", "scan1.ply")
    out = tmp_path / "m.json"
    assert main(["evaluate", "--dtu-root", str(dtu_root), "--recon-dir", str(rec), "--scans",
                 "1", "--quiet", "--json", str(out)]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and f"metrics -> {out}" in cap.out
    assert json.loads(out.read_text())["dtu"]["scans"]["1"]["accuracy"] == pytest.approx(0.1)
