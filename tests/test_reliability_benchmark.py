"""benchmarks/reliability.py: its outcome classifier on hand-made runs, and its smallest group
(reader fuzzing) on this tree."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def rel():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import reliability
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return reliability


def _run(code: str, timeout: float = 60) -> tuple[int | None, str, bool]:
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=timeout)
        return p.returncode, p.stderr, False
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")
        return None, err, True


def test_classify_cli_on_real_subprocesses(rel):
    """A traceback, one clean error line, exit 0 on a broken or a valid input, a message
    without the file's name, a second line, a crash by signal and a timeout, each classified
    from the subprocess's own status and stderr."""
    rc, err, to = _run("raise KeyError('boom')")
    assert rc == 1 and rel.classify_cli(rc, err, to, broken=True) == "traceback"
    rc, err, to = _run("import sys; print('cvptools fuse: error: x.pfm: truncated', "
                       "file=sys.stderr); sys.exit(2)")
    assert rel.classify_cli(rc, err, to, broken=True, names=["x.pfm"]) == "clean"
    assert rel.classify_cli(rc, err, to, broken=True, names=["y.pfm"]) == "unclear"
    rc, err, to = _run("pass")
    assert rel.classify_cli(rc, err, to, broken=True) == "silent_wrong"
    assert rel.classify_cli(rc, err, to, broken=False) == "ok"
    rc, err, to = _run("import sys; print('cvptools fuse: error: a', file=sys.stderr); "
                       "print('more', file=sys.stderr); sys.exit(2)")
    assert rel.classify_cli(rc, err, to, broken=True) == "unclear"
    rc, err, to = _run("import os, signal; os.kill(os.getpid(), signal.SIGSEGV)")
    assert rc < 0 and rel.classify_cli(rc, err, to, broken=True) == "traceback"
    rc, err, to = _run("import time; time.sleep(30)", timeout=0.5)
    assert to and rel.classify_cli(rc, err, to, broken=True) == "hang"


def test_classify_exception(rel):
    assert rel.classify_exception(None, "", ["f.pfm"], False) == "ok"
    assert rel.classify_exception("ValueError", "/a/f.pfm:2: bad", ["f.pfm"], True) == "clean"
    assert rel.classify_exception("ValueError", "bad", ["f.pfm"], True) == "unclear"
    assert rel.classify_exception("IndexError", "f.pfm", ["f.pfm"], False) == "traceback"
    assert rel.classify_exception("MemoryError", "", ["f.pfm"], False) == "excess_memory"


def test_fuzz_cases_are_deterministic_and_seeds_valid(rel, tmp_path):
    """Same seed, same files; the unmutated seeds are valid files (this tree's readers
    read them back to the values written)."""
    from cvptools.data.io import read_cam_txt, read_pair_txt, read_pfm
    from cvptools.data.ply import read_ply

    a = rel.fuzz_cases("pfm", 6, seed=3)
    assert a == rel.fuzz_cases("pfm", 6, seed=3)
    assert a != rel.fuzz_cases("pfm", 6, seed=4)
    seeds = rel._seeds()
    (tmp_path / "d.pfm").write_bytes(seeds["pfm"][0][1]["d.pfm"])
    d = read_pfm(tmp_path / "d.pfm")
    assert d.shape == (64, 80) and d[0, 0] == 500 and d[1, 2] == 502.5
    (tmp_path / "c.txt").write_bytes(seeds["cam_txt"][0][1]["00000001_cam.txt"])
    cam = read_cam_txt(tmp_path / "c.txt")
    assert cam.depth_min == 425 and cam.depth_max == 905
    (tmp_path / "p.txt").write_bytes(seeds["pair_txt"][0][1]["pair.txt"])
    assert read_pair_txt(tmp_path / "p.txt")[3][0] == (2, 263.6)
    (tmp_path / "r.ply").write_bytes(seeds["ply"][0][1]["r.ply"])
    xyz = np.random.default_rng(0).uniform(-50, 50, (120, 3)).astype(np.float32)
    np.testing.assert_array_equal(read_ply(tmp_path / "r.ply")["xyz"], xyz)


def test_colmap_seed_reads_back(rel, tmp_path):
    """The hand-packed COLMAP text and binary models read back as written."""
    from cvptools.data.colmap import read_colmap_model

    spec = rel.tiny_colmap()
    for kind, files in (("txt", spec.text()), ("bin", spec.binary())):
        d = tmp_path / kind
        d.mkdir()
        for name, content in files.items():
            (d / name).write_bytes(content.encode() if isinstance(content, str) else content)
        m = read_colmap_model(d)
        assert sorted(m.images) == [1, 2] and m.images[2].name == "b.png"
        np.testing.assert_allclose(m.cameras[1].params, [100, 100, 40, 32])
        assert list(m.points3D[2].rgb) == [200, 100, 0]
        assert list(m.points3D[1].image_ids) == [1, 2]


def test_fuzz_group_runs_on_this_tree(rel, tmp_path):
    """The fuzz group on a handful of PFM cases: every case classified, the named
    100000x100000 header refused cleanly without allocating, the worker importing this
    tree."""
    cases, meta = rel.run_fuzz(ROOT, tmp_path, seed=1, per_reader=3, timeout=60,
                               readers=["pfm"])
    assert Path(meta["cvptools_file"]).resolve() == ROOT / "cvptools" / "__init__.py"
    assert len(cases) == len(rel.fuzz_cases("pfm", 3, 1))
    by_name = {c["name"]: c for c in cases}
    big = by_name["pfm/header_100000x100000"]
    assert big["outcome"] == "clean" and big["traced_peak_mib"] < 64
    assert all(c["outcome"] in rel.OUTCOMES for c in cases)
    counts = rel.summarise(cases)
    assert counts["tried"] == len(cases) == sum(counts[k] for k in rel.OUTCOMES)
    assert "fuzz" in rel.table({"t": {"fuzz": {"summary": counts}}}, ["fuzz"])
