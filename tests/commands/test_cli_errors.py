"""User errors of the pipeline commands: exit status 2 and one line on stderr, no traceback.

Each case runs ``python -m cvptools`` in a subprocess on a tiny hand-written scene (2 views,
40x32 images) broken in one way.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cvptools.data.io import write_cam_txt, write_image, write_pair_txt

K = np.array([[60.0, 0, 19.5], [0, 60.0, 15.5], [0, 0, 1]])


def make_scene(root: Path, sizes=((32, 40), (32, 40))) -> Path:
    """A valid 2-view MVSNet scene; ``sizes`` are the images' ``(H, W)``."""
    rng = np.random.default_rng(0)
    for vid, (h, w) in enumerate(sizes):
        write_image(root / "images" / f"{vid:08d}.png", rng.random((h, w, 3)))
        E = np.eye(4)
        E[0, 3] = -20.0 * vid
        write_cam_txt(root / "cams" / f"{vid:08d}_cam.txt", K, E, 425.0, 2.5, 192)
    write_pair_txt(root / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    return root


def _cases(root: Path) -> dict[str, list]:
    """Command lines of every case, with their broken inputs written under ``root``."""
    cases = {"bad_path": ["infer", root / "no_such_scene", "--out", root / "out_bad"]}
    scene = make_scene(root / "nocam")
    (scene / "cams" / "00000001_cam.txt").unlink()
    cases["missing_camera"] = ["infer", scene, "--out", root / "out_nocam"]
    scene = make_scene(root / "range")
    cam = scene / "cams" / "00000000_cam.txt"
    lines = cam.read_text().splitlines()
    lines[-1] = "900.0 2.5 192 425.0"  # depth_min >= depth_max: swapped
    cam.write_text("\n".join(lines) + "\n")
    cases["wrong_depth_range"] = ["reconstruct", scene, "--out", root / "out_range"]
    scene = make_scene(root / "sizes", sizes=((32, 40), (48, 64)))
    # A missing checkpoint too: the scene must be refused first, before any weights.
    cases["different_sizes"] = ["infer", scene, "--out", root / "out_sizes", "--weights",
                                root / "none.pt"]
    scene = make_scene(root / "ok")
    ckpt = root / "broken.pt"
    ckpt.write_bytes(b"this is not a checkpoint")
    cases["unreadable_checkpoint"] = ["infer", scene, "--out", root / "out_ckpt", "--weights",
                                      ckpt]
    return cases


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, dict[str, tuple[int, str]]]:
    """Every case run at once (the subprocesses' start-up dominates): ``{case: (rc, err)}``."""
    root = tmp_path_factory.mktemp("cli")
    procs = {name: subprocess.Popen([sys.executable, "-m", "cvptools", *map(str, args)],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                    text=True)
             for name, args in _cases(root).items()}
    out = {}
    for name, p in procs.items():
        _, err = p.communicate(timeout=180)
        out[name] = (p.returncode, err)
    return root, out


def one_line_error(runs, case: str, *needles: str) -> Path:
    root, results = runs
    rc, err = results[case]
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return root


def test_bad_path(runs):
    root = one_line_error(runs, "bad_path", "no_such_scene", "no such folder")
    assert not (root / "out_bad").exists()


def test_missing_camera(runs):
    one_line_error(runs, "missing_camera", "00000001_cam.txt", "camera file missing")


def test_wrong_depth_range(runs):
    one_line_error(runs, "wrong_depth_range", "00000000_cam.txt", "depth_max", "swapped")


def test_images_of_different_sizes(runs):
    one_line_error(runs, "different_sizes", "images differ in size", "view 0 is 32x40",
                   "view 1 is 48x64")


def test_unreadable_checkpoint(runs):
    root = one_line_error(runs, "unreadable_checkpoint", "broken.pt", "not a readable checkpoint")
    assert not list(root.glob("out_ckpt/**/*.pfm"))


# The two below run in-process (main() is what the subprocesses run; saves start-up time).
def _main_error(capsys, *args) -> str:
    from cvptools.cli import main

    assert main([str(a) for a in args]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


def test_fuse_of_unfinished_inference(tmp_path, capsys):
    scene = make_scene(tmp_path / "s")
    (scene / "depth_est").mkdir()
    (scene / "confidence").mkdir()
    err = _main_error(capsys, "fuse", scene, "--out", tmp_path / "c.ply", "--quiet")
    assert "depth_est" in err and "00000000.pfm" in err and "resume" in err
    assert not (tmp_path / "c.ply").exists()


def test_fuse_of_an_input_scene(tmp_path, capsys):
    scene = make_scene(tmp_path / "s")
    err = _main_error(capsys, "fuse", scene, "--out", tmp_path / "c.ply", "--quiet")
    assert "not an inference output" in err and "missing depth_est/, confidence/" in err
    assert "input scene" in err and "cvptools infer" in err
    assert not (tmp_path / "c.ply").exists()


def test_evaluate_with_a_bad_mask_file(tmp_path, capsys):
    (tmp_path / "a.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\n"
                                     b"property float x\nproperty float y\n"
                                     b"property float z\nend_header\n0 0 0\n")
    (tmp_path / "m.mat").write_bytes(b"not a mat file")
    err = _main_error(capsys, "evaluate", "--ply", tmp_path / "a.ply", "--gt",
                      tmp_path / "a.ply", "--obs-mask", tmp_path / "m.mat")
    assert "m.mat" in err and "not a readable .mat file" in err


# Bad values the library refuses naming its own arguments: the CLI names the flags.
FLAG_CASES = {
    "legacy_without_weights": (["infer", "{scene}", "--out", "{out}", "--legacy"],
                               "--legacy needs --weights (a released-format checkpoint)"),
    "views": (["infer", "{scene}", "--out", "{out}", "--views", "1"], "--views must be >= 2"),
    "device": (["infer", "{scene}", "--out", "{out}", "--device", "tpu"],
               "--device must be auto, cpu or cuda[:N]"),
    "levels": (["infer", "{scene}", "--out", "{out}", "--levels", "many"],
               "--levels must be 'auto' or an integer"),
    "planes": (["infer", "{scene}", "--out", "{out}", "--planes", "7"],
               "--planes must be an even int"),
    "reconstruct_views": (["reconstruct", "{scene}", "--out", "{out}", "--views", "0"],
                          "--views must be >= 2"),
    "reconstruct_threshold": (["reconstruct", "{scene}", "--out", "{out}", "--threshold", "0"],
                              "--threshold must be > 0"),
    "fuse_conf": (["fuse", "{scene}", "--out", "{out}/c.ply", "--conf", "2"],
                  "--conf must be in [0, 1]"),
    "fuse_views": (["fuse", "{scene}", "--out", "{out}/c.ply", "--min-views", "5",
                    "--num-src", "2"], "--min-views 5 exceeds --num-src 2"),
    "evaluate_threshold": (["evaluate", "--ply", "{scene}/a.ply", "--gt", "{scene}/a.ply",
                            "--threshold", "0"], "--threshold must be > 0"),
    "evaluate_seed": (["evaluate", "--ply", "{scene}/a.ply", "--gt", "{scene}/a.ply",
                       "--seed", "-1"], "--seed must be an int >= 0"),
    "demo_views": (["demo", "--out", "{out}", "--views", "1"], "--views must be an int >= 2"),
    "demo_planes": (["demo", "--out", "{out}", "--planes", "5"], "--planes must be an even int"),
}


@pytest.mark.parametrize("case", sorted(FLAG_CASES))
def test_library_argument_errors_name_the_flag(case, tmp_path, capsys):
    args, needle = FLAG_CASES[case]
    scene = make_scene(tmp_path / "s")
    err = _main_error(capsys, *(a.format(scene=scene, out=tmp_path / "out") for a in args))
    assert needle in err, err
    assert not re.search(r"\b[a-z_]+=", err), err  # no library argument name left
    assert not list(tmp_path.glob("out/**/*.pfm"))


@pytest.mark.parametrize("command", ["infer", "demo"])
def test_missing_bundled_weights_name_the_flag(command, tmp_path, capsys, monkeypatch):
    import cvptools.pipeline.demo as demo
    import cvptools.pipeline.infer as infer

    missing = tmp_path / "missing.pt"
    monkeypatch.setattr(infer, "bundled_weights_path", lambda: missing)
    monkeypatch.setattr(demo, "bundled_weights_path", lambda: missing)
    args = {"infer": ["infer", make_scene(tmp_path / "s"), "--out", tmp_path / "out"],
            "demo": ["demo", "--out", tmp_path / "out", "--quiet"]}[command]
    err = _main_error(capsys, *args)
    assert "bundled weights" in err and "not installed yet" in err, err
    assert "pass --weights" in err and "weights=" not in err, err
    assert not (tmp_path / "out").exists()


def test_name_flags_rewrites_only_argument_names():
    from cvptools.cli import name_flags

    flags = {"legacy": "--legacy", "weights": "--weights", "min_views": "--min-views",
             "num_src": "--num-src", "crop": "--crop", "device": "--device"}
    assert name_flags("crop must be one of ('center',)", flags) == \
        "--crop must be one of ('center',)"
    assert name_flags("legacy=True needs weights= (a file)", flags) == \
        "--legacy needs --weights (a file)"
    assert name_flags("min_views=4 exceeds num_src=3", flags) == "--min-views 4 exceeds --num-src 3"
    assert name_flags("device='cuda': no CUDA (use device='cpu')", flags) == \
        "--device cuda: no CUDA (use --device cpu)"
    # Words that are not argument references stay: later words, paths, longer names.
    for text in ("cropping failed", "the crop is empty", "/data/weights=1/x.pt: missing",
                 "devices differ"):
        assert name_flags(text, flags) == text
