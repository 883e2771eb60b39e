"""The notebooks run top to bottom (they import the package and define no API). The two
heaviest notebooks have files of their own (test_notebook_design.py,
test_notebook_partial.py), so the test workers share the notebooks' time evenly."""

import pytest

from tests.notebooks import NOTEBOOKS, run_notebook

pytestmark = pytest.mark.slow  # the full suite only (python -m pytest)

HEAVY = ("03_configuration_design.ipynb", "04_partial_measurements.ipynb")


@pytest.mark.parametrize("path", [p for p in NOTEBOOKS if p.name not in HEAVY],
                         ids=lambda p: p.name)  # fmt: skip
def test_notebook_runs(path, monkeypatch):
    run_notebook(path, monkeypatch)


def test_there_are_notebooks():
    assert NOTEBOOKS and all(any(p.name == h for p in NOTEBOOKS) for h in HEAVY)
