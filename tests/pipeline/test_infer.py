"""Scene inference: input planning, scene discovery, ranks, resumption, every promised file.

The network is randomly initialised (the bundled weights are tested, when installed, in
``test_bundled_weights_accuracy``): these tests check the plumbing, not the depth quality.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cvptools.cli import main
from cvptools.data.io import read_cam_txt, read_image, read_pair_txt, read_pfm
from cvptools.geometry.camera import Camera
from cvptools.pipeline.infer import (
    InferSettings,
    bundled_weights_path,
    discover_scenes,
    infer_scene,
    load_model,
    plan_input,
    view_finished,
    view_paths,
)


# ------------------------------------------------------------------------------ planning
def test_plan_input_centre_and_top_left_crops():
    p = plan_input(130, 167, levels=2)  # 2^2 = 4: 128 x 164
    assert p.crop == (1, 1, 128, 164) and p.levels == 2 and p.resized == (130, 167)
    assert plan_input(130, 167, levels=2, crop="top-left").crop == (0, 0, 128, 164)
    # Auto levels as in the paper: 1600x1200 -> 5 levels, cropped to 1600x1184, centred.
    auto = plan_input(1200, 1600)
    assert auto.levels == 5 and auto.crop == (8, 0, 1184, 1600)
    with pytest.raises(ValueError, match="too small for 5 pyramid levels"):
        plan_input(24, 40, levels=5)
    with pytest.raises(ValueError, match=r"^size must be at least 16 px a side .* \(12, 40\)"):
        plan_input(12, 40, levels=1)
    with pytest.raises(ValueError, match="^crop must be one of"):
        plan_input(128, 160, crop="middle")


def test_plan_input_intrinsics_follow_resize_then_crop():
    K = torch.tensor([[300.0, 0.5, 80.2], [0, 310.0, 61.7], [0, 0, 1]], dtype=torch.float64)
    p = plan_input(128, 160, size=(70, 90), levels=2)
    assert p.resized == (70, 90) and p.crop == (1, 1, 68, 88)
    expect = Camera(K[None], torch.eye(4, dtype=torch.float64)[None], 128, 160).resize(
        70, 90).crop(1, 1, 68, 88).intrinsics[0]
    assert torch.allclose(p.transform_intrinsics(K), expect, atol=1e-12)
    # Half-pixel rule by hand: cx' = s (cx + 0.5) - 0.5 - left.
    sx = 90 / 160
    assert p.transform_intrinsics(K)[0, 2].item() == pytest.approx(sx * (80.2 + 0.5) - 0.5 - 1)


def test_discover_scenes_layouts(tmp_path):
    def scene(path: Path) -> Path:
        path.mkdir(parents=True)
        (path / "pair.txt").write_text("0\n")
        return path

    single = scene(tmp_path / "one" / "scan1")
    assert discover_scenes(single) == [single]
    scene(tmp_path / "one" / "scan4")
    assert [p.name for p in discover_scenes(tmp_path / "one")] == ["scan1", "scan4"]
    fam = scene(tmp_path / "tnt" / "intermediate" / "Family")
    aud = scene(tmp_path / "tnt" / "advanced" / "Auditorium")
    assert discover_scenes(tmp_path / "tnt") == [aud, fam]
    with pytest.raises(FileNotFoundError, match="no such folder"):
        discover_scenes(tmp_path / "missing")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        discover_scenes(tmp_path / "file.txt")
    (tmp_path / "half" / "images").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="pair.txt missing"):
        discover_scenes(tmp_path / "half")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="neither a scene"):
        discover_scenes(tmp_path / "empty")


# ------------------------------------------------------------------------------ inference
@pytest.fixture(scope="module")
def inferred(scene3, random_checkpoint, tmp_path_factory):
    """The 3-view scene inferred by two simulated torchrun ranks."""
    out = tmp_path_factory.mktemp("infer")
    net = load_model(random_checkpoint, planes=8)
    settings = InferSettings(num_views=2, progress=False, weights_name=str(random_checkpoint))
    r0 = infer_scene(scene3, out, net, settings, rank=0, world_size=2)
    r1 = infer_scene(scene3, out, net, settings, rank=1, world_size=2)
    return out, r0, r1


def test_ranks_split_the_views(inferred):
    _, r0, r1 = inferred
    assert r0.computed == [0, 2] and r1.computed == [1]
    assert r0.skipped == r1.skipped == []


def test_every_promised_file(inferred, scene3):
    out, r0, _ = inferred
    d = out / "scene3"
    assert read_pair_txt(d / "pair.txt") == read_pair_txt(scene3 / "pair.txt")
    meta = json.loads((d / "infer.json").read_text())
    assert meta["plan"]["crop"] == [0, 0, 128, 160] and meta["model"]["coarse_planes"] == 8
    assert Path(meta["source"]) == scene3.resolve()
    for vid in range(3):
        f = view_paths(d, vid)
        depth, conf = read_pfm(f["depth"]), read_pfm(f["confidence"])
        assert depth.shape == conf.shape == (128, 160)
        assert np.isfinite(depth).all() and (depth > 0).all()
        assert (conf >= 0).all() and (conf <= 1 + 1e-6).all()
        for key in ("depth_preview", "confidence_preview"):
            assert read_image(f[key]).shape == (128, 160, 3)
        # No resize, no crop: the cameras and images are the scene's own.
        cam, orig = read_cam_txt(f["cam"]), read_cam_txt(scene3 / "cams" / f"{vid:08d}_cam.txt")
        assert np.allclose(cam.intrinsics, orig.intrinsics, atol=1e-12)
        assert np.allclose(cam.extrinsics, orig.extrinsics, atol=1e-12)
        assert (cam.depth_min, cam.depth_max) == pytest.approx((orig.depth_min, orig.depth_max))
        img = read_image(f["image"])
        assert np.abs(img - read_image(scene3 / "images" / f"{vid:08d}.png")).max() < 1.5 / 255
    assert not list(d.rglob(".*tmp*"))  # no temporary file left behind


def test_cli_resumes_and_refuses_changed_settings(inferred, random_checkpoint, capsys):
    out, _, _ = inferred
    scene = Path(json.loads((out / "scene3" / "infer.json").read_text())["source"])
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "scene3" / "depth_est").iterdir()}
    args = ["infer", str(scene), "--out", str(out), "--weights", str(random_checkpoint),
            "--views", "2", "--planes", "8", "--quiet"]
    assert main(args) == 0
    assert "0 views computed, 3 already done" in capsys.readouterr().out
    assert mtimes == {p: p.stat().st_mtime_ns for p in (out / "scene3" / "depth_est").iterdir()}
    assert main(args[:-3] + ["--planes", "16", "--quiet"]) == 2
    assert "other settings (model differ)" in capsys.readouterr().err


def test_reconstruct_cli_fuses_and_evaluates(inferred, random_checkpoint, capsys):
    out, _, _ = inferred
    scene = Path(json.loads((out / "scene3" / "infer.json").read_text())["source"])
    args = ["reconstruct", str(scene.parent), "--out", str(out), "--weights",
            str(random_checkpoint), "--views", "2", "--planes", "8", "--quiet"]
    assert main(args) == 0
    table = capsys.readouterr().out
    assert "scene3" in table and "depth MAE" in table
    ply = out / "scene3.ply"
    assert ply.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0")
    m = json.loads((out / "scene3" / "metrics.json").read_text())
    assert m["views_computed"] == 0 and m["views_skipped"] == 3
    assert m["depth"]["valid_pixels"] > 0 and m["depth"]["mae"] > 0
    assert m["cloud"]["num_gt"] > 0 and m["fusion"]["min_views"] == 2  # synthetic preset
    for name in ("cloud_accuracy.ply", "cloud_completeness.ply"):
        assert (out / "scene3" / "eval" / name).is_file()
    assert "scene3" in json.loads((out / "metrics.json").read_text())["scenes"]


def test_resize_and_crop_reach_the_written_cameras(scene3, random_checkpoint, tmp_path):
    net = load_model(random_checkpoint, planes=8, levels=2)
    r = infer_scene(scene3, tmp_path, net, InferSettings(num_views=2, size=(70, 90),
                                                         progress=False), view_ids=[0])
    assert r.plan.crop == (1, 1, 68, 88) and r.computed == [0]
    f = view_paths(tmp_path / "scene3", 0)
    assert read_pfm(f["depth"]).shape == (68, 88)
    assert read_image(f["image"]).shape == (68, 88, 3)
    orig = read_cam_txt(scene3 / "cams" / "00000000_cam.txt")
    K = torch.from_numpy(orig.intrinsics)
    expect = Camera(K[None], torch.eye(4, dtype=torch.float64)[None], 128, 160).resize(
        70, 90).crop(1, 1, 68, 88).intrinsics[0].numpy()
    assert np.allclose(read_cam_txt(f["cam"]).intrinsics, expect, atol=1e-12)


@pytest.mark.skipif(not bundled_weights_path().is_file(),
                    reason="bundled weights cvptools/weights/cvp_synthetic.pt not installed yet; "
                           "bar: depth mean abs error < 10 mm (about one pixel of disparity) "
                           "and > 50 % of pixels within 4 mm on a held-out 160x128 scene")
def test_bundled_weights_accuracy(scene8, tmp_path):
    from cvptools.pipeline.evaluate import evaluate_depth_dir

    net = load_model(None)
    infer_scene(scene8, tmp_path, net, InferSettings(num_views=5, progress=False))
    m = evaluate_depth_dir(tmp_path / "scene8", scene8)["mean"]
    assert m["mae"] < 10.0, m
    assert m["within_4"] > 0.5, m


def test_distributed_env_and_device(monkeypatch):
    from cvptools.pipeline.infer import distributed_env, resolve_device

    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    assert distributed_env() == (0, 1, 0)
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert distributed_env() == (3, 4, 1)
    monkeypatch.setenv("RANK", "4")
    with pytest.raises(ValueError, match="RANK < WORLD_SIZE"):
        distributed_env()
    assert resolve_device("cpu").type == "cpu"
    with pytest.raises(ValueError, match="^device must be"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")


RELEASED = (Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "official_cvp"
            / "checkpoint_random_seed0.ckpt")


@pytest.mark.skipif(not RELEASED.is_file(), reason="released-format fixture checkpoint absent")
def test_released_checkpoint_with_legacy_numerics(scene3, tmp_path):
    net = load_model(RELEASED, legacy=True)
    assert net.config.legacy is not None and net.config.coarse_planes == 48  # its own count
    r = infer_scene(scene3, tmp_path, net, InferSettings(num_views=3, progress=False,
                                                         weights_name=str(RELEASED)),
                    view_ids=[1])
    assert r.computed == [1]
    depth = read_pfm(view_paths(tmp_path / "scene3", 1)["depth"])
    assert depth.shape == (128, 160) and np.isfinite(depth).all()
    meta = json.loads((tmp_path / "scene3" / "infer.json").read_text())
    assert meta["model"]["legacy"]["variance"] is True
    with pytest.raises(ValueError, match=r"legacy=True needs weights="):
        load_model(None, legacy=True)


# ------------------------------------------------------------------------------ timing
def _timing(out: Path) -> dict | None:
    return json.loads((out / "scene3" / "infer.json").read_text()).get("timing")


def test_resumed_runs_keep_and_merge_the_timing(scene3, random_checkpoint, tmp_path):
    # 64x80 input: one pyramid level, fast. Truth: the InferenceResult.seconds of each run.
    net = load_model(random_checkpoint, planes=8)
    settings = InferSettings(num_views=2, size=(64, 80), progress=False,
                             weights_name=str(random_checkpoint))
    r1 = infer_scene(scene3, tmp_path, net, settings, view_ids=[0])
    t1 = _timing(tmp_path)
    assert t1["views"] == 1 and t1["seconds"] == pytest.approx(r1.seconds)
    assert t1["device"] == "cpu" and t1["world_size"] == 1
    assert r1.computed == [0] and r1.timing_source == "this run" and r1.timing == t1

    # Two more views on the same device: seconds and views add up.
    r2 = infer_scene(scene3, tmp_path, net, settings)
    t2 = _timing(tmp_path)
    assert r2.computed == [1, 2] and r2.skipped == [0]
    assert t2["views"] == 3 and t2["seconds"] == pytest.approx(r1.seconds + r2.seconds)
    assert t2["seconds_per_view"] == pytest.approx((r1.seconds + r2.seconds) / 3)
    assert r2.timing_source == "this run and earlier runs (infer.json)" and r2.timing == t2

    # Nothing left to compute: the timing of the runs that computed the views is kept.
    r3 = infer_scene(scene3, tmp_path, net, settings)
    assert r3.computed == [] and r3.skipped == [0, 1, 2]
    assert _timing(tmp_path) == t2 and r3.timing == t2
    assert r3.timing_source == "earlier run (infer.json)"

    # A previous timing of another device is not mixed in: this run's alone.
    meta_path = tmp_path / "scene3" / "infer.json"
    meta = json.loads(meta_path.read_text())
    meta["timing"]["device"] = "cuda:7"
    meta_path.write_text(json.dumps(meta))
    view_paths(tmp_path / "scene3", 2)["confidence"].unlink()  # view 2 unfinished again
    r4 = infer_scene(scene3, tmp_path, net, settings)
    assert r4.computed == [2] and r4.timing_source == "this run"
    assert _timing(tmp_path)["views"] == 1
    assert _timing(tmp_path)["seconds"] == pytest.approx(r4.seconds)

    # --overwrite: the previous timing (1 view on cpu) is discarded, not merged.
    r5 = infer_scene(scene3, tmp_path, net, dataclasses.replace(settings, overwrite=True),
                     view_ids=[1])
    assert r5.computed == [1] and r5.timing_source == "this run"
    assert _timing(tmp_path)["views"] == 1
    assert _timing(tmp_path)["seconds"] == pytest.approx(r5.seconds)

    # An infer.json without timing (older version) and nothing computed: still none, said so.
    meta = json.loads(meta_path.read_text())
    del meta["timing"]
    meta_path.write_text(json.dumps(meta))
    r6 = infer_scene(scene3, tmp_path, net, settings)
    assert r6.computed == [] and r6.timing is None and r6.timing_source == "unknown"
    assert _timing(tmp_path) is None
    assert "plan" in json.loads(meta_path.read_text())  # the settings are still written


def test_load_model_upsampling_override():
    """The bundled weights select at discontinuities unless asked for the paper's bicubic;
    a bad value names the field before any file is read."""
    assert load_model(None).config.upsampling == "select"
    assert load_model(None, upsampling="bicubic").config.upsampling == "bicubic"
    with pytest.raises(ValueError, match="upsampling"):
        load_model("/nonexistent.pt", upsampling="nearest")


# ------------------------------------------------------------------------------ arguments
@pytest.mark.parametrize("kwargs, field", [
    (dict(num_views=1), "num_views"),
    (dict(num_views=2.5), "num_views"),
    (dict(num_views=True), "num_views"),
    (dict(size=(0, 80)), "size"),
    (dict(size=(2, 2)), "size must be at least 16 px"),
    (dict(size=(80, 15)), "size must be at least 16 px"),
    (dict(size="80x64"), "size"),
    (dict(crop="middle"), "crop"),
    (dict(device="tpu:x"), "device"),
    (dict(overwrite=1), "overwrite"),
    (dict(progress="no"), "progress"),
    (dict(weights_name=3), "weights_name"),
])
def test_infer_settings_refuse_bad_fields_by_name(kwargs, field):
    with pytest.raises(ValueError, match=rf"^{field} ") as info:
        InferSettings(**kwargs)
    assert "--" not in str(info.value)


def test_infer_settings_normalise_and_stay_frozen():
    s = InferSettings(num_views=np.int64(3), size=[64.0, 80], weights_name=Path("w.pt"))
    assert (s.num_views, s.size, s.weights_name) == (3, (64, 80), "w.pt")
    assert type(s.num_views) is int
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.num_views = 4  # type: ignore[misc]
    assert InferSettings(device=torch.device("cpu")).device == torch.device("cpu")


def test_infer_scene_refuses_the_old_positional_call(scene3, random_checkpoint, tmp_path):
    net = load_model(random_checkpoint, planes=8)
    with pytest.raises(TypeError, match="settings must be an InferSettings"):
        infer_scene(scene3, tmp_path, net, 2)  # num_views in the settings' place
    with pytest.raises(TypeError, match="model must be a CVPMVSNet"):
        infer_scene(scene3, net, tmp_path)  # model and out_root swapped
    with pytest.raises(ValueError, match="^rank must be"):
        infer_scene(scene3, tmp_path, net, rank=2, world_size=2)
    assert not (tmp_path / "scene3").exists()


@pytest.mark.parametrize("call, argument", [
    (lambda: load_model(None, precision="fp16"), "precision"),
    (lambda: load_model(None, levels="many"), "levels"),
    (lambda: load_model(None, legacy=True), "legacy=True needs weights="),
    (lambda: plan_input(128, 160, crop="middle"), "crop"),
    (lambda: plan_input(128, 160, size=(0, 10)), "size"),
    (lambda: plan_input(128, 160, levels=0), "levels"),
    (lambda: __import__("cvptools.pipeline.infer").pipeline.infer.resolve_device("tpu"),
     "device"),
])
def test_library_errors_name_arguments_not_flags(call, argument):
    with pytest.raises(ValueError) as info:
        call()
    msg = str(info.value)
    assert msg.startswith(argument) and "--" not in msg, msg


def test_load_model_returns_a_new_network_with_the_overrides(random_checkpoint):
    from cvptools.models import CVPMVSNet

    stored = CVPMVSNet.load(random_checkpoint)
    net = load_model(random_checkpoint, planes=16, levels=2, precision="bf16")
    assert (net.config.coarse_planes, net.config.levels, net.config.precision) == (16, 2, "bf16")
    assert not net.training
    for (k, a), b in zip(stored.state_dict().items(), net.state_dict().values()):
        assert torch.equal(a, b), k
    # Loading twice with other overrides leaves the first network as it was.
    other = load_model(random_checkpoint, planes=8)
    assert net.config.coarse_planes == 16 and other.config.coarse_planes == 8


def _damage(path: Path, how: str) -> None:
    if how == "empty":
        path.write_bytes(b"")
    elif how == "truncated":
        path.write_bytes(path.read_bytes()[:-7])
    elif how == "header_only":
        path.write_bytes(path.read_bytes()[:20])
    else:  # wrong size in the header, right number of bytes for it
        read = read_pfm(path)
        from cvptools.data.io import write_pfm

        write_pfm(path, read[:-1])


@pytest.mark.parametrize("which,how", [("depth", "empty"), ("confidence", "truncated"),
                                       ("depth", "header_only"), ("confidence", "other_size")])
def test_resume_recomputes_a_view_whose_pfm_is_not_whole(scene3, random_checkpoint, tmp_path,
                                                         how, which):
    net = load_model(random_checkpoint, planes=8)
    settings = InferSettings(num_views=2, size=(64, 80), progress=False,
                             weights_name=str(random_checkpoint))
    infer_scene(scene3, tmp_path, net, settings)
    out = tmp_path / scene3.name
    paths = view_paths(out, 1)
    want = read_pfm(paths[which])
    _damage(paths[which], how)
    assert not view_finished(out, 1, (64, 80))
    r = infer_scene(scene3, tmp_path, net, settings)
    assert r.computed == [1] and sorted(r.skipped) == [0, 2]
    np.testing.assert_array_equal(read_pfm(paths[which]), want)
    assert view_finished(out, 1, (64, 80))


def test_resume_rewrites_a_damaged_image_of_a_finished_view(scene3, random_checkpoint,
                                                            tmp_path):
    net = load_model(random_checkpoint, planes=8)
    settings = InferSettings(num_views=2, size=(64, 80), progress=False,
                             weights_name=str(random_checkpoint))
    infer_scene(scene3, tmp_path, net, settings)
    paths = view_paths(tmp_path / scene3.name, 2)
    image, cam = paths["image"].read_bytes(), paths["cam"].read_bytes()
    paths["image"].write_bytes(image[: len(image) // 2])
    paths["cam"].write_bytes(b"")
    r = infer_scene(scene3, tmp_path, net, settings)
    assert r.computed == [] and sorted(r.skipped) == [0, 1, 2]
    assert paths["image"].read_bytes() == image and paths["cam"].read_bytes() == cam


def test_start_removes_temporaries_of_dead_runs_only(scene3, random_checkpoint, tmp_path):
    import os
    import subprocess

    from cvptools._atomic import temp_path

    out = tmp_path / scene3.name
    proc = subprocess.Popen(["true"])  # a process that has exited: its pid is dead
    proc.wait()
    stale = temp_path(out / "depth_est" / "00000005.pfm")
    stale = stale.with_name(stale.name.replace(f".{os.getpid()}-", f".{proc.pid}-"))
    live = temp_path(out / "confidence" / "00000005.pfm")  # this process: alive
    foreign = out / "depth_est" / ".notes.tmp-x.txt"  # not the package's pattern
    for p in (stale, live, foreign):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x" * 100)
    net = load_model(random_checkpoint, planes=8)
    infer_scene(scene3, tmp_path, net, InferSettings(num_views=2, size=(64, 80),
                                                     progress=False), view_ids=[0])
    assert not stale.exists() and live.exists() and foreign.exists()


def test_infer_scene_reports_each_computed_view_to_the_thread_governor(
        scene3, random_checkpoint, tmp_path):
    class Governor:  # the interface infer_scene uses of cvptools.runtime.ThreadGovernor
        def __init__(self):
            self.calls = []

        def start(self):
            self.calls.append("start")

        def finished(self, seconds, items):
            self.calls.append((seconds, items))

    net = load_model(random_checkpoint, planes=8, levels=2)
    settings = InferSettings(num_views=2, progress=False)
    gov = Governor()
    r = infer_scene(scene3, tmp_path, net, settings, view_ids=[0, 1], threads=gov)
    h, w = r.plan.size
    assert gov.calls[0] == "start" and len(gov.calls) == 3
    for seconds, items in gov.calls[1:]:  # per view: its network time, its megapixels
        assert 0 < seconds <= r.seconds and items == pytest.approx(h * w / 1e6)
    assert sum(s for s, _ in gov.calls[1:]) == pytest.approx(r.seconds)
    again = Governor()
    infer_scene(scene3, tmp_path, net, settings, view_ids=[0, 1], threads=again)
    assert again.calls == ["start"]  # resumed: nothing computed, nothing measured
