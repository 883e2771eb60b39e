"""The flag table's cases of `verify`, `compensate`, `export`, `example` and `simulate`
(`flag_table.py`)."""

import pytest

from tests.cli.flag_table import OTHERS, SLOW, build_world, run_case

CASES = OTHERS + [c for c in SLOW if c.verb == "simulate"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("world"))


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_other_verbs_flags(case, world, tmp_path, capsys):
    run_case(case, world, tmp_path, capsys)
