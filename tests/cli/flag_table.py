"""The table of `stewart-jax` flags on success paths (issue 28), shared by the test files
that run it (`test_flags_*.py`, split so that the suite's workers share the work).

Each `Case` runs `main(argv)` in this process on small campaigns of one shared machine
(`build_world`: the same row counts throughout, so the compiled programs are shared) and
checks what the flags it names did: not the exit code alone. `test_flag_table.py` fails
when the parser has a flag that no case names."""

import csv
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import child_xla_flags
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.campaign.io.csv_files import (
    save_distance_measurements,
    save_measurements,
    save_point_measurements,
)
from stewart_jax.campaign.io.json_files import save_geometry
from stewart_jax.campaign.simulation import simulate_free_poses
from stewart_jax.cli import main

ROWS = 48  # every campaign's row count: 8 configurations a leg, or 48 free poses
OUTLIER_ROW = 12  # CSV row (header = row 1) of the fixed-leg campaign whose x is 1 cm off
BAD_FIT_ROW = 9  # CSV row of the tracker campaign with one point 5 mm off
TARGETS = np.array([[0.4, 0.0, 0.02], [-0.2, 0.34641, 0.02], [-0.2, -0.34641, 0.02]])  # {P}
W2B = (Rotation.from_rotvec([0.1, -0.2, 0.6]).as_matrix(), np.array([1.5, -2.3, 0.8]))
PIVOT, TOOL = np.array([0.3, 0.2, 0.4]), np.array([0.02, 0.01, 0.05])  # {B}, {P}
HEXAPOD_SIM = Path("/usr/share/doc/linuxcnc/examples/sample-configs/sim/axis/vismach/hexapod-sim")


@dataclasses.dataclass(frozen=True)
class Run:
    """One case's run: exit status, stdout, stderr and its own output directory."""

    rc: int
    out: str
    err: str
    dir: Path


@dataclasses.dataclass(frozen=True)
class Case:
    """`verb` run with `argv(world, dir)`; `flags` are the flags whose effect `check(world,
    run)` asserts."""

    name: str
    verb: str
    flags: tuple[str, ...]
    argv: Callable[[dict, Path], list[str]]
    check: Callable[[dict, Run], None]
    rc: int = 0  # 2 where the flag's effect is a refusal (named, nothing written); 3 --strict
    env: dict | None = None  # run in a process of its own with this environment added


def run_case(case: Case, world: dict, directory: Path, capsys) -> Run:
    capsys.readouterr()
    argv = case.argv(world, directory)
    assert argv[0] == case.verb
    for flag in case.flags:
        assert flag in argv, f"{case.name}: names {flag} but does not pass it"
    if case.env is None:
        rc = main(argv)
        captured = capsys.readouterr()
    else:
        env = dict(os.environ, **case.env)
        env["XLA_FLAGS"] = child_xla_flags()
        captured = subprocess.run([sys.executable, "-m", "stewart_jax", *argv], env=env,
                                  capture_output=True, text=True, timeout=300)  # fmt: skip
        rc = captured.returncode
        captured.out, captured.err = captured.stdout, captured.stderr
    run = Run(rc, captured.out, captured.err, directory)
    assert rc == case.rc, captured.err
    if rc == 2:
        assert len(captured.err.strip().splitlines()) == 1, captured.err
    case.check(world, run)
    return run


# --- the shared machine and its campaigns ----------------------------------------------


def _matrix_json(rotation, translation, units="m"):
    k = 1e3 if units == "mm" else 1.0
    m = np.r_[np.c_[rotation, translation * k], [[0, 0, 0, 1]]]
    return json.dumps({"matrix": m.tolist(), "units": units})


def build_world(d: Path) -> dict:
    """The machine (the paper's nominal; a truth 1 cm off, with reading scales for the
    free poses) and its files in `d`."""
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(11), nominal, 0.01, 0.005)
    scaled = dataclasses.replace(truth, scale=np.array([2e-3, -1.5e-3, 1e-3, -2e-3, 1.5e-3,
                                                        -1e-3]))  # fmt: skip
    w = {"dir": d, "nominal": nominal, "truth": truth, "scaled": scaled}
    for name in ("nominal", "truth", "scaled"):
        save_geometry(w[name], d / f"{name}.json", leg_scale=name == "scaled")
    fixed = sj.simulate_measurements(jax.random.PRNGKey(12), truth, configurations=8,
                                     noise="V").measurements  # fmt: skip
    assert len(fixed.fixed_leg) == ROWS
    clean = fixed
    t = np.asarray(fixed.translation).copy()
    t[OUTLIER_ROW - 2, 0] += 0.01
    fixed = dataclasses.replace(fixed, translation=t)
    save_measurements(clean, d / "clean.csv")
    save_measurements(fixed, d / "fixed.csv")
    w["fixed"], w["clean"] = fixed, clean
    free = simulate_free_poses(jax.random.PRNGKey(13), scaled, ROWS, noise="V").measurements
    save_measurements(free, d / "free.csv")
    w["free"] = free
    held = simulate_free_poses(jax.random.PRNGKey(14), truth, ROWS, noise="V").measurements
    save_measurements(held, d / "held.csv")
    w["held"] = held
    # a tracker in {W}, in mm: three targets a row, 0.01 mm noise, one point 5 mm off
    exact = simulate_free_poses(jax.random.PRNGKey(15), truth, ROWS).measurements
    r, tt = np.asarray(exact.rotation), np.asarray(exact.translation)
    points = np.einsum("nij,kj->nki", r, TARGETS) + tt[:, None, :]
    points_w = (points - W2B[1]) @ W2B[0]
    points_w += np.random.default_rng(0).normal(0, 1e-5, points_w.shape)
    points_w[BAD_FIT_ROW - 2, 1] += 0.005
    save_point_measurements(exact.fixed_leg, exact.commands, points_w, d / "points.csv", "mm")
    (d / "targets.json").write_text(json.dumps({"targets": (TARGETS * 1e3).tolist(),
                                                "units": "mm"}))  # fmt: skip
    (d / "w2b.json").write_text(_matrix_json(*W2B, "mm"))
    w["exact"] = exact
    # one target a row in {B} (its position known to 3 mm), and one distance a row
    save_point_measurements(exact.fixed_leg, exact.commands, points[:, :1], d / "point1.csv")
    guess = TARGETS[0] + [3e-3, -2e-3, 0]
    (d / "guess.json").write_text(json.dumps({"targets": [guess.tolist()]}))
    dist = np.linalg.norm(PIVOT - (r @ TOOL + tt), axis=1)
    save_distance_measurements(exact.fixed_leg, exact.commands, dist, d / "distances.csv")
    (d / "setup.json").write_text(json.dumps({"pivot": PIVOT.tolist(), "tool": TOOL.tolist()}))
    # a calibration to verify, compensate and export: the joint fit of the clean campaign
    cal = sj.calibrate(nominal, clean, predict=False).geometry
    save_geometry(cal, d / "cal.json")
    save_geometry(cal, d / "cal_world.json", extra={"world_to_base": json.loads(
        _matrix_json(*W2B))})  # fmt: skip
    w["cal"] = cal
    return w


def load_json(path):
    return json.loads(Path(path).read_text())


def csv_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def joint_error(g, truth) -> float:
    """Largest joint-position error of `g` against `truth`, metres."""
    return float(np.abs(np.r_[np.asarray(g.base) - truth.base,
                              np.asarray(g.plate) - truth.plate]).max())  # fmt: skip


def placeholder(path: Path) -> str:
    """An earlier run's output at `path` (for `--overwrite`); returns the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("an earlier run's output\n")
    return str(path)


def replaced(path: Path) -> bool:
    return path.read_text() != "an earlier run's output\n"


def _f(w, name):
    return str(w["dir"] / name)


def _geometry(path):
    return sj.load_geometry(path)


# --- calibrate ------------------------------------------------------------------------


def _calibrate_joint(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _f(w, "fixed.csv"), "--output", placeholder(d / "cal.json"), "--overwrite",
            "--folds", "3", "--tolerance", "0.05", "0.01", "--report", str(d / "report"),
            "--method", "joint"]  # fmt: skip


def _check_calibrate_joint(w, r):
    assert replaced(r.dir / "cal.json")  # --overwrite replaced the earlier output
    diag = load_json(r.dir / "cal.json")["diagnostics"]
    assert diag["method"] == "joint" and all(leg["converged"] for leg in diag["legs"])
    assert joint_error(_geometry(r.dir / "cal.json"), w["truth"]) * 3 < joint_error(
        w["nominal"], w["truth"])  # fmt: skip
    assert diag["cross_validation"]["folds"] == 3 and diag["cross_validation"]["rms_m"] > 0
    assert diag["outlier_rows"] == [OUTLIER_ROW]  # the default threshold (5) names it
    fit = diag["fit_for_purpose"]  # a 1 cm / 0.05 rad tolerance: FIT, said first
    assert fit["fit"] is True and fit["tolerance_m"] == 0.01 and fit["tolerance_rad"] == 0.05
    assert fit["position_p95_m"] < 0.01
    assert r.out.splitlines()[1].startswith("FIT for purpose")
    report = load_json(r.dir / "report" / "report.json")
    assert report["summary"]["rows"] == ROWS and (r.dir / "report" / "index.html").exists()


def _calibrate_per_leg_one_iteration(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _f(w, "clean.csv"), "--output", str(d / "cal.json"), "--method", "per-leg",
            "--max-iterations", "1"]  # fmt: skip


def _check_per_leg_one_iteration(w, r):
    """One LM iteration a leg: every leg unconverged, named, and nothing written."""
    for leg in range(1, 7):
        assert f"leg {leg}: identification did not converge in 1 iterations" in r.err
    assert not (r.dir / "cal.json").exists()


def _calibrate_huber(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _f(w, "fixed.csv"), "--output", str(d / "cal.json"), "--loss", "huber",
            "--f-scale", "1e-4", "--folds", "0", "--method", "joint"]  # fmt: skip


def _check_huber(w, r):
    """The 1 cm outlier pulls the least-squares fit; huber bounds its influence."""
    diag = load_json(r.dir / "cal.json")["diagnostics"]
    assert diag["loss"] == "huber" and {leg["f_scale_m"] for leg in diag["legs"]} == {1e-4}
    linear = sj.calibrate(w["nominal"], w["fixed"], predict=False, folds=0).geometry
    clean = sj.calibrate(w["nominal"], w["clean"], predict=False, folds=0).geometry
    huber = _geometry(r.dir / "cal.json")
    assert joint_error(huber, clean) * 3 < joint_error(linear, clean)
    assert "cross-validated" not in r.out  # --folds 0: skipped


def _calibrate_threshold(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _f(w, "fixed.csv"), "--output", str(d / "cal.json"), "--outlier-threshold",
            "1000"]  # fmt: skip


def _check_threshold(w, r):
    diag = load_json(r.dir / "cal.json")["diagnostics"]
    assert diag["outlier_threshold"] == 1000 and diag["outlier_rows"] == []  # default: [12]


def _calibrate_reject(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _f(w, "fixed.csv"), "--output", str(d / "cal.json"), "--reject-outliers"]


def _check_reject(w, r):
    diag = load_json(r.dir / "cal.json")["diagnostics"]
    assert diag["rejected_rows"] == [OUTLIER_ROW] and diag["rows_used"] == ROWS - 1
    assert diag["method"] == "output-error"  # the default for full poses with a nominal
    assert f"rejected 1 outlier rows (beyond 5 robust standard deviations) and refitted " \
           f"without them: rows {OUTLIER_ROW}" in r.out
    clean = sj.calibrate(w["nominal"], w["clean"], method="output-error", predict=False,
                         folds=0).geometry  # fmt: skip
    assert joint_error(_geometry(r.dir / "cal.json"), clean) < 2e-4


def _calibrate_scale(w, d):
    return ["calibrate", "--measurements", _f(w, "free.csv"), "--output", str(d / "cal.json"),
            "--leg-scale", "--compare-models", "--pose-noise", "1.15e-4", "1.15e-5",
            "--nominal", _f(w, "nominal.json"), "--method", "joint"]  # fmt: skip


def _check_scale(w, r):
    doc = load_json(r.dir / "cal.json")
    diag = doc["diagnostics"]
    assert diag["model"] == "leg scale" and len(doc["scale"]) == 6
    std = np.array([leg["std_scale"] for leg in diag["legs"]])
    assert np.all(np.abs(np.array(doc["scale"]) - w["scaled"].scale) < 3 * std)
    assert np.all(np.sign(doc["scale"]) == np.sign(w["scaled"].scale))  # +-1..2e-3 true
    # weighted by the device noise: a normalised chi-square a leg, near 1 for noise V
    chi2 = np.array([leg["normalised_chi_square"] for leg in diag["legs"]])
    assert np.all((chi2 > 0.3) & (chi2 < 2)) and "chi2/dof" in r.out
    assert diag["model_comparison"]["supported"] == "leg scale"
    assert "the data support the leg-scale model" in r.out


def _calibrate_default(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _f(w, "free.csv"), "--output", str(d / "cal.json"), "--leg-scale",
            "--compare-models", "--folds", "3"]  # fmt: skip


def _check_default(w, r):
    """Full poses and a nominal: output-error by default, its cross-validation and the
    model comparison in the output-error's terms (the scale errors 1-2e-3 are found)."""
    diag = load_json(r.dir / "cal.json")["diagnostics"]
    assert diag["method"] == "output-error" and diag["model"] == "leg scale"
    cv = diag["cross_validation"]
    assert cv["folds"] == 3 and cv["converged_folds"] == 3 and 0 < cv["rms_m"] < 1e-3
    comparison = diag["model_comparison"]
    assert comparison["folds"] == 3 and comparison["supported"] == "leg scale"
    rms = comparison["cross_validated_rms_m"]
    assert rms["leg scale"] < 0.95 * rms["geometric"]
    assert "cross-validated RMS plate position error (3 folds)" in r.out
    assert "RMS weighted error of held-out rows" in r.out
    assert np.all(np.sign(load_json(r.dir / "cal.json")["scale"]) == np.sign(w["scaled"].scale))


def _calibrate_points(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _f(w, "points.csv"), "--targets", _f(w, "targets.json"), "--units", "mm",
            "--world-to-base", _f(w, "w2b.json"), "--max-fit-residual", "1e-4", "--output",
            str(d / "cal.json")]  # fmt: skip


def _check_points(w, r):
    diag = load_json(r.dir / "cal.json")["diagnostics"]
    assert diag["rows_used"] == ROWS - 1  # the 5 mm point's row is not used
    assert f"rejected 1 rows with a pose-fit residual above 0.0001 m: rows {BAD_FIT_ROW}" in r.out
    # mm in, metres out, the poses mapped into {B} by the transform
    assert joint_error(_geometry(r.dir / "cal.json"), w["truth"]) * 2 < joint_error(
        w["nominal"], w["truth"])  # fmt: skip


def _calibrate_world(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _f(w, "points.csv"), "--targets", _f(w, "targets.json"), "--units", "mm",
            "--measurement-frame", "world", "--max-fit-residual", "1e-4", "--output",
            str(d / "cal.json")]  # fmt: skip


def _check_world(w, r):
    doc = load_json(r.dir / "cal.json")
    m = np.asarray(doc["world_to_base"]["matrix"])  # estimated {W} -> {B}
    # {B} of the estimate is where the identified base joints fit the nominal's: within the
    # truth's 1 cm joint errors of the transform that made the data
    assert Rotation.from_matrix(m[:3, :3].T @ W2B[0]).magnitude() < np.radians(0.5)
    assert np.abs(m[:3, 3] - W2B[1]).max() < 0.01
    assert doc["diagnostics"]["frame"]["world_to_base"] == "estimated"


def _calibrate_distances(w, d):
    return ["calibrate", "--method", "output-error", "--nominal", _f(w, "nominal.json"),
            "--measurements", _f(w, "distances.csv"), "--distance-setup", _f(w, "setup.json"),
            "--output", str(d / "cal.json")]  # fmt: skip


def _check_distances(w, r):
    """The distances through FK, with the setup's pivot and tool: reproduced exactly
    (noise-free data), where the nominal misses them by millimetres."""
    doc = load_json(r.dir / "cal.json")
    diag = doc["diagnostics"]
    assert diag["measurement"] == "distances" and diag["converged"] and diag["rms_error"] < 1e-9
    np.testing.assert_allclose(doc["pivot"], PIVOT, rtol=0)
    np.testing.assert_allclose(doc["tool"], TOOL, rtol=0)
    fk = sj.forward_kinematics(w["nominal"], w["exact"].commands)
    d = np.linalg.norm(PIVOT - (np.asarray(fk.rotation) @ TOOL + np.asarray(fk.translation)),
                       axis=1)  # fmt: skip
    measured = np.loadtxt(w["dir"] / "distances.csv", delimiter=",", skiprows=1)[:, 7]
    assert np.nanmax(np.abs(d - measured)) > 1e-3


def _calibrate_estimate(w, d):
    return ["calibrate", "--method", "output-error", "--nominal", _f(w, "nominal.json"),
            "--measurements", _f(w, "point1.csv"), "--targets", _f(w, "guess.json"),
            "--estimate-targets", "--output", str(d / "cal.json")]  # fmt: skip


def _check_estimate(w, r):
    """The target (given 3.6 mm off) is estimated too: 45 unknowns, the points reproduced
    exactly (noise-free), the target moved from its guess."""
    doc = load_json(r.dir / "cal.json")
    diag = doc["diagnostics"]
    assert "rank 39 of 45 unknowns" in r.out and diag["rms_error"] < 1e-9
    guess = np.array(load_json(w["dir"] / "guess.json")["targets"][0])
    assert np.linalg.norm(np.array(doc["targets"][0]) - guess) > 1e-3


# a station move half way through a campaign of free poses of the truth (noise V): the later
# half measured in a frame turned 2 degrees and shifted 37 mm (simulate --sessions 2's move)
MOVE_ROWS = 120
MOVE = (Rotation.from_rotvec([0.011128, 0.012887, -0.030472]).as_matrix(),
        np.array([0.006843, -0.027324, -0.023992]))  # fmt: skip
# --strict: the 48 held-back rows moved by as much about another axis (with MOVE, the one-frame
# joint fit of these rows is rank-deficient in a leg, which is refused before any check)
STRICT_MOVE = (Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.0, 0.8])).as_matrix(),
               np.array([0.021, -0.020, 0.023]))  # fmt: skip


def _move_row(rows: int) -> int:
    """The CSV row (header = row 1) of the first moved row."""
    return rows // 2 + 2


def _moved(w, d, rows: int = MOVE_ROWS, move=MOVE) -> str:
    """A campaign of `rows` free poses with the instrument moved by `move` (rotation,
    translation) from `_move_row(rows)` on, no session column (written into `d`); returns its
    path."""
    m = (w["held"] if rows == ROWS else simulate_free_poses(
        jax.random.PRNGKey(16), w["truth"], rows, noise="V").measurements)  # fmt: skip
    r, t = np.asarray(m.rotation).copy(), np.asarray(m.translation).copy()
    later = np.arange(len(t)) >= rows // 2
    r[later] = np.einsum("ij,njk->nik", move[0], r[later])
    t[later] = t[later] @ move[0].T + move[1]
    path = d / "moved.csv"
    save_measurements(dataclasses.replace(m, rotation=r, translation=t), path)
    return str(path)


def _calibrate_auto_sessions(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements", _moved(w, d),
            "--output", str(d / "cal.json"), "--method", "joint", "--pose-noise", "1.15e-4",
            "1.15e-5", "--sessions", "auto"]  # fmt: skip


def _check_auto_sessions(w, r):
    """The move is found at its row, calibrated as a session (marked detected) with the
    move's frame change, and the refit passes its chi2 test."""
    diag = load_json(r.dir / "cal.json")["diagnostics"]
    checks = diag["checks"]
    assert checks["detected_sessions"]["first_rows"] == [_move_row(MOVE_ROWS)]
    assert checks["goodness"]["passed"] and checks["failed"] == []
    later = diag["sessions"]["s2"]
    assert later["detected"] and later["rows"] == MOVE_ROWS // 2
    assert abs(later["rotation_deg"] - 2.0) < 0.05
    assert (f"--sessions auto: calibrated with sessions detected from rows "
            f"{_move_row(MOVE_ROWS)} on") in r.out


def _calibrate_strict(w, d):
    return ["calibrate", "--nominal", _f(w, "nominal.json"), "--measurements",
            _moved(w, d, ROWS, STRICT_MOVE), "--output", str(d / "cal.json"), "--method", "joint",
            "--pose-noise", "1.15e-4", "1.15e-5", "--strict"]  # fmt: skip


def _check_strict(w, r):
    """The moved campaign fails its chi2 and row-order checks: exit 3, the outputs written,
    the step named at its row."""
    checks = load_json(r.dir / "cal.json")["diagnostics"]["checks"]
    assert {"chi2", "row order"} <= set(checks["failed"])
    assert checks["row_order"]["steps"][0]["first_row"] == _move_row(ROWS)
    assert checks["goodness"]["reliable"] is False and checks["goodness"]["scaled_by"] > 10
    assert "--strict: the fit failed its chi2, row order" in r.out and "(exit 3" in r.out
    assert f"the rows change from row {_move_row(ROWS)} on" in r.out


def _calibrate_point_noise(w, d):
    (d / "target.json").write_text(json.dumps({"targets": [TARGETS[0].tolist()]}))
    return ["calibrate", "--method", "output-error", "--nominal", _f(w, "nominal.json"),
            "--measurements", _f(w, "point1.csv"), "--targets", str(d / "target.json"),
            "--point-noise", "1e-5", "--output", str(d / "cal.json")]  # fmt: skip


def _check_point_noise(w, r):
    """Noise-free points against a stated 0.01 mm: tested, and far too small a chi2 is
    named (the stated noise is larger than the data show)."""
    g = load_json(r.dir / "cal.json")["diagnostics"]["checks"]["goodness"]
    assert g["noise"] == "stated" and g["what"] == "point" and g["passed"] and g["too_small"]
    assert "under the stated point noise" in r.out
    assert "the stated point noise is larger than the data show" in r.out


def _calibrate_distance_noise(w, d):
    return ["calibrate", "--method", "output-error", "--nominal", _f(w, "nominal.json"),
            "--measurements", _f(w, "distances.csv"), "--distance-setup", _f(w, "setup.json"),
            "--distance-noise", "1e-5", "--output", str(d / "cal.json")]  # fmt: skip


def _check_distance_noise(w, r):
    g = load_json(r.dir / "cal.json")["diagnostics"]["checks"]["goodness"]
    assert g["noise"] == "stated" and g["what"] == "distance" and g["too_small"]
    assert "under the stated distance noise" in r.out


CALIBRATE = [
    Case("calibrate joint: folds, tolerance, report, overwrite", "calibrate",
         ("--nominal", "--measurements", "--output", "--overwrite", "--folds", "--tolerance",
          "--report", "--method"), _calibrate_joint, _check_calibrate_joint),
    Case("calibrate per-leg, one iteration", "calibrate", ("--method", "--max-iterations"),
         _calibrate_per_leg_one_iteration, _check_per_leg_one_iteration, rc=2),
    Case("calibrate huber", "calibrate", ("--loss", "--f-scale", "--folds"), _calibrate_huber,
         _check_huber),
    Case("calibrate outlier threshold", "calibrate", ("--outlier-threshold",),
         _calibrate_threshold, _check_threshold),
    Case("calibrate reject outliers", "calibrate", ("--reject-outliers",), _calibrate_reject,
         _check_reject),
    Case("calibrate leg scale, compare models, pose noise", "calibrate",
         ("--leg-scale", "--compare-models", "--pose-noise"), _calibrate_scale, _check_scale),
    Case("calibrate, the default for full poses: output-error, compare models", "calibrate",
         ("--compare-models", "--folds", "--leg-scale"), _calibrate_default, _check_default),
    Case("calibrate tracker points in mm in {W}", "calibrate",
         ("--targets", "--units", "--world-to-base", "--max-fit-residual"), _calibrate_points,
         _check_points),
    Case("calibrate, the world frame estimated", "calibrate", ("--measurement-frame",),
         _calibrate_world, _check_world),
    Case("calibrate output-error from distances", "calibrate", ("--distance-setup",),
         _calibrate_distances, _check_distances),
    Case("calibrate output-error, targets estimated", "calibrate", ("--estimate-targets",),
         _calibrate_estimate, _check_estimate),
    Case("calibrate a moved instrument, sessions auto", "calibrate", ("--sessions",),
         _calibrate_auto_sessions, _check_auto_sessions),
    Case("calibrate a moved instrument, strict", "calibrate", ("--strict",), _calibrate_strict,
         _check_strict, rc=3),
    Case("calibrate points, the point noise stated", "calibrate", ("--point-noise",),
         _calibrate_point_noise, _check_point_noise),
    Case("calibrate distances, the distance noise stated", "calibrate", ("--distance-noise",),
         _calibrate_distance_noise, _check_distance_noise),
]  # fmt: skip


# --- verify ---------------------------------------------------------------------------


def _verify_poses(w, d):
    return ["verify", "--geometry", _f(w, "cal.json"), "--measurements", _f(w, "held.csv"),
            "--nominal", _f(w, "nominal.json"), "--output", placeholder(d / "v.json"),
            "--overwrite", "--tolerance", "0.05", "0.01", "--report", str(d / "report")]


def _check_verify_poses(w, r):
    assert replaced(r.dir / "v.json")
    doc = load_json(r.dir / "v.json")
    ours = sj.verify(w["cal"], w["held"])  # the Python API on the same rows
    np.testing.assert_allclose([x["position_m"] for x in doc["per_row"]], ours.error_m,
                               rtol=0, atol=1e-14)  # fmt: skip
    assert doc["nominal"]["position_m"]["mean"] > 5 * doc["position_m"]["mean"]  # --nominal
    assert doc["fit_for_purpose"]["fit"] is True and "FIT for purpose" in r.out
    report = load_json(r.dir / "report" / "report.json")
    assert report["summary"]["error_m"] == doc["position_m"]


def _verify_points(w, d):
    return ["verify", "--geometry", _f(w, "cal.json"), "--measurements", _f(w, "points.csv"),
            "--targets", _f(w, "targets.json"), "--units", "mm", "--world-to-base",
            _f(w, "w2b.json"), "--max-fit-residual", "1e-4", "--output", str(d / "v.json")]


def _check_verify_points(w, r):
    doc = load_json(r.dir / "v.json")
    assert doc["pose_fit"]["rejected_rows"] == [BAD_FIT_ROW] and doc["rows"] == ROWS - 1
    assert BAD_FIT_ROW not in [x["row"] for x in doc["per_row"]]
    assert doc["position_m"]["max"] < 2e-3  # mm read as mm, the frame mapped: near


def _verify_frame(w, d):
    return ["verify", "--geometry", _f(w, "cal_world.json"), "--measurements",
            _f(w, "held.csv"), "--measurement-frame", "base", "--output", str(d / "v.json")]


def _check_verify_frame(w, r):
    """The geometry stores a {W} -> {B} transform; `--measurement-frame base` says the
    held-back poses are in {B} already: not mapped, so the errors are those of {B}."""
    doc = load_json(r.dir / "v.json")
    assert "in {B}" in doc["frame"] or "base" in doc["frame"], doc["frame"]
    ours = sj.verify(w["cal"], w["held"])
    np.testing.assert_allclose([x["position_m"] for x in doc["per_row"]], ours.error_m,
                               rtol=0, atol=1e-14)  # fmt: skip


def _verify_distances(w, d):
    return ["verify", "--geometry", _f(w, "truth.json"), "--measurements",
            _f(w, "distances.csv"), "--distance-setup", _f(w, "setup.json"), "--output",
            str(d / "v.json")]  # fmt: skip


def _check_verify_distances(w, r):
    doc = load_json(r.dir / "v.json")  # the truth, noise-free distances: exact
    assert doc["measurement"] == "distances" and doc["error_m"]["max"] < 1e-9


# --- compensate and export ----------------------------------------------------------


def _poses_abc(w, d):
    """Desired poses X,Y,Z (mm) A,B,C (deg) in {W}; row 4 beyond the stroke, row 5 tilted
    20 degrees."""
    abc = np.array([[0, 0, 0], [2, -3, 5], [0, 0, 0], [0, 0, 0], [20, 0, 0.0]])
    xyz_b = np.array([[0, 0, 1.0], [0.02, -0.01, 1.03], [0.01, 0, 0.99], [0, 0, 1.3],
                      [0, 0, 1.0]])  # fmt: skip
    r_b = sj.model.rotations.abc_to_matrix(abc)
    r_w = np.einsum("ji,njk->nik", W2B[0], r_b)  # {B} -> {W}
    xyz_w = (xyz_b - W2B[1]) @ W2B[0]
    abc_w = np.asarray(sj.model.rotations.matrix_to_abc(r_w))
    lines = ["X,Y,Z,A,B,C"] + [",".join(f"{v:.17g}" for v in (*p * 1e3, *a))
                               for p, a in zip(xyz_w, abc_w)]  # fmt: skip
    (d / "poses.csv").write_text("\n".join(lines) + "\n")
    return r_b, xyz_b


def _compensate(w, d):
    w["poses_b"] = _poses_abc(w, d)
    return ["compensate", "--geometry", _f(w, "cal.json"), "--poses", str(d / "poses.csv"),
            "--pose-format", "xyzabc", "--units", "mm", "--world-to-base", _f(w, "w2b.json"),
            "--stroke", "1050", "1300", "--max-tilt", "10", "--output",
            placeholder(d / "commands.csv"), "--overwrite"]  # fmt: skip


def _check_compensate(w, r):
    assert replaced(r.dir / "commands.csv")
    rows = csv_rows(r.dir / "commands.csv")
    readings = np.array([[float(x[f"l{i}"]) for i in range(1, 7)] for x in rows]) * 1e-3
    np.testing.assert_allclose(readings, sj.compensate(w["cal"], *w["poses_b"]), atol=1e-12)
    assert [x["pose_row"] for x in rows if x["ok"] == "0"] == ["5", "6"]
    assert rows[3]["out_of_stroke"] and not rows[0]["out_of_stroke"]  # --stroke, in mm
    assert rows[4]["in_mode"] == "0" and rows[0]["in_mode"] == "1"  # --max-tilt 10 deg
    assert "out of stroke: rows 5, 6 of" in r.out and "working mode (tilt 10 deg" in r.out


def _corrected(w, d):
    w["poses_b"] = _poses_abc(w, d)
    return ["compensate", "--geometry", _f(w, "cal.json"), "--controller-geometry",
            _f(w, "nominal.json"), "--poses", str(d / "poses.csv"), "--units", "mm",
            "--world-to-base", _f(w, "w2b.json"), "--stroke", "1050", "1300", "--max-tilt",
            "10", "--output-poses", str(d / "corrected.csv")]  # fmt: skip


def _check_corrected(w, r):
    """Through the nominal's own inverse kinematics (struts: no offset, no scale), each
    corrected pose gives the calibrated readings of its desired pose; the two rows that
    fail have no pose."""
    rows = csv_rows(r.dir / "corrected.csv")
    need = np.asarray(sj.compensate(w["cal"], *w["poses_b"]))
    assert [x["pose_row"] for x in rows if x["ok"] == "0"] == ["5", "6"]
    assert rows[3]["X"] == "" and "out of stroke" in rows[3]["reason"]
    assert "outside the working mode" in rows[4]["reason"]
    g = w["nominal"]
    for k in (0, 1, 2):
        abc = np.array([float(rows[k][c]) for c in "ABC"])
        r_b = W2B[0] @ sj.model.rotations.abc_to_matrix(abc)
        x_b = W2B[0] @ (np.array([float(rows[k][c]) for c in "XYZ"]) * 1e-3) + W2B[1]
        struts = np.linalg.norm(np.asarray(g.base) - np.asarray(g.plate) @ r_b.T - x_b, axis=-1)
        readings = (struts - np.asarray(g.offsets)) / (1 + np.asarray(g.scale))
        np.testing.assert_allclose(readings, need[k], atol=1e-11)
    assert "3 of 5 ok" in r.out and "not corrected" in r.out


def _compensate_cone(w, d):
    q = np.asarray(sj.model.rotations.matrix_to_quaternion(np.eye(3)))
    (d / "poses.csv").write_text("x,y,z,qw,qx,qy,qz\n0,0,1," + ",".join(map(str, q)) + "\n")
    return ["compensate", "--geometry", _f(w, "cal.json"), "--poses", str(d / "poses.csv"),
            "--pose-format", "quaternion", "--joint-angle", "20", "--output",
            str(d / "commands.csv")]  # fmt: skip


def _check_compensate_cone(w, r):
    """At home the legs lean about 35 degrees from the base normal: a 20 degree ball-joint
    cone puts the pose outside the working mode; the default (90) does not."""
    rows = csv_rows(r.dir / "commands.csv")
    assert rows[0]["in_mode"] == "0" and "joint angle 20 deg" in r.out


def _export_json(w, d):
    return ["export", "--geometry", _f(w, "cal.json"), "--format", "json", "--units", "mm",
            "--tolerance", "0.05", "0.01", "--output-dir", str(d / "j")]  # fmt: skip


def _check_export_json(w, r):
    doc = load_json(r.dir / "j" / "joints.json")
    assert doc["units"] == "mm"
    np.testing.assert_allclose([leg["base"] for leg in doc["legs"]],
                               np.asarray(w["cal"].base) * 1e3, rtol=1e-15)  # fmt: skip
    assert "fit for purpose: unknown" in r.out  # cal.json holds no prediction


def _export_linuxcnc(w, d):
    config = d / "config"
    shutil.copytree(HEXAPOD_SIM, config)
    (d / "out").mkdir()
    placeholder(d / "out" / "kinematics.hal")
    return ["export", "--geometry", _f(w, "cal.json"), "--format", "linuxcnc", "--ini",
            str(config / "hexapod.ini"), "--output-dir", str(d / "out"), "--overwrite"]


def _check_export_linuxcnc(w, r):
    hal = (r.dir / "out" / "kinematics.hal").read_text()
    values = {s.split()[1]: float(s.split()[2]) for s in hal.splitlines()
              if s.startswith("setp genhexkins.")}  # fmt: skip
    inch = 0.0254  # the machine's INI is in inches
    assert np.isclose(values["genhexkins.base.2.y"] * inch, np.asarray(w["cal"].base)[2, 1])
    assert (r.dir / "out" / "hexapod.ini").exists() and "export (linuxcnc, inch)" in r.out


def _export_csv(w, d):
    return ["export", "--geometry", _f(w, "cal.json"), "--format", "csv", "--output-dir",
            str(d / "c")]  # fmt: skip


def _check_export_csv(w, r):
    rows = csv_rows(r.dir / "c" / "joints.csv")  # metres by default
    np.testing.assert_allclose([float(x["offset"]) for x in rows], w["cal"].offsets, rtol=0)


def _example(w, d):
    (d / "ex").mkdir()
    placeholder(d / "ex" / "truth.json")
    return ["example", "--output-dir", str(d / "ex"), "--overwrite"]


def _check_example(w, r):
    assert replaced(r.dir / "ex" / "truth.json")
    assert sorted(p.name for p in (r.dir / "ex").iterdir()) == [
        "holdout.csv", "measurements.csv", "nominal.json", "truth.json"]
    assert len(sj.load_measurements(r.dir / "ex" / "holdout.csv").fixed_leg) == 40


OTHERS = [
    Case("verify poses beside the nominal", "verify",
         ("--geometry", "--measurements", "--nominal", "--output", "--overwrite", "--tolerance",
          "--report"), _verify_poses, _check_verify_poses),
    Case("verify tracker points", "verify",
         ("--targets", "--units", "--world-to-base", "--max-fit-residual"), _verify_points,
         _check_verify_points),
    Case("verify, the frame said", "verify", ("--measurement-frame",), _verify_frame,
         _check_verify_frame),
    Case("verify distances", "verify", ("--distance-setup",), _verify_distances,
         _check_verify_distances),
    Case("compensate X Y Z A B C in mm in {W}", "compensate",
         ("--geometry", "--poses", "--pose-format", "--units", "--world-to-base", "--stroke",
          "--max-tilt", "--output", "--overwrite"), _compensate, _check_compensate),
    Case("compensate, a ball-joint cone", "compensate", ("--pose-format", "--joint-angle"),
         _compensate_cone, _check_compensate_cone),
    Case("compensate: corrected poses for a controller with the nominal", "compensate",
         ("--controller-geometry", "--output-poses"), _corrected, _check_corrected),
    Case("export json in mm", "export",
         ("--geometry", "--format", "--units", "--tolerance", "--output-dir"), _export_json,
         _check_export_json),
    Case("export linuxcnc into the machine's INI", "export", ("--ini", "--overwrite"),
         _export_linuxcnc, _check_export_linuxcnc),
    Case("export csv", "export", ("--format",), _export_csv, _check_export_csv),
    Case("example", "example", ("--output-dir", "--overwrite"), _example, _check_example),
]  # fmt: skip


# --- simulate -------------------------------------------------------------------------


def _simulate_fixed(w, d):
    placeholder(d / "sim" / "measurements.csv")
    return ["simulate", "--output-dir", str(d / "sim"), "--overwrite", "--nominal",
            _f(w, "nominal.json"), "--noise", "none", "--configurations", "7", "--seed", "3",
            "--perturbation", "0.01", "--offset-perturbation", "0.005",
            "--scale-perturbation", "0.002", "--fixed-length", "1.02", "--span", "1.1",
            "1.3"]  # fmt: skip


def _check_simulate_fixed(w, r):
    d = r.dir / "sim"
    assert replaced(d / "measurements.csv")
    m = sj.load_measurements(d / "measurements.csv")
    nominal, truth = _geometry(d / "nominal.json"), _geometry(d / "truth.json")
    fixed, c = np.asarray(m.fixed_leg), np.asarray(m.commands)
    assert len(fixed) == 42 and sorted(set(fixed)) == [1, 2, 3, 4, 5, 6]  # 7 a leg
    for leg in range(1, 7):  # --fixed-length: the held leg; --span: the others
        rows = fixed == leg
        np.testing.assert_array_equal(c[rows, leg - 1], 1.02)
        moving = np.delete(c[rows], leg - 1, axis=1)
        assert moving.min() >= 1.1 and moving.max() <= 1.3 and moving.max() - moving.min() > 0.1
    for name, h in (("base", 0.01), ("plate", 0.01), ("offsets", 0.005), ("scale", 0.002)):
        diff = np.abs(np.asarray(getattr(truth, name)) - np.asarray(getattr(nominal, name)))
        assert 0.3 * h < diff.max() <= h, name  # drawn in +-h
    # --noise none: the poses are exact, the truth's lengths at them are the readings
    readings = np.asarray(sj.inverse_kinematics(truth, m.rotation, m.translation))
    np.testing.assert_allclose(readings, c, atol=1e-9)
    # --seed: the same seed gives the same files, another seed another platform
    again = [a if a != str(d) else str(r.dir / "again") for a in _simulate_fixed(w, r.dir)]
    assert main(again) == 0
    assert (r.dir / "again" / "truth.json").read_text() == (d / "truth.json").read_text()
    other = [a if a != "3" else "4" for a in again] + ["--overwrite"]
    assert main(other) == 0
    assert (r.dir / "again" / "truth.json").read_text() != (d / "truth.json").read_text()


def _simulate_free(w, d):
    return ["simulate", "--output-dir", str(d / "sim"), "--nominal", _f(w, "nominal.json"),
            "--free", "20", "--workspace", "0.01", "0.02", "0.005", "2", "--home-height",
            "1.05", "--perturbation", "0.0005", "--offset-perturbation", "0.0005"]


def _check_simulate_free(w, r):
    """Free poses commanded around the home pose at `--home-height`, inside the workspace
    (up to the 0.5 mm platform errors)."""
    m = sj.load_measurements(r.dir / "sim" / "measurements.csv")
    t = np.asarray(m.translation)
    assert len(t) == 20 and set(np.asarray(m.fixed_leg)) == {0}
    assert np.abs(t[:, 0]).max() <= 0.013 and np.abs(t[:, 1]).max() <= 0.023
    assert np.abs(t[:, 1]).max() > 0.012  # --workspace: y spans twice x
    assert np.abs(t[:, 2] - 1.05).max() <= 0.008
    tilt = np.degrees(np.arccos(np.asarray(m.rotation)[:, 2, 2]))
    assert tilt.max() <= 2.2
    assert "height 1.05 m, given" in r.out


def _simulate_plan(w, d):
    plan = np.asarray(w["clean"].commands)[:12]
    lines = ["fixed_leg,l1,l2,l3,l4,l5,l6"] + ["0," + ",".join(f"{v:.17g}" for v in c)
                                               for c in plan]  # fmt: skip
    (d / "plan.csv").write_text("\n".join(lines) + "\n")
    return ["simulate", "--output-dir", str(d / "sim"), "--plan", str(d / "plan.csv"),
            "--truth", _f(w, "truth.json"), "--noise", "V"]  # fmt: skip


def _check_simulate_plan(w, r):
    m = sj.load_measurements(r.dir / "sim" / "measurements.csv")
    np.testing.assert_array_equal(m.commands, np.asarray(w["clean"].commands)[:12])
    assert (r.dir / "sim" / "truth.json").read_text() == (w["dir"] / "truth.json").read_text()
    fk = sj.forward_kinematics(w["truth"], m.commands)  # the given truth was measured
    assert np.abs(np.asarray(fk.translation) - np.asarray(m.translation)).max() < 5e-5


def _simulate_tracker(w, d):
    return ["simulate", "--output-dir", str(d / "sim"), "--configurations", "7",
            "--targets", _f(w, "targets.json"), "--tracker-noise", "1e-5", "--world-to-base",
            _f(w, "w2b.json"), "--units", "mm"]  # fmt: skip


def _check_simulate_tracker(w, r):
    """Points in mm, in the tracker's frame {W}: mapped into {B} they are the targets on
    the plate, rigid to the noise."""
    rows = np.loadtxt(r.dir / "sim" / "measurements.csv", delimiter=",", skiprows=1)
    points = rows[:, 7:].reshape(-1, 3, 3) * 1e-3 @ W2B[0].T + W2B[1]
    assert 0.3 < points[:, :, 2].min() and points[:, :, 2].max() < 1.5  # the plate, in {B}
    spread = np.linalg.norm(points[:, 0] - points[:, 1], axis=1)
    truth = np.linalg.norm(TARGETS[0] - TARGETS[1])
    assert np.abs(spread - truth).max() < 1e-4 and np.abs(spread - truth).max() > 1e-7


def _simulate_distances(w, d):
    return ["simulate", "--output-dir", str(d / "sim"), "--configurations", "7",
            "--distance-setup", _f(w, "setup.json")]  # fmt: skip


def _check_simulate_distances(w, r):
    rows = np.loadtxt(r.dir / "sim" / "measurements.csv", delimiter=",", skiprows=1)
    truth = _geometry(r.dir / "sim" / "truth.json")
    fk = sj.forward_kinematics(truth, rows[:, 1:7])
    expected = np.linalg.norm(PIVOT - (np.asarray(fk.rotation) @ TOOL
                                       + np.asarray(fk.translation)), axis=1)  # fmt: skip
    np.testing.assert_allclose(rows[:, 7], expected, atol=1e-9)  # no --tracker-noise: exact


# --- design, study, reproduce ---------------------------------------------------------


def design_limits():
    """The design case's limits as the CLI builds them from its flags (`cmd_design`):
    tests/planning/test_design.py designs with them too, the same method, bucket (10 and 11
    configurations: 12), restarts and chunk (5 to 8 steps), so that the two share their
    compiled programs through the suite's store, whichever runs first."""
    from stewart_jax.planning.constraints import DesignConstraints

    return DesignConstraints(stroke=(1.05, 1.3), joint_angle_rad=math.radians(70.0),
                             max_tilt_rad=math.radians(20.0), max_fk_condition=25.0,
                             robust_m=0.004)  # fmt: skip


def _design(w, d):
    return ["design", "--nominal", _f(w, "nominal.json"), "--configurations", "10",
            "--method", "joint", "--objective", "d-opt", "--stroke", "1.05", "1.3",
            "--joint-angle", "70", "--max-tilt", "20", "--max-condition", "25", "--margin",
            "0.004", "--restarts", "2", "--steps", "5", "--seed", "1", "--output",
            placeholder(d / "plan.csv"), "--overwrite"]  # fmt: skip


def _angles_deg(g, commands):
    """Plate tilt and the largest base and plate joint angles (deg) of FK poses, in numpy."""
    fk = sj.forward_kinematics(g, commands)
    R, t = np.asarray(fk.rotation), np.asarray(fk.translation)
    plate = np.einsum("nij,kj->nki", R, np.asarray(g.plate)) + t[:, None]
    legs = plate - np.asarray(g.base)[None]
    legs /= np.linalg.norm(legs, axis=-1, keepdims=True)
    tilt = np.degrees(np.arccos(R[:, 2, 2]))
    base = np.degrees(np.arccos(legs[..., 2])).max(axis=1)
    top = np.degrees(np.arccos(np.einsum("nkj,nj->nk", legs, R[:, :, 2]))).max(axis=1)
    return np.asarray(fk.valid), tilt, base, top


def _check_design(w, r):
    from stewart_jax.campaign.io.plans import load_plan

    assert replaced(r.dir / "plan.csv")
    fixed, commands = load_plan(r.dir / "plan.csv")
    assert len(fixed) == 60 and set(fixed) == {0}  # --method joint: 6 M free rows
    assert commands.min() >= 1.05 and commands.max() <= 1.3  # --stroke
    valid, tilt, base, top = _angles_deg(w["nominal"], commands)
    assert valid.all() and tilt.max() <= 20 and max(base.max(), top.max()) <= 70
    # --margin: valid on platforms anywhere within +-4 mm of the nominal (the corners of
    # the box of each joint's errors, a few drawn), within the untightened limits
    rng = np.random.default_rng(0)
    for _ in range(4):
        g = w["nominal"]
        g = sj.Geometry(np.asarray(g.base) + 0.004 * rng.choice([-1, 1], (6, 3)),
                        np.asarray(g.plate) + 0.004 * rng.choice([-1, 1], (6, 3)),
                        0.004 * rng.choice([-1, 1], 6))  # fmt: skip
        valid, tilt, base, top = _angles_deg(g, commands)
        assert valid.all() and tilt.max() <= 20 and max(base.max(), top.max()) <= 70
    line = next(s for s in r.out.splitlines() if s.startswith("designed"))
    assert "objective d-opt" in line  # --objective, minimised from the start
    start, designed = (float(v) for v in line.split("): ")[1].split(";")[0].split(" at the "
                       "random start -> "))  # fmt: skip
    assert designed < start
    # --max-condition: the package's own check of every limit, the condition included
    from stewart_jax.planning.constraints import feasible

    assert np.asarray(feasible(w["nominal"], commands, design_limits())).all()
    # the plan measured (noise-free) on a platform built to millimetres, then calibrated
    # from it: every leg converged at full rank, on the truth where the nominal is not
    sim = r.dir / "sim"
    assert main(["simulate", "--plan", str(r.dir / "plan.csv"), "--noise", "none", "--seed",
                 "5", "--perturbation", "0.002", "--offset-perturbation", "0.002", "--output-dir",
                 str(sim)]) == 0  # fmt: skip
    np.testing.assert_array_equal(sj.load_measurements(sim / "measurements.csv").commands,
                                  commands)  # fmt: skip
    assert main(["calibrate", "--nominal", str(sim / "nominal.json"), "--measurements",
                 str(sim / "measurements.csv"), "--output", str(r.dir / "cal.json"),
                 "--method", "joint"]) == 0  # the method the plan was designed for
    legs = load_json(r.dir / "cal.json")["diagnostics"]["legs"]
    assert all(leg["converged"] and leg["rank"] == 7 for leg in legs)
    truth = _geometry(sim / "truth.json")
    calibrated = _geometry(r.dir / "cal.json")
    assert joint_error(calibrated, truth) < 1e-6 < joint_error(w["nominal"], truth)


def _study_fixed(w, d):
    return ["study", "--noise", "V", "--configurations", "8", "--noise-scale", "1", "4",
            "--trials", "4", "--chunk", "2", "--verification-poses", "6", "--seed", "2",
            "--method", "per-leg", "--perturbation", "0.002", "--offset-perturbation",
            "0.001", "--fixed-length", "1.02", "--span", "1.1", "1.3", "--output-dir",
            str(d / "study")]  # fmt: skip


def _check_study_fixed(w, r):
    s = load_json(r.dir / "study" / "summary.json")
    assert s["method"] == "per-leg" and s["trials"] == 4 and s["seed"] == 2
    assert s["campaign"]["fixed_length_m"] == 1.02 and s["campaign"]["span_m"] == [1.1, 1.3]
    assert load_json(r.dir / "study" / "study.json")["block"] == 2  # --chunk
    a, b = s["points"]  # --noise-scale 1 4: the errors grow about 4x
    assert [a["noise_scale"], b["noise_scale"]] == [1.0, 4.0]
    assert 2 < b["pos_err_mean_m"]["median"] / a["pos_err_mean_m"]["median"] < 8
    assert a["verification_scored_median"] == 6  # --verification-poses
    # --perturbation 2 mm, --offset-perturbation 1 mm: the nominal is about 1 cm off at the
    # plate (about 10 cm with the defaults, 3 cm and 1 cm)
    assert a["nominal_pos_err_mean_m"]["p95"] < 0.03
    assert a["trials"] == 4 and a["valid"] == 4


def _study_free(w, d):
    hexapod = {"units": "mm", "base": [[256.5, 704.8, 0], [-256.5, 704.8, 0],
               [-738.6, -130.2, 0], [-482.1, -574.5, 0], [482.1, -574.5, 0], [738.6, -130.2, 0]],
               "plate": [[225, 389.7, 0], [-225, 389.7, 0], [-450, 0, 0], [-225, -389.7, 0],
                         [225, -389.7, 0], [450, 0, 0]]}  # fmt: skip
    (d / "hexapod.json").write_text(json.dumps(hexapod))
    return ["study", "--nominal", str(d / "hexapod.json"), "--noise", "V", "--free", "24",
            "--workspace", "0.04", "0.04", "0.03", "5", "--home-height", "0.6",
            "--leg-scale", "--scale-perturbation", "0.002", "--pose-noise", "1.15e-4",
            "1.15e-5", "--trials", "2", "--output-dir", str(d / "study")]  # fmt: skip


def _check_study_free(w, r):
    s = load_json(r.dir / "study" / "summary.json")
    assert s["campaign"]["kind"] == "free" and s["campaign"]["workspace"] == [0.04, 0.04,
                                                                               0.03, 5.0]
    assert s["leg_scale"] is True and s["truth"]["scale_perturbation"] == 0.002
    assert s["pose_noise_weighting"] == [1.15e-4, 1.15e-5]
    p = s["points"][0]
    assert p["rows_used_median"] == 24 and p["scale_err_max"]["median"] > 0  # scales drawn
    assert "height 0.6 m, given" in s["campaign"]["source"]
    assert s["nominal"]["name"].endswith("hexapod.json")


def _study_plan(w, d):
    plan = np.asarray(w["clean"].commands)
    lines = ["fixed_leg,l1,l2,l3,l4,l5,l6"] + [
        f"{leg}," + ",".join(f"{v:.17g}" for v in c)
        for leg, c in zip(np.asarray(w["clean"].fixed_leg), plan)]  # fmt: skip
    (d / "plan.csv").write_text("\n".join(lines) + "\n")
    return ["study", "--plan", str(d / "plan.csv"), "--noise", "V", "--trials", "2",
            "--output-dir", str(d / "study")]  # fmt: skip


def _check_study_plan(w, r):
    s = load_json(r.dir / "study" / "summary.json")
    assert s["campaign"]["kind"] == "plan" and s["campaign"]["plan"].endswith("plan.csv")
    assert 0 < s["points"][0]["rows_used_median"] <= ROWS


def _study_cluster(w, d):
    return ["study", "--cluster", "--noise", "V", "--configurations", "8", "--trials", "2",
            "--output-dir", str(d / "study")]  # fmt: skip


def _check_study_cluster(w, r):
    """A one-task SLURM job: the process joins JAX's distributed runtime as the launcher's
    environment says (without --cluster it would not)."""
    run = load_json(r.dir / "study" / "summary.json")["run"]
    assert run["distributed"] is True and run["processes"] == 1


SLURM_ONE_TASK = {"SLURM_JOB_ID": "4242", "SLURM_NTASKS": "1", "SLURM_PROCID": "0",
                  "SLURM_LOCALID": "0", "SLURM_STEP_NODELIST": "localhost",
                  "SLURM_NODELIST": "localhost"}  # fmt: skip


def _reproduce(w, d):
    placeholder(d / "rep" / "table1.md")
    return ["reproduce", "--quick", "--trials", "24", "--seed", "7", "--output-dir",
            str(d / "rep"), "--overwrite"]  # fmt: skip


def _check_reproduce(w, r):
    """Every file, 24 trials a point (--trials; --quick alone: 32), the seed recorded, and
    on this seeded run the paper's claims hold and Table I is an identification's."""
    out = r.dir / "rep"
    assert replaced(out / "table1.md")
    names = {"table1.md", "fig4_convergence.png", "fig5_noise.png", "fig6_configurations.png",
             "report.json", "report.md"}  # fmt: skip
    assert names <= {p.name for p in out.iterdir()}
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    report = load_json(out / "report.json")
    assert report["settings"]["trials_per_point"] == 24 and report["settings"]["seed"] == 7
    assert len(report["fig4"]["iterations"]) == len(report["fig4"]["rms_param_error_m"])
    keys = {"pos_err_mean_m", "rot_err_mean_rad", "param_err_rms_m", "trials", "invalid"}
    assert set(report["noise_study"]) == {"I", "II", "III", "IV", "V"}
    assert set(report["configuration_study"]) == {"7", "8", "10", "12", "14", "18", "24", "36"}
    for entry in [*report["noise_study"].values(), *report["configuration_study"].values()]:
        assert keys <= set(entry) and entry["trials"] == 24
    assert len(report["claims"]) == 5
    for c in report["claims"]:
        assert c["holds"] is True, c
        assert f"[holds] {c['claim']}" in r.out
    # Table I: the identified leg-1 parameters are an identification's, equal to the actual
    # platform's (noise-free) to 1e-9 m, and the table shows those identified numbers
    t = report["table1"]
    identified, actual = np.asarray(t["identified"]), np.asarray(t["actual"])
    np.testing.assert_allclose(actual, [0.3171, 0.9451, -0.0154, 0.2925, 0.5392, 0.0163])
    err = np.abs(identified - actual).max()
    assert 0 < err < 1e-9 and np.isclose(err, t["max_abs_error_m"], rtol=1e-6)
    rows = {line.split("|")[1].strip(): [float(v) for v in line.split("|")[2:-1]]
            for line in (out / "table1.md").read_text().splitlines()
            if line.startswith("| ") and "parameter" not in line}  # fmt: skip
    np.testing.assert_array_equal(rows["identified"], np.round(identified, 6))
    np.testing.assert_array_equal(rows["nominal"], np.round(t["nominal"], 6))
    assert "trials per point" in (out / "report.md").read_text()


SLOW = [
    Case("simulate fixed-leg: ranges, perturbations, seed", "simulate",
         ("--output-dir", "--overwrite", "--nominal", "--noise", "--configurations", "--seed",
          "--perturbation", "--offset-perturbation", "--scale-perturbation", "--fixed-length",
          "--span"), _simulate_fixed, _check_simulate_fixed),
    Case("simulate free poses", "simulate", ("--free", "--workspace", "--home-height"),
         _simulate_free, _check_simulate_free),
    Case("simulate a plan on a given truth", "simulate", ("--plan", "--truth"),
         _simulate_plan, _check_simulate_plan),
    Case("simulate a tracker in mm in {W}", "simulate",
         ("--targets", "--tracker-noise", "--world-to-base", "--units"), _simulate_tracker,
         _check_simulate_tracker),
    Case("simulate distances", "simulate", ("--distance-setup",), _simulate_distances,
         _check_simulate_distances),
    Case("design with every limit", "design",
         ("--nominal", "--configurations", "--method", "--objective", "--stroke",
          "--joint-angle", "--max-tilt", "--max-condition", "--margin", "--restarts",
          "--steps", "--seed", "--output", "--overwrite"), _design, _check_design),
    Case("study fixed-leg, per-leg", "study",
         ("--noise", "--configurations", "--noise-scale", "--trials", "--chunk",
          "--verification-poses", "--seed", "--method", "--perturbation",
          "--offset-perturbation", "--fixed-length", "--span", "--output-dir"), _study_fixed,
         _check_study_fixed),
    Case("study free poses, leg scale, your nominal", "study",
         ("--nominal", "--free", "--workspace", "--home-height", "--leg-scale",
          "--scale-perturbation", "--pose-noise"), _study_free, _check_study_free),
    Case("study a plan", "study", ("--plan",), _study_plan, _check_study_plan),
    Case("study in a cluster job", "study", ("--cluster",), _study_cluster,
         _check_study_cluster, env=SLURM_ONE_TASK),
    Case("reproduce", "reproduce", ("--quick", "--trials", "--seed", "--output-dir",
                                    "--overwrite"), _reproduce, _check_reproduce),
]  # fmt: skip


# Flags whose success path needs processes of their own, run by the named test (which
# passes the flag and asserts its effect): `--processes 2` spawns a local cluster; the
# top-level `--version` exits; `--start-timeout` needs a process that cannot join.
ELSEWHERE = {
    ("study", "--processes"): "tests/studies/test_study_cli.py::"
    "test_study_is_the_same_in_processes_devices_and_after_an_interruption",
    ("", "--version"): "tests/test_docs.py::test_version_from_one_place",
    # sessions: the column, the stored frames and verify's two flags, end to end
    **{(verb, flag): "tests/campaign/test_sessions.py::test_sessions_through_the_cli"
       for verb, flag in (("simulate", "--sessions"), ("simulate", "--station-move"),
                          ("verify", "--session"), ("verify", "--estimate-frame"))},
    # the instrument's noise given to verify: checked on points and distances with a bent leg
    ("verify", "--instrument-noise"): "tests/calibration/test_verify_consistency.py::"
    "test_points_and_distances_tell_the_instrument_from_the_machine",
    # a start that cannot join: its processes must be started (or stopped) from outside
    ("study", "--start-timeout"): "tests/studies/test_study_start.py::"
    "test_a_process_whose_peer_never_comes_fails_in_one_line",
    # every verb's --verbose (one code path, in main): taken by each verb and its line
    # checked on `example` in process, on calibrate's cold, warm and rejected runs in fresh
    # processes
    **{(verb, "--verbose"): "tests/cli/test_cli.py::test_every_verb_takes_verbose"
       for verb in ("calibrate", "verify", "compensate", "export", "simulate", "design",
                    "study", "reproduce", "example")},
}

ALL_CASES = CALIBRATE + OTHERS + SLOW


def parser_flags(parser) -> set[tuple[str, str]]:
    """Every `(verb, --flag)` of the `stewart-jax` parser (`""` for the top level)."""
    import argparse

    flags = set()

    def walk(p, verb):
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, name)
            elif not isinstance(action, argparse._HelpAction):
                flags.update((verb, s) for s in action.option_strings if s.startswith("--"))

    walk(parser, "")
    return flags


def missing_flags(parser, cases=ALL_CASES, elsewhere=ELSEWHERE) -> list[str]:
    covered = {(c.verb, f) for c in cases for f in c.flags} | set(elsewhere)
    return sorted(f"{verb or 'stewart-jax'} {flag}" for verb, flag in parser_flags(parser)
                  - covered)  # fmt: skip


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The machine and its files, once a test file (a test file runs in one worker)."""
    return build_world(tmp_path_factory.mktemp("world"))
