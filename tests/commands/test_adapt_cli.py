"""``cvptools adapt`` on bad arguments: one line on stderr, exit status 2, nothing written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cvptools.data.io import write_cam_txt, write_image, write_pair_txt


def make_scene(root: Path) -> Path:
    """A valid 2-view 40x32 MVSNet scene."""
    K = np.array([[60.0, 0, 19.5], [0, 60.0, 15.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    for vid in range(2):
        write_image(root / "images" / f"{vid:08d}.png", rng.random((32, 40, 3)))
        E = np.eye(4)
        E[0, 3] = -20.0 * vid
        write_cam_txt(root / "cams" / f"{vid:08d}_cam.txt", K, E, 425.0, 2.5, 192)
    write_pair_txt(root / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    return root


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt_cli")
    scene = make_scene(root / "scene")
    out = root / "out" / "a.pt"
    cases = {
        "missing_scene": ([root / "none", "--out", out], "none"),
        "bad_size": ([scene, "--out", out, "--height", "30"], "--height"),
        "negative_steps": ([scene, "--out", out, "--steps", "-3"], "--steps"),
        "odd_planes": ([scene, "--out", out, "--planes", "7"], "--planes"),
        "min_views": ([scene, "--out", out, "--min-views", "5", "--label-sources", "2"],
                      "--min-views"),
        "no_checkpoint": ([scene, "--out", out, "--resume"], "no checkpoint"),
        "out_is_folder": ([scene, "--out", root], "is a folder"),
        "missing_weights": ([scene, "--out", out, "--weights", root / "w.pt", "--height",
                             "32", "--width", "40", "--steps", "1"], "w.pt"),
    }
    res = {}
    for name, (argv, _) in cases.items():
        p = subprocess.run([sys.executable, "-m", "cvptools", "adapt", *map(str, argv)],
                           capture_output=True, text=True, timeout=300,
                           env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
        res[name] = (p.returncode, p.stderr)
    return cases, res, out


@pytest.mark.parametrize("case", ["missing_scene", "bad_size", "negative_steps", "odd_planes",
                                  "min_views", "no_checkpoint", "out_is_folder",
                                  "missing_weights"])
def test_bad_arguments_one_line_exit_2(runs, case):
    cases, res, out = runs
    rc, err = res[case]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert cases[case][1] in lines[0], lines[0]
    assert not out.exists()


def test_help_lists_the_flags():
    p = subprocess.run([sys.executable, "-m", "cvptools", "adapt", "--help"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0
    for flag in ("--out", "--weights", "--steps", "--pseudo-steps", "--resume"):
        assert flag in p.stdout
