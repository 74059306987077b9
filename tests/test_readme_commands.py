"""Every shell command of README.md and docs/*.md works as documented.

The fenced ``bash`` blocks of README.md and of the pages directly in docs/ (not
docs/tutorials/, which tutorials/build.py generates from executed notebooks) are split into
commands (comments dropped, ``\\`` continuations joined). Then:

* every ``cvptools ...`` command parses with the real parser, exactly as written (so every
  subcommand and flag it names exists); ``torchrun ... -m cvptools.train ...`` parses with
  that module's parser; ``make TARGET`` names a target of the Makefile; ``pip`` commands
  (downloads) and other programs are listed but not run;
* the commands of :data:`FULL_RUN` run to completion, in document order, in one temporary
  folder (``test_documented_commands_run``, marked slow), with the substitutions of
  :data:`SMALLER` that make them small. The DTU commands run on a stand-in built from the
  synthetic scene the README writes: ``DTU_TEST_ROOT/scan1`` holds its images, cameras and
  ``pair.txt`` (DTU's test layout), ``DTU_EVAL`` its ground-truth cloud as
  ``Points/stl/stl001_total.ply`` with an observation mask covering its evaluation box and a
  ground plane below everything (DTU's evaluation layout), since DTU itself is a download;
* the ``python`` blocks of :data:`PYTHON_RUN` run too (slow), each distinct block once; the
  other pages' blocks name inputs of the reader's own (a COLMAP workspace, ...) and are
  only compiled.

Commands that are only parsed, and why, are in :data:`PARSE_ONLY` (by subcommand).
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: The documented commands run to completion (as written in the docs, comments dropped).
FULL_RUN = (
    "cvptools synth scenes --views 10 --point-spacing 1 --size 160x128",
    "cvptools plan scenes/scene_20000",
    "cvptools reconstruct scenes/scene_20000 --out out",
    "cvptools infer DTU_TEST_ROOT --out out --views 5",
    "cvptools fuse out/scan1 --out scan1.ply --preset dtu",
    "cvptools evaluate --dtu-root DTU_EVAL --recon-dir . --scans 1",
    "cvptools plan --size 640x480",
    "cvptools --version",
)

#: Pages whose ``python`` blocks run to completion (the others are compiled only).
PYTHON_RUN = ("README.md", "docs/index.md", "docs/kornia.md")

#: Substitutions applied to :data:`FULL_RUN` before running: a smaller synthetic scene
#: (80x64 px, one pyramid level, 6 views) keeps the chain at seconds per command.
SMALLER = (("--size 160x128", "--size 80x64"), ("--views 10", "--views 6"))

#: Why the other ``cvptools`` commands are only parsed, by command text or subcommand.
PARSE_ONLY = {
    "cvptools reconstruct scenes/scene_20000 --out out --device cuda:0": "needs a GPU; the "
                                                                          "same on the CPU runs",
    "cvptools infer my_scenes/ --out depth_out --weights adapted.pt": "needs weights adapted "
        "to your scenes; tests/pipeline/test_infer.py runs infer --weights on saved weights",
    "cvptools reconstruct MY_SCENE --out OUT": "a placeholder scene; the same command runs on "
        "scenes/scene_20000 above",
    "cvptools reconstruct scenes/temple --out out": "needs the Middlebury set imported by "
        "convert; benchmarks/real_scenes.py reconstructs it",
    "demo": "a 640x480 reconstruction of minutes; tests/pipeline/test_demo.py runs it small",
    "train": "training takes hours; tests/training runs the loop on tiny data",
    "colmap2mvs": "needs a COLMAP model of your photos; tests/data/test_colmap.py converts "
                  "hand-written models",
    "convert-checkpoint": "needs the checkpoint released with the paper (tests/models use "
                          "it when its fixtures are present)",
    "convert": "needs the real photo sets; tests/commands/test_convert.py converts "
               "hand-written ones",
    "mvs2colmap": "needs an inference output; tests/commands/test_mvs2colmap.py and "
                  "tests/pipeline/test_colmap_workspace.py run it",
    "adapt": "fine-tuning takes minutes to hours; tests/training/test_adapt.py and "
             "tests/commands/test_adapt_cli.py run it small",
    "export": "exports the full network; tests/pipeline/test_export_onnx.py runs it small",
}


@dataclass(frozen=True)
class Command:
    """One documented shell command."""

    path: Path
    line: int
    text: str  # as written, the comment dropped
    argv: tuple[str, ...]

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def fenced_blocks(path: Path, languages: tuple[str, ...]) -> list[tuple[int, str]]:
    """``(first line number, text)`` of the fenced blocks of ``path`` in ``languages``."""
    blocks, current, start, lang = [], None, 0, None
    for i, line in enumerate(path.read_text().splitlines(), 1):
        fence = re.match(r"^\s*```(\w*)\s*$", line)
        if current is None and fence:
            current, start, lang = [], i + 1, fence.group(1)
        elif current is not None and re.match(r"^\s*```\s*$", line):
            if lang in languages:
                blocks.append((start, "\n".join(current)))
            current = None
        elif current is not None:
            current.append(line)
    return blocks


def shell_commands(path: Path) -> list[Command]:
    """The commands of the ``bash`` / ``sh`` / ``shell`` / ``console`` blocks of ``path``."""
    out = []
    for start, block in fenced_blocks(path, ("bash", "sh", "shell", "console")):
        pending, first = "", None
        for k, raw in enumerate(block.splitlines()):
            line = raw[2:] if raw.startswith("$ ") else raw
            if first is None:
                first = start + k
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1] + " "
                continue
            argv = tuple(shlex.split(pending + line, comments=True))
            if argv:
                out.append(Command(path, first, shlex.join(argv), argv))
            pending, first = "", None
    return out


def documented_commands() -> list[Command]:
    return [c for p in DOCS for c in shell_commands(p)]


def _make_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([A-Za-z][\w-]*):", text, flags=re.M))


def _parse_cvptools(argv: list[str]) -> str:
    """Parse ``cvptools argv``; returns the subcommand ('' for bare options like --version)."""
    from cvptools.cli import build_parser

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --version, --help exit 0 after printing
        assert exc.code == 0, f"cvptools {shlex.join(argv)}: the parser refused it"
        return ""
    assert getattr(args, "func", None) is not None, f"cvptools {shlex.join(argv)}: no command"
    return args.command


# --------------------------------------------------------------------------- fast checks
def test_the_documents_have_commands():
    cmds = documented_commands()
    progs = {c.argv[0] for c in cmds}
    assert {"cvptools", "make"} <= progs, progs
    assert sum(c.argv[0] == "cvptools" for c in cmds) >= 10


def test_every_full_run_command_is_documented():
    texts = {c.text for c in documented_commands()}
    missing = [t for t in FULL_RUN if t not in texts]
    assert not missing, f"FULL_RUN names commands the docs no longer have: {missing}"


def test_every_documented_command_parses(capsys):
    cmds = documented_commands()
    targets = _make_targets()
    unexplained = []
    for c in cmds:
        prog, rest = c.argv[0], list(c.argv[1:])
        if prog == "cvptools":
            sub = _parse_cvptools(rest)
            if c.text not in FULL_RUN and c.text not in PARSE_ONLY and sub not in PARSE_ONLY:
                unexplained.append(c.where)
        elif prog == "torchrun":
            assert "-m" in rest, c.where
            module = rest[rest.index("-m") + 1]
            assert module == "cvptools.train", f"{c.where}: torchrun of {module}"
            from cvptools.train import build_parser

            build_parser().parse_args([a for a in rest[rest.index("-m") + 2:] if a != "..."])
        elif prog == "make":
            assert rest and all(t in targets for t in rest), f"{c.where}: {c.text}"
        # pip (downloads), python -c (run by a slow test) and other programs are not parsed.
    capsys.readouterr()
    if unexplained:  # parsed only: add them to FULL_RUN, or say why in PARSE_ONLY
        warnings.warn(f"documented commands only parsed: {', '.join(unexplained)}",
                      stacklevel=1)


# --------------------------------------------------------------------------- full runs
def _dtu_test_root(work: Path) -> None:
    """DTU's test layout, ``DTU_TEST_ROOT/scan1``, from the synthetic scene."""
    scene, scan = work / "scenes" / "scene_20000", work / "DTU_TEST_ROOT" / "scan1"
    for sub in ("images", "cams"):
        shutil.copytree(scene / sub, scan / sub)
    shutil.copy(scene / "pair.txt", scan / "pair.txt")


def _dtu_eval_root(work: Path) -> None:
    """DTU's evaluation layout, ``DTU_EVAL``, with the synthetic scene's ground truth."""
    import json

    from scipy.io import savemat

    scene, root = work / "scenes" / "scene_20000", work / "DTU_EVAL"
    (root / "Points" / "stl").mkdir(parents=True)
    (root / "ObsMask").mkdir()
    shutil.copy(scene / "points.ply", root / "Points" / "stl" / "stl001_total.ply")
    bounds = np.asarray(json.loads((scene / "scene.json").read_text())["bounds"])
    res = 4.0
    shape = np.ceil((bounds[1] - bounds[0]) / res).astype(int) + 1
    savemat(root / "ObsMask" / "ObsMask1_10.mat",
            {"ObsMask": np.ones(shape, dtype=bool), "BB": bounds, "Res": np.array([[res]])})
    savemat(root / "ObsMask" / "Plane1.mat", {"P": np.array([[0.0], [0.0], [0.0], [1.0]])})


#: Set-up run before a command of :data:`FULL_RUN` (the DTU stand-ins).
BEFORE = {
    "cvptools infer DTU_TEST_ROOT --out out --views 5": _dtu_test_root,
    "cvptools evaluate --dtu-root DTU_EVAL --recon-dir . --scans 1": _dtu_eval_root,
}


def _smaller(text: str) -> list[str]:
    for old, new in SMALLER:
        text = text.replace(old, new)
    return shlex.split(text)


def _check_outputs(text: str, out: str, work: Path) -> None:
    """What each full-run command must have written or printed."""
    if text.startswith("cvptools synth"):
        assert (work / "scenes" / "scene_20000" / "pair.txt").is_file()
        assert "scenes/scene_20000" in out
    elif text.startswith("cvptools plan scenes"):
        assert "1 pyramid levels" in out and "GiB" in out and "GFLOP" in out
    elif text.startswith("cvptools reconstruct"):
        assert (work / "out" / "scene_20000.ply").is_file()
        assert "out/scene_20000.ply" in out and "[u]" in out
        assert (work / "out" / "metrics.json").is_file()
    elif text.startswith("cvptools infer"):
        assert len(list((work / "out" / "scan1" / "depth_est").glob("*.pfm"))) == 6
    elif text.startswith("cvptools fuse"):
        assert (work / "scan1.ply").is_file() and "scan1.ply" in out
    elif text.startswith("cvptools evaluate"):
        row = next(line for line in out.splitlines() if line.startswith("scan1 "))
        acc = float(row.split()[1])
        assert 0 < acc < 20, row  # mm, on the synthetic stand-in
    elif text.startswith("cvptools plan --size"):
        assert "4 pyramid levels" in out


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_documented_commands_run(tmp_path, monkeypatch, capsys):
    from cvptools.cli import main

    documented = {c.text: c for c in documented_commands()}
    monkeypatch.chdir(tmp_path)
    for text in FULL_RUN:
        cmd = documented[text]
        if text in BEFORE:
            BEFORE[text](tmp_path)
        argv = _smaller(text)
        try:
            rc = main(argv[1:])
        except SystemExit as exc:  # --version
            rc = exc.code
        captured = capsys.readouterr()
        assert rc == 0, f"{cmd.where}: {shlex.join(argv)} failed:\n{captured.err[-2000:]}"
        _check_outputs(text, captured.out, tmp_path)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_documented_python_examples_run(tmp_path, monkeypatch, capsys):
    blocks = {}
    for path in DOCS:
        for line, text in fenced_blocks(path, ("python",)):
            where = f"{path.relative_to(ROOT)}:{line}"
            code = compile(text, where, "exec")  # every block is valid Python
            if str(path.relative_to(ROOT)) in PYTHON_RUN and ">>>" not in text:
                blocks.setdefault(text, (where, code))
    assert len(blocks) >= 2
    monkeypatch.chdir(tmp_path)
    for where, code in blocks.values():
        namespace: dict = {"__name__": "__docs__"}
        try:
            exec(code, namespace)
        except Exception as exc:  # pragma: no cover - the message is the point
            pytest.fail(f"{where}: the example raised {type(exc).__name__}: {exc}")
    capsys.readouterr()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_documented_python_c_commands_run(tmp_path):
    for c in documented_commands():
        if c.argv[0] == "python" and len(c.argv) == 3 and c.argv[1] == "-c":
            res = subprocess.run([sys.executable, "-c", c.argv[2]], cwd=tmp_path,
                                 capture_output=True, text=True, timeout=120)
            assert res.returncode == 0, f"{c.where}: {res.stderr[-1000:]}"
