"""Running a notebook in a fresh kernel, for the notebook tests."""

from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))


def run_notebook(path: Path, monkeypatch) -> None:
    """Execute `path` top to bottom at the tests' small size; no cell may raise."""
    monkeypatch.setenv("STEWART_JAX_NOTEBOOK_TRIALS", "32")  # --quick-sized studies
    nb = nbformat.read(path, as_version=4)
    # a guard against a hung kernel, not a speed check (speed is benchmarks/' business):
    # cold compiles on a slow 2-core day take minutes a cell
    NotebookClient(nb, timeout=1200, kernel_name="python3").execute()
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"
    ]
    assert not errors
