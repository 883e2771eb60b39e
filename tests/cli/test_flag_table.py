"""The flag table covers the parser: every flag of every verb has a case that passes it
on a success path and checks its effect (`flag_table.py`; the cases run in
`test_flags_*.py`)."""

import re
from pathlib import Path

from stewart_jax.cli import build_parser
from tests.cli.flag_table import ALL_CASES, ELSEWHERE, missing_flags, parser_flags

ROOT = Path(__file__).resolve().parents[2]


def test_every_parser_flag_has_a_case():
    assert missing_flags(build_parser()) == []


def test_a_flag_added_to_the_parser_without_a_case_is_named():
    parser = build_parser()
    verify = next(a for a in parser._actions if hasattr(a, "choices") and a.choices)
    verify.choices["verify"].add_argument("--new-flag", type=float)
    assert missing_flags(parser) == ["verify --new-flag"]


def test_the_table_names_real_flags_and_tests():
    flags = parser_flags(build_parser())
    stale = [(c.name, f) for c in ALL_CASES for f in c.flags if (c.verb, f) not in flags]
    assert stale == []
    assert len({c.name for c in ALL_CASES}) == len(ALL_CASES)
    for (verb, flag), test in ELSEWHERE.items():
        path, name = test.split("::")
        source = (ROOT / path).read_text()
        body = re.search(rf"def {name}\(.*?(?=\ndef |\n@|\Z)", source, re.S)
        assert body and f'"{flag}"' in body.group(0), (verb, flag, test)
