"""The flag table's cases of `design`, `study` and `reproduce` (`flag_table.py`)."""

import pytest

from tests.cli import flag_table
from tests.cli.flag_table import SLOW, run_case

world = flag_table.world  # the fixture: the machine, built once for this file

CASES = [c for c in SLOW if c.verb in ("design", "study", "reproduce")]


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_study_verbs_flags(case, world, tmp_path, capsys):
    run_case(case, world, tmp_path, capsys)
