"""The flag table's cases of `design`, `study` and `reproduce` (`flag_table.py`)."""

import pytest

from tests.cli.flag_table import SLOW, build_world, run_case

CASES = [c for c in SLOW if c.verb in ("design", "study", "reproduce")]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("world"))


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_study_verbs_flags(case, world, tmp_path, capsys):
    run_case(case, world, tmp_path, capsys)
