"""Output-error calibration through the differentiable FK: one target, distances, full poses;
the gauge, the identifiability report, the uncertainty, the CLI."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.calibration.output_error.front import calibrate_output_error, predict
from stewart_jax.calibration.output_error.gauge import gauge_basis, pivoted_qr
from stewart_jax.calibration.output_error.model import output_residuals, solve
from stewart_jax.campaign.io.json_files import load_geometry, load_instrument, save_geometry
from stewart_jax.campaign.measurement import (
    DistanceMeasurements,
    DistanceSetup,
    PointMeasurements,
    measured_distances,
)
from stewart_jax.campaign.simulation import simulate_free_poses
from stewart_jax.cli import main
from tests import reference as ref

TARGET = np.array([[0.05, -0.03, 0.02]])  # one reflector on the plate, {P}, m
WORLD = (Rotation.from_rotvec([0.1, -0.2, 0.9]).as_matrix(), np.array([1.2, -0.3, 0.05]))
CHI2_3_95 = 7.8147  # 95 % quantile of a chi-square with 3 degrees of freedom


def _points(m, targets, world=None):
    """Targets at the poses of `m` in {B}, or with `world` (the {W} -> {B} transform `(R,
    t)`) in {W}."""
    p = np.einsum("nij,kj->nki", np.asarray(m.rotation), targets)
    p = p + np.asarray(m.translation)[:, None]
    return p if world is None else (p - world[1]) @ world[0]


@pytest.fixture(scope="module")
def platform(paper):
    truth = sj.perturb_geometry(jax.random.PRNGKey(1), paper, 0.003, 0.002)
    camp = simulate_free_poses(jax.random.PRNGKey(2), truth, 40).measurements
    new = simulate_free_poses(jax.random.PRNGKey(3), truth, 25).measurements
    return paper, truth, camp, new


def _point_data(camp, points):
    return PointMeasurements(np.asarray(camp.fixed_leg), np.asarray(camp.commands), points)


@pytest.fixture(scope="module")
def one_target(platform):
    """Noise-free single-target calibration, target 3 mm off and estimated, in {B}."""
    nominal, truth, camp, _ = platform
    data = _point_data(camp, _points(camp, TARGET))
    return calibrate_output_error(nominal, data, targets=TARGET + 0.003, estimate=True)


@pytest.mark.slow
def test_output_error_jacobian_equals_central_differences(platform, one_target):
    """The Jacobian through the implicit FK (forward mode) against central differences of
    the residual, at a point off the solution."""
    cal = one_target
    args = (cal.data, cal.model)
    x = jnp.asarray(cal.x + 1e-3 * np.random.default_rng(0).standard_normal(cal.x.shape))
    jac = np.asarray(jax.jacfwd(output_residuals)(x, args))
    fd = ref.central_difference(lambda v: output_residuals(jnp.asarray(v), args), x)
    # step 1e-6: truncation ~1e-12 of a 1 m scale, rounding ~1e-10
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-8)


@pytest.mark.slow
def test_one_target_noise_free_predicts_new_points(platform, one_target):
    nominal, truth, _, new = platform
    cal = one_target
    assert cal.converged and cal.rms_residual < 1e-12
    assert cal.gauge_dimension == 6 and cal.rank == len(cal.x) - 6
    assert not cal.undetermined
    values, _ = predict(cal, np.asarray(new.commands))
    np.testing.assert_allclose(values, _points(new, TARGET).reshape(len(values), 3), atol=1e-8)


@pytest.mark.slow
def test_gauge_step_leaves_the_predictions_unchanged(platform, one_target):
    """Re-solving against a reference moved along the plate-frame gauge (1 mm, 1 mrad)
    moves the parameters with it and leaves every prediction as it was."""
    _, _, _, new = platform
    cal = one_target
    basis = gauge_basis(cal.x, cal.model, cal.data)
    assert basis.shape[1] == 6
    # every gauge direction is a null direction of the output-error Jacobian
    jac = np.asarray(jax.jacfwd(output_residuals)(jnp.asarray(cal.x), (cal.data, cal.model)))
    assert np.abs(jac @ basis).max() < 1e-9 * np.abs(jac).max()
    moved_ref = cal.x + basis @ np.array([1e-3, -1e-3, 5e-4, 1e-3, 0.0, -1e-3])
    x2 = np.asarray(solve(jnp.asarray(cal.x), jnp.asarray(moved_ref), cal.data, cal.model,
                             1.0)[0])  # fmt: skip
    assert np.abs(x2 - cal.x).max() > 1e-4  # the gauge followed the reference
    moved = dataclasses.replace(cal, x=x2)
    before, _ = predict(cal, np.asarray(new.commands))
    after, _ = predict(moved, np.asarray(new.commands))
    np.testing.assert_allclose(after, before, atol=1e-9)


@pytest.mark.slow
def test_full_poses_output_error_equals_the_leg_residual_method(platform):
    """Noise-free full poses in {B}, with the reading-scale model (the truth's scale is 0):
    both methods recover the truth; no gauge, full rank."""
    nominal, truth, camp, _ = platform
    joint = sj.calibrate(nominal, camp, leg_scale=True)
    out = sj.calibrate(nominal, camp, method="output-error", leg_scale=True)
    assert out.gauge_dimension == 0 and out.rank == 48 and not out.undetermined
    for field in ("base", "plate", "offsets", "scale"):
        np.testing.assert_allclose(getattr(out.geometry, field), getattr(joint.geometry, field),
                                   atol=1e-9)  # fmt: skip
        np.testing.assert_allclose(getattr(out.geometry, field), getattr(truth, field),
                                   atol=1e-9)  # fmt: skip


@pytest.mark.slow
def test_distances_from_one_pivot_calibrate_what_they_observe(platform):
    """A ball bar from one pivot: the predicted distances at new readings are recovered;
    the frame gauge (rotations about the pivot and the tool point) and whatever else the
    data cannot determine is reported, with rank + gauge + undetermined = unknowns."""
    nominal, truth, _, _ = platform
    camp = simulate_free_poses(jax.random.PRNGKey(4), truth, 150).measurements
    new = simulate_free_poses(jax.random.PRNGKey(5), truth, 20).measurements
    setup = DistanceSetup(pivot=np.array([0.3, 0.2, 0.4]), tool=np.array([0.02, 0.01, 0.05]))
    data = DistanceMeasurements(np.asarray(camp.fixed_leg), np.asarray(camp.commands),
                                measured_distances(setup, camp.rotation, camp.translation))
    cal = sj.calibrate(nominal, data, method="output-error", distance_setup=setup)
    assert cal.converged and cal.rms_residual < 1e-11
    assert cal.gauge_dimension == 6
    assert cal.rank + cal.gauge_dimension + len(cal.undetermined) == len(cal.x)
    assert cal.rank < len(cal.x) - 6 or not cal.undetermined
    values, _ = predict(cal, np.asarray(new.commands))
    want = measured_distances(setup, new.rotation, new.translation)
    np.testing.assert_allclose(values[:, 0], want, atol=1e-8)
    assert len(cal.dependent_parameters) == len(cal.x) - cal.rank


@pytest.mark.slow
def test_single_target_error_bound_covers_the_truth(platform):
    """200 single-target calibrations with 0.01 mm point noise: the predicted 95 % error
    ellipsoid of the target position at a new reading holds the true position in about
    95 % of the trials (binomial std 1.5 %)."""
    nominal, truth, camp, new = platform
    clean = _points(camp, TARGET)
    want = _points(new, TARGET)[0, 0]
    rng = np.random.default_rng(0)
    hits = []
    for _ in range(200):
        data = _point_data(camp, clean + 1e-5 * rng.standard_normal(clean.shape))
        cal = calibrate_output_error(nominal, data, targets=TARGET + 0.003, estimate=True)
        v, c = predict(cal, np.asarray(new.commands[:1]))
        e = v[0] - want
        hits.append(e @ np.linalg.solve(c[0], e) <= CHI2_3_95)
    assert 0.90 <= np.mean(hits) <= 0.99, np.mean(hits)


# --- the CLI --------------------------------------------------------------------------------


def _write(path, doc):
    Path(path).write_text(json.dumps(doc))
    return str(path)


@pytest.fixture(scope="module")
def tracker_campaign(tmp_path_factory):
    """The issue's campaign: 120 free poses, one target, a tracker frame in mm (noise-free
    and 0.01 mm), with 4 targets a row too for the comparison."""
    d = tmp_path_factory.mktemp("tracker")
    quat = Rotation.from_matrix(WORLD[0]).as_quat()  # x, y, z, w
    w2b = _write(d / "w2b.json", {"quaternion": [quat[3], *quat[:3]],
                                  "translation": (WORLD[1] * 1e3).tolist(), "units": "mm"})
    one = _write(d / "one.json", {"targets": (TARGET * 1e3).tolist(), "units": "mm"})
    four_t = np.vstack([TARGET, [[-0.1, 0.08, 0.0], [0.09, 0.1, 0.03], [0.0, -0.12, 0.04]]])
    four = _write(d / "four.json", {"targets": (four_t * 1e3).tolist(), "units": "mm"})
    common = ["simulate", "--free", "120", "--world-to-base", w2b, "--units", "mm",
              "--perturbation", "0.003", "--offset-perturbation", "0.002", "--seed", "3"]
    out = {}
    for name, targets, noise in (("clean", one, "0"), ("noisy", one, "1e-5"),
                                 ("four", four, "1e-5")):  # fmt: skip
        assert main(common + ["--output-dir", str(d / name), "--targets", targets,
                              "--tracker-noise", noise]) == 0  # fmt: skip
        out[name] = d / name
    # the same truth and readings, and new readings for the verification
    assert main(["simulate", "--free", "60", "--truth", str(d / "clean" / "truth.json"),
                 "--seed", "9", "--output-dir", str(d / "new")]) == 0  # fmt: skip
    assert main(["simulate", "--free", "60", "--truth", str(d / "clean" / "truth.json"),
                 "--seed", "9", "--targets", one, "--world-to-base", w2b, "--units", "mm",
                 "--output-dir", str(d / "new_points")]) == 0  # fmt: skip
    guess = _write(d / "guess.json", {"targets": ((TARGET + [0.003, -0.004, 0.0]) * 1e3).tolist(),
                                      "units": "mm"})  # fmt: skip
    return d, dict(w2b=w2b, one=one, four_targets=four, guess=guess, **out)


def _target_error(cal_json, new_csv, world):
    """Per new reading, the distance of the predicted target (in the calibration's frame)
    from the true one."""
    doc = json.loads(Path(cal_json).read_text())
    geometry = load_geometry(cal_json)
    new = sj.load_measurements(new_csv)
    truth_points = _points(new, TARGET, WORLD)[:, 0]
    fk = sj.forward_kinematics(geometry, new.commands)
    target = np.asarray(doc.get("targets", TARGET))
    pred = _points(fk, target)[:, 0]
    if "world_to_base" in doc:
        m = np.asarray(doc["world_to_base"]["matrix"])
        world = (m[:3, :3], m[:3, 3])  # the estimated transform
    pred = (pred - world[1]) @ world[0]  # {B} -> {W}
    return np.linalg.norm(pred - truth_points, axis=-1)


@pytest.mark.slow
def test_cli_single_target_tracker_campaign(tracker_campaign, tmp_path, capsys):
    d, f = tracker_campaign
    errors = {}
    for name in ("clean", "noisy"):
        out = tmp_path / f"{name}.json"
        args = ["calibrate", "--method", "output-error", "--nominal",
                str(f[name] / "nominal.json"), "--measurements", str(f[name] / "measurements.csv"),
                "--targets", f["guess"], "--estimate-targets", "--units", "mm",
                "--measurement-frame", "world", "--output", str(out)]  # fmt: skip
        assert main(args) == 0
        text = capsys.readouterr().out
        assert "rank 39 of 45" in text and "gauge 6: the plate frame" in text
        assert "frame: measurements in {W}; estimated {W} -> {B}" in text
        doc = json.loads(out.read_text())
        ident = doc["diagnostics"]["identifiability"]
        assert ident["rank"] == 39 and ident["gauge_dimension"] == 6
        assert len(doc["targets"]) == 1 and "world_to_base" in doc
        assert doc["diagnostics"]["frame"]["world_to_base"] == "estimated"
        errors[name] = _target_error(out, d / "new" / "measurements.csv", WORLD)
    assert errors["clean"].max() <= 1e-8
    # verify on held-back single-target points in the tracker frame, with the calibration's
    # own target and tracker transform
    report = tmp_path / "verify.json"
    assert main(["verify", "--geometry", str(tmp_path / "clean.json"), "--measurements",
                 str(d / "new_points" / "measurements.csv"), "--units", "mm",
                 "--output", str(report)]) == 0  # fmt: skip
    assert "target position error" in capsys.readouterr().out
    assert json.loads(report.read_text())["error_m"]["max"] <= 1e-8
    # 4 targets a row, poses fitted, joint method in {B}: the full-pose reference
    ref_out = tmp_path / "four.json"
    assert main(["calibrate", "--nominal", str(f["four"] / "nominal.json"), "--measurements",
                 str(f["four"] / "measurements.csv"), "--targets", f["four_targets"],
                 "--units", "mm", "--world-to-base", f["w2b"], "--output", str(ref_out)]) == 0
    capsys.readouterr()
    four = _target_error(ref_out, d / "new" / "measurements.csv", WORLD)
    rms = {k: float(np.sqrt(np.mean(v**2))) for k, v in errors.items()}
    rms_four = float(np.sqrt(np.mean(four**2)))
    print(f"RMS target error at 60 new readings: one target {rms['noisy']:.3e} m, four targets "
          f"{rms_four:.3e} m")  # fmt: skip
    assert rms["noisy"] <= 2.0 * rms_four, (rms, rms_four)


@pytest.mark.slow
def test_cli_distances_round_trip(tmp_path, capsys):
    setup = _write(tmp_path / "bar.json", {"pivot": [300.0, 200.0, 400.0],
                                           "tool": [20.0, 10.0, 50.0], "units": "mm"})  # fmt: skip
    sim = tmp_path / "sim"
    assert main(["simulate", "--free", "150", "--distance-setup", setup, "--units", "mm",
                 "--perturbation", "0.003", "--output-dir", str(sim)]) == 0  # fmt: skip
    assert Path(sim / "measurements.csv").read_text().splitlines()[0] == (
        "fixed_leg,l1,l2,l3,l4,l5,l6,d"
    )
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--method", "output-error", "--nominal", str(sim / "nominal.json"),
                 "--measurements", str(sim / "measurements.csv"), "--distance-setup", setup,
                 "--units", "mm", "--output", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "rotation about the pivot" in text
    doc = json.loads(out.read_text())
    assert doc["pivot"] == pytest.approx([0.3, 0.2, 0.4])
    ident = doc["diagnostics"]["identifiability"]
    assert ident["rank"] + ident["gauge_dimension"] + len(ident["undetermined"]) == 42
    held = tmp_path / "held"
    assert main(["simulate", "--free", "30", "--truth", str(sim / "truth.json"), "--seed", "5",
                 "--distance-setup", setup, "--units", "mm", "--output-dir", str(held)]) == 0
    report = tmp_path / "verify.json"
    assert main(["verify", "--geometry", str(out), "--measurements",
                 str(held / "measurements.csv"), "--units", "mm", "--output", str(report)]) == 0
    assert json.loads(report.read_text())["error_m"]["max"] <= 1e-8


def _one_line_error(capsys, args, *needles):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    for n in needles:
        assert n in err, err
    return err


@pytest.mark.slow
def test_cli_bad_partial_inputs(tracker_campaign, tmp_path, capsys):
    d, f = tracker_campaign
    meas = str(f["clean"] / "measurements.csv")
    nominal = str(f["clean"] / "nominal.json")
    out = tmp_path / "x.json"
    # one target with the joint method: needs 3, points to output-error
    _one_line_error(capsys, ["calibrate", "--measurements", meas, "--targets", f["one"],
                             "--units", "mm", "--output", str(out)],
                    "at least 3", "--method output-error")  # fmt: skip
    # a distance file without its setup
    dist = tmp_path / "d.csv"
    dist.write_text("fixed_leg,l1,l2,l3,l4,l5,l6,d\n" + "0,1,1,1,1,1,1,0.5\n" * 3)
    _one_line_error(capsys, ["calibrate", "--method", "output-error", "--nominal", nominal,
                             "--measurements", str(dist), "--output", str(out)],
                    str(dist), "--distance-setup")  # fmt: skip
    _one_line_error(capsys, ["calibrate", "--measurements", str(dist), "--output", str(out)],
                    "--method output-error")  # fmt: skip
    # estimated targets with too few rows
    few = tmp_path / "few.csv"
    few.write_text("\n".join(Path(meas).read_text().splitlines()[:11]) + "\n")
    _one_line_error(capsys, ["calibrate", "--method", "output-error", "--nominal", nominal,
                             "--measurements", str(few), "--targets", f["guess"],
                             "--estimate-targets", "--units", "mm", "--output", str(out)],
                    str(few), "10 usable rows", "at least 14 rows")  # fmt: skip
    # output-error without a nominal
    _one_line_error(capsys, ["calibrate", "--method", "output-error", "--measurements", meas,
                             "--targets", f["one"], "--output", str(out)], "--nominal")  # fmt: skip
    assert not out.exists()


def test_save_geometry_extra_keys_load_back(tmp_path, paper):
    path = tmp_path / "g.json"
    targets = np.array([[0.05, -0.03, 0.02], [-0.1, 0.2, 0.03]])
    pivot, tool = np.array([0.01, -0.02, -0.15]), np.array([0.003, 0.004, 0.1])
    save_geometry(paper, path, extra={"targets": targets.tolist(), "pivot": pivot.tolist(),
                                      "tool": tool.tolist()})  # fmt: skip
    back = load_geometry(path)
    for name in ("base", "plate", "offsets", "scale"):
        np.testing.assert_array_equal(getattr(back, name), getattr(paper, name))
    instrument = load_instrument(path)  # the extra keys, read back exactly
    assert set(instrument) == {"targets", "pivot", "tool"}
    np.testing.assert_array_equal(instrument["targets"], targets)
    np.testing.assert_array_equal(instrument["pivot"], pivot)
    np.testing.assert_array_equal(instrument["tool"], tool)


@pytest.mark.slow
def test_a_wrong_row_is_named_and_rejected(platform):
    """One target point 5 mm off in row 17 of 120 (tracker frame estimated, noise 0.01 mm):
    named, and the refit without it predicts as the clean fit does. (With 40 rows for 39
    observable unknowns, a left-out row's own prediction error is too large to judge it by:
    leverage.) 120 rows in {W}, as the CLI campaign's: one compiled problem for both."""
    nominal, truth, _, new = platform
    camp = simulate_free_poses(jax.random.PRNGKey(6), truth, 120).measurements
    rng = np.random.default_rng(1)
    clean = _points(camp, TARGET, WORLD) + 1e-5 * rng.standard_normal((120, 1, 3))
    bad = clean.copy()
    bad[17, 0, 1] += 5e-3
    kw = dict(method="output-error", targets=TARGET + 0.003, estimate_targets=True,
              world_frame=True)  # fmt: skip
    good = sj.calibrate(nominal, _point_data(camp, clean), **kw)
    named = sj.calibrate(nominal, _point_data(camp, bad), **kw)
    assert 17 in named.outliers
    fixed = sj.calibrate(nominal, _point_data(camp, bad), reject_outliers=True, **kw)
    assert fixed.rejected == (17,)
    want = _points(new, TARGET, WORLD)[:, 0]
    err = {k: np.sqrt(np.mean(np.sum((predict(c, np.asarray(new.commands))[0] - want) ** 2,
                                     -1)))
           for k, c in (("good", good), ("named", named), ("fixed", fixed))}  # fmt: skip
    assert err["fixed"] <= 1.2 * err["good"] < err["named"], err


@pytest.mark.slow
def test_a_constant_reading_leaves_offset_and_scale_undetermined(platform):
    """Built to lose a parameter beyond the gauge: only the rows that hold leg 3 fixed, with
    the reading-scale model, so leg 3's scale and offset are one number. The report names
    them; the poses they predict are still exact."""
    nominal, truth, _, _ = platform
    # 40 rows, as the full-pose test's: one compiled problem for both
    camp = sj.simulate_measurements(jax.random.PRNGKey(7), truth, configurations=40)
    rows = np.flatnonzero(np.asarray(camp.measurements.fixed_leg) == 3)
    assert len(rows) == 40
    sub = jax.tree.map(lambda a: np.asarray(a)[rows], camp.measurements)
    cal = sj.calibrate(nominal, sub, method="output-error", leg_scale=True)
    assert cal.gauge_dimension == 0 and cal.rank == 47
    (u,) = cal.undetermined
    assert set(u["parameters"]) == {"leg 3 dl", "leg 3 s"}
    assert any("leg 3 dl" in w and "leg 3 s" in w for w in cal.warnings())
    assert cal.rms_residual < 1e-11


@pytest.mark.slow
def test_pivoted_qr_equals_scipy():
    import scipy.linalg

    rng = np.random.default_rng(0)
    a = rng.standard_normal((40, 9))
    a[:, 5] = a[:, 1] - 2 * a[:, 2]  # one dependent column
    diag, perm = pivoted_qr(a)
    _, r, want = scipy.linalg.qr(a, pivoting=True, mode="economic")
    np.testing.assert_array_equal(perm, want)
    np.testing.assert_allclose(diag, np.abs(np.diag(r)), rtol=1e-12, atol=1e-14)
    assert diag[-1] < 1e-14 * diag[0] and diag[-2] > 1e-3 * diag[0]


@pytest.mark.slow
@pytest.mark.parametrize("leg_scale", [False, True], ids=["geometric", "leg scale"])
def test_output_error_cross_validation_predicts_each_fold_by_a_fit_to_the_others(platform,
                                                                                 leg_scale):
    """`folds=3`: row j is in fold j mod 3, and a fold's held-out errors are those of the fit
    to the other folds' rows: here a separate calibration of those rows, its FK at the held-out
    readings solved by scipy from the measured poses, against the measured poses. With the
    reading scales, the folds fit them too (a fold's solve starts from the full fit, whose
    scales saw the held-out rows)."""
    nominal, truth, _, _ = platform
    if leg_scale:
        truth = dataclasses.replace(truth, scale=np.linspace(-2e-3, 2e-3, 6))
    camp = simulate_free_poses(jax.random.PRNGKey(4), truth, 30, noise="V").measurements
    cal = sj.calibrate(nominal, camp, method="output-error", folds=3, leg_scale=leg_scale)
    cv = cal.cross_validation
    held = cv["held_out_errors"]
    assert cv["folds"] == 3 and cv["converged_folds"] == 3 and held.shape == (30, 6)
    test = np.arange(30) % 3 == 1
    train = jax.tree.map(lambda a: np.asarray(a)[~test], camp)
    g = sj.calibrate(nominal, train, method="output-error", predict=False,
                     leg_scale=leg_scale).geometry  # fmt: skip
    base, plate, offsets = (np.asarray(a) for a in (g.base, g.plate, g.offsets))
    if leg_scale:
        assert np.abs(np.asarray(g.scale) - np.asarray(cal.geometry.scale)).max() > 1e-7
    for j in np.flatnonzero(test):
        r_meas, t_meas = np.asarray(camp.rotation[j]), np.asarray(camp.translation[j])
        x0 = np.r_[Rotation.from_matrix(r_meas).as_rotvec(), t_meas]
        lengths = (1 + np.asarray(g.scale)) * np.asarray(camp.commands[j])
        r, t, worst = ref.fk_scipy(base, plate, offsets, lengths, x0)
        assert worst < 1e-12
        np.testing.assert_allclose(held[j, :3], t - t_meas, rtol=0, atol=1e-9)
        angle = Rotation.from_matrix(r @ r_meas.T).magnitude()
        assert abs(np.linalg.norm(held[j, 3:]) - np.sin(angle)) < 1e-9
    assert np.isclose(cv["rms_m"], np.sqrt(np.mean(held[:, :3] ** 2)))
    assert cv["rms_m"] > np.sqrt(np.mean(cal.residuals_m[:, :3] ** 2))  # held out: larger
    assert cv["rotation_rms_rad"] > 0 and cv["weighted_rms"] > 0


@pytest.mark.slow
def test_a_fold_solved_to_its_precision_predicts_as_one_solved_to_the_rounding(
        platform, monkeypatch):  # fmt: skip
    """The folds' LM stops within `FOLD_PRECISION` (1e-3) of a standard deviation of its
    optimum, from a Gauss-Newton first step: their held-out errors agree with folds solved
    as the fit itself is (`model.FTOL`, `model.DAMPING`) within 1e-3 of each held-out
    prediction's standard deviation."""
    from stewart_jax.calibration.output_error import checks, front
    from stewart_jax.calibration.output_error import model as oe_model

    nominal, truth, _, _ = platform
    camp = simulate_free_poses(jax.random.PRNGKey(4), truth, 30, noise="V").measurements
    iterations, solve0 = [], front._dispatched_solve

    def recorded(*args, **kwargs):
        done = solve0(*args, **kwargs)

        def result():
            out = done()
            iterations.append(int(out[1]))
            return out

        return result

    monkeypatch.setattr(front, "_dispatched_solve", recorded)
    loose = sj.calibrate(nominal, camp, method="output-error", folds=3)
    loose_folds = iterations[-3:]
    monkeypatch.setattr(checks, "FOLD_DAMPING", oe_model.DAMPING)
    monkeypatch.setattr(checks, "fold_ftol", lambda *_: oe_model.FTOL)
    tight = sj.calibrate(nominal, camp, method="output-error", folds=3)
    assert sum(loose_folds) < sum(iterations[-3:]), (loose_folds, iterations[-3:])
    _, cov = predict(tight, np.asarray(camp.commands))
    sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))[:, :3]  # the position's, m
    a, b = (c.cross_validation["held_out_errors"][:, :3] for c in (loose, tight))
    assert np.all(np.abs(a - b) <= 1e-3 * sd), np.max(np.abs(a - b) / sd)
    assert loose.cross_validation["converged_folds"] == 3


@pytest.mark.slow
def test_output_error_model_comparison_finds_reading_scales(platform):
    """`compare_models` with the output-error method: reading scales of 2e-3 in the data are
    supported by the cross-validated weighted pose error; without them, the geometric model."""
    nominal, truth, _, _ = platform
    scaled = dataclasses.replace(truth, scale=np.array([2e-3, -2e-3, 1.5e-3, -1e-3, 2e-3, 1e-3]))
    for geometry, supported in ((scaled, "leg scale"), (truth, "geometric")):
        camp = simulate_free_poses(jax.random.PRNGKey(5), geometry, 48, noise="V").measurements
        comparison = sj.compare_models(nominal, camp, method="output-error", folds=3,
                                       predict=False)  # fmt: skip
        assert comparison["supported"] == supported, comparison["verdict"]
        assert comparison["measure"] == "RMS weighted error of held-out rows"


TRACED = []


def _traced(event, seconds, fun_name=None, **_):
    if event == "/jax/core/compile/jaxpr_trace_duration":
        TRACED.append(fun_name)


jax.monitoring.register_event_duration_secs_listener(_traced)


@pytest.mark.slow
def test_nearby_row_counts_share_one_solve_and_the_padding_changes_nothing(platform, one_target):
    """37 rows run padded to 40, the fixture's size: the fit traces no solve of its own, and
    its result equals the solve of the 37 rows unpadded (noisy points, so the minimum is the
    data's, not the truth)."""
    from stewart_jax.calibration.output_error.front import _start

    nominal, _, camp, _ = platform
    sub = jax.tree.map(lambda a: np.asarray(a)[:37], camp)
    clean = _points(sub, TARGET)
    data = _point_data(sub, clean + 1e-5 * np.random.default_rng(7).standard_normal(clean.shape))
    TRACED.clear()
    cal = calibrate_output_error(nominal, data, targets=TARGET + 0.003, estimate=True)
    assert "solve" not in TRACED, TRACED  # one_target's program (40 rows)
    x0 = np.concatenate(_start("points", TARGET + 0.003, None, nominal, True, False))
    x, _, converged, _, _, _, errors, _ = (np.asarray(a) for a in solve(
        x0, x0, cal.data, cal.model, 1.0, "linear", 100))  # fmt: skip
    assert converged and cal.converged
    np.testing.assert_allclose(cal.x, x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(cal.residuals_m, errors, rtol=0, atol=1e-13)


def test_output_error_without_a_noise_scales_position_and_rotation_apart(paper):
    """Without a stated noise, the position and rotation residuals each get their own
    variance (the weighting by `rotation_length_m` is a guess): over repeated noise on the
    same poses, the predicted mean plate position error is the true one (one pooled
    residual scale put the rotation's share into the position's: 1.8x)."""
    truth = sj.perturb_geometry(jax.random.PRNGKey(3), paper, 0.01, 0.005)
    clean = jax.tree.map(np.asarray, simulate_free_poses(jax.random.PRNGKey(4), truth, 60)
                         .measurements)  # fmt: skip
    sd_rot, sd_pos = 1e-4, 1e-5  # the rotation's displacement at 0.2 m: twice the position
    rng = np.random.default_rng(6)
    predicted, true = [], []
    for _ in range(12):
        w = sd_rot * rng.standard_normal((60, 3))
        rot = np.stack([Rotation.from_rotvec(v).as_matrix() for v in w]) @ clean.rotation
        m = sj.Measurements(fixed_leg=clean.fixed_leg, commands=clean.commands, rotation=rot,
                            translation=clean.translation + sd_pos * rng.standard_normal((60, 3)))
        cal = calibrate_output_error(paper, m)
        predicted.append(cal.predicted["mean"])
        true.append(np.mean(np.asarray(sj.pose_errors(truth, cal.geometry, m.commands).position_m)))
    assert 0.8 < np.mean(predicted) / np.mean(true) < 1.25


def test_the_equation_error_start_is_the_joint_methods_solution_without_its_per_leg_stage():
    """The output-error method's start (the joint method's least squares on full poses)
    runs the joint stage from the nominal and the closed-form lift only: on the shipped
    example (noisy, the nominal millimetres off) it is the joint method's geometry, which
    also starts from the per-leg solution; the per-leg stage is not compiled in, and
    campaigns of one row bucket (other groups, free poses) call the same program."""
    from stewart_jax.calibration import front, kernel

    example = Path(sj.__file__).parent / "data" / "example"
    nominal = load_geometry(example / "nominal.json")
    camp = sj.load_measurements(example / "measurements.csv")
    start = front._equation_error_start(nominal, camp, False, 100)
    joint = sj.calibrate(nominal, camp, method="joint", folds=0)
    assert joint.per_leg_diagnostics is not None  # the joint method: the per-leg stage too
    for field in ("base", "plate", "offsets"):
        np.testing.assert_allclose(getattr(start, field), getattr(joint.geometry, field),
                                   atol=1e-10)  # fmt: skip
    calls = []

    def recorded(*args, **kwargs):  # the start's program key: shapes and static arguments
        calls.append((jax.tree.map(np.shape, args), kwargs))
        return original(*args, **kwargs)

    original = kernel._fit_once
    try:
        kernel._fit_once = recorded
        fit = kernel._fit(nominal, camp, "joint", None, 100, False, "linear", None,
                          np.ones(len(camp.fixed_leg), bool), as_start=True)  # fmt: skip
        # the same row bucket: leg 1's group of 24 rows and leg 6's of 12; free poses
        rows = np.r_[np.arange(102), np.flatnonzero(np.asarray(camp.fixed_leg) == 1)[:6]]
        other = jax.tree.map(lambda a: np.asarray(a)[rows], camp)
        free = dataclasses.replace(camp, fixed_leg=np.zeros_like(np.asarray(camp.fixed_leg)))
        for data in (other, free):
            kernel._fit(nominal, data, "joint", None, 100, False, "linear", None,
                        np.ones(len(data.fixed_leg), bool), as_start=True)  # fmt: skip
    finally:
        kernel._fit_once = original
    assert fit.per_leg_diagnostics is None
    assert calls[0][1]["per_leg"] is False and calls[0][1]["lifts"] == (False, True)
    assert calls[0] == calls[1] == calls[2]


@pytest.mark.slow
def test_the_equation_error_start_from_a_nominal_centimetres_off(paper):
    """The start without the per-leg stage, from a nominal 3 cm off (joints) and 1 cm
    (offsets), Table II noise V: the same geometry as the joint method, which also starts
    from the per-leg solution."""
    from stewart_jax.calibration import front

    truth = sj.perturb_geometry(jax.random.PRNGKey(7), paper, 0.03, 0.01)
    camp = sj.simulate_measurements(jax.random.PRNGKey(8), truth, configurations=18,
                                    noise="V").measurements  # fmt: skip
    start = front._equation_error_start(paper, camp, False, 100)
    joint = sj.calibrate(paper, camp, method="joint", folds=0)
    assert start is not None
    for field in ("base", "plate", "offsets"):
        np.testing.assert_allclose(getattr(start, field), getattr(joint.geometry, field),
                                   atol=1e-9)  # fmt: skip
