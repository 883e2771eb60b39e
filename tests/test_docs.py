"""The documentation site: a strict MkDocs build, its checks on the API reference, the CLI
reference generated from the parser, and the file-format examples read by the loaders."""

import argparse
import csv
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import stewart_jax as sj
from stewart_jax.campaign.io.csv_files import load_measurements, read_partial
from stewart_jax.campaign.io.json_files import (
    load_distance_setup,
    load_geometry,
    load_targets,
    load_transform,
)
from stewart_jax.campaign.io.plans import load_plan
from stewart_jax.campaign.io.poses import CONTROLLER_POSE_COLUMNS, CORRECTED_COLUMNS, read_poses
from stewart_jax.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _repo_url() -> str:
    return yaml.safe_load((ROOT / "mkdocs.yml").read_text())["repo_url"]


def _hooks():
    spec = importlib.util.spec_from_file_location("docs_hooks", DOCS / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """`mkdocs build --strict` of the repository's docs into a fresh directory."""
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                          str(out)], cwd=ROOT, env=env, capture_output=True, text=True)  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "WARNING" not in run.stderr, run.stderr[-3000:]
    return out


@pytest.mark.slow
def test_strict_build_has_every_page_and_public_name(site):
    for page in ["index.html", "getting-started/index.html", "cli/index.html",
                 "file-formats/index.html", "benchmarks/index.html", "decisions/index.html",
                 "changelog/index.html", "notebooks/index.html", "guides/paper-method/index.html",
                 "guides/real-campaigns/index.html", "guides/partial-measurements/index.html",
                 "guides/design/index.html", "guides/studies/index.html",
                 "guides/reports/index.html"]:  # fmt: skip
        assert (site / page).is_file(), page
    for page in site.rglob("*.html"):  # a code fence that did not open or close shows as text
        assert "```" not in page.read_text(), page.relative_to(site)
    api = "".join(p.read_text() for p in (site / "api").rglob("index.html"))
    for name in sj.__all__:
        assert f'id="stewart_jax.{name}"' in api, name
    # every entry renders its conventions (frame, units, shape, equation)
    assert api.count("Conventions") >= len(sj.__all__)
    # the benchmark table and the changelog are included from their files, not copied
    bench = (site / "benchmarks/index.html").read_text()
    first = (ROOT / "benchmarks/results.md").read_text().split("\n", 1)[0]
    assert first.split(" on ")[0] in bench
    assert sj.__version__ in (site / "changelog/index.html").read_text()


def test_cli_reference_is_the_parser(site):
    page = (site / "cli/index.html").read_text()
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, command in sub.choices.items():
        assert f"stewart-jax {name}" in page, name
        for action in command._actions:
            if isinstance(action, argparse._HelpAction):  # -h is left out of the tables
                continue
            for flag in action.option_strings:
                assert f"<code>{flag}</code>" in page, (name, flag)


def test_api_check_names_what_is_missing(tmp_path):
    hooks = _hooks()
    assert hooks.check_api(DOCS) == []
    assert hooks.check_repo_links(DOCS, _repo_url()) == []
    # a page without one entry
    docs = tmp_path / "docs"
    shutil.copytree(DOCS / "api", docs / "api")
    page = docs / "api" / "model.md"
    page.write_text(page.read_text().replace("::: stewart_jax.compensate\n", ""))
    assert hooks.check_api(docs) == [
        "stewart_jax.compensate: 0 API entries (no page), need 1"]
    # a docstring without its units, and one without its conventions
    pkg = tmp_path / "src"
    shutil.copytree(ROOT / "stewart_jax", pkg / "stewart_jax",
                    ignore=shutil.ignore_patterns("__pycache__", "data"))  # fmt: skip
    source = pkg / "stewart_jax" / "model" / "kinematics.py"
    text = source.read_text()
    text = text.replace("        - Units: Metres.\n        - Shape: `rotation (..., 3, 3)`, "
                        "`translation (..., 3)` -> `(..., 6)`.\n        - Paper: Problem 4",
                        "        - Shape: `rotation (..., 3, 3)`, `translation (..., 3)` -> "
                        "`(..., 6)`.\n        - Paper: Problem 4", 1)  # fmt: skip
    start = text.index("    Conventions:", text.index("def forward_kinematics"))
    end = text.index('    """', start)
    text = text[:start] + text[end:]
    source.write_text(text)
    assert hooks.check_api(DOCS, root=pkg) == [
        "stewart_jax.compensate: its Conventions section does not say its units",
        "stewart_jax.forward_kinematics: the docstring has no Conventions section",
    ]


def test_a_renamed_notebook_breaks_the_links(tmp_path):
    hooks = _hooks()
    docs = tmp_path / "docs"
    shutil.copytree(DOCS, docs, ignore=shutil.ignore_patterns("images"))
    for page in docs.rglob("*.md"):  # every link to the notebook, as after a rename
        page.write_text(page.read_text().replace("02_monte_carlo_noise", "02_noise"))
    problems = hooks.check_repo_links(docs, _repo_url())
    assert "notebooks.md: links to notebooks/02_noise.ipynb, which is not in the repository" \
        in problems
    assert "notebooks/02_monte_carlo_noise.ipynb is not linked from the docs" in problems


def _examples():
    text = (DOCS / "file-formats.md").read_text()
    return dict(re.findall(r'```\w+ title="([^"]+)"\n(.*?)\n```', text, re.S))


def test_file_format_examples_load(tmp_path, capsys):
    """Every example on the file-formats page is read, as shown, by the loader that reads
    such files; `verify` scores the 3-row poses, 2-row points and 2-row distances."""
    examples = _examples()
    for name, text in examples.items():
        (tmp_path / name).write_text(text + "\n")
    f = {name: tmp_path / name for name in examples}
    geometry = str(f["geometry.json"])
    for data, extra in (
        ("measurements.csv", []),
        ("points.csv", ["--targets", str(f["targets.json"]), "--world-to-base",
                        str(f["world_to_base.json"]), "--units", "mm"]),
        ("distances.csv", ["--distance-setup", str(f["distance_setup.json"]), "--units", "mm"]),
    ):  # fmt: skip
        rc = main(["verify", "--geometry", geometry, "--measurements", str(f[data]), *extra])
        text = capsys.readouterr()
        assert rc == 0, text.err
        rows = {"measurements.csv": 3, "points.csv": 2, "distances.csv": 2}[data]
        assert re.search(rf"on \d+ of {rows} configurations", text.out), text.out

    g = load_geometry(f["geometry.json"])
    np.testing.assert_allclose(g.base, sj.zhuang_roth_1993().base, atol=1e-4)
    np.testing.assert_allclose(g.plate, sj.zhuang_roth_1993().plate, atol=1e-4)
    m = load_measurements(f["measurements.csv"])
    assert list(np.asarray(m.fixed_leg)) == [1, 1, 0] and m.commands.shape == (3, 6)
    targets = load_targets(f["targets.json"])
    np.testing.assert_allclose(targets[1], [-0.2, 0.34641, 0.02])
    points = read_partial(f["points.csv"], units="mm", targets=len(targets))
    assert np.asarray(points.measurements.points).shape == (2, 3, 3)
    distances = read_partial(f["distances.csv"], units="mm")
    np.testing.assert_allclose(np.asarray(distances.measurements.distances)[0], 1.2816946)
    setup = load_distance_setup(f["distance_setup.json"])
    np.testing.assert_allclose(np.asarray(setup.pivot), [0, 0, -0.15])
    r1, t1 = load_transform(f["world_to_base.json"])
    r2, t2 = load_transform(f["world_to_base_matrix.json"])
    for r, t in ((r1, t1), (r2, t2)):
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(t, [1.5, -2.3, 0.8])
    fixed_leg, commands = load_plan(f["plan.csv"])
    rows = len(examples["plan.csv"].split("\n")) - 1
    assert set(fixed_leg) == {1} and commands.shape == (rows, 6)
    poses = read_poses(f["poses.csv"], units="mm")
    assert poses.pose_format == "xyzabc" and poses.rotation.shape[1:] == (3, 3)
    with open(f["corrected.csv"], newline="") as fh:  # what compensate --output-poses writes
        corrected = list(csv.DictReader(fh))
    assert tuple(corrected[0]) == CONTROLLER_POSE_COLUMNS + CORRECTED_COLUMNS
    assert corrected[0]["ok"] == "1" and float(corrected[0]["Z"]) > 0
    assert corrected[1]["ok"] == "0" and corrected[1]["X"] == "" and corrected[1]["reason"]
    np.testing.assert_allclose(poses.translation[1], [0.02, -0.01, 1.03])
    calibrated = load_geometry(f["calibrated.json"])  # the diagnostics are ignored
    shipped = load_geometry(ROOT / "stewart_jax/data/example/nominal.json")
    assert np.abs(np.asarray(calibrated.base) - np.asarray(shipped.base)).max() < 0.05
    assert json.loads(examples["calibrated.json"])["diagnostics"]["rows_used"] == 108


def test_version_from_one_place(capsys):
    """pyproject reads the version from stewart_jax/_version.py; the changelog's newest entry
    names it."""
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'dynamic = ["version"]' in pyproject
    assert 'path = "stewart_jax/_version.py"' in pyproject
    newest = re.search(r"^## \[([^\]]+)\]", (ROOT / "CHANGELOG.md").read_text(), re.M)
    assert newest and newest.group(1) == sj.__version__
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--version"])
    assert capsys.readouterr().out == f"stewart-jax {sj.__version__}\n"
