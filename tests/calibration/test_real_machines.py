"""Real machines: reading-scale errors, robust losses and named outliers, free-pose campaigns,
cross-validated model choice."""

import json
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.calibration.joint import joint_residuals
from stewart_jax.calibration.kernel import leg_residuals_m
from stewart_jax.calibration.outliers import find_outliers
from stewart_jax.campaign.simulation import simulate_free_poses
from stewart_jax.cli import main
from stewart_jax.model.geometry import joint_parameters
from stewart_jax.numerics.lm import LOSSES, robust_weights
from tests import reference as ref

SIGMA_V = (2e-4 / np.sqrt(3), 2e-5 / np.sqrt(3))  # Table II type V as standard deviations


@pytest.fixture(scope="module")
def scaled(unseen):
    """A free-pose campaign (120 rows) on the unseen platform with +-0.5 % scale errors."""
    nominal, truth, span, _ = unseen
    truth = sj.Geometry(truth.base, truth.plate, truth.offsets,
                        np.array([0.004, -0.003, 0.005, -0.0045, 0.002, -0.001]))  # fmt: skip
    out = {}
    for noise in ("none", "V"):
        c = simulate_free_poses(jax.random.PRNGKey(3), truth, 120, noise=noise, span=span)
        assert bool(c.complete[0])
        out[noise] = c
    return nominal, truth, span, out


@pytest.mark.slow
def test_free_poses_are_valid_under_the_truth_and_deterministic(scaled):
    nominal, truth, span, campaigns = scaled
    c = campaigns["none"]
    m = c.measurements
    assert np.all(np.asarray(m.fixed_leg) == 0)
    cmds = np.asarray(m.commands)
    assert cmds.min() >= span[0] and cmds.max() <= span[1]
    # readings are the truth's IK of the true poses (scale included), and FK from home
    # under the truth returns exactly those poses
    np.testing.assert_allclose(
        sj.inverse_kinematics(truth, c.true_rotation, c.true_translation), cmds, atol=1e-12
    )
    fk = sj.forward_kinematics(truth, cmds)
    assert np.all(np.asarray(fk.valid))
    np.testing.assert_allclose(fk.translation, c.true_translation, atol=1e-9)
    again = simulate_free_poses(jax.random.PRNGKey(3), truth, 120, noise="none", span=span)
    np.testing.assert_array_equal(again.measurements.commands, cmds)


@pytest.mark.slow
def test_scale_model_is_exact_on_noise_free_data(scaled):
    nominal, truth, _, campaigns = scaled
    cal = sj.calibrate(nominal, campaigns["none"].measurements, leg_scale=True, predict=False)
    assert not cal.problems()
    np.testing.assert_allclose(
        joint_parameters(cal.geometry, True), joint_parameters(truth, True), atol=1e-9
    )
    np.testing.assert_allclose(cal.geometry.scale, truth.scale, atol=1e-9)


def test_scale_model_matches_an_independent_scipy_fit(scaled):
    nominal, _, _, campaigns = scaled
    m = campaigns["V"].measurements
    cal = sj.calibrate(nominal, m, leg_scale=True, predict=False)
    x0 = np.concatenate([joint_parameters(nominal), np.zeros((6, 1))], 1)
    expected = ref.joint8_fit(x0, np.asarray(m.rotation), np.asarray(m.translation),
                              np.asarray(m.commands))  # fmt: skip
    # a free campaign in a 10-degree workspace leaves b and Δl correlated (condition number
    # about 2500): the two minimisers agree in cost to 1e-12 and in parameters to ~2e-8 m
    np.testing.assert_allclose(joint_parameters(cal.geometry, True), expected, atol=1e-7)


@pytest.mark.slow
def test_scale_is_within_three_sigma_of_zero_without_scale_errors(unseen, unseen_campaigns):
    nominal, *_ = unseen
    cal = sj.calibrate(nominal, unseen_campaigns["V"].measurements, leg_scale=True,
                       predict=False)  # fmt: skip
    s, std = np.asarray(cal.geometry.scale), cal.std[:, 7]
    assert cal.covariance.shape == (6, 8, 8) and cal.parameter_names[-1] == "s"
    assert np.all(np.abs(s) < 3 * std), (s, std)
    assert np.all(std < 1e-3)  # determined: the fixed-leg campaign moves every leg


def test_eight_parameter_jacobian_equals_the_closed_form(scaled):
    """Eq. (13)-style derivative of the scale model's residual ||b - R p - t|| - (1+s) l - Δl:
    d/db = u, d/dp = -Rᵀu, d/dΔl = -1, d/ds = -l, against autodiff."""
    _, truth, _, campaigns = scaled
    m = campaigns["V"].measurements
    R, t, cmds = (np.asarray(a) for a in (m.rotation, m.translation, m.commands))
    x = np.asarray(joint_parameters(truth, True))[2] + 1e-3
    v = x[:3] - np.einsum("nij,j->ni", R, x[3:6]) - t
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    closed = np.concatenate(
        [u, -np.einsum("nji,nj->ni", R, u), -np.ones((len(u), 1)), -cmds[:, 2:3]], axis=1
    )
    data = (R, t, cmds[:, 2], np.ones(len(u)))
    np.testing.assert_allclose(jax.jacfwd(joint_residuals)(jnp.asarray(x), data), closed,
                               atol=1e-12)  # fmt: skip


@pytest.mark.slow
def test_cross_validation_supports_the_model_the_data_have(scaled, unseen, unseen_campaigns):
    nominal, _, _, campaigns = scaled
    with_scale = sj.compare_models(nominal, campaigns["V"].measurements, predict=False)
    assert with_scale["supported"] == "leg scale", with_scale["verdict"]
    without = sj.compare_models(unseen[0], unseen_campaigns["V"].measurements, predict=False)
    assert without["supported"] == "geometric", without["verdict"]


def test_model_verdict_takes_a_perfect_fit_and_the_margin():
    from stewart_jax.calibration.comparison import model_verdict

    supported, verdict = model_verdict(1e-4, 0.0)  # noise-free data, the model they have
    assert supported == "leg scale" and "zero, against 0.0001" in verdict
    assert model_verdict(1e-4, 5e-5) == ("leg scale", "the data support the leg-scale model: "
                                         "its cross-validated residual is 2x lower")  # fmt: skip
    assert model_verdict(1e-4, 0.97e-4)[0] == "geometric"  # 3 % better: not enough
    assert model_verdict(0.0, 0.0)[0] == "geometric"  # both exact: the simpler model


@pytest.mark.slow
def test_a_leg_whose_readings_do_not_vary_cannot_identify_its_scale(unseen, unseen_campaigns):
    nominal, *_ = unseen
    m = unseen_campaigns["none"].measurements
    rows = np.flatnonzero(np.asarray(m.fixed_leg) == 3)  # leg 3 held at one reading
    sub = jax.tree.map(lambda a: np.asarray(a)[rows], m)
    sub = sj.Measurements(np.zeros(len(rows), np.int64), sub.commands, sub.rotation,
                          sub.translation)  # fmt: skip
    cal = sj.calibrate(nominal, sub, leg_scale=True, predict=False)
    flagged = {u["leg"]: u for u in cal.undetermined}
    assert 3 in flagged and "s" in flagged[3]["parameters"] and "dl" in flagged[3]["parameters"]
    assert flagged[3]["severity"] == "undetermined"
    assert any(line.startswith("leg 3:") and "scale" in line for line in cal.problems())


@pytest.mark.parametrize("loss", LOSSES)
def test_robust_weights_match_numpy(loss):
    r = np.linspace(-5e-4, 5e-4, 41)
    np.testing.assert_allclose(
        robust_weights(loss, jnp.asarray(r), 1e-4), ref.robust_weight(loss, r, 1e-4), rtol=1e-13
    )


@pytest.mark.slow
@pytest.mark.parametrize("loss", ["huber", "soft-l1", "cauchy"])
def test_robust_lm_matches_scipy(scaled, loss):
    nominal, _, _, campaigns = scaled
    m = campaigns["V"].measurements
    t = np.asarray(m.translation).copy()
    t[[7, 50]] += [[0.004, 0, 0], [0, -0.003, 0.002]]
    m = sj.Measurements(m.fixed_leg, m.commands, m.rotation, t)
    cal = sj.calibrate(nominal, m, leg_scale=True, loss=loss, f_scale_m=5e-5, predict=False)
    start = np.asarray(joint_parameters(cal.geometry, True))
    expected = ref.joint8_fit(start, np.asarray(m.rotation), t, np.asarray(m.commands), loss,
                              5e-5)  # fmt: skip
    np.testing.assert_allclose(joint_parameters(cal.geometry, True), expected, atol=1e-7)


def _outlier_campaign(seed, rows=(40,), shift=(0.005, 0.0, 0.0)):
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(seed), nominal, 0.03, 0.01)
    c = sj.simulate_measurements(jax.random.PRNGKey(100 + seed), truth, noise="V")
    m = c.measurements
    t = np.asarray(m.translation).copy()
    t[list(rows)] += np.asarray(shift)
    return nominal, truth, m, sj.Measurements(m.fixed_leg, m.commands, m.rotation, t)


@pytest.mark.slow
def test_one_bad_row_is_named_and_huber_keeps_the_clean_accuracy():
    """One row 5 mm off in a 108-row noise-V campaign. Huber's influence is bounded, not
    zero, and varies with the draw (measured 0.95-1.5x over 8 seeds), so the bar is on the
    mean over six seeds; the reject-and-refit route must be within 1.1x on every seed."""
    ratios = []
    for seed in range(6):
        nominal, truth, clean_m, bad_m = _outlier_campaign(seed)
        cmds, *_ = sj.sample_commands(jax.random.PRNGKey(7), truth, 100)

        def error(g, truth=truth, cmds=cmds):
            return float(np.nanmean(sj.pose_errors(truth, g, cmds).position_m))

        clean = sj.calibrate(nominal, clean_m, predict=False)
        linear = sj.calibrate(nominal, bad_m, predict=False)
        assert clean.outliers == () and linear.outliers == (40,)
        huber = sj.calibrate(nominal, bad_m, loss="huber", predict=False)
        assert huber.outliers == (40,)
        rejected = sj.calibrate(nominal, bad_m, reject_outliers=True, predict=False)
        assert rejected.rejected == (40,) and rejected.outliers == ()
        assert error(rejected.geometry) < 1.1 * error(clean.geometry)
        assert error(linear.geometry) > 1.5 * error(clean.geometry)  # what is at stake
        ratios.append(error(huber.geometry) / error(clean.geometry))
    assert np.mean(ratios) < 1.3, ratios


def test_outliers_are_rows_beyond_k_robust_sigmas():
    rng = np.random.default_rng(0)
    r = rng.normal(0, 1e-5, (200, 6))
    r[17, 2] = 8e-5  # 8 sigma
    r[90, 4] = -6e-5
    used = np.ones(200, bool)
    assert list(find_outliers(r, used, 5.0)) == [17, 90]
    assert list(find_outliers(r, used, 7.0)) == [17]
    used[17] = False
    assert list(find_outliers(r, used, 5.0)) == [90]


def _cli(capsys, *args):
    try:
        rc = main([str(a) for a in args])
    except SystemExit as e:  # argparse's own errors (one line, exit 2)
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def bad_row_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("outlier")
    nominal, _, _, bad_m = _outlier_campaign(0)
    sj.save_geometry(nominal, d / "nominal.json")
    sj.save_measurements(bad_m, d / "bad.csv")
    _, _, _, many = _outlier_campaign(0, rows=tuple(range(0, 108, 9)))  # 12 rows, > 10 %
    sj.save_measurements(many, d / "many.csv")
    return d


@pytest.mark.slow
def test_cli_names_the_bad_row_without_being_asked(capsys, bad_row_files):
    d = bad_row_files
    rc, out, _ = _cli(capsys, "calibrate", "--nominal", d / "nominal.json", "--measurements",
                      d / "bad.csv", "--output", d / "cal.json", "--folds", 0)  # fmt: skip
    assert rc == 0
    assert "rows 42: suspected outliers" in out  # row index 40 is spreadsheet row 42
    diag = json.loads((d / "cal.json").read_text())["diagnostics"]
    assert diag["outlier_rows"] == [42] and diag["rejected_rows"] == []
    assert diag["method"] == "output-error"  # the default for full poses with a nominal
    assert any(w.startswith("rows 42: suspected outliers") for w in diag["warnings"])
    rc, out, _ = _cli(capsys, "calibrate", "--nominal", d / "nominal.json", "--measurements",
                      d / "bad.csv", "--output", d / "rej.json", "--reject-outliers",
                      "--folds", 0)  # fmt: skip
    assert rc == 0 and "rejected 1 outlier rows" in out and "rows 42" in out
    diag = json.loads((d / "rej.json").read_text())["diagnostics"]
    assert diag["rejected_rows"] == [42] and diag["rows_used"] == 107
    assert diag["outlier_rows"] == []


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--reject-outliers", "--measurements-many"], "more than 10 %"),
        (["--method", "per-leg", "--leg-scale"], "--leg-scale: the per-leg method cannot"),
        (["--loss", "huber", "--f-scale", "0"], "--f-scale: must be a positive"),
        (["--loss", "huber", "--f-scale=-1e-5"], "--f-scale: must be a positive"),
        (["--loss", "tukey"], "invalid choice: 'tukey'"),
        (["--outlier-threshold", "0"], "--outlier-threshold"),
    ],
)
def test_cli_bad_robust_and_scale_options_exit_2_with_one_line(
    capsys, bad_row_files, extra, needle
):
    d = bad_row_files
    meas = d / ("many.csv" if "--measurements-many" in extra else "bad.csv")
    extra = [e for e in extra if e != "--measurements-many"]
    out = d / "never.json"
    rc, _, err = _cli(capsys, "calibrate", "--nominal", d / "nominal.json", "--measurements",
                      meas, "--output", out, "--folds", 0, *extra)  # fmt: skip
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert "Traceback" not in err and not out.exists()


@pytest.mark.slow
def test_cli_free_scale_campaign_round_trip(capsys, tmp_path):
    """120 free poses: the size of the real-campaigns guide's scale rehearsal (and of the
    partial-measurements notebook's campaign), whose compiled output-error solves these
    share through the suite's store."""
    d = tmp_path / "free"
    rc, out, err = _cli(capsys, "simulate", "--output-dir", d, "--free", 120,
                        "--scale-perturbation", 0.005, "--perturbation", 0.01,
                        "--workspace", 0.04, 0.04, 0.04, 8, "--seed", 2)  # fmt: skip
    assert rc == 0, err
    assert "120 free poses" in out
    truth = json.loads((d / "truth.json").read_text())
    assert len(truth["scale"]) == 6 and max(map(abs, truth["scale"])) <= 0.005
    assert sj.load_geometry(d / "truth.json").scale.tolist() == truth["scale"]
    rc, out, err = _cli(capsys, "calibrate", "--nominal", d / "nominal.json", "--measurements",
                        d / "measurements.csv", "--output", tmp_path / "cal.json",
                        "--leg-scale", "--compare-models")  # fmt: skip
    assert rc == 0, err
    assert "the data support the leg-scale model" in out
    cal = json.loads((tmp_path / "cal.json").read_text())
    np.testing.assert_allclose(cal["scale"], truth["scale"], atol=1e-9)  # noise-free
    assert cal["diagnostics"]["model"] == "leg scale"
    assert cal["diagnostics"]["model_comparison"]["supported"] == "leg scale"
    # verify uses the scale of the geometry file
    rc, out, _ = _cli(capsys, "verify", "--geometry", tmp_path / "cal.json", "--measurements",
                      d / "measurements.csv")  # fmt: skip
    assert rc == 0
    report_mean = float(out.split("position error:")[1].split("mean")[1].split("m,")[0])
    assert report_mean < 1e-9


def test_geometry_json_scale_round_trip_and_range(tmp_path):
    g = sj.Geometry(np.ones((6, 3)), np.zeros((6, 3)), np.zeros(6), np.full(6, 0.01))
    sj.save_geometry(g, tmp_path / "g.json")
    assert sj.load_geometry(tmp_path / "g.json").scale.tolist() == [0.01] * 6
    sj.save_geometry(sj.Geometry(np.ones((6, 3)), np.zeros((6, 3))), tmp_path / "h.json")
    assert "scale" not in json.loads((tmp_path / "h.json").read_text())
    doc = json.loads((tmp_path / "g.json").read_text())
    doc["scale"][4] = 0.7
    Path(tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(sj.InputError, match=r'"scale"\[4\]: 0.7 is out of range'):
        sj.load_geometry(tmp_path / "bad.json")


def test_scale_enters_ik_fk_and_residuals(unseen):
    _, truth, _, _ = unseen
    g = sj.Geometry(truth.base, truth.plate, truth.offsets, np.full(6, 0.01))
    r, t = np.eye(3), np.array([0.0, 0.0, 0.9])
    lengths = np.linalg.norm(np.asarray(truth.base) - np.asarray(truth.plate) - t, axis=1)
    cmds = sj.inverse_kinematics(g, r, t)
    np.testing.assert_allclose(cmds, (lengths - np.asarray(truth.offsets)) / 1.01, rtol=1e-14)
    np.testing.assert_allclose(sj.forward_kinematics(g, cmds).translation, t, atol=1e-10)
    m = sj.Measurements(np.zeros(1), np.asarray(cmds)[None], r[None], t[None])
    np.testing.assert_allclose(leg_residuals_m(g, m), 0.0, atol=1e-12)


@pytest.mark.slow
def test_robust_std_equals_numpy_on_numpy_and_jax_arrays():
    """The sort-based NaN median behind the robust scale, against numpy's nanmedian (rows
    of 1-7, NaN entries, an all-NaN column), on numpy and on jax arrays."""
    from stewart_jax.calibration.outliers import MAD_TO_STD, RESIDUAL_FLOOR_M, robust_std

    rng = np.random.default_rng(1)
    for n in range(1, 8):
        r = rng.normal(size=(n, 5)) * 1e-4
        r[rng.random((n, 5)) < 0.4] = np.nan
        r[:, 0] = np.nan
        used = rng.random(n) < 0.8
        ref = np.where(used[:, None], r, np.nan)
        ref = np.where(np.isfinite(ref).any(axis=0), ref, 0.0)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(ref, axis=0)
            std = np.maximum(MAD_TO_STD * np.nanmedian(np.abs(ref - med), axis=0),
                             RESIDUAL_FLOOR_M)  # fmt: skip
        for xp in (np, jnp):
            got_std, got_med = robust_std(xp.asarray(r), xp.asarray(used))
            np.testing.assert_allclose(np.asarray(got_med), med, rtol=1e-15, atol=0)
            np.testing.assert_allclose(np.asarray(got_std), std, rtol=1e-15, atol=0)
