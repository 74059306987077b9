"""Reconstruction: the timing reported by resumed runs, and output names that evaluate reads.

The network is randomly initialised and runs at 80x64 (one pyramid level): plumbing only.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.io import savemat

from cvptools.cli import main
from cvptools.data.ply import read_ply, write_ply
from cvptools.pipeline.evaluate import evaluate_point_cloud
from cvptools.pipeline.infer import InferSettings, load_model
from cvptools.pipeline.reconstruct import ReconstructSettings, reconstruct_scene


def test_resumed_reconstruction_reports_the_inference_timing(scene3, random_checkpoint,
                                                             tmp_path):
    net = load_model(random_checkpoint, planes=8)
    settings = ReconstructSettings(InferSettings(num_views=2, size=(64, 80), progress=False,
                                                 weights_name=str(random_checkpoint)))
    metrics = tmp_path / "scene3" / "metrics.json"
    first = reconstruct_scene(scene3, tmp_path, net, settings)
    spv = first.inference.seconds / 3  # truth: the network time of the run that computed them
    m1 = json.loads(metrics.read_text())
    assert m1["views_computed"] == 3 and m1["seconds_per_view"] == pytest.approx(spv)
    assert m1["timing_source"] == "this run"

    # Every view resumed: the number is still that of the run that computed the views.
    second = reconstruct_scene(scene3, tmp_path, net, settings)
    m2 = json.loads(metrics.read_text())
    assert m2["views_computed"] == 0 and m2["views_skipped"] == 3
    assert m2["seconds_per_view"] == pytest.approx(spv)
    assert m2["timing_source"] == "earlier run (infer.json)"
    assert second.seconds_per_view == pytest.approx(spv)

    # No run recorded a timing (an infer.json of an older version): null, and why.
    meta_path = tmp_path / "scene3" / "infer.json"
    meta = json.loads(meta_path.read_text())
    del meta["timing"]
    meta_path.write_text(json.dumps(meta))
    reconstruct_scene(scene3, tmp_path, net, settings)
    m3 = json.loads(metrics.read_text())
    assert m3["seconds_per_view"] is None and m3["timing_source"] == "unknown"


def _fake_dtu(root: Path, gt: np.ndarray, recon: np.ndarray) -> Path:
    """DTU evaluation data of scan 1: ``gt`` as stl, every point observed and above plane."""
    write_ply(root / "Points" / "stl" / "stl001_total.ply", gt)
    pts = np.concatenate([gt, recon])
    lo, res = pts.min(0) - 10.0, 10.0
    shape = np.ceil((pts.max(0) + 10.0 - lo) / res).astype(int) + 1
    (root / "ObsMask").mkdir(parents=True)
    savemat(root / "ObsMask" / "ObsMask1_10.mat",
            {"ObsMask": np.ones(shape, np.uint8), "BB": np.stack([lo, lo + res * (shape - 1)]),
             "Res": np.array([[res]])})
    savemat(root / "ObsMask" / "Plane1.mat", {"P": np.array([[0.0], [0.0], [0.0], [1.0]])})
    return root


def test_reconstruct_output_is_evaluated_with_default_flags(scene3, random_checkpoint,
                                                            tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(scene3, data / "scan1")  # a DTU-named scene
    out = tmp_path / "out"
    assert main(["reconstruct", str(data), "--out", str(out), "--weights",
                 str(random_checkpoint), "--views", "2", "--planes", "8", "--size", "80x64",
                 "--no-eval", "--quiet"]) == 0
    ply = out / "scan1.ply"
    gt = read_ply(data / "scan1" / "points.ply")["xyz"]
    dtu = _fake_dtu(tmp_path / "dtu", gt, read_ply(ply)["xyz"])
    capsys.readouterr()
    assert main(["evaluate", "--dtu-root", str(dtu), "--recon-dir", str(out), "--scans", "1",
                 "--json", str(tmp_path / "dtu.json")]) == 0
    got = json.loads((tmp_path / "dtu.json").read_text())["dtu"]["scans"]["1"]
    # Truth: the same cloud evaluated directly (all observed, nothing below the plane).
    want = evaluate_point_cloud(ply, dtu / "Points" / "stl" / "stl001_total.ply").summary()
    assert got["num_recon"] == want["num_recon"] == len(read_ply(ply)["xyz"])
    assert got["num_gt"] == want["num_gt"] == len(gt)
    for k in ("accuracy", "completeness", "fscore"):
        if want[k] != want[k]:  # NaN (an empty cloud from the random network) -> null
            assert got[k] is None
        else:
            assert got[k] == pytest.approx(want[k])


@pytest.mark.parametrize("kwargs, argument", [
    (dict(infer=5), "infer must be an InferSettings"),
    (dict(fusion="dtu"), "fusion must be None or a FusionParams"),
    (dict(evaluate="yes"), "evaluate must be True or False"),
    (dict(threshold=0), "threshold must be > 0"),
    (dict(dtu_eval=3), "dtu_eval must be None or a folder"),
])
def test_reconstruct_settings_name_the_field(kwargs, argument):
    with pytest.raises(ValueError) as info:
        ReconstructSettings(**kwargs)
    msg = str(info.value)
    assert msg.startswith(argument) and "--" not in msg, msg
    assert ReconstructSettings(threshold=2).threshold == 2.0


def test_reconstruct_scene_refuses_infer_settings_in_place_of_its_own(scene3, tmp_path):
    with pytest.raises(TypeError, match="settings must be a ReconstructSettings"):
        reconstruct_scene(scene3, tmp_path, None, InferSettings())
