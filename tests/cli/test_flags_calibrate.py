"""The flag table's `calibrate` cases (`flag_table.py`)."""

import pytest

from tests.cli.flag_table import CALIBRATE, build_world, run_case


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("world"))


@pytest.mark.slow
@pytest.mark.parametrize("case", CALIBRATE, ids=lambda c: c.name)
def test_calibrate_flags(case, world, tmp_path, capsys):
    run_case(case, world, tmp_path, capsys)
