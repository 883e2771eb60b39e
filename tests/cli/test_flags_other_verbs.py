"""The flag table's cases of `verify`, `compensate`, `export`, `example` and `simulate`
(`flag_table.py`)."""

import pytest

from tests.cli import flag_table
from tests.cli.flag_table import OTHERS, SLOW, run_case

world = flag_table.world  # the fixture: the machine, built once for this file

CASES = OTHERS + [c for c in SLOW if c.verb == "simulate"]


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_other_verbs_flags(case, world, tmp_path, capsys):
    run_case(case, world, tmp_path, capsys)
