"""The flag table covers the parser: every flag of every verb has a case that passes it
on a success path and checks its effect (`flag_table.py`; the cases run in
`test_flags_*.py`)."""

import re
from pathlib import Path

import pytest

from stewart_jax.cli import build_parser, main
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


REFUSALS = {  # verb: (argv with {d} the directory, the output that exists)
    "calibrate": ("calibrate --nominal {d}/nominal.json --measurements {d}/measurements.csv "
                  "--output {d}/out.json", "out.json"),
    "calibrate --report": ("calibrate --nominal {d}/nominal.json --measurements "
                           "{d}/measurements.csv --output {d}/new.json --report {d}/rep",
                           "rep/report.json"),
    "verify": ("verify --geometry {d}/nominal.json --measurements {d}/holdout.csv --output "
               "{d}/out.json", "out.json"),
    "compensate": ("compensate --geometry {d}/nominal.json --poses {d}/poses.csv --output "
                   "{d}/out.csv", "out.csv"),
    "export": ("export --geometry {d}/nominal.json --format csv --output-dir {d}/exp",
               "exp/joints.csv"),
    "simulate": ("simulate --output-dir {d}/sim", "sim/truth.json"),
    "design": ("design --configurations 7 --output {d}/plan.csv", "plan.csv"),
    "reproduce": ("reproduce --quick --output-dir {d}/rep", "rep/report.md"),
    "example": ("example --output-dir {d}/ex", "ex/holdout.csv"),
}


@pytest.mark.parametrize("verb", list(REFUSALS))
def test_an_earlier_output_is_refused_without_overwrite(verb, tmp_path, capsys):
    """One rule for outputs: an output an earlier run left is named and refused, before any
    work, unless --overwrite; the file is untouched."""
    assert main(["example", "--output-dir", str(tmp_path)]) == 0
    (tmp_path / "poses.csv").write_text("X,Y,Z,A,B,C\n0,0,1,0,0,0\n")
    argv, existing = REFUSALS[verb]
    target = tmp_path / existing
    target.parent.mkdir(exist_ok=True)
    target.write_text("earlier\n")
    capsys.readouterr()
    assert main(argv.format(d=tmp_path).split()) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(target) in err and "pass --overwrite" in err, err
    assert target.read_text() == "earlier\n"
    assert not (tmp_path / "new.json").exists()
