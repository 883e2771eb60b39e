"""`calibrate`'s fit checks at the command line (issue 54): the WARNING lines and the JSON's
`diagnostics.checks` (a step's spreadsheet `first_row`), `--sessions auto`, `--strict`'s
exit status, `--pose-noise` / `--point-noise` / `--distance-noise` and a targets or
distance-setup JSON's `"noise"`, and the refusals of bad combinations."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stewart_jax.cli import main

SIGMA = ("1.1547005e-4", "1.1547005e-5")  # noise V's std per axis (rad, m): a / sqrt(3)
TARGETS_MM = [[50.0, -30.0, 20.0], [-100.0, 80.0, 0.0], [90.0, 100.0, 30.0]]
PIVOT, TOOL = [0.3, 0.2, 0.4], [0.02, 0.01, 0.05]
N, HALF = 60, 30  # the simulated station moves before row index 30 of 60


def _write(path, text):
    Path(path).write_text(text)
    return str(path)


def _drop_column(lines, name):
    k = lines[0].split(",").index(name)
    return [",".join(c for i, c in enumerate(row.split(",")) if i != k) for row in lines]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """60 free poses (noise V) measured in two sessions, the station moved 2 deg and 37 mm
    between them (`mv/`, with its session column); the same rows without the column
    (`plain`); target-point and distance files made from the poses (numpy, for the
    refusals); targets and distance-setup JSONs, with a good and a bad "noise"."""
    d = tmp_path_factory.mktemp("fit_checks")
    assert main(["simulate", "--output-dir", str(d / "mv"), "--free", "60", "--noise", "V",
                 "--sessions", "2", "--station-move", "2", "37", "--seed", "3"]) == 0  # fmt: skip
    lines = (d / "mv" / "measurements.csv").read_text().splitlines()
    plain = _drop_column(lines, "session")
    head = plain[0].split(",")
    rows = np.array([[float(v) for v in r.split(",")] for r in plain[1:]])
    lengths = rows[:, :7]
    t = rows[:, [head.index(c) for c in ("x", "y", "z")]]
    q = rows[:, [head.index(c) for c in ("qx", "qy", "qz", "qw")]]
    rot = Rotation.from_quat(q).as_matrix()
    targets = 1e-3 * np.asarray(TARGETS_MM)
    p = np.einsum("nij,kj->nki", rot, targets) + t[:, None]
    cols = ",".join(plain[0].split(",")[:7])
    pcols = ",".join(f"t{k}_{a}" for k in range(1, 4) for a in "xyz")
    dist = np.linalg.norm(np.asarray(PIVOT) - rot @ np.asarray(TOOL) - t, axis=1)

    def table(header, values):
        return "\n".join([header] + [",".join(f"{v:.17g}" for v in r) for r in values]) + "\n"

    out = {
        "dir": d, "nominal": str(d / "mv" / "nominal.json"),
        "column": str(d / "mv" / "measurements.csv"),
        "plain": _write(d / "plain.csv", "\n".join(plain) + "\n"),
        "points": _write(d / "points.csv", table(f"{cols},{pcols}",
                                                 np.hstack([lengths, p.reshape(60, 9)]))),
        "distances": _write(d / "distances.csv", table(f"{cols},d",
                                                       np.hstack([lengths, dist[:, None]]))),
        "targets": _write(d / "t.json", json.dumps({"targets": TARGETS_MM, "units": "mm"})),
        "targets_bad_noise": _write(d / "t_bad.json", json.dumps(
            {"targets": TARGETS_MM, "units": "mm", "noise": "x"})),
        "setup": _write(d / "s.json", json.dumps({"pivot": PIVOT, "tool": TOOL})),
        "setup_bad_noise": _write(d / "s_bad.json", json.dumps(
            {"pivot": PIVOT, "tool": TOOL, "noise": "x"})),
    }  # fmt: skip
    return out


def _calibrate(files, tmp_path, measurements, *extra, name="g.json"):
    out = tmp_path / name
    rc = main(["calibrate", "--nominal", files["nominal"], "--measurements", measurements,
               "--output", str(out), *extra])  # fmt: skip
    return rc, out


def _warnings(text):
    return [line[9:] for line in text.splitlines() if line.startswith("WARNING: ")]


def _assert_no_lone_verdict(text, failed):
    """The identifiability verdict never stands alone beside a failed check."""
    for line in text.splitlines():
        if "every parameter combination beyond the gauge is determined" in line and failed:
            assert "but the fit fails its" in line and "determined is not accurate" in line, line


# --- refusals ---------------------------------------------------------------------------

_BAD = [
    pytest.param("plain", ("--point-noise", "-1"), ("--point-noise", "-1"),
                 id="point-noise-negative"),
    pytest.param("points", ("--method", "output-error", "--targets", "{targets}",
                            "--point-noise", "0"), ("--point-noise",), id="point-noise-zero"),
    pytest.param("plain", ("--point-noise", "1e-5"), ("--point-noise", "plain.csv"),
                 id="point-noise-on-poses"),
    pytest.param("plain", ("--distance-noise", "1e-5"), ("--distance-noise", "plain.csv"),
                 id="distance-noise-on-poses"),
    pytest.param("plain", ("--distance-noise", "nan"), ("--distance-noise",),
                 id="distance-noise-nan"),
    pytest.param("points", ("--method", "output-error", "--targets", "{targets}",
                            "--pose-noise", *SIGMA), ("--pose-noise", "points.csv"),
                 id="pose-noise-on-points-output-error"),
    pytest.param("points", ("--targets", "{targets}", "--point-noise", "1e-5"),
                 ("--point-noise", "--method output-error"), id="point-noise-with-joint"),
    pytest.param("distances", ("--method", "output-error", "--distance-setup", "{setup}",
                               "--pose-noise", *SIGMA), ("--pose-noise", "distances.csv"),
                 id="pose-noise-on-distances"),
    pytest.param("column", ("--sessions", "auto"), ("--sessions auto", "session column"),
                 id="sessions-auto-with-a-column"),
    pytest.param("plain", ("--sessions", "auto", "--method", "per-leg"),
                 ("--sessions auto", "per-leg"), id="sessions-auto-per-leg"),
    pytest.param("points", ("--method", "output-error", "--targets", "{targets_bad_noise}"),
                 ("t_bad.json", '"noise"'), id="targets-noise-x"),
    pytest.param("distances", ("--method", "output-error", "--distance-setup",
                               "{setup_bad_noise}"), ("s_bad.json", '"noise"'),
                 id="setup-noise-x"),
    pytest.param("points", ("--targets", "{targets_bad_noise}"), ("t_bad.json", '"noise"'),
                 marks=[pytest.mark.slow],
                 id="targets-noise-x-joint"),
]  # fmt: skip


@pytest.mark.parametrize("data, extra, needles", _BAD)
def test_bad_noise_and_session_settings_are_refused(files, tmp_path, capsys, data, extra,
                                                    needles):  # fmt: skip
    """Exit 2, one line on stderr naming the flag or the file, no output written."""
    extra = [a.format(**files) for a in extra]
    rc, out = _calibrate(files, tmp_path, files[data], *extra)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert not out.exists()


# --- a moved station --------------------------------------------------------------------


def _step_line(text):
    lines = [w for w in _warnings(text) if w.startswith("the rows change from row ")]
    assert len(lines) == 1, text
    return lines[0], int(re.match(r"the rows change from row (\d+) on", lines[0]).group(1))


def test_a_moved_station_is_named_and_strict_exits_3(files, tmp_path, capsys):
    """The joint fit of the moved rows without their session column: one WARNING line names
    the spreadsheet row the station moved at (header row 1: 0-based index i is row i + 2),
    as the JSON's `first_row`; --strict exits 3 after writing the output; a fold that did
    not converge is named."""
    rc, out = _calibrate(files, tmp_path, files["plain"], "--method", "joint", "--strict")
    text = capsys.readouterr().out
    assert rc == 3, text
    assert out.exists() and "--strict: the fit failed its row order" in text
    line, row = _step_line(text)
    assert abs(row - (HALF + 2)) <= 2
    assert "moved instrument station" in line and "--sessions auto" in line
    checks = json.loads(out.read_text())["diagnostics"]["checks"]
    (step,) = checks["row_order"]["steps"]
    assert step["first_row"] == row == step["row_index"] + 2 and step["model"] == "station"
    assert "row order" in checks["failed"]
    folds = checks["prediction"]["failed_folds"] if checks["prediction"] else []
    named = [w for w in _warnings(text) if w.startswith("cross-validation folds")]
    assert ("folds" in checks["failed"]) == bool(folds) == bool(named)
    if folds:
        assert named[0].startswith(f"cross-validation folds {', '.join(map(str, folds))} did")


@pytest.mark.slow
def test_first_row_counts_the_file_lines(files, tmp_path, capsys):
    """Blank lines before the data move every spreadsheet row: the line and `first_row`
    give the file's own line number."""
    lines = Path(files["plain"]).read_text().splitlines()
    shifted = _write(tmp_path / "blank.csv", "\n".join([lines[0], "", ""] + lines[1:]) + "\n")
    rc, out = _calibrate(files, tmp_path, shifted, "--method", "joint")
    text = capsys.readouterr().out
    assert rc == 0
    _, row = _step_line(text)
    (step,) = json.loads(out.read_text())["diagnostics"]["checks"]["row_order"]["steps"]
    assert row == step["first_row"] == step["row_index"] + 4


@pytest.mark.slow
def test_strict_exits_0_on_clean_data(tmp_path, capsys):
    assert main(["simulate", "--output-dir", str(tmp_path), "--free", "60", "--noise", "V",
                 "--seed", "3"]) == 0  # fmt: skip
    out = tmp_path / "g.json"
    rc = main(["calibrate", "--nominal", str(tmp_path / "nominal.json"), "--measurements",
               str(tmp_path / "measurements.csv"), "--output", str(out), "--method", "joint",
               "--pose-noise", *SIGMA, "--strict"])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0, text
    checks = json.loads(out.read_text())["diagnostics"]["checks"]
    assert checks["failed"] == [] and checks["goodness"]["passed"]
    assert "row order: no step or drift" in text and "--strict" not in text
    assert "goodness of fit: chi2" in text and "under the stated pose noise" in text


@pytest.mark.slow
@pytest.mark.parametrize("method", ["joint", "output-error"])
def test_sessions_auto_calibrates_with_the_detected_session(files, tmp_path, capsys, method):
    """--sessions auto on the rows without their column: two sessions from the detected
    row, marked detected in the JSON (the report in the diagnostics), and the calibration
    the session column gives (the same rows in each session: the same fit)."""
    folds = ["--folds", "0"] if method == "output-error" else []  # 5 misfit folds: 3 min
    rc, auto = _calibrate(files, tmp_path, files["plain"], "--method", method, "--sessions",
                          "auto", "--strict", *folds, name="auto.json")  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "--sessions auto: calibrated with sessions detected from rows 32 on" in text
    doc = json.loads(auto.read_text())
    sessions = doc["sessions"]  # the transforms verify uses; the report in the diagnostics
    assert list(sessions) == ["s1", "s2"]
    report = doc["diagnostics"]["sessions"]
    assert all(s["detected"] for s in report.values()) and report["s2"]["rows"] == N - HALF
    assert doc["diagnostics"]["checks"]["detected_sessions"]["first_rows"] == [HALF + 2]
    rc, column = _calibrate(files, tmp_path, files["column"], "--method", method, *folds,
                            name="column.json")  # fmt: skip
    capsys.readouterr()
    assert rc == 0
    col = json.loads(column.read_text())
    for field in ("base", "plate", "offsets"):
        np.testing.assert_allclose(doc[field], col[field], atol=1e-6)
    np.testing.assert_allclose(sessions["s2"]["matrix"], col["sessions"]["s2"]["matrix"],
                               atol=1e-6)  # fmt: skip
    truth = json.loads((files["dir"] / "mv" / "sessions.json").read_text())["sessions"]
    np.testing.assert_allclose(sessions["s2"]["matrix"], truth["s2"]["matrix"], atol=2e-4)


@pytest.mark.slow
def test_a_misfit_says_chi2_and_row_order(files, tmp_path, capsys):
    """The joint fit of the moved rows with the pose noise stated: chi2 fails (one line, its
    Birge ratio), the station is named, and the cross-validated leg residual is beyond what
    the noise and the predicted error explain; the predicted error is marked UNRELIABLE."""
    rc, out = _calibrate(files, tmp_path, files["plain"], "--method", "joint", "--pose-noise",
                         *SIGMA, "--strict")  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 3
    checks = json.loads(out.read_text())["diagnostics"]["checks"]
    # the prediction check takes the noise and the prediction as the Birge ratio scales
    # them: no second alarm for the misfit chi2 names
    assert {"chi2", "row order"} <= set(checks["failed"])
    assert "prediction" not in checks["failed"] and checks["prediction"]["scaled_by"] > 100
    warn = _warnings(text)
    chi2 = [w for w in warn if w.startswith("the model does not explain the data")]
    assert len(chi2) == 1
    s = checks["goodness"]["birge_ratio"]
    assert f"residuals {s:.3g}x the stated pose noise" in chi2[0] and "likely causes" in chi2[0]
    assert sum("the predicted error understates the real one" in w for w in warn) == 0
    assert "UNRELIABLE" in text
    _, row = _step_line(text)
    assert abs(row - (HALF + 2)) <= 2


@pytest.mark.slow
def test_stated_pose_noise_output_error(tmp_path, capsys):
    """Output-error full poses (the default with a nominal): the honest noise passes, its
    line and JSON; the noise stated 5x too small fails chi2 with one WARNING line naming the
    Birge ratio, the predicted error scaled and UNRELIABLE, the identifiability verdict
    qualified, --strict 3; stated 10x too large, the noise is said to be too large."""
    assert main(["simulate", "--output-dir", str(tmp_path), "--free", "60", "--noise", "V",
                 "--seed", "3"]) == 0  # fmt: skip
    base = ["calibrate", "--nominal", str(tmp_path / "nominal.json"), "--measurements",
            str(tmp_path / "measurements.csv"), "--folds", "0"]  # fmt: skip
    assert main(base + ["--output", str(tmp_path / "a.json"), "--pose-noise", *SIGMA]) == 0
    text = capsys.readouterr().out
    g = json.loads((tmp_path / "a.json").read_text())["diagnostics"]["checks"]["goodness"]
    assert g["tested"] and g["passed"] and g["dof"] == 6 * 60 - 42
    assert f"goodness of fit: chi2 {g['chi_square']:.4g} on {g['dof']} degrees" in text
    _assert_no_lone_verdict(text, [])
    low = [f"{float(v) / 5:.8g}" for v in SIGMA]
    rc = main(base + ["--output", str(tmp_path / "b.json"), "--pose-noise", *low, "--strict"])
    text = capsys.readouterr().out
    assert rc == 3 and (tmp_path / "b.json").exists()
    doc = json.loads((tmp_path / "b.json").read_text())["diagnostics"]
    b = doc["checks"]["goodness"]
    assert not b["passed"] and doc["checks"]["failed"] == ["chi2"]  # no folds: no prediction
    np.testing.assert_allclose(b["birge_ratio"], 5 * g["birge_ratio"], rtol=1e-4)
    chi2 = [w for w in _warnings(text) if "the stated pose noise" in w]
    assert len(chi2) == 1 and f"residuals {b['birge_ratio']:.3g}x the stated pose noise" in chi2[0]
    assert f"scaled by the Birge ratio {b['birge_ratio']:.4g}" in text and "UNRELIABLE" in text
    assert "but the fit fails its chi2" in text
    _assert_no_lone_verdict(text, doc["checks"]["failed"])
    high = [f"{float(v) * 10:.8g}" for v in SIGMA]
    assert main(base + ["--output", str(tmp_path / "c.json"), "--pose-noise", *high,
                        "--strict"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert sum("the stated pose noise is larger than the data show" in w
               for w in _warnings(text)) == 1  # fmt: skip


@pytest.mark.slow
def test_point_noise_from_the_targets_file_or_the_flag(tmp_path, capsys):
    """A targets JSON's "noise" (in its units) is the stated point noise; --point-noise
    overrides it; without either, no chi2 test and the line names --point-noise."""
    t = _write(tmp_path / "t.json", json.dumps({"targets": TARGETS_MM, "units": "mm",
                                                "noise": 0.01}))  # fmt: skip
    assert main(["simulate", "--output-dir", str(tmp_path / "sim"), "--free", "60", "--targets",
                 t, "--tracker-noise", "1e-5", "--seed", "3"]) == 0  # fmt: skip
    base = ["calibrate", "--nominal", str(tmp_path / "sim" / "nominal.json"), "--measurements",
            str(tmp_path / "sim" / "measurements.csv"), "--method", "output-error", "--folds",
            "0"]  # fmt: skip
    assert main(base + ["--targets", t, "--output", str(tmp_path / "a.json")]) == 0
    g = json.loads((tmp_path / "a.json").read_text())["diagnostics"]["checks"]["goodness"]
    assert g["tested"] and g["what"] == "point" and g["passed"], g
    assert "under the stated point noise" in capsys.readouterr().out
    assert main(base + ["--targets", t, "--point-noise", "2.5e-6", "--output",
                        str(tmp_path / "b.json")]) == 0  # fmt: skip
    b = json.loads((tmp_path / "b.json").read_text())["diagnostics"]["checks"]["goodness"]
    assert not b["passed"] and b["what"] == "point"
    np.testing.assert_allclose(b["birge_ratio"], 4 * g["birge_ratio"], rtol=1e-3)
    assert any("x the stated point noise" in w for w in _warnings(capsys.readouterr().out))
    plain = _write(tmp_path / "t0.json", json.dumps({"targets": TARGETS_MM, "units": "mm"}))
    assert main(base + ["--targets", plain, "--output", str(tmp_path / "c.json")]) == 0
    text = capsys.readouterr().out
    assert "no stated noise" in text and "--point-noise" in text


@pytest.mark.slow
def test_distance_noise_from_the_flag_or_the_setup_file(tmp_path, capsys):
    setup = _write(tmp_path / "s.json", json.dumps({"pivot": PIVOT, "tool": TOOL}))
    assert main(["simulate", "--output-dir", str(tmp_path / "sim"), "--free", "100",
                 "--distance-setup", setup, "--tracker-noise", "1e-5",
                 "--seed", "3"]) == 0  # fmt: skip
    base = ["calibrate", "--nominal", str(tmp_path / "sim" / "nominal.json"), "--measurements",
            str(tmp_path / "sim" / "measurements.csv"), "--method", "output-error", "--folds",
            "0"]  # fmt: skip
    assert main(base + ["--distance-setup", setup, "--distance-noise", "1e-5", "--output",
                        str(tmp_path / "a.json")]) == 0  # fmt: skip
    g = json.loads((tmp_path / "a.json").read_text())["diagnostics"]["checks"]["goodness"]
    assert g["tested"] and g["what"] == "distance" and g["passed"], g
    assert "under the stated distance noise" in capsys.readouterr().out
    noisy = _write(tmp_path / "s1.json", json.dumps({"pivot": PIVOT, "tool": TOOL,
                                                     "noise": 2.5e-6}))  # fmt: skip
    assert main(base + ["--distance-setup", noisy, "--output", str(tmp_path / "b.json")]) == 0
    b = json.loads((tmp_path / "b.json").read_text())["diagnostics"]["checks"]["goodness"]
    assert not b["passed"]
    np.testing.assert_allclose(b["birge_ratio"], 4 * g["birge_ratio"], rtol=1e-3)
    assert any("x the stated distance noise" in w for w in _warnings(capsys.readouterr().out))


# --- checks before the fit (item 4) ------------------------------------------------------


def _scaled_copy(path, out, factor, columns=range(1, 10)):
    """A copy of a poses CSV with the leg readings and positions (columns 1-9) scaled."""
    lines = Path(path).read_text().splitlines()
    rows = [lines[0]]
    for line in lines[1:]:
        f = line.split(",")
        rows.append(",".join(f"{float(v) * factor:.17g}" if i in columns else v
                             for i, v in enumerate(f)))  # fmt: skip
    return _write(out, "\n".join(rows) + "\n")


def _geometry_in_mm(path, out):
    doc = json.loads(Path(path).read_text())
    for key in ("base", "plate"):
        doc[key] = [[1e3 * v for v in row] for row in doc[key]]
    doc["offsets"] = [1e3 * v for v in doc.get("offsets", [0.0] * 6)]
    doc["units"] = "mm"
    return _write(out, json.dumps(doc))


@pytest.mark.parametrize("method", [None, "joint", "per-leg"])
def test_units_that_disagree_fail_before_the_fit(files, tmp_path, capsys, method):
    """The issue's example: a geometry in mm, its measurements in mm read without --units:
    one line naming the row, the column and --units mm, nothing written, in well under a
    second of work (no fit runs)."""
    geometry = _geometry_in_mm(files["nominal"], tmp_path / "nominal_mm.json")
    data = _scaled_copy(files["plain"], tmp_path / "mm.csv", 1e3)
    out = tmp_path / "g.json"
    extra = [] if method is None else ["--method", method]
    if method == "per-leg":  # per-leg needs fixed-leg groups: free poses are refused first
        extra = ["--method", "joint"]
    rc = main(["calibrate", "--nominal", geometry, "--measurements", data, "--output",
               str(out), *extra])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and not out.exists()
    assert re.search(r"mm\.csv: row \d+: column l\d: the readings give leg lengths", err[0])
    assert "pass --units mm" in err[0] and '"units": "mm"' in err[0]
    # with --units mm the same files pass the checks (and calibrate)
    assert main(["calibrate", "--nominal", geometry, "--measurements", data, "--output",
                 str(out), "--units", "mm", "--method", "joint", "--folds", "0"]) == 0  # fmt: skip


def test_one_row_typed_wrong_fails_before_the_fit(files, tmp_path, capsys):
    """A plate position typed 5 m off in one row: refused with that row's number."""
    lines = Path(files["plain"]).read_text().splitlines()
    f = lines[10].split(",")
    f[lines[0].split(",").index("x")] = "5.0"
    lines[10] = ",".join(f)
    data = _write(tmp_path / "one_bad.csv", "\n".join(lines) + "\n")
    rc, out = _calibrate(files, tmp_path, data, "--method", "joint")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and not out.exists()
    assert "one_bad.csv: row 11: column l" in err[0] and "check the row" in err[0]


# --- verify runs the row-order test (item 2) ---------------------------------------------


def test_verify_names_a_move_within_its_rows(files, tmp_path, capsys):
    """A calibration from the labelled sessions; the held-back rows are the same rows
    without their column: verify names the move at the session's first row, in its JSON
    and a WARNING line; with the column mapping each row, no step."""
    rc, geometry = _calibrate(files, tmp_path, files["column"], "--method", "joint",
                              "--folds", "0")  # fmt: skip
    assert rc == 0
    capsys.readouterr()
    report = tmp_path / "v.json"
    assert main(["verify", "--geometry", str(geometry), "--measurements", files["plain"],
                 "--output", str(report)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    order = json.loads(report.read_text())["row_order"]
    assert [abs(e["first_row"] - (HALF + 2)) <= 2 for e in order["steps"]] == [True]
    assert order["steps"][0]["model"] == "station"
    line = [w for w in text.splitlines() if "WARNING: the rows change from row" in w]
    assert len(line) == 1 and "the instrument moved during these rows" in line[0]
    assert main(["verify", "--geometry", str(geometry), "--measurements", files["column"],
                 "--output", str(report), "--overwrite"]) == 0  # fmt: skip
    assert json.loads(report.read_text())["row_order"]["steps"] == []
    assert "row order: no step or drift within these rows" in capsys.readouterr().out


# --- a solve that stops says what its residuals showed (item 1) --------------------------


def test_a_solve_that_stops_says_what_to_check(files, tmp_path, capsys):
    """The moved rows, the joint method held to 2 iterations: one line, naming the step the
    row-order test saw (spreadsheet row) and what to check before raising the limit."""
    rc, out = _calibrate(files, tmp_path, files["plain"], "--method", "joint",
                         "--max-iterations", "2", "--folds", "0")  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and not out.exists()
    assert "did not converge" in err[0] and "before raising --max-iterations" in err[0]
    assert err[0].count("before raising --max-iterations") == 1
    m = re.search(r"the row-order test: the rows change from row (\d+) on", err[0])
    assert m and abs(int(m.group(1)) - (HALF + 2)) <= 2, err[0]


def test_sessions_auto_says_when_it_adds_none(tmp_path, capsys):
    """Clean data with --sessions auto: the plain fit, and a line saying no session was
    added."""
    d = tmp_path / "clean"
    assert main(["simulate", "--output-dir", str(d), "--free", "60", "--noise", "V",
                 "--seed", "5"]) == 0  # fmt: skip
    capsys.readouterr()
    out = tmp_path / "g.json"
    assert main(["calibrate", "--nominal", str(d / "nominal.json"), "--measurements",
                 str(d / "measurements.csv"), "--output", str(out), "--method", "joint",
                 "--sessions", "auto", "--folds", "0"]) == 0  # fmt: skip
    assert "--sessions auto: no station move confirmed" in capsys.readouterr().out
    assert "sessions" not in json.loads(out.read_text())
