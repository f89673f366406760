"""The notebooks: every one is kept stripped and its code parses; the soil-model notebook runs
here, and all of them run at smoke resolution with ``make notebooks`` (a study each: together
they took ~200 s of the suite's ~900 worker-seconds, so they live outside ``make test``)."""

import ast
import glob
import os

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK_DIR = os.path.join(os.path.dirname(__file__), "..", "notebooks")
NOTEBOOKS = sorted(glob.glob(os.path.join(NOTEBOOK_DIR, "*.ipynb")))
#: executed by ``make test`` too: cheap (seconds), and it exercises the kernel set-up
IN_SUITE = ("01_soil_model.ipynb",)


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 1
    assert all(os.path.basename(p) in map(os.path.basename, NOTEBOOKS) for p in IN_SUITE)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[os.path.basename(p) for p in NOTEBOOKS])
def test_notebook_is_stripped_and_parses(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), \
        "notebooks are kept with outputs stripped (regenerate with scripts/build_notebooks.py)"
    for cell in nb.cells:
        if cell.cell_type == "code":
            ast.parse("\n".join(line for line in cell.source.splitlines()
                                if not line.lstrip().startswith(("%", "!"))))


def _execute(path, monkeypatch):
    monkeypatch.setenv("JAXPEN_NOTEBOOK_RESOLUTION", "smoke")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": NOTEBOOK_DIR}}).execute()


@pytest.mark.parametrize("name", IN_SUITE)
def test_notebook_runs(name, monkeypatch):
    _execute(os.path.join(NOTEBOOK_DIR, name), monkeypatch)


@pytest.mark.notebooks
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[os.path.basename(p) for p in NOTEBOOKS])
def test_every_notebook_runs(path, monkeypatch):
    """``make notebooks``: every notebook executes at smoke resolution."""
    _execute(path, monkeypatch)
