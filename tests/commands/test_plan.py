"""The ``plan`` command and :mod:`cvptools.pipeline.plan`: the plan follows the sampling
principle level by level, a scene's own cameras give it (checked against rectified stereo's
closed form), and the FLOP count matches the benchmarks' independent per-layer formula."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from cvptools.cli import main
from cvptools.data.io import write_cam_txt, write_image, write_pair_txt
from cvptools.models import CVPConfig
from cvptools.pipeline.plan import (
    MEASURED_GFLOPS,
    estimate_memory_gib,
    network_flops,
    plan_scene,
)

ROOT = Path(__file__).resolve().parents[2]
ROW = re.compile(r"^\s+(\d)\s+(\d+)x(\d+)\s+(\d+)\s+(\d+)\s+([\d.e+-]+)$", flags=re.M)


def test_plan_prints_levels_and_halving_plane_counts(capsys):
    assert main(["plan", "--size", "640x480"]) == 0
    out = capsys.readouterr().out
    assert "4 pyramid levels" in out
    rows = ROW.findall(out)
    assert [int(r[0]) for r in rows] == [0, 1, 2, 3]
    assert [(int(r[1]), int(r[2])) for r in rows] == [(640, 480), (320, 240), (160, 120), (80, 60)]
    assert [int(r[3]) for r in rows] == [8, 8, 8, 96]  # residual levels, then the sweep
    planes = [int(r[4]) for r in rows]
    steps = [float(r[5]) for r in rows]
    # Halving the resolution halves the epipolar segment: half the planes, twice the step.
    for a, b in zip(planes, planes[1:]):
        assert abs(a / b - 2) < 0.05
    for a, b in zip(steps, steps[1:]):
        assert abs(b / a - 2) < 0.01
    assert "GFLOP" in out and "GiB" in out


def test_rig_plan_does_not_depend_on_the_unit(capsys):
    # The rig looks from the middle of the depth range: metres plan like millimetres.
    assert main(["plan", "--size", "640x480", "--depth-min", "425", "--depth-max", "905"]) == 0
    mm = ROW.findall(capsys.readouterr().out)
    assert main(["plan", "--size", "640x480", "--depth-min", "0.425", "--depth-max",
                 "0.905"]) == 0
    m = ROW.findall(capsys.readouterr().out)
    assert [r[4] for r in mm] == [r[4] for r in m]
    for a, b in zip(mm, m):
        assert float(b[5]) == pytest.approx(float(a[5]) / 1000, rel=2e-3)
    # DTU's rig at 640x480: ~40-50 coarse planes (the paper's 48), not thousands.
    assert 30 < int(mm[-1][4]) < 60


def test_plan_rejects_bad_size(capsys):
    assert main(["plan", "--size", "640by480"]) == 2
    assert "--size" in capsys.readouterr().err


def _stereo_scene(root: Path, f: float, baseline: float, dmin: float, dmax: float,
                  width: int = 64, height: int = 48) -> Path:
    """Two rectified views: same orientation, the second moved by ``baseline`` along x."""
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    for vid, x in ((0, 0.0), (1, baseline)):
        E = np.eye(4)
        E[0, 3] = -x  # world-to-camera: the camera centre is at (x, 0, 0)
        write_cam_txt(root / "cams" / f"{vid:08d}_cam.txt", K, E, dmin, (dmax - dmin) / 192,
                      192, dmax)
        write_image(root / "images" / f"{vid:08d}.png", np.full((height, width, 3), 0.5))
    write_pair_txt(root / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    return root


def _rectified_planes(f: float, b: float, dmin: float, dmax: float) -> int:
    """Planes 0.5 px apart: the disparity span f b (1/dmin - 1/dmax) over 0.5 px."""
    return math.ceil(f * b * (1 / dmin - 1 / dmax) / 0.5)


def _rectified_step(f: float, b: float, d: float, p: float = 0.5) -> float:
    """Half the depth span between disparities f b / d -+ p (the 0.5 px step)."""
    fb = f * b
    return (fb / (fb / d - p) - fb / (fb / d + p)) / 2


@pytest.mark.parametrize("unit", [1.0, 0.001], ids=["mm", "m"])
def test_scene_plan_matches_rectified_stereo(tmp_path, unit):
    f, b, dmin, dmax = 60.0, 40.0 * unit, 400.0 * unit, 900.0 * unit
    scene = _stereo_scene(tmp_path / "s", f, b, dmin, dmax)
    p = plan_scene(scene, num_views=2, levels=2, config=CVPConfig(coarse_planes=48))
    assert p.focal == pytest.approx(f)
    assert p.baseline == pytest.approx(b)
    assert p.depth_range == pytest.approx((dmin, dmax))
    assert [lv.size for lv in p.levels] == [(48, 64), (24, 32)]
    assert [lv.hypotheses for lv in p.levels] == [8, 48]
    for lv in p.levels:
        fl = f * 0.5 ** lv.level  # the focal length of level l (half-pixel rule: f' = s f)
        assert lv.planes_needed == _rectified_planes(fl, b, dmin, dmax)
        assert lv.step == pytest.approx(_rectified_step(fl, b, (dmin + dmax) / 2), rel=1e-6)
    assert p.flops == network_flops(48, 64, 2, 2, CVPConfig(coarse_planes=48))
    assert p.seconds_per_view == pytest.approx(p.flops["total"] / MEASURED_GFLOPS / 1e9)
    assert p.memory_gib == pytest.approx(estimate_memory_gib(48, 64))


def test_scene_plan_command_reads_the_scene(tmp_path, capsys):
    scene = _stereo_scene(tmp_path / "s", 60.0, 40.0, 400.0, 900.0)
    assert main(["plan", str(scene), "--views", "2", "--levels", "2", "--planes", "48",
                 "--gflops", "1000"]) == 0
    out = capsys.readouterr().out
    assert "focal 60 px" in out and "baseline to the best source view 40" in out
    assert "depth 400-900" in out
    rows = ROW.findall(out)
    assert [int(r[4]) for r in rows] == [_rectified_planes(60 * 0.5 ** lvl, 40, 400, 900)
                                        for lvl in (0, 1)]
    assert "at 1000 GFLOP/s" in out and "the scene's 2 depth maps" in out
    # Rig flags make no sense with a scene.
    assert main(["plan", str(scene), "--depth-min", "1"]) == 2
    assert "--depth-min" in capsys.readouterr().err
    assert main(["plan", str(scene), "--levels", "two"]) == 2
    assert "--levels" in capsys.readouterr().err


def test_network_flops_match_the_benchmarks_layer_by_layer_count():
    # benchmarks/forward.py counts each convolution from its shapes (the shipped weights: 96
    # coarse planes; random weights: 48).
    results = json.loads((ROOT / "benchmarks" / "results_forward.json").read_text())
    seen = 0
    for run in results["runs"].values():
        for r in run["results"]:
            (w, h), views = map(int, r["case"].split("/")[0].split("x")), int(
                r["case"].split("/")[1])
            levels = {128: 2, 480: 4, 1184: 5}[h]
            planes = 96 if r.get("weights") == "shipped" else 48
            f = network_flops(h, w, views, levels, CVPConfig(coarse_planes=planes))
            assert f["features"] == r["flops"]["feature"], r["case"]
            assert f["regularizer"] == r["flops"]["regularizer"], r["case"]
            seen += 1
    assert seen >= 3


def test_memory_line_goes_through_the_measured_peaks():
    # The quiet shipped runs of benchmarks/results_forward.json the line is fitted to.
    results = json.loads((ROOT / "benchmarks" / "results_forward.json").read_text())
    peaks = {r["case"]: r["peak_rss_gib"] for run in results["runs"].values()
             if not run["args"].get("busy") for r in run["results"]
             if r.get("weights") == "shipped"}
    assert estimate_memory_gib(480, 640) == pytest.approx(peaks["640x480/5"], abs=0.01)
    assert estimate_memory_gib(1184, 1600) == pytest.approx(peaks["1600x1184/5"], abs=0.01)


@pytest.mark.parametrize("kwargs, name", [({"num_views": 1}, "num_views"),
                                          ({"gflops": 0.0}, "gflops"),
                                          ({"max_references": 0}, "max_references")])
def test_plan_scene_refuses_bad_arguments(tmp_path, kwargs, name):
    scene = _stereo_scene(tmp_path / "s", 60.0, 40.0, 400.0, 900.0)
    with pytest.raises(ValueError, match=name):
        plan_scene(scene, **kwargs)
