"""The documentation builds with ``mkdocs build --strict`` (every warning is an error)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

for module in ("mkdocs", "mkdocstrings", "material"):
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed (pip install -e '.[docs]')",
                    allow_module_level=True)


def _hook():
    spec = importlib.util.spec_from_file_location(
        "cli_reference", ROOT / "docs" / "hooks" / "cli_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(600)
def test_mkdocs_strict_build(tmp_path):
    site = tmp_path / "site"
    res = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    log = res.stdout + res.stderr
    assert res.returncode == 0, log[-4000:]
    warnings = [line for line in log.splitlines() if re.match(r"^\S*WARNING\b", line)]
    assert not warnings, "\n".join(warnings)
    for page in ("index.html", "concepts/index.html", "design/index.html", "cli/index.html",
                 "tutorials/01_depth_sampling/index.html", "api/geometry/index.html"):
        assert (site / page).is_file(), page
    # The API pages were rendered from docstrings, not left as ::: directives.
    geometry = (site / "api/geometry/index.html").read_text()
    assert "residual_search_range" in geometry and ":::" not in geometry


def test_cli_page_lists_every_command_and_flag():
    from cvptools.cli import build_parser

    md = _hook().cli_markdown()
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    assert sub.choices, "no subcommand registered"
    for name, p in sub.choices.items():
        assert f"## `{name}`" in md
        for action in p._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}`" in md, (name, flag)
