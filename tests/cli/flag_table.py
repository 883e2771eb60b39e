"""The table of `stewart-jax` flags on success paths (issue 28), shared by the test files
that run it (`test_flags_*.py`, split so that the suite's workers share the work).

Each `Case` runs `main(argv)` in this process on small campaigns of one shared machine
(`build_world`: the same row counts throughout, so the compiled programs are shared) and
checks what the flags it names did: not the exit code alone. `test_flag_table.py` fails
when the parser has a flag that no case names."""

import csv
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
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
    rc: int = 0  # 2 where the flag's effect is a refusal (named, nothing written)


def run_case(case: Case, world: dict, directory: Path, capsys) -> Run:
    capsys.readouterr()
    argv = case.argv(world, directory)
    assert argv[0] == case.verb
    for flag in case.flags:
        assert flag in argv, f"{case.name}: names {flag} but does not pass it"
    rc = main(argv)
    captured = capsys.readouterr()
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
    (d / "guess.json").write_text(json.dumps({"targets": [(TARGETS[0] + [3e-3, -2e-3, 0]).tolist()]}))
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
            "--f-scale", "1e-4", "--folds", "0"]  # fmt: skip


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
    clean = sj.calibrate(w["nominal"], w["clean"], predict=False, folds=0).geometry
    assert joint_error(_geometry(r.dir / "cal.json"), clean) < 2e-4


def _calibrate_scale(w, d):
    return ["calibrate", "--measurements", _f(w, "free.csv"), "--output", str(d / "cal.json"),
            "--leg-scale", "--compare-models", "--pose-noise", "1.15e-4", "1.15e-5",
            "--nominal", _f(w, "nominal.json")]  # fmt: skip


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
    Case("calibrate tracker points in mm in {W}", "calibrate",
         ("--targets", "--units", "--world-to-base", "--max-fit-residual"), _calibrate_points,
         _check_points),
    Case("calibrate, the world frame estimated", "calibrate", ("--measurement-frame",),
         _calibrate_world, _check_world),
    Case("calibrate output-error from distances", "calibrate", ("--distance-setup",),
         _calibrate_distances, _check_distances),
    Case("calibrate output-error, targets estimated", "calibrate", ("--estimate-targets",),
         _calibrate_estimate, _check_estimate),
]  # fmt: skip
