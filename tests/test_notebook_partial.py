"""The partial measurements notebook runs top to bottom (see test_notebooks.py)."""

from tests.notebooks import NOTEBOOKS, run_notebook


def test_notebook_runs(monkeypatch):
    (path,) = [p for p in NOTEBOOKS if p.name == "04_partial_measurements.ipynb"]
    run_notebook(path, monkeypatch)
