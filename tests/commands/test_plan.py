"""The ``plan`` command: the printed plan follows the sampling principle level by level."""

import re

from cvptools.cli import main


def test_plan_prints_levels_and_halving_plane_counts(capsys):
    assert main(["plan", "--size", "640x480"]) == 0
    out = capsys.readouterr().out
    assert "4 pyramid levels" in out
    rows = re.findall(r"^\s+(\d)\s+(\d+)x(\d+)\s+(\d+)\s+([\d.]+)$", out, flags=re.M)
    assert [int(r[0]) for r in rows] == [0, 1, 2, 3]
    assert [(int(r[1]), int(r[2])) for r in rows] == [(640, 480), (320, 240), (160, 120), (80, 60)]
    planes = [int(r[3]) for r in rows]
    steps = [float(r[4]) for r in rows]
    # Halving the resolution halves the epipolar segment: half the planes, twice the step.
    for a, b in zip(planes, planes[1:]):
        assert abs(a / b - 2) < 0.05
    for a, b in zip(steps, steps[1:]):
        assert abs(b / a - 2) < 0.01


def test_plan_rejects_bad_size(capsys):
    assert main(["plan", "--size", "640by480"]) == 2
    assert "--size" in capsys.readouterr().err
