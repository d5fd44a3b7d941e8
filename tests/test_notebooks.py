"""Every notebook in notebooks/ runs top to bottom, small and fast, without an error.

The notebooks read their image size and ray-tree depth from the environment
(``DIFFHALL_NOTEBOOK_SIZE``, ``DIFFHALL_NOTEBOOK_DEPTH``); here they run tiny and
shallow so that the whole set stays inside the suite's time budget. Cells check
what they show (terms summing to the render, derivatives agreeing, fits
recovering), so a notebook that runs is also a notebook whose claims hold.
"""

from __future__ import annotations

import time
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))

TEST_ENV = {
    "DIFFHALL_NOTEBOOK_SIZE": "24",
    "DIFFHALL_NOTEBOOK_DEPTH": "2",
    "MPLBACKEND": "module://matplotlib_inline.backend_inline",
}
TIME_LIMIT_S = 120.0  # per notebook, on a 2-core machine


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{path.name}: cell {i} has outputs"
            assert cell.execution_count is None, f"{path.name}: cell {i} has an execution count"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, monkeypatch):
    for key, value in TEST_ENV.items():
        monkeypatch.setenv(key, value)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        timeout=int(TIME_LIMIT_S * 2),
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError, naming the cell, on any error
    elapsed = time.perf_counter() - start
    errors = [
        out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs
        if out.output_type == "error"
    ]
    assert not errors
    images = sum(
        "image/png" in out.get("data", {})
        for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs
    )
    assert images > 0, f"{path.name} drew no figure"
    assert elapsed < TIME_LIMIT_S, f"{path.name} took {elapsed:.0f} s"
