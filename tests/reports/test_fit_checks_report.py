"""The report's "Fit checks" (issue 54): each row's residual size against its row number, a
suspected step drawn at its row, the χ² and row-order verdicts beside the figure, a failed
check in red. Campaigns of our own: 80 free poses, noise V, the second 40 measured from a
station moved by 2 deg and 37 mm (`simulate --sessions 2`); with the session column the
fit is clean, without it the instrument's move is a misfit from the first of those rows."""

import dataclasses
import json
import re
from pathlib import Path

import jax
import numpy as np
import pytest
from matplotlib.colors import to_hex

import stewart_jax as sj
from stewart_jax.cli import main
from stewart_jax.reports.content import FIGURES
from stewart_jax.reports.figures import OUTLIER, fit_checks
from tests.reports.test_report import check_report

# noise V: uniform ±2e-4 rad, ±2e-5 m per component, so its standard deviations a/√3
SIGMA = (f"{2e-4 / np.sqrt(3):.6g}", f"{2e-5 / np.sqrt(3):.6g}")
CHECK = re.compile(r'<li class="(failed|passed|untested|info)">(.*?)</li>')


def _checks(directory) -> list[tuple[str, str]]:
    """The page's check lines: `(status, text without tags)`."""
    page = (Path(directory) / "index.html").read_text(encoding="utf-8")
    section = page[page.index("<h2>Fit checks</h2>"):page.index("<h2>Residuals</h2>")]
    return [(s, re.sub(r"<[^>]+>", "", t)) for s, t in CHECK.findall(section)]


def _title(fig):
    """The figure's suptitle, as its text artist (for its colour)."""
    return next(t for t in fig.texts if t.get_text() == fig.get_suptitle())


def _step_lines(fig) -> dict:
    """`{gid: x}` of the figure's step lines."""
    out = {}
    for line in fig.axes[0].lines:
        gid = line.get_gid()
        if gid and gid.startswith("step row "):
            x = np.asarray(line.get_xdata(), float)
            assert x[0] == x[1], gid  # vertical
            out[gid] = float(x[0])
    return out


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """`(directory, first spreadsheet row of the moved session)`: the simulated files and
    `moved.csv`, the same rows without the session column."""
    d = tmp_path_factory.mktemp("fit-checks")
    assert main(["simulate", "--output-dir", str(d / "sim"), "--free", "80", "--noise", "V",
                 "--sessions", "2", "--station-move", "2", "37"]) == 0  # fmt: skip
    lines = (d / "sim" / "measurements.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[-1] == "session"
    labels = [r.rsplit(",", 1)[1] for r in lines[1:]]
    first = labels.index("s2") + 2  # the header is row 1
    assert labels[: first - 2] == ["s1"] * (first - 2) and set(labels[first - 2:]) == {"s2"}
    (d / "moved.csv").write_text("\n".join(r.rsplit(",", 1)[0] for r in lines) + "\n")
    return d, first


def _calibrate(capsys, d, measurements, name, *extra):
    capsys.readouterr()
    report = d / name
    assert main(["calibrate", "--nominal", str(d / "sim" / "nominal.json"), "--measurements",
                 str(measurements), "--output", str(d / f"{name}.json"), "--method", "joint",
                 "--report", str(report), *extra]) == 0  # fmt: skip
    out = capsys.readouterr().out
    pngs = sorted(p.name for p in report.glob("*.png"))
    # the count the CLI prints is the figures written: the new one among them
    assert f"wrote {report / 'index.html'} ({len(pngs)} figures, report.json)" in out
    assert len(pngs) == len(FIGURES["calibration"]) == 6 and "fit_checks.png" in pngs
    data, page = check_report(report)
    return data, page, out


@pytest.mark.slow
def test_a_moved_instrument_is_drawn_at_its_row_and_fails_the_checks(campaign, capsys):
    d, first = campaign
    data, page, out = _calibrate(capsys, d, d / "moved.csv", "moved", "--pose-noise", *SIGMA)
    fc = data["fit_checks"]
    assert fc["rows"] == list(range(2, 82)) and fc["row_label"] == "row of the CSV file"
    # the suspected session starts at the first moved row; its line is between it and the
    # row before
    assert [e["row"] for e in fc["steps"]] == [first]
    step = fc["steps"][0]
    assert step["row_index"] == first - 2 and step["line_x"] == first - 0.5
    assert step["translation_mm"] > 10 and step["chi_square_percent"] > 50
    assert fc["status"]["chi2"] == fc["status"]["row_order"] == "failed"
    assert {"chi2", "row order"} <= set(fc["failed"])
    # a misfit at a glance: the rows' residuals are tens of times the stated noise
    size = np.asarray(fc["size"], float)
    assert fc["about"]["unit"] == "1" and fc["about"]["reference"] == 1.0
    assert np.median(size) > 20
    # beside the figure: the failed χ² and the step, in red (the page's failed style)
    lines = _checks(d / "moved")
    chi2 = [t for s, t in lines if t.startswith("χ²")]
    assert chi2 and chi2[0].startswith("χ² test FAILED") and "Birge ratio" in chi2[0]
    assert ("failed", chi2[0]) in lines
    assert any(s == "failed" and f"the rows change from row {first} on" in t for s, t in lines)
    assert "li.failed {" in (d / "moved" / "index.html").read_text(encoding="utf-8")
    # and in the report's verdict, as calibrate's summary warns
    warnings = [t for level, t in page.verdicts if level == "warning"]
    assert any(t.startswith(f"the rows change from row {first} on") for t in warnings)
    assert any(t.startswith("the model does not explain the data") for t in warnings)
    assert f"the rows change from row {first} on" in out
    # the figure drawn from report.json: one step line at the row, a red title
    fig = fit_checks(data)
    assert _step_lines(fig) == {f"step row {first}": first - 0.5}
    title = _title(fig)
    assert "FAILED" in title.get_text() and to_hex(title.get_color()) == OUTLIER
    assert f"suspected new session from row {first}" in title.get_text()
    assert fig.axes[0].get_yscale() == "log"


@pytest.mark.slow
def test_the_same_rows_with_their_session_column_mark_no_step(campaign, capsys):
    d, _ = campaign
    data, page, _ = _calibrate(capsys, d, d / "sim" / "measurements.csv", "clean",
                               "--pose-noise", *SIGMA)  # fmt: skip
    fc = data["fit_checks"]
    assert fc["steps"] == [] and not (fc["drift"] or {}).get("named")
    assert fc["status"] == {"chi2": "passed", "row_order": "passed", "prediction": "passed"}
    assert fc["failed"] == []
    g = fc["goodness"]
    assert g["tested"] and g["passed"] and 0.7 < g["birge_ratio"] < 1.3
    size = np.asarray(fc["size"], float)
    assert 0.5 < np.median(size) < 1.5  # each row about its stated noise
    lines = _checks(d / "clean")
    assert [s for s, _ in lines] == ["passed", "passed", "passed"]
    assert lines[0][1].startswith("χ² test passed: χ² ")
    assert lines[1][1].startswith("row order passed: no step or drift (p = ")
    assert not any(t.startswith("the rows change") for _, t in page.verdicts)
    fig = fit_checks(data)
    assert _step_lines(fig) == {}
    assert "FAILED" not in _title(fig).get_text()
    assert to_hex(_title(fig).get_color()) == "#000000"


@pytest.mark.slow
def test_without_a_stated_noise_the_sizes_are_metres_and_chi2_untested(tmp_path):
    """From Python: a clean campaign (40 free poses, noise V, 1-based row numbers) with no
    noise stated."""
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(1), nominal, 0.01, 0.01)
    m = sj.simulate_free_poses(jax.random.PRNGKey(3), truth, 40, noise="V").measurements
    cal = sj.calibrate(nominal, m, method="joint")
    r = sj.report(cal, tmp_path / "r", measurements=m, nominal=nominal)
    assert "fit_checks" in r.figures
    data, _ = check_report(tmp_path / "r")
    assert data == json.loads(json.dumps(r.data))
    fc = data["fit_checks"]
    assert fc["status"]["chi2"] == "untested" and fc["goodness"]["tested"] is False
    assert fc["steps"] == [] and fc["failed"] == []
    assert fc["about"] == {"quantity": "RMS of the row's six leg residuals",
                           "label": "RMS leg residual", "unit": "m", "noise": "none",
                           "reference": None}  # fmt: skip
    # the size is each row's RMS leg residual, in metres
    res = np.asarray(cal.residuals_m, float)
    np.testing.assert_allclose(fc["size"], np.sqrt(np.mean(res**2, axis=1)), rtol=1e-12)
    assert fc["rows"] == list(range(1, 41))
    lines = _checks(tmp_path / "r")
    assert lines[0][0] == "untested" and lines[0][1].startswith("χ² test: no stated noise")
    assert "χ²: no stated noise, not tested" in r.figures["fit_checks"].get_suptitle()
    # a result without checks: the sizes still drawn, every check untested
    bare = sj.report(dataclasses.replace(cal, checks=None), measurements=m)
    fc = bare.data["fit_checks"]
    assert fc["status"] == {"chi2": "untested", "row_order": "untested", "prediction": None}
    assert fc["goodness"] is None and fc["size"] == data["fit_checks"]["size"]
    assert "row order: not tested" in bare.figures["fit_checks"].get_suptitle()
    assert '<li class="untested">row order: not tested</li>' in bare.html
