"""``cvptools reconstruct``: a COLMAP workspace is named as such (with the conversion to
run), and the report says where the clouds went and in which units."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import pytest

from cvptools.cli import main
from cvptools.commands.reconstruct import colmap_workspace_hint, print_reports


def _model(folder: Path, ext: str = "bin") -> None:
    folder.mkdir(parents=True)
    for name in ("cameras", "images", "points3D"):
        (folder / f"{name}.{ext}").write_bytes(b"")


@pytest.mark.parametrize("model, images", [("sparse/0", "images"), ("sparse", "images"),
                                           ("dense/sparse", "dense/images")])
def test_colmap_workspace_is_named_with_the_conversion(tmp_path, capsys, model, images):
    ws = tmp_path / "ws"
    (ws / "images").mkdir(parents=True)
    _model(ws / model, "txt" if model == "sparse" else "bin")
    hint = colmap_workspace_hint(ws)
    assert f"cvptools colmap2mvs {ws / model} {ws / images} SCENE" in hint
    assert main(["reconstruct", str(ws), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "COLMAP workspace" in err and "cvptools colmap2mvs" in err
    assert err.count("\n") == 1  # one line
    assert not (tmp_path / "out").exists()


def test_a_model_folder_itself_is_recognised(tmp_path):
    _model(tmp_path / "m")
    assert "colmap2mvs " + str(tmp_path / "m") + " IMAGES_DIR SCENE" in colmap_workspace_hint(
        tmp_path / "m")


def test_other_folders_get_no_hint(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    (tmp_path / "sparse").mkdir()  # no model files in it
    assert colmap_workspace_hint(tmp_path) is None
    assert main(["reconstruct", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "pair.txt missing" in err and "colmap2mvs" not in err


def _report(ply, points, depth=None, cloud=None, spv=1.5):
    return SimpleNamespace(ply=Path(ply), num_points=points, depth=depth, cloud=cloud,
                           seconds_per_view=spv)


def test_report_names_each_cloud_and_the_units(tmp_path, capsys):
    (tmp_path / "metrics.json").write_text("{}")
    reports = {
        "a": _report(tmp_path / "a.ply", 12, {"mae": 1.25, "within_1": 0.5, "within_2": 0.75},
                     {"accuracy": 0.5, "completeness": 0.25, "overall": 0.375,
                      "fscore": 0.5}),
        "b": _report(tmp_path / "b.ply", 7, spv=math.nan),
    }
    print_reports(reports, threshold=2.0, out_root=tmp_path)
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"a: 12 points -> {tmp_path / 'a.ply'}"
    assert out[1] == f"b: 7 points -> {tmp_path / 'b.ply'}"
    head = out[2]
    for col in ("infer [s/view]", "depth MAE [u]", "<1u [%]", "acc [u]", "f@2u [%]"):
        assert col in head
    a = out[3].split()
    assert a == ["a", "12", "1.50", "1.25", "50.0", "75.0", "0.500", "0.250", "0.375", "50.0"]
    assert out[4].split() == ["b", "7", *["-"] * 8]  # no timing, no ground truth
    assert out[5].startswith("u: the scene's unit (mm for DTU")
    assert out[6] == f"metrics -> {tmp_path / 'metrics.json'}"
