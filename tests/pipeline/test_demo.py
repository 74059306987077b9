"""The demo: every output of a (random-weights) run, its picture and its missing-weights line."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cvptools.data.io import read_image
from cvptools.data.scene import MVSScene
from cvptools.pipeline.demo import DemoSettings, render_cloud, run_demo
from cvptools.pipeline.fuse import FuseSettings, fuse_depth_maps, fusion_params
from cvptools.pipeline.infer import bundled_weights_path


def test_demo_writes_everything(random_checkpoint, tmp_path):
    # 80x64 keeps it fast (one pyramid level); random weights: plumbing, not accuracy.
    lines = []
    settings = DemoSettings(size=(80, 64), num_views=3, views_per_ref=2, planes=8,
                            device="cpu", progress=False)
    m = run_demo(tmp_path, random_checkpoint, settings, log=lines.append)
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
    m2 = run_demo(tmp_path, random_checkpoint, settings, log=lines.append)
    assert m2["views_computed"] == 0 and m2["views_skipped"] == 3
    # ... and reports the inference speed of the run that computed the views.
    assert saved["seconds_per_view"] > 0 and saved["timing_source"] == "this run"
    assert m2["seconds_per_view"] == pytest.approx(saved["seconds_per_view"])
    assert m2["timing_source"] == "earlier run (infer.json)"


def test_render_of_a_fused_cloud_shows_the_scene(scene8, tmp_path, gt_fusion_input):
    src = gt_fusion_input(scene8, tmp_path / "in")
    fuse_depth_maps(src, tmp_path / "c.ply", fusion_params("synthetic"),
                    FuseSettings(progress=False), view_ids=[0, 1])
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


@pytest.mark.parametrize("kwargs, argument", [
    (dict(size=(0, 64)), "size must be (width, height)"),
    (dict(size=80), "size must be (width, height)"),
    (dict(num_views=1), "num_views must be an int >= 2"),
    (dict(views_per_ref=1), "views_per_ref must be an int >= 2"),
    (dict(planes=7), "planes must be an even int >= 2"),
    (dict(device=None), "device must be"),
    (dict(threshold=-1.0), "threshold must be a number > 0"),
    (dict(overwrite="no"), "overwrite must be True or False"),
])
def test_demo_settings_name_the_field(kwargs, argument):
    with pytest.raises(ValueError) as info:
        DemoSettings(**kwargs)
    msg = str(info.value)
    assert msg.startswith(argument) and "--" not in msg, msg


def test_demo_without_bundled_weights_names_the_argument(tmp_path, monkeypatch):
    import cvptools.pipeline.demo as demo

    monkeypatch.setattr(demo, "bundled_weights_path", lambda: tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError) as info:
        run_demo(tmp_path / "out", None, DemoSettings(progress=False))
    assert "weights=" in str(info.value) and "--" not in str(info.value)
    assert not (tmp_path / "out").exists()
