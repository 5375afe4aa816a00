"""The rough-vs-refined notebook: committed with the outputs of `make notebook` (30 scenes, the default
database), and run top to bottom here on 3 scenes and a coarse database, so it cannot rot."""

from __future__ import annotations

import base64
import json
import os
import re
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "rough_vs_refined.ipynb"
FIGURE = REPO / "benchmarks" / "results" / "rough_vs_refined.png"
SCENES = 3          # the suite's small set (BINPICK_NOTEBOOK_SCENES)
STEP_DEG = 20       # and its coarse database (BINPICK_NOTEBOOK_STEP)
DEFAULT_SCENES = 30  # what `make notebook` runs and commits (benchmarks/notebook.py)
DEFAULT_STEP_DEG = 5
CELL_TIMEOUT_S = 600


def kernel_spec(folder: Path) -> Path:
    """A "python3" kernel spec running this very interpreter (the venv's, where binpick is installed)."""
    spec = folder / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (binpick tests)", "language": "python"}))
    return folder


def text_outputs(notebook) -> list[str]:
    """Printed text and Markdown of every code cell, in order."""
    texts = []
    for cell in notebook.cells:
        for output in cell.get("outputs", []):
            if output.get("output_type") == "stream":
                texts.append(output["text"])
            elif "data" in output:
                texts.append(output["data"].get("text/markdown", output["data"].get("text/plain", "")))
    return texts


@pytest.fixture(scope="module")
def executed(tmp_path_factory, request):
    """The notebook, executed in a fresh kernel with the test's small settings and an empty cache."""
    monkeypatch = pytest.MonkeyPatch()
    request.addfinalizer(monkeypatch.undo)
    work = tmp_path_factory.mktemp("notebook")
    monkeypatch.setenv("BINPICK_NOTEBOOK_SCENES", str(SCENES))
    monkeypatch.setenv("BINPICK_NOTEBOOK_STEP", str(STEP_DEG))
    monkeypatch.setenv("BINPICK_CACHE", str(work / "cache"))
    monkeypatch.setenv("JUPYTER_PATH", str(kernel_spec(work / "jupyter")))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    # The kernel runs in a scratch folder: put the repository first on its path, as running from it would.
    monkeypatch.setenv("PYTHONPATH", str(REPO), prepend=os.pathsep)
    notebook = nbformat.read(str(NOTEBOOK), as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(work)}})
    client.execute()  # raises CellExecutionError at the first failing cell
    return notebook


def test_committed_with_the_outputs_of_make_notebook():
    """The committed notebook shows what it found: every code cell ran, on the default run's settings,
    and the README's figure is its main figure."""
    notebook = nbformat.read(str(NOTEBOOK), as_version=4)
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert code and all(cell.execution_count is not None for cell in code)
    assert not [o for cell in code for o in cell.outputs if o.get("output_type") == "error"]
    text = "\n".join(text_outputs(notebook))
    assert f"{DEFAULT_SCENES} scenes from seed 0, database step {DEFAULT_STEP_DEG:g} deg" in text
    assert re.search(rf"scenes evaluated: {DEFAULT_SCENES} \(\d+ picks matched\)", text)
    main = [cell for cell in code if "main-figure" in cell.metadata.get("tags", [])]
    assert len(main) == 1
    png = [o["data"]["image/png"] for o in main[0].outputs if "image/png" in o.get("data", {})]
    assert len(png) == 1 and base64.b64decode(png[0]) == FIGURE.read_bytes()


def test_runs_without_errors(executed):
    errors = [output for cell in executed.cells for output in cell.get("outputs", [])
              if output.get("output_type") == "error"]
    assert not errors


def test_summary_of_the_small_set(executed):
    text = "\n".join(text_outputs(executed))
    assert f"{SCENES} scenes from seed 0, database step {STEP_DEG} deg" in text
    assert re.search(rf"scenes evaluated: {SCENES} \(\d+ picks matched\)", text)
    strict = re.search(r"strict-correct \(0.5 mm, 2 deg\): rough (\d+)/(\d+) .*, refined (\d+)/(\d+)", text)
    assert strict, text
    assert int(strict.group(2)) == int(strict.group(4)) == SCENES
    assert int(strict.group(3)) >= int(strict.group(1))  # refinement does not lose strict picks
    better = re.search(r"refined ADD-S < rough ADD-S: (\d+)/(\d+)", text)
    assert better and int(better.group(1)) >= 1


def test_table_has_a_row_per_scene(executed):
    tables = [t for t in text_outputs(executed) if t.startswith("| scene | config | status")]
    assert len(tables) == 1
    rows = tables[0].splitlines()[2:]
    assert [row.split("|")[1].strip() for row in rows] == [str(i) for i in range(SCENES)]


def test_draws_the_figures(executed):
    images = [output for cell in executed.cells for output in cell.get("outputs", [])
              if "image/png" in output.get("data", {})]
    assert len(images) == 3  # histograms, CDFs, overlays
