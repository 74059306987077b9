"""The tutorials execute headless, fast, and their committed notebooks match the scripts.

Each tutorial runs in a fresh Jupyter kernel exactly as ``make tutorials`` runs it (nbclient,
working directory ``tutorials/``) but writes nothing. The per-tutorial budget is 3 minutes on
2 cores. Marked slow: the three take about a minute together on an idle machine.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = sorted((ROOT / "tutorials").glob("[0-9][0-9]_*.py"))

pytest.importorskip("jupytext", reason="jupytext is needed to read the tutorial scripts")
pytest.importorskip("nbclient", reason="nbclient is needed to execute the tutorials")
pytest.importorskip("ipykernel", reason="ipykernel is needed to execute the tutorials")


def _build():
    spec = importlib.util.spec_from_file_location("tutorials_build",
                                                  ROOT / "tutorials" / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_there_are_tutorials():
    names = [p.name for p in TUTORIALS]
    assert names[:3] == ["01_depth_sampling.py", "02_residual_search_range.py",
                         "03_layers_in_your_network.py"]


@pytest.mark.parametrize("path", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_committed_notebook_and_page_are_current(path):
    build = _build()
    assert not build.is_stale(path), (
        f"{path.with_suffix('.ipynb').name} is missing or differs from {path.name}: "
        "run `make tutorials`")
    nb = __import__("nbformat").read(path.with_suffix(".ipynb"), as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.get("outputs") is not None for c in code)
    assert not [o for c in code for o in c.outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    page = ROOT / "docs" / "tutorials" / f"{path.stem}.md"
    assert page.is_file(), f"{page} missing: run `make tutorials`"
    for line in page.read_text().splitlines():
        if line.startswith("![") and "](" in line:
            target = line.split("](", 1)[1].rstrip(")")
            assert (page.parent / target).is_file(), target


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("path", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_executes(path):
    build = _build()
    nb = build.execute(path)  # raises CellExecutionError naming the failing cell
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "no figure was produced"


def test_markdown_converter_keeps_text_code_outputs_and_tagged_figures():
    import base64

    import nbformat

    png = b"\x89PNG\r\n\x1a\nfake"
    nb = nbformat.v4.new_notebook()
    nb.cells = [
        nbformat.v4.new_markdown_cell("# Title\n\nSome *text*."),
        nbformat.v4.new_code_cell("print('hi')", outputs=[
            nbformat.v4.new_output("stream", name="stdout", text="hi\n")]),
        nbformat.v4.new_code_cell("fig", metadata={"tags": ["figure-demo"]}, outputs=[
            nbformat.v4.new_output("display_data", data={
                "image/png": base64.b64encode(png).decode(), "text/plain": "<Figure>"})]),
        nbformat.v4.new_code_cell("", outputs=[]),
    ]
    md, images, figures = _build().notebook_to_markdown(nb, "99_demo")
    assert "# Title\n\nSome *text*." in md
    assert "```python\nprint('hi')\n```" in md and "```text\nhi\n```" in md
    assert "![output of cell 2](99_demo_files/cell02_0.png)" in md
    assert "<Figure>" not in md  # the PNG replaces the text form
    assert images == {"99_demo_files/cell02_0.png": png}
    assert figures == {"demo": png}
    assert md.count("```python") == 2  # the empty cell is dropped
