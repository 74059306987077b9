"""Bad arguments, bad files and a full disk: every subcommand prints one line, exit status 2.

One case per subcommand of :data:`cvptools.cli.COMMANDS`, run in-process through
:func:`cvptools.cli.main`. A full disk is an ``OSError(ENOSPC)`` injected into the write of the
file being produced (no tmpfs can be mounted on the test machines).
"""

from __future__ import annotations

import errno
import io
import sys
from pathlib import Path

import numpy as np
import pytest

from cvptools.cli import COMMANDS, main

sys.path.insert(0, str(Path(__file__).parent))
from test_cli_errors import make_scene  # noqa: E402

sys.path.insert(0, str(Path(__file__).parents[1] / "training"))
from train_helpers import tiny_flags  # noqa: E402


def one_line(capsys, argv, *needles) -> str:
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


class FullDisk(io.FileIO):
    """A file whose writes fail as on a full disk."""

    def write(self, b):
        raise OSError(errno.ENOSPC, "No space left on device")


def full_disk_open(file, mode="r", *args, **kwargs):
    """``open`` whose files opened for writing fail as on a full disk."""
    if "w" in mode or "a" in mode or "+" in mode:
        return FullDisk(file, "w")
    return open(file, mode, *args, **kwargs)


def no_temps(folder: Path) -> list[str]:
    return sorted(p.name for p in Path(folder).rglob("*.tmp-*"))


def test_every_subcommand_has_a_case():
    names = {n.split("test_", 1)[1].split("_", 1)[0] for n in globals() if n.startswith("test_")}
    wanted = {c.split("_")[0] for c in COMMANDS}
    assert wanted <= names, wanted - names


def test_plan_bad_size(capsys):
    one_line(capsys, ["plan", "--size", "big"], "--size")


def test_synth_out_is_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    one_line(capsys, ["synth", tmp_path / "f", "--scenes", "1", "--size", "40x32",
                      "--views", "2"], str(tmp_path / "f"))


def test_colmap2mvs_rgb_out_of_range(tmp_path, capsys):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    (sparse / "cameras.txt").write_text("1 PINHOLE 40 32 50 52 20 16\n")
    (sparse / "images.txt").write_text("1 1 0 0 0 0 0 5 1 a.png\n\n")
    (sparse / "points3D.txt").write_text("3 0 0 1 300 0 0 0.1 1 0\n")
    (tmp_path / "imgs").mkdir()
    one_line(capsys, ["colmap2mvs", sparse, tmp_path / "imgs", tmp_path / "out"],
             "points3D.txt:1", "colour 300 out of range")
    assert not (tmp_path / "out").exists()


def test_colmap2mvs_num_depth_zero_names_the_flag(tmp_path, capsys):
    sparse = tmp_path / "sparse"
    sparse.mkdir()
    one_line(capsys, ["colmap2mvs", sparse, tmp_path, tmp_path / "out", "--num-depth", "0"],
             "--num-depth must be an int >= 1")
    assert not (tmp_path / "out").exists()


def test_train_on_a_full_disk(tmp_path, capsys, monkeypatch):
    import cvptools.training.checkpoint as ckpt

    monkeypatch.setattr(ckpt, "open", full_disk_open, raising=False)
    out = tmp_path / "run"
    one_line(capsys, ["train", "--out", out, "--no-progress", "--quiet",
                      *tiny_flags(train_scenes=2, val_scenes=0, max_steps_per_epoch=1)],
             "epoch_001.pt", "No space left on device", "disk is full")
    assert not (out / "last.pt").exists() and no_temps(out) == []


def test_train_export_zip_writer_failure_is_one_line(tmp_path, capsys, monkeypatch):
    from cvptools.models.cvp import CVPMVSNet

    def failing_save(self, path, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    monkeypatch.setattr(CVPMVSNet, "save", failing_save)
    out = tmp_path / "run"
    one_line(capsys, ["train", "--out", out, "--no-progress", "--quiet",
                      *tiny_flags(train_scenes=2, val_scenes=0, max_steps_per_epoch=1)],
             "model.pt", "is the disk full")


def test_infer_out_is_a_file(tmp_path, capsys):
    scene = make_scene(tmp_path / "s")
    (tmp_path / "o").write_text("x")
    one_line(capsys, ["infer", scene, "--out", tmp_path / "o"], str(tmp_path / "o"))


def test_fuse_out_is_an_existing_folder(tmp_path, capsys):
    scene = make_scene(tmp_path / "s")
    (tmp_path / "dir").mkdir()
    one_line(capsys, ["fuse", scene, "--out", tmp_path / "dir", "--quiet"],
             "--out", "is a folder")
    assert list((tmp_path / "dir").iterdir()) == []


def test_evaluate_json_is_a_folder(tmp_path, capsys):
    ply = tmp_path / "a.ply"
    ply.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                    b"property float y\nproperty float z\nend_header\n0 0 0\n")
    (tmp_path / "j").mkdir()
    one_line(capsys, ["evaluate", "--ply", ply, "--gt", ply, "--json", tmp_path / "j"],
             "--json", "is a folder")


def test_evaluate_truncated_ply_header(tmp_path, capsys):
    ply = tmp_path / "a.ply"
    ply.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float")
    one_line(capsys, ["evaluate", "--ply", ply, "--gt", ply], "a.ply", "truncated PLY header")


def test_reconstruct_out_is_a_file(tmp_path, capsys):
    scene = make_scene(tmp_path / "s")
    (tmp_path / "o").write_text("x")
    one_line(capsys, ["reconstruct", scene, "--out", tmp_path / "o", "--no-eval"],
             str(tmp_path / "o"))


def test_demo_out_is_a_file(tmp_path, capsys):
    (tmp_path / "o").write_text("x")
    one_line(capsys, ["demo", "--out", tmp_path / "o", "--quiet"], str(tmp_path / "o"))


def test_convert_checkpoint_garbage(tmp_path, capsys):
    (tmp_path / "x.ckpt").write_bytes(b"garbage")
    one_line(capsys, ["convert-checkpoint", tmp_path / "x.ckpt", tmp_path / "y.pt"], "x.ckpt")
    assert not (tmp_path / "y.pt").exists()


def test_fuse_on_a_full_disk_leaves_nothing(tmp_path, capsys, monkeypatch):
    import cvptools.data.ply as ply

    scene = make_scene(tmp_path / "s")
    for vid in (0, 1):  # finished views: constant depth, full confidence
        from cvptools.data.io import write_pfm

        write_pfm(scene / "depth_est" / f"{vid:08d}.pfm", np.full((32, 40), 500, np.float32))
        write_pfm(scene / "confidence" / f"{vid:08d}.pfm", np.ones((32, 40), np.float32))
    monkeypatch.setattr(ply, "open", full_disk_open, raising=False)
    one_line(capsys, ["fuse", scene, "--out", tmp_path / "c.ply", "--quiet", "--min-views",
                      "0"], "c.ply", "No space left on device")
    assert not (tmp_path / "c.ply").exists() and no_temps(tmp_path) == []


@pytest.mark.parametrize("fn", ["atomic_write_text"])
def test_atomic_write_on_a_full_disk_names_the_file(tmp_path, monkeypatch, fn):
    import cvptools._atomic as atomic

    def replace(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", replace)
    with pytest.raises(OSError) as info:
        getattr(atomic, fn)(tmp_path / "a.txt", "hello")
    assert info.value.errno == errno.ENOSPC and str(tmp_path / "a.txt") in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_adapt_out_is_an_existing_folder(tmp_path, capsys):
    scene = make_scene(tmp_path / "s")
    (tmp_path / "dir").mkdir()
    line = one_line(capsys, ["adapt", scene, "--out", tmp_path / "dir", "--steps", "1",
                             "--quiet"], str(tmp_path / "dir"))
    assert "Traceback" not in line
    assert list((tmp_path / "dir").iterdir()) == []


def test_mvs2colmap_on_a_scene_that_was_never_inferred(tmp_path, capsys):
    scene = make_scene(tmp_path / "s")  # an input scene: no depth_est/ to convert
    one_line(capsys, ["mvs2colmap", scene, tmp_path / "ws", "--quiet"], str(scene))
    assert not (tmp_path / "ws").exists()


def test_export_onnx_into_an_existing_folder(tmp_path, capsys):
    (tmp_path / "dir.onnx").mkdir()
    one_line(capsys, ["export", "--onnx", tmp_path / "dir.onnx", "--size", "160x128",
                      "--views", "3"], str(tmp_path / "dir.onnx"))
    assert list((tmp_path / "dir.onnx").iterdir()) == []


def test_atomic_write_under_a_file_names_the_file_in_the_way(tmp_path):
    import cvptools._atomic as atomic

    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(NotADirectoryError, match=r"afile: is a file, not a folder"):
        atomic.atomic_write_text(blocker / "sub" / "m.json", "{}")
    assert blocker.read_text() == "x"
    made = atomic.make_folder(tmp_path / "a" / "b")
    assert made.is_dir()

