"""The partial measurements notebook runs top to bottom (see test_notebooks.py)."""

import pytest

from tests.notebooks import NOTEBOOKS, run_notebook

pytestmark = pytest.mark.slow  # the full suite only (python -m pytest)


def test_notebook_runs(monkeypatch):
    (path,) = [p for p in NOTEBOOKS if p.name == "04_partial_measurements.ipynb"]
    run_notebook(path, monkeypatch)
