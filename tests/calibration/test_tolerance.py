"""Fit for the machine: the tolerance's verdict on `calibrate`, `verify` and the report, and
parameter warnings that follow the tolerance, grouped below the answer."""

import csv
import json

import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.calibration.tolerance import fit_for_purpose, tolerance_std_limits
from stewart_jax.cli import main
from stewart_jax.model.rotations import abc_to_matrix


def test_fit_for_purpose_compares_both_parts():
    ok = fit_for_purpose(1e-4, 2e-4, (3e-4, 2e-4), "predicted pose error")
    assert ok["fit"] and ok["level"] == "ok" and ok["text"].startswith("FIT for purpose")
    assert not fit_for_purpose(1e-4, 4e-4, (3e-4, 2e-4), "x")["fit"]  # orientation too large
    assert not fit_for_purpose(3e-4, 1e-4, (3e-4, 2e-4), "x")["fit"]  # position too large
    assert fit_for_purpose(1e-4, None, (3e-4, 2e-4), "x")["fit"]  # no orientation: position
    assert fit_for_purpose(None, None, (3e-4, 2e-4), "x")["fit"] is None
    assert tolerance_std_limits((1e-3, 2e-3), 1.0) == {"m": 1e-3, "s": 1e-3}
    with pytest.raises(ValueError, match="--tolerance"):
        fit_for_purpose(1e-4, 1e-4, (0.0, 1e-3), "x")


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    d = tmp_path_factory.mktemp("example")
    assert main(["example", "--output-dir", str(d)]) == 0
    return d


def test_calibrate_and_verify_with_a_tolerance(example, tmp_path, capsys):
    capsys.readouterr()
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--nominal", str(example / "nominal.json"), "--measurements",
                 str(example / "measurements.csv"), "--tolerance", "2e-4", "1e-4", "--output",
                 str(out), "--method", "joint"]) == 0  # fmt: skip
    text = capsys.readouterr().out.splitlines()
    assert text[1].startswith("NOT fit for purpose: predicted pose error")  # right below the method
    doc = json.loads(out.read_text())["diagnostics"]
    fit = doc["fit_for_purpose"]
    p = doc["predicted_pose_error_at_measured_commands"]
    assert fit["fit"] is False and fit["position_p95_m"] == p["pos_err_p95_m"]
    assert fit["std_limits"]["m"] == 5e-5 and fit["loose_parameters"]
    grouped = [w for w in doc["warnings"] if "less well determined than the tolerance" in w]
    assert len(grouped) == 1 and not any("poorly determined" in w for w in doc["warnings"])
    assert main(["calibrate", "--nominal", str(example / "nominal.json"), "--measurements",
                 str(example / "measurements.csv"), "--tolerance", "1e-2", "1e-2", "--output",
                 str(tmp_path / "loose.json"), "--folds", "0"]) == 0  # fmt: skip
    doc = json.loads((tmp_path / "loose.json").read_text())["diagnostics"]
    assert doc["method"] == "output-error"  # the default for full poses with a nominal
    assert doc["fit_for_purpose"]["fit"] is True
    assert doc["fit_for_purpose"]["loose_parameters"] == []
    capsys.readouterr()
    assert main(["verify", "--geometry", str(out), "--measurements",
                 str(example / "holdout.csv"), "--tolerance", "1e-2", "1e-2", "--output",
                 str(tmp_path / "ver.json")]) == 0  # fmt: skip
    assert "FIT for purpose: measured plate position error" in capsys.readouterr().out
    ver = json.loads((tmp_path / "ver.json").read_text())
    assert ver["fit_for_purpose"]["fit"] is True
    assert main(["verify", "--geometry", str(out), "--measurements",
                 str(example / "holdout.csv"), "--tolerance", "-1", "1e-2"]) == 2


def test_the_report_opens_with_the_answer(example):
    nominal = sj.load_geometry(example / "nominal.json")
    m = sj.load_measurements(example / "measurements.csv")
    cal = sj.calibrate(nominal, m)
    plain = sj.report(cal, measurements=m).data["verdicts"]
    judged = sj.report(cal, measurements=m, tolerance=(2e-4, 1e-4)).data["verdicts"]
    assert "fit for purpose" in judged[0]["text"] and judged[0]["fit_for_purpose"] is False
    assert "less well determined than the tolerance" in judged[1]["text"]
    assert not any("poorly determined" in v["text"] for v in judged)
    assert not any("fit for purpose" in v["text"] for v in plain)
    fit = sj.report(cal, measurements=m, tolerance=(1e-2, 1e-2)).data["verdicts"]
    assert fit[0]["text"].startswith("FIT for purpose") and fit[1]["level"] == "ok"
    assert np.isfinite(cal.predicted["pos_err_p95_m"])


@pytest.mark.slow
def test_the_default_calibration_chains_into_export_compensate_and_the_next_calibration(
        example, tmp_path, capsys):  # fmt: skip
    """The default for full poses (output-error) feeds every later verb: `export
    --tolerance` judges its predicted pose error, `compensate` commands its legs, and it is
    the next calibration's nominal."""
    nominal, measurements = str(example / "nominal.json"), str(example / "measurements.csv")
    cal = tmp_path / "cal.json"
    assert main(["calibrate", "--nominal", nominal, "--measurements", measurements,
                 "--output", str(cal), "--folds", "0"]) == 0  # fmt: skip
    diag = json.loads(cal.read_text())["diagnostics"]
    assert diag["method"] == "output-error"
    p = diag["predicted_error_at_measured_readings"]
    assert 0 < p["rot_mean_rad"] < p["rot_p95_rad"] < 1e-3
    capsys.readouterr()
    assert main(["export", "--geometry", str(cal), "--format", "linuxcnc", "--tolerance",
                 "1e-2", "1e-2", "--output-dir", str(tmp_path / "lcnc")]) == 0  # fmt: skip
    assert "FIT for purpose: predicted pose error over the measured workspace" in (
        capsys.readouterr().out)  # fmt: skip
    assert (tmp_path / "lcnc" / "APPLY.txt").exists()
    poses = np.array([[0, 0, 1000, 0, 0, 0], [20, -10, 1030, 2, -3, 5], [-15, 25, 980, -1, 2, -4]])
    (tmp_path / "poses.csv").write_text("X,Y,Z,A,B,C\n" + "\n".join(
        ",".join(f"{v:g}" for v in row) for row in poses) + "\n")  # fmt: skip
    assert main(["compensate", "--geometry", str(cal), "--poses", str(tmp_path / "poses.csv"),
                 "--units", "mm", "--output", str(tmp_path / "cmds.csv")]) == 0  # fmt: skip
    with open(tmp_path / "cmds.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    g = sj.load_geometry(cal)
    base, plate, offsets = (np.asarray(a) for a in (g.base, g.plate, g.offsets))
    for row, pose in zip(rows, poses):  # eq. (1)-(2) in numpy: l = ||b - R p - t|| - Δl
        r = np.asarray(abc_to_matrix(np.asarray(pose[3:], float)))
        lengths = np.linalg.norm(base - plate @ r.T - pose[:3] / 1e3, axis=1) - offsets
        assert row["ok"] == "1"
        np.testing.assert_allclose([float(row[f"l{i}"]) for i in range(1, 7)], lengths * 1e3,
                                   rtol=0, atol=1e-9)  # fmt: skip
    again = tmp_path / "again.json"
    assert main(["calibrate", "--nominal", str(cal), "--measurements", measurements,
                 "--output", str(again), "--folds", "0"]) == 0  # fmt: skip
    # started at the solution, the same solution within a tenth of its standard deviations
    # (not to 1e-9: a rotation error is weighted by the nominal's RMS plate radius)
    g2 = sj.load_geometry(again)
    x, x2 = (np.c_[np.asarray(h.base), np.asarray(h.plate), np.asarray(h.offsets)] for h in (g, g2))
    std = np.asarray(diag["std"][:42]).reshape(6, 7)
    assert np.all(np.abs(x2 - x) < 0.1 * std)
