"""The range check: exact synthetic depth is plausible, a range nearer than the scene is not.

Truth: the synthetic scenes' depths are exact ray-cast values (cvptools.data.synthetic), and a
depth range entirely nearer than the scene (``[0.3, 0.6] * depth_min``) cannot hold the true
depth of any pixel, so the network's depth there is wrong wherever it is confident.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from cvptools.data.io import read_cam_txt, read_pfm, write_cam_txt, write_image
from cvptools.data.scene import MVSScene
from cvptools.geometry.camera import Camera
from cvptools.pipeline.infer import InferSettings, bundled_weights_path, infer_scene, load_model
from cvptools.pipeline.plausibility import (
    RATIO_THRESHOLD,
    depth_sharpness,
    range_plausibility,
    scene_verdict,
)

#: Text of the scene warning of :func:`infer_scene` (not of the network's end-plane check).
WARNING = r"depth range may not bracket the scene: in \d+ of \d+ checked views"

needs_weights = pytest.mark.skipif(not bundled_weights_path().is_file(),
                                   reason="bundled weights not installed")


def _inputs(scene_dir: Path, ref: int = 0):
    """``(ref_image, ref_cam, gt_depth, src_images, src_cams)`` of a scene, float32."""
    scene = MVSScene(scene_dir)
    s = scene.sample(ref, scene.num_views - 1)
    imgs, K, E = s["images"], s["intrinsics"].float(), s["extrinsics"].float()
    h, w = imgs.shape[-2:]
    cams = [Camera(K[i:i + 1], E[i:i + 1], h, w) for i in range(len(K))]
    images = [imgs[i:i + 1] for i in range(len(K))]
    return images[0], cams[0], s["depth"][None].float(), images[1:], cams[1:]


def _copy_scene(src: Path, dst: Path, depth_scale: tuple[float, float] | None = None,
                grey: bool = False) -> Path:
    """A copy of a scene with the cams' depth range scaled from ``depth_min`` (``(a, b)`` ->
    ``[a * depth_min, b * depth_min]``) and / or every image a constant grey."""
    shutil.copytree(src, dst)
    for cam_path in sorted((dst / "cams").glob("*_cam.txt")):
        cam = read_cam_txt(cam_path)
        if depth_scale is not None:
            lo, hi = (f * cam.depth_min for f in depth_scale)
            write_cam_txt(cam_path, cam.intrinsics, cam.extrinsics, lo,
                          (hi - lo) / cam.num_depth, cam.num_depth, hi)
    if grey:
        for img in sorted((dst / "images").glob("*.png")):
            h, w = MVSScene(dst).image_size()
            write_image(img, np.full((h, w, 3), 0.5, dtype=np.float32))
    return dst


def _range_warnings(record) -> list[str]:
    import re

    return [str(w.message) for w in record if re.search(WARNING, str(w.message))]


# ------------------------------------------------------------------------------ the function
def test_exact_depth_is_plausible_and_a_wrong_one_is_not(scene3):
    ref_img, ref, gt, srcs, cams = _inputs(scene3)
    good = range_plausibility(ref_img, ref, gt, srcs, cams)
    assert good.verdict == "plausible"
    assert good.ratio < RATIO_THRESHOLD
    assert good.textured_share > 0.3 and good.voting_pixels == round(good.textured_share
                                                                     * gt.numel())
    # A depth map of noise around the truth (+-10%): not at a photometric minimum.
    gen = torch.Generator().manual_seed(0)
    noisy = gt * (1 + 0.1 * (2 * torch.rand(gt.shape, generator=gen) - 1))
    bad = range_plausibility(ref_img, ref, noisy, srcs, cams)
    assert bad.verdict == "implausible" and bad.ratio >= RATIO_THRESHOLD
    assert bad.ratio > good.ratio + 0.3  # clearly apart, not both at the threshold


def test_sharpness_ratio_is_one_where_pixels_do_not_vote(scene3):
    ref_img, ref, gt, srcs, cams = _inputs(scene3)
    depth = gt.clone()
    depth[:, :, :40] = 0  # invalid depth: no vote
    ratio, votes = depth_sharpness(ref_img, ref, depth, srcs, cams)
    assert not votes[:, :, :40].any() and bool((ratio[~votes] == 1).all())
    assert votes.any()
    # A threshold above every gradient: nothing votes, the view is undetermined.
    _, none = depth_sharpness(ref_img, ref, gt, srcs, cams, min_gradient=10.0)
    assert not none.any()
    r = range_plausibility(ref_img, ref, gt, srcs, cams, min_gradient=10.0)
    assert r.verdict == "undetermined" and math.isnan(r.ratio) and r.voting_pixels == 0
    assert r.to_dict()["ratio"] is None


def test_constant_grey_images_are_undetermined(scene3):
    ref_img, ref, gt, srcs, cams = _inputs(scene3)
    grey = torch.full_like(ref_img, 0.5)
    r = range_plausibility(grey, ref, gt, [torch.full_like(s, 0.5) for s in srcs], cams)
    assert r.verdict == "undetermined" and r.textured_share == 0.0


def test_scene_verdict_needs_a_majority():
    p, i, u = "plausible", "implausible", "undetermined"
    assert scene_verdict([i, i, p]) == "implausible"
    assert scene_verdict([i, p]) == "undetermined"
    assert scene_verdict([i, u, u]) == "undetermined"
    assert scene_verdict([p, p, u]) == "plausible"
    assert scene_verdict([]) == "undetermined"
    with pytest.raises(ValueError, match=r"^verdicts\[1\] must be one of"):
        scene_verdict([p, "fine"])


@pytest.mark.parametrize("kwargs, match", [
    ({"step": 0.0}, "^step must be in"),
    ({"step": 1.5}, "^step must be in"),
    ({"min_gradient": -1.0}, "^min_gradient must be >= 0"),
    ({"ratio_threshold": 0.0}, "^ratio_threshold must be > 0"),
    ({"min_textured_share": 2.0}, "^min_textured_share must be in"),
    ({"reduce": "max"}, "^reduce must be one of"),
])
def test_bad_arguments_are_named(scene3, kwargs, match):
    ref_img, ref, gt, srcs, cams = _inputs(scene3)
    with pytest.raises(ValueError, match=match):
        range_plausibility(ref_img, ref, gt, srcs, cams, **kwargs)


def test_one_reference_view_only(scene3):
    ref_img, ref, gt, srcs, cams = _inputs(scene3)
    with pytest.raises(ValueError, match="^ref_image must have shape \\(1, C, H, W\\)"):
        range_plausibility(ref_img[0], ref, gt, srcs, cams)


# ------------------------------------------------------------------------------ inference
@needs_weights
def test_infer_warns_once_when_the_range_is_too_near(scene3, tmp_path):
    near = _copy_scene(scene3, tmp_path / "near", depth_scale=(0.3, 0.6))
    net = load_model()
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        r = infer_scene(near, tmp_path / "out", net, InferSettings(num_views=3, progress=False),
                        view_ids=[0, 1])
    found = _range_warnings(record)
    assert len(found) == 1, [str(w.message) for w in record]
    cam = read_cam_txt(near / "cams" / "00000000_cam.txt")
    assert str(near) in found[0] and f"{cam.depth_min:g}" in found[0]
    assert "cam.txt" in found[0] and "colmap2mvs" in found[0]
    assert {v: c.verdict for v, c in r.range_checks.items()} == {0: "implausible",
                                                                 1: "implausible"}
    # The depth really is wrong: the check is not crying wolf.
    gt = read_pfm(scene3 / "depths" / "00000000.pfm")
    est = read_pfm(r.out_dir / "depth_est" / "00000000.pfm")
    assert np.median(np.abs(est - gt)[gt > 0]) > 100  # mm
    meta = json.loads((r.out_dir / "infer.json").read_text())
    assert meta["range_check"]["scene"] == "implausible"
    assert set(meta["range_check"]["views"]) == {"0", "1"}


@needs_weights
def test_true_range_gives_no_warning_and_the_check_changes_no_depth(scene3, tmp_path):
    net = load_model()
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        on = infer_scene(scene3, tmp_path / "on", net,
                         InferSettings(num_views=3, progress=False), view_ids=[0])
    assert not _range_warnings(record)
    assert on.range_checks[0].verdict == "plausible"
    assert on.range_checks[0].ratio < RATIO_THRESHOLD
    meta = json.loads((on.out_dir / "infer.json").read_text())
    assert meta["range_check"]["views"]["0"]["verdict"] == "plausible"
    off = infer_scene(scene3, tmp_path / "off", net,
                      InferSettings(num_views=3, progress=False, range_check=False),
                      view_ids=[0])
    assert off.range_checks == {}
    assert "range_check" not in json.loads((off.out_dir / "infer.json").read_text())
    for kind in ("depth_est", "confidence"):
        a = read_pfm(on.out_dir / kind / "00000000.pfm")
        b = read_pfm(off.out_dir / kind / "00000000.pfm")
        assert np.array_equal(a, b)


@needs_weights
def test_grey_scene_is_undetermined_and_does_not_warn(scene3, tmp_path):
    grey = _copy_scene(scene3, tmp_path / "grey", grey=True)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        r = infer_scene(grey, tmp_path / "out", load_model(),
                        InferSettings(num_views=3, progress=False), view_ids=[0])
    assert not _range_warnings(record)
    assert r.range_checks[0].verdict == "undetermined"


def test_resume_keeps_earlier_verdicts_and_overwrite_drops_them(scene3, tmp_path,
                                                                random_checkpoint):
    net = load_model(random_checkpoint, planes=8)
    settings = InferSettings(num_views=2, progress=False, weights_name=str(random_checkpoint))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a random network's depth may well be implausible
        infer_scene(scene3, tmp_path, net, settings, view_ids=[0])
        infer_scene(scene3, tmp_path, net, settings, view_ids=[0, 1])
        views = json.loads((tmp_path / scene3.name / "infer.json").read_text())
        assert set(views["range_check"]["views"]) == {"0", "1"}
        import dataclasses

        again = dataclasses.replace(settings, overwrite=True)
        infer_scene(scene3, tmp_path, net, again, view_ids=[1])
    views = json.loads((tmp_path / scene3.name / "infer.json").read_text())["range_check"]
    assert set(views["views"]) == {"1"}


def test_cli_flag_turns_the_check_off():
    from cvptools.commands.infer import add_input_arguments, settings_from_args

    p = argparse.ArgumentParser()
    p.add_argument("--weights", default=None)
    add_input_arguments(p)
    assert settings_from_args(p.parse_args([])).range_check is True
    assert settings_from_args(p.parse_args(["--no-range-check"])).range_check is False
    with pytest.raises(ValueError, match="^range_check must be True or False"):
        InferSettings(range_check=1)
