"""Every notebook in notebooks/ runs top to bottom, as a reader runs it, without an error.

Each runs once, at its default image size and ray-tree depth (the environment
variables ``DIFFHALL_NOTEBOOK_SIZE`` and ``DIFFHALL_NOTEBOOK_DEPTH``, which a reader
may set to make them smaller, are cleared here). Cells check what they show (terms
summing to the render, the two modes of differentiation agreeing, fits recovering),
so a notebook that runs is also a notebook whose claims hold at the size it is read
at.
"""

from __future__ import annotations

import resource
import time
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))

TEST_ENV = {"MPLBACKEND": "module://matplotlib_inline.backend_inline"}
SIZE_VARIABLES = ("DIFFHALL_NOTEBOOK_SIZE", "DIFFHALL_NOTEBOOK_DEPTH")
TIME_LIMIT_S = 120.0  # per notebook, on a 2-core machine


def _children_cpu_s() -> float:
    """CPU seconds used by this process's finished children (the notebook kernels)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def test_notebooks_exist():
    names = [p.name for p in NOTEBOOKS]
    for expected in ("01_hall_model.ipynb", "02_gradients.ipynb", "03_material_fitting.ipynb"):
        assert expected in names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{path.name}: cell {i} has outputs"
            assert cell.execution_count is None, f"{path.name}: cell {i} has an execution count"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_at_its_default_size(path, monkeypatch):
    for key, value in TEST_ENV.items():
        monkeypatch.setenv(key, value)
    for key in SIZE_VARIABLES:
        monkeypatch.delenv(key, raising=False)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        timeout=600,  # per cell: generous, the CPU-time check below is the budget
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    start, start_cpu = time.perf_counter(), _children_cpu_s()
    client.execute()  # raises CellExecutionError, naming the cell, on any error
    elapsed, cpu = time.perf_counter() - start, _children_cpu_s() - start_cpu
    print(f"{path.name}: {elapsed:.1f} s wall, {cpu:.1f} s kernel CPU")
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
    # Wall time depends on whatever else the machine runs; the kernel's CPU time does
    # not, and bounds the wall time of this (CPU-bound) work on an idle machine.
    assert cpu < TIME_LIMIT_S, f"{path.name} used {cpu:.0f} s of CPU ({elapsed:.0f} s wall)"
