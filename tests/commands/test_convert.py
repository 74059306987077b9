"""``cvptools convert``: end to end on tiny hand-made Strecha and Middlebury sets, and user
errors as one line on stderr with exit status 2 (no traceback)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cvptools.cli import main
from cvptools.data.io import read_cam_txt, read_pair_txt, write_image
from cvptools.data.scene import MVSScene

K0 = np.array([[60.0, 0.0, 19.5], [0.0, 61.0, 15.5], [0.0, 0.0, 1.0]])


def aimed(center: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at the origin."""
    z = -center / np.linalg.norm(center)
    x = np.cross(np.array([0.0, 0.0, -1.0]), z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def centres(n: int = 4, radius: float = 0.6) -> list[np.ndarray]:
    return [radius * np.array([math.cos(0.4 * k), math.sin(0.4 * k), 0.1]) for k in range(n)]


def middlebury_set(root: Path) -> Path:
    root.mkdir(parents=True)
    rng = np.random.default_rng(0)
    lines = ["4"]
    for k, C in enumerate(centres()):
        R = aimed(C)
        name = f"tSR{k + 1:04d}.png"
        write_image(root / name, rng.random((32, 40, 3)))
        nums = [*K0.ravel(), *R.ravel(), *(-R @ C)]
        lines.append(name + " " + " ".join(repr(float(x)) for x in nums))
    (root / "tSR_par.txt").write_text("\n".join(lines) + "\n")
    (root / "README.txt").write_text("The bounding box is\n(-0.05 -0.05 -0.05)\n"
                                     "(0.05 0.05 0.05)\n")
    return root


def strecha_set(root: Path) -> Path:
    rng = np.random.default_rng(0)
    for k, C in enumerate(centres(4, 8.0)):
        name = f"{k:04d}.jpg"
        write_image(root / "images" / name, rng.random((32, 40, 3)))
        rows = [*K0, (0, 0, 0), *aimed(C).T, C]
        p = root / "gt_dense_cameras" / f"{name}.camera"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("".join(" ".join(repr(float(x)) for x in r) + "\n" for r in rows)
                     + "40 32\n")
    return root


def test_convert_middlebury_end_to_end_in_a_subprocess(tmp_path):
    src = middlebury_set(tmp_path / "set")
    out = tmp_path / "scene"
    p = subprocess.run([sys.executable, "-m", "cvptools", "convert", "--from", "middlebury",
                        str(src), str(out), "--size", "20x16", "--views", "2", "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "wrote 4 views" in p.stdout
    scene = MVSScene(out)
    assert scene.num_views == 4 and scene.image_size() == (16, 20)
    assert all(len(srcs) == 2 for srcs in read_pair_txt(out / "pair.txt").values())
    cam = read_cam_txt(out / "cams" / "00000000_cam.txt")
    np.testing.assert_allclose(cam.intrinsics[0], [30.0, 0.0, 0.5 * 20.0 - 0.5])


def test_convert_strecha_in_process(tmp_path, capsys):
    src = strecha_set(tmp_path / "set")
    assert main(["convert", "--from", "strecha", str(src), str(tmp_path / "s"), "--max-size",
                 "20", "--quiet"]) == 0
    cam = read_cam_txt(tmp_path / "s" / "cams" / "00000002_cam.txt")
    # cameras aimed at the origin: the principal rays meet there, D = |C|, range D/2..2D
    dist = 8.0 * math.sqrt(1.01)
    assert (cam.depth_min, cam.depth_max) == pytest.approx((dist / 2, dist * 2))
    assert MVSScene(tmp_path / "s").image_size() == (16, 20)
    assert main(["convert", "--from", "strecha", str(src), str(tmp_path / "s"), "--overwrite",
                 "--depth-range", "2", "30", "--quiet"]) == 0
    cam = read_cam_txt(tmp_path / "s" / "cams" / "00000002_cam.txt")
    assert (cam.depth_min, cam.depth_max) == pytest.approx((2.0, 30.0))
    assert MVSScene(tmp_path / "s").image_size() == (32, 40)


def _one_line_error(capsys, argv: list[str], *needles: str) -> str:
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("cvptools convert: error: ")
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def test_bad_inputs_give_one_line_and_status_2(tmp_path, capsys):
    src = middlebury_set(tmp_path / "set")
    _one_line_error(capsys, ["convert", "--from", "middlebury", tmp_path / "none",
                             tmp_path / "o"], "none: no such folder or file")
    _one_line_error(capsys, ["convert", "--from", "middlebury", src, tmp_path / "o",
                             "--size", "20x16", "--max-size", "20"],
                    "--size", "--max-size", "give one of them")
    _one_line_error(capsys, ["convert", "--from", "middlebury", src, tmp_path / "o",
                             "--views", "0"], "--views must be an int >= 1")
    _one_line_error(capsys, ["convert", "--from", "middlebury", src, tmp_path / "o",
                             "--depth-range", "1", "2"], "--depth-range applies to")
    par = src / "tSR_par.txt"
    par.write_text(par.read_text().replace("60.0", "-60.0", 1))
    _one_line_error(capsys, ["convert", "--from", "middlebury", src, tmp_path / "o"],
                    "tSR_par.txt:2:", "fx")
    _one_line_error(capsys, ["convert", "--from", "strecha", src, tmp_path / "o"],
                    "no *.camera file")
    _one_line_error(capsys, ["convert", "--from", "strecha", src, tmp_path / "o",
                             "--size", "20"], "--size must look like 640x480", "'20'")
    _one_line_error(capsys, ["convert", "--from", "strecha", src, tmp_path / "o",
                             "--size", "0x16"], "--size must be positive")


def test_bad_input_in_a_subprocess_prints_no_traceback(tmp_path):
    src = strecha_set(tmp_path / "set")
    (src / "gt_dense_cameras" / "0001.jpg.camera").write_text("1 2 3\n")
    p = subprocess.run([sys.executable, "-m", "cvptools", "convert", "--from", "strecha",
                        str(src), str(tmp_path / "o")], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "0001.jpg.camera:2: missing row 2 of 9" in lines[0], p.stderr
