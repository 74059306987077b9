"""The demo: every output of a (random-weights) run, its picture and its missing-weights line."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cvptools.data.io import read_image
from cvptools.data.scene import MVSScene
from cvptools.pipeline.demo import render_cloud, run_demo
from cvptools.pipeline.fuse import fuse_depth_maps, fusion_params
from cvptools.pipeline.infer import bundled_weights_path


def test_demo_writes_everything(random_checkpoint, tmp_path):
    # 80x64 keeps it fast (one pyramid level); random weights: plumbing, not accuracy.
    lines = []
    m = run_demo(tmp_path, random_checkpoint, size=(80, 64), num_views=3, views_per_ref=2,
                 planes=8, device="cpu", progress=False, log=lines.append)
    text = "\n".join(lines)
    assert "MAE [mm]" in text and "f-score@2mm" in text
    name = "demo_31337"
    for p in (f"scene/{name}/points.ply", f"scene/{name}/scene.json", f"recon/{name}.ply",
              f"recon/{name}/depth_est/00000002.pfm", f"recon/{name}/confidence/00000000.pfm",
              f"recon/{name}/metrics.json", "pointcloud.png", "metrics.json"):
        assert (tmp_path / p).is_file(), p
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 31337 and saved["views_computed"] == 3
    assert saved["depth"]["valid_pixels"] > 0 and m["picture"].endswith("pointcloud.png")
    # A second run reuses the scene and the finished views.
    m2 = run_demo(tmp_path, random_checkpoint, size=(80, 64), num_views=3, views_per_ref=2,
                  planes=8, device="cpu", progress=False, log=lines.append)
    assert m2["views_computed"] == 0 and m2["views_skipped"] == 3
    # ... and reports the inference speed of the run that computed the views.
    assert saved["seconds_per_view"] > 0 and saved["timing_source"] == "this run"
    assert m2["seconds_per_view"] == pytest.approx(saved["seconds_per_view"])
    assert m2["timing_source"] == "earlier run (infer.json)"


def test_render_of_a_fused_cloud_shows_the_scene(scene8, tmp_path, gt_fusion_input):
    src = gt_fusion_input(scene8, tmp_path / "in")
    fuse_depth_maps(src, tmp_path / "c.ply", fusion_params("synthetic"), view_ids=[0, 1],
                    progress=False)
    cam = MVSScene(scene8).load_camera(0)
    render_cloud(tmp_path / "c.ply", tmp_path / "c.png", view=cam, window_size=(320, 256))
    img = read_image(tmp_path / "c.png")
    assert img.shape == (256, 320, 3)
    # Seen from view 0 the cloud covers most of the picture and carries the image colours.
    covered = (img < 0.98).any(2).mean()
    assert covered > 0.5, covered
    ref = read_image(scene8 / "images" / "00000000.png")
    assert abs(img.mean() - ref.mean()) < 0.15


@pytest.mark.skipif(bundled_weights_path().is_file(), reason="the bundled weights exist")
def test_demo_without_bundled_weights_fails_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cvptools", "demo", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert "bundled weights" in r.stderr and "--weights" in r.stderr
    assert not np.any([p.is_file() for p in tmp_path.rglob("*")])  # nothing written
