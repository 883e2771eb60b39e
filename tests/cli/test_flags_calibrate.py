"""The flag table's `calibrate` cases (`flag_table.py`)."""

import pytest

from tests.cli import flag_table
from tests.cli.flag_table import CALIBRATE, run_case

world = flag_table.world  # the fixture: the machine, built once for this file


@pytest.mark.slow
@pytest.mark.parametrize("case", CALIBRATE, ids=lambda c: c.name)
def test_calibrate_flags(case, world, tmp_path, capsys):
    run_case(case, world, tmp_path, capsys)
