"""``cvptools synth``: progress per rendered view, ``--quiet``, and where the scenes went."""

from pathlib import Path

from cvptools.cli import build_parser, main
from cvptools.data.synthetic import make_scene

TINY = ["--size", "40x32", "--views", "3", "--point-spacing", "0", "--supersample", "1"]


def test_synth_names_the_scene_folders_and_counts_views(tmp_path, capsys):
    out = tmp_path / "scenes"
    assert main(["synth", str(out), "--scenes", "2", *TINY]) == 0
    cap = capsys.readouterr()
    # The folders written, named by seed (the test split starts at 20000).
    for seed in (20000, 20001):
        assert (out / f"scene_{seed}" / "pair.txt").is_file()
        assert str(out / f"scene_{seed}") in cap.out
    # One bar over every rendered view of every scene, left on screen when done.
    assert "6/6" in cap.err and "view" in cap.err


def test_synth_quiet_prints_no_bar(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "s"), "--quiet", *TINY]) == 0
    cap = capsys.readouterr()
    assert cap.err == ""
    assert str(tmp_path / "s" / "scene_20000") in cap.out


def test_make_scene_reports_each_stage_in_order():
    calls = []
    make_scene(20000, 40, 32, 5, supersample=1, point_spacing=2.0, chunk_rays=40 * 32 * 2,
               progress=lambda stage, done, total: calls.append((stage, done, total)))
    stages = [c[0] for c in calls]
    order = ["build", "render", "pairs", "points"]
    assert [s for i, s in enumerate(stages) if i == 0 or stages[i - 1] != s] == order
    render = [(d, t) for s, d, t in calls if s == "render"]
    # Two views per group (chunk_rays): 0, 2, 4, 5 of 5 views.
    assert render == [(0, 5), (2, 5), (4, 5), (5, 5)]
    for stage in ("build", "pairs", "points"):
        assert [(d, t) for s, d, t in calls if s == stage] == [(0, 1), (1, 1)]


def test_make_scene_without_point_cloud_skips_its_stage():
    calls = []
    make_scene(20000, 40, 32, 2, supersample=1, point_spacing=None,
               progress=lambda stage, done, total: calls.append(stage))
    assert "points" not in calls and calls[-1] == "pairs"


def test_help_states_the_cost_of_the_defaults():
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ ==
               "_SubParsersAction")
    text = " ".join(sub.choices["synth"].format_help().split())
    assert "49 views" in text and "0.5 mm" in text and "--quiet" in text
    assert "s of CPU time" in text


def test_tiny_scene_folder_layout(tmp_path):
    assert main(["synth", str(tmp_path), "--quiet", *TINY]) == 0
    scene = Path(tmp_path) / "scene_20000"
    assert sorted(p.name for p in (scene / "images").iterdir()) == [
        "00000000.png", "00000001.png", "00000002.png"]
