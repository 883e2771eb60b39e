"""Release readiness: the sdist and the wheel build from the repository, and the wheel,
installed into a fresh virtual environment with its dependencies, runs its command line on
the shipped example and the README's Python example, away from the source tree."""

import json
import os
import re
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

import stewart_jax as sj
from tests.conftest import child_xla_flags

pytestmark = pytest.mark.slow  # the full suite only (python -m pytest)

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, **kwargs):
    run = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    assert run.returncode == 0, f"{cmd}\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}"
    return run.stdout


def test_wheel_installs_and_runs_in_a_fresh_venv(tmp_path):
    dist = tmp_path / "dist"
    # the sdist first, then the wheel built from the sdist: a file the sdist lacks fails here
    _run([sys.executable, "-m", "build", "--outdir", str(dist), str(ROOT)])
    version = sj.__version__
    wheel = dist / f"stewart_jax-{version}-py3-none-any.whl"
    sdist = dist / f"stewart_jax-{version}.tar.gz"
    assert wheel.is_file() and sdist.is_file(), sorted(p.name for p in dist.iterdir())

    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        metadata = z.read(f"stewart_jax-{version}.dist-info/METADATA").decode()
        entry_points = z.read(f"stewart_jax-{version}.dist-info/entry_points.txt").decode()
    for name in ("stewart_jax/cli/parser.py", "stewart_jax/reports/page.py",
                 "stewart_jax/calibration/output_error/front.py",
                 "stewart_jax/data/example/measurements.csv",
                 "stewart_jax/data/example/nominal.json", f"stewart_jax-{version}.dist-info/"
                 "licenses/LICENSE"):  # fmt: skip
        assert name in names, name
    assert not any(n.startswith(("tests/", "docs/", "benchmarks/")) for n in names)
    assert "stewart-jax = stewart_jax.cli:run" in entry_points
    for field in ("Requires-Python: >=3.11", "License-Expression: MIT",
                  "Classifier: Programming Language :: Python :: 3.11",
                  "Project-URL: Documentation", "Project-URL: Changelog",
                  "Provides-Extra: docs", "Requires-Dist: jax"):  # fmt: skip
        assert field in metadata, field
    with tarfile.open(sdist) as t:
        members = {m.split("/", 1)[1] for m in t.getnames() if "/" in m}
    for name in ("pyproject.toml", "README.md", "CHANGELOG.md", "LICENSE", "mkdocs.yml",
                 "docs/hooks.py", "tests/conftest.py", "stewart_jax/__init__.py"):  # fmt: skip
        assert name in members, name

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)])
    _run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", str(wheel)])

    work = tmp_path / "work"  # away from the source tree: only the installed wheel imports
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    # the suite's compilation cache and store (inherited): the wheel's modules are the
    # tree's, so the programs it builds are those the suite has stored (a changed source
    # would only miss the store and trace); a user's cold first run is benchmarks/compile's
    env.update(XLA_FLAGS=child_xla_flags(),
               PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}")  # fmt: skip
    python, cli = str(venv / "bin" / "python"), str(venv / "bin" / "stewart-jax")
    where = _run([python, "-c", "import stewart_jax; print(stewart_jax.__file__)"], cwd=work,
                 env=env)  # fmt: skip
    assert Path(where.strip()).is_relative_to(venv), where
    assert _run([cli, "--version"], cwd=work, env=env) == f"stewart-jax {version}\n"

    printed = _run([cli, "example", "--output-dir", "ex"], cwd=work, env=env)
    assert "stewart-jax calibrate --nominal ex/nominal.json" in printed
    out = _run([cli, "calibrate", "--nominal", "ex/nominal.json", "--measurements",
                "ex/measurements.csv", "--output", "ex/calibrated.json"], cwd=work, env=env)
    assert "108 of 108 rows used" in out
    calibrated = json.loads((work / "ex/calibrated.json").read_text())
    truth = json.loads((work / "ex/truth.json").read_text())
    assert calibrated["diagnostics"]["problems"] == []
    for key in ("base", "plate", "offsets"):  # noise V, 108 rows: errors of about 0.1 mm
        error = np.abs(np.subtract(calibrated[key], truth[key])).max()
        assert error < 1e-3, (key, error)
    verified = _run([cli, "verify", "--geometry", "ex/calibrated.json", "--measurements",
                     "ex/holdout.csv"], cwd=work, env=env)  # fmt: skip
    assert "on 40 of 40 configurations" in verified

    readme = (ROOT / "README.md").read_text()
    example = re.search(r"## Python quick-start\n\n```python\n(.*?)```", readme, re.S).group(1)
    assert len(example.strip().splitlines()) <= 14
    lines = _run([python, "-c", example], cwd=work, env=env).strip().splitlines()
    assert lines[0].startswith("[] "), lines  # no failed leg; the largest std follows
    assert 0 < float(lines[0].split()[1]) < 1e-3
    assert 0 < float(lines[1]) < 1e-3, lines  # mean position error after calibration, m


def test_example_writes_the_shipped_files_and_never_overwrites(tmp_path, capsys):
    from stewart_jax.cli import main
    from stewart_jax.cli.example import EXAMPLE_FILES

    out = tmp_path / "ex"
    assert main(["example", "--output-dir", str(out)]) == 0
    shipped = ROOT / "stewart_jax" / "data" / "example"
    for name in EXAMPLE_FILES:
        assert (out / name).read_bytes() == (shipped / name).read_bytes(), name
    m = sj.load_measurements(out / "measurements.csv")
    assert m.commands.shape == (108, 6)
    assert f"stewart-jax calibrate --nominal {out}/nominal.json" in capsys.readouterr().out
    (out / "holdout.csv").write_text("mine\n")
    assert main(["example", "--output-dir", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"stewart-jax: error: {out}/nominal.json: exists (and 3 more of its "
                   "files), from an earlier run; pass --overwrite to replace them")
    assert (out / "holdout.csv").read_text() == "mine\n"
    assert main(["example", "--output-dir", str(tmp_path / "no" / "such")]) == 2
    assert "parent directory" in capsys.readouterr().err
