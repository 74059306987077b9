"""``cvptools mvs2colmap``: a workspace from a small inference output, and bad inputs as one
line and exit status 2."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cvptools.cli import main
from cvptools.data.colmap import read_colmap_model
from cvptools.data.colmap_dense import read_colmap_array
from cvptools.data.io import write_cam_txt, write_image, write_pair_txt, write_pfm

K = np.array([[60.0, 0, 19.5], [0, 60.0, 15.5], [0, 0, 1]])


def make_result(root: Path) -> Path:
    """A 2-view 40x32 inference output: a fronto-parallel plane at depth 500 seen by two
    cameras 20 apart (so each view agrees with the other), confidence 0.9 except the top
    4 rows (0.2)."""
    rng = np.random.default_rng(0)
    conf = np.full((32, 40), 0.9, np.float32)
    conf[:4] = 0.2
    for vid in range(2):
        E = np.eye(4)
        E[0, 3] = -20.0 * vid
        write_image(root / "images" / f"{vid:08d}.png", rng.random((32, 40, 3)))
        write_cam_txt(root / "cams" / f"{vid:08d}_cam.txt", K, E, 425.0, 2.5, 192)
        write_pfm(root / "depth_est" / f"{vid:08d}.pfm", np.full((32, 40), 500.0, np.float32))
        write_pfm(root / "confidence" / f"{vid:08d}.pfm", conf)
    write_pair_txt(root / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    return root


def _error(capsys, *args) -> str:
    """Run the CLI expecting exit status 2 and one line on stderr; returns the line."""
    assert main([str(a) for a in args]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("cvptools mvs2colmap: error: ")
    return err


def test_writes_a_workspace(tmp_path, capsys):
    res = make_result(tmp_path / "res")
    ws = tmp_path / "ws"
    assert main(["mvs2colmap", str(res), str(ws), "--min-confidence", "0.5", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "wrote 2 views" in out and "colmap stereo_fusion --workspace_path" in out
    d = read_colmap_array(ws / "stereo" / "depth_maps" / "00000001.png.geometric.bin")
    assert (d[:4] == 0).all() and (d[4:] == 500.0).all()
    n = read_colmap_array(ws / "stereo" / "normal_maps" / "00000001.png.photometric.bin")
    # A fronto-parallel plane: the normal is -z in the camera frame, away from the hole.
    np.testing.assert_allclose(n[6:-1, 1:-1], np.broadcast_to([0, 0, -1.0], n[6:-1, 1:-1].shape),
                               atol=1e-6)
    model = read_colmap_model(ws / "sparse")
    assert [c.params.tolist() for c in model.cameras.values()] == [[60.0, 60.0, 19.5, 15.5]] * 2
    assert len(model.points3D) > 0
    assert (ws / "stereo" / "fusion.cfg").read_text() == "00000000.png\n00000001.png\n"


def test_sparse_pixel_convention_flag(tmp_path, capsys):
    res = make_result(tmp_path / "res")
    assert main(["mvs2colmap", str(res), str(tmp_path / "ws"), "--pixel-convention", "sparse",
                 "--quiet"]) == 0
    model = read_colmap_model(tmp_path / "ws" / "sparse")
    assert model.cameras[1].params.tolist() == [60.0, 60.0, 20.0, 16.0]


def test_missing_result_folder(tmp_path, capsys):
    err = _error(capsys, "mvs2colmap", tmp_path / "none", tmp_path / "ws")
    assert "none" in err
    assert not (tmp_path / "ws").exists()


def test_missing_depth_map(tmp_path, capsys):
    res = make_result(tmp_path / "res")
    (res / "depth_est" / "00000001.pfm").unlink()
    err = _error(capsys, "mvs2colmap", res, tmp_path / "ws", "--quiet")
    assert "00000001.pfm" in err


def test_corrupt_depth_map(tmp_path, capsys):
    res = make_result(tmp_path / "res")
    (res / "depth_est" / "00000000.pfm").write_bytes(b"Pf\n40 32\n-1\n" + bytes(10))
    err = _error(capsys, "mvs2colmap", res, tmp_path / "ws", "--quiet")
    assert "00000000.pfm" in err and "truncated" in err


@pytest.mark.parametrize("flag, value, needle", [
    ("--min-confidence", "1.5", "--min-confidence must be a number in [0, 1]"),
    ("--num-src", "0", "--num-src must be an int >= 1"),
    ("--sparse-points", "0", "--sparse-points must be an int >= 1"),
])
def test_bad_flag_values_name_the_flag(tmp_path, capsys, flag, value, needle):
    res = make_result(tmp_path / "res")
    err = _error(capsys, "mvs2colmap", res, tmp_path / "ws", flag, value, "--quiet")
    assert needle in err


def test_existing_workspace_needs_overwrite(tmp_path, capsys):
    res = make_result(tmp_path / "res")
    assert main(["mvs2colmap", str(res), str(tmp_path / "ws"), "--quiet"]) == 0
    err = _error(capsys, "mvs2colmap", res, tmp_path / "ws", "--quiet")
    assert "--overwrite" in err and "not empty" in err
    assert main(["mvs2colmap", str(res), str(tmp_path / "ws"), "--quiet", "--overwrite"]) == 0


def test_unknown_pixel_convention_is_an_argparse_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["mvs2colmap", str(tmp_path), str(tmp_path / "ws"), "--pixel-convention", "x"])
    assert info.value.code == 2
    assert "--pixel-convention" in capsys.readouterr().err
