import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.calibration.lift import joint_lift, per_leg_lift
from stewart_jax.calibration.per_leg import group_by_leg
from stewart_jax.calibration.uncertainty import covariance


def _x(g):
    return np.concatenate(
        [np.asarray(g.base), np.asarray(g.plate), np.asarray(g.offsets)[:, None]], 1
    )


def _joint_scipy(x0, m):
    """Independent joint method: scipy least_squares on ||b - R p - t|| - l - Δl per leg."""
    R, t, cmds = np.asarray(m.rotation), np.asarray(m.translation), np.asarray(m.commands)
    out = []
    for i in range(6):

        def r(x, i=i):
            v = x[:3] - np.einsum("nij,j->ni", R, x[3:6]) - t
            return np.linalg.norm(v, axis=1) - cmds[:, i] - x[6]

        out.append(least_squares(r, x0[i], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15).x)
    return np.array(out)


@pytest.mark.parametrize("n", [7, 8])
def test_the_closed_form_joint_jacobian_equals_autodiff(n):
    """`joint_linearisation` (the LM's linearisation of the joint problem) against
    `jax.jacfwd` of `joint_residuals`, with weighted rows, padding of weight 0 holding NaN
    and, for n = 8, the reading scale."""
    from stewart_jax.calibration.joint import joint_linearisation, joint_residuals

    rng = np.random.default_rng(3)
    rot = Rotation.random(12, random_state=4).as_matrix()
    trans = rng.normal(size=(12, 3)) * 0.1 + [0.0, 0.0, 1.0]
    cmds, w = rng.uniform(1.0, 1.3, 12), rng.uniform(0.5, 2.0, 12)
    w[[3, 9]] = 0.0
    trans[9] = np.nan  # padding: its values never reach the residual or the Jacobian
    x = jnp.asarray(np.r_[1.0, 0.2, 0.0, 0.5, -0.1, 0.0, 0.01, 0.002][:n])
    data = tuple(jnp.asarray(a) for a in (rot, trans, cmds, w))
    r, jac, _ = jax.jit(joint_linearisation)(x, data)
    xn = np.asarray(x)
    scale = 1.0 + (xn[7] if n == 8 else 0.0)
    v = xn[:3] - rot @ xn[3:6] - np.nan_to_num(trans)
    expected = np.where(w > 0, w * (np.linalg.norm(v, axis=1) - scale * cmds - xn[6]), 0.0)
    np.testing.assert_allclose(r, expected, rtol=1e-13, atol=1e-15)  # numpy, eq. (2)
    np.testing.assert_allclose(jac, jax.jacfwd(joint_residuals)(x, data), rtol=1e-12,
                               atol=1e-14)  # fmt: skip
    assert np.all(np.asarray(jac)[[3, 9]] == 0.0) and np.isfinite(np.asarray(jac)).all()


@pytest.mark.slow
def test_joint_matches_independent_scipy_on_noisy_data(unseen, unseen_campaigns):
    nominal, truth, _, _ = unseen
    m = unseen_campaigns["V"].measurements
    cal = sj.calibrate(nominal, m, method="joint")
    ref = _joint_scipy(np.concatenate([nominal.base, nominal.plate, np.zeros((6, 1))], 1), m)
    np.testing.assert_allclose(_x(cal.geometry), ref, atol=1e-8)
    per_leg = sj.calibrate(nominal, m, method="per-leg")
    assert (
        np.abs(_x(cal.geometry) - _x(truth)).max() < np.abs(_x(per_leg.geometry) - _x(truth)).max()
    )


@pytest.mark.slow
def test_closed_form_starts_alone_recover_noise_free_truth(unseen, unseen_campaigns):
    _, truth, _, _ = unseen
    m = unseen_campaigns["none"].measurements
    n = len(m.fixed_leg)
    for i in range(6):
        x, cond = joint_lift(m.rotation, m.translation, m.commands[:, i], jnp.ones(n))
        np.testing.assert_allclose(x, _x(truth)[i], atol=1e-9)
        assert 1 < float(cond) < 1e8
    rot, trans, mask, _ = group_by_leg(m)
    x, cond = jax.vmap(per_leg_lift)(rot, trans, mask)
    np.testing.assert_allclose(x, _x(truth)[:, :6], atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["joint", "per-leg"])
def test_noise_free_with_no_nominal_and_one_metre_off(unseen, unseen_campaigns, method):
    nominal, truth, _, _ = unseen
    m = unseen_campaigns["none"].measurements
    rng = np.random.default_rng(0)
    far = sj.Geometry(base=np.asarray(nominal.base) + rng.choice([-1.0, 1.0], (6, 3)),
                      plate=-np.asarray(nominal.plate), offsets=np.zeros(6))  # fmt: skip
    for start in (None, far, sj.Geometry(np.zeros((6, 3)), np.zeros((6, 3)))):
        cal = sj.calibrate(start, m, method=method, predict=False)
        assert np.abs(_x(cal.geometry) - _x(truth)).max() <= 1e-9, (method, cal.start)
        assert cal.problems() == []


def test_plain_lm_from_a_far_nominal_fails_without_the_lift(unseen, unseen_campaigns):
    """Why the closed-form start matters: LM from a mirrored nominal alone ends elsewhere."""
    nominal, truth, _, _ = unseen
    m = unseen_campaigns["none"].measurements
    rot, trans, mask, fixed = group_by_leg(m)
    mirrored = np.concatenate([-np.asarray(nominal.base), -np.asarray(nominal.plate)], 1)
    x, _, _ = sj.identify_legs(mirrored, rot, trans, mask, fixed, 100)
    assert np.abs(np.asarray(x) - _x(truth)[:, :6]).max() > 0.1


@pytest.fixture(scope="module")
def monte_carlo(unseen, unseen_campaigns):
    """600 noisy copies of one campaign (Table II V-like uniform noise), joint fits."""
    _, truth, _, _ = unseen
    c = unseen_campaigns["none"]
    m = c.measurements
    a_rot, a_pos = 2e-4, 2e-5
    sigma = jnp.array([a_rot, a_pos]) / np.sqrt(3.0)
    n = len(m.fixed_leg)
    keys = jax.random.split(jax.random.PRNGKey(7), 600 * n).reshape(600, n, -1)
    noisy = jax.vmap(jax.vmap(lambda k, r, t: sj.add_pose_noise(k, r, t, a_rot, a_pos)))(
        keys, jnp.broadcast_to(c.true_rotation, (600, n, 3, 3)),
        jnp.broadcast_to(c.true_translation, (600, n, 3)),
    )  # fmt: skip
    x0 = jnp.asarray(_x(truth))
    fit = jax.jit(
        jax.vmap(lambda r, t: sj.identify_joint(x0, r, t, m.commands, jnp.ones(n), sigma))
    )
    x, diag, jac, res, _ = fit(*noisy)
    known = jax.vmap(jax.vmap(lambda j, r: covariance(j, r, n, True)))(jac, res)
    estimated = jax.vmap(jax.vmap(lambda j, r: covariance(j, r, n, False)))(jac, res)
    return (
        np.asarray(x),
        _x(truth),
        np.asarray(known),
        np.asarray(estimated),
        np.asarray(diag.cost),
        n,
    )


@pytest.mark.slow
def test_covariance_matches_monte_carlo_spread(monte_carlo):
    x, truth, known, _, _, _ = monte_carlo
    empirical = x.std(axis=0)  # (6, 7)
    predicted = np.sqrt(np.diagonal(known.mean(axis=0), axis1=-2, axis2=-1))
    ratio = empirical / predicted
    assert np.all(np.abs(ratio - 1) <= 0.15), ratio


def test_confidence_intervals_cover_the_truth(monte_carlo):
    x, truth, _, estimated, _, _ = monte_carlo
    sd = np.sqrt(np.diagonal(estimated, axis1=-2, axis2=-1))  # each trial's own estimate
    inside = np.abs(x - truth) <= 1.96 * sd
    for name, cols in (("base", slice(0, 3)), ("plate", slice(3, 6)), ("offset", slice(6, 7))):
        coverage = inside[..., cols].mean()
        assert 0.90 <= coverage <= 0.99, (name, coverage)


@pytest.mark.slow
def test_chi_square_tells_whether_the_noise_is_right(monte_carlo, unseen, unseen_campaigns):
    _, _, _, _, cost, n = monte_carlo
    assert 0.95 < np.mean(cost) / (n - 7) < 1.05  # right noise: chi2 / dof ~ 1 (per leg)
    nominal, _, _, _ = unseen
    m = unseen_campaigns["V"].measurements
    right = sj.calibrate(nominal, m, pose_noise=(2e-4 / np.sqrt(3), 2e-5 / np.sqrt(3)))
    lo, hi = right.chi_square_bounds
    assert np.all((right.chi_square >= lo) & (right.chi_square <= hi))
    wrong = sj.calibrate(nominal, m, pose_noise=(2e-5, 2e-6), predict=False)  # 6x too small
    assert np.all(wrong.chi_square > hi)


def test_observability_indices_match_numpy(unseen, unseen_campaigns):
    nominal, _, _, _ = unseen
    cal = sj.calibrate(nominal, unseen_campaigns["V"].measurements, predict=False)
    m = unseen_campaigns["V"].measurements
    obs = cal.observability()
    for i in range(6):

        def r(x, i=i):
            v = x[:3] - np.einsum("nij,j->ni", np.asarray(m.rotation), x[3:6]) - m.translation
            return np.linalg.norm(v, axis=1) - np.asarray(m.commands)[:, i] - x[6]

        x = _x(cal.geometry)[i]
        eps = 1e-7
        jac = np.stack([(r(x + eps * e) - r(x - eps * e)) / (2 * eps) for e in np.eye(7)], 1)
        s = np.linalg.svd(jac, compute_uv=False)
        np.testing.assert_allclose(obs["O1"][i], np.prod(s), rtol=1e-5)
        np.testing.assert_allclose(obs["O2"][i], s[0] / s[-1], rtol=1e-5)
        np.testing.assert_allclose(obs["O3"][i], s[-1], rtol=1e-5)
        np.testing.assert_allclose(obs["O4"][i], s[-1] ** 2 / s[0], rtol=1e-5)


@pytest.mark.slow
def test_predicted_pose_error_is_the_right_size(unseen, unseen_campaigns):
    """The covariance-predicted verification error agrees with the actual error of the
    calibration within a factor of three (one data set: a sanity check, not a coverage)."""
    nominal, truth, span, _ = unseen
    cal = sj.calibrate(nominal, unseen_campaigns["V"].measurements)
    cmds, *_ = sj.sample_commands(jax.random.PRNGKey(9), truth, 30, span=span)
    actual = sj.pose_errors(truth, cal.geometry, cmds)
    p = sj.predicted_pose_error(cal.geometry, jnp.asarray(cal.covariance), cmds)
    ratio = np.nanmean(actual.position_m) / p["pos_err_mean_m"]
    assert 1 / 3 < ratio < 3, ratio
    assert p["pos_err_p95_m"] > p["pos_err_mean_m"]


def test_observability_of_both_problems_in_a_joint_calibration(unseen, unseen_campaigns):
    nominal, _, _, _ = unseen
    cal = sj.calibrate(nominal, unseen_campaigns["V"].measurements, predict=False)
    joint, per_leg = cal.observability(), cal.observability("per-leg")
    assert joint["O2"].shape == per_leg["O2"].shape == (6,)
    np.testing.assert_allclose(per_leg["O2"], cal.per_leg_diagnostics.condition_number)
    with pytest.raises(ValueError):
        cal.observability("design")


@pytest.mark.slow
def test_free_configurations_count_in_the_joint_method(unseen, unseen_campaigns, tmp_path):
    """Rows with fixed_leg 0 (no leg held) constrain every leg in the joint method; the CSV
    round trip keeps them; the per-leg method ignores them."""
    nominal, truth, span, _ = unseen
    m = unseen_campaigns["none"].measurements
    cmds, rot, trans, found = sj.sample_commands(jax.random.PRNGKey(4), truth, 20, span=span)
    assert int(found) == 20
    both = sj.Measurements(
        fixed_leg=np.r_[np.asarray(m.fixed_leg), np.zeros(20, int)],
        commands=np.r_[np.asarray(m.commands), np.asarray(cmds)],
        rotation=np.r_[np.asarray(m.rotation), np.asarray(rot)],
        translation=np.r_[np.asarray(m.translation), np.asarray(trans)],
    )
    sj.save_measurements(both, tmp_path / "m.csv")
    loaded = sj.load_measurements(tmp_path / "m.csv")
    assert int((np.asarray(loaded.fixed_leg) == 0).sum()) == 20
    joint = sj.calibrate(None, loaded, predict=False)
    assert np.all(np.asarray(joint.diagnostics.configurations) == len(both.fixed_leg))
    assert np.abs(_x(joint.geometry) - _x(truth)).max() <= 1e-9
    free_only = jax.tree.map(lambda a: np.asarray(a)[-20:], both)  # no groups at all
    cal = sj.calibrate(None, free_only, predict=False)
    assert np.abs(_x(cal.geometry) - _x(truth)).max() <= 1e-9
    per_leg = sj.calibrate(nominal, loaded, method="per-leg", predict=False)
    np.testing.assert_array_equal(per_leg.diagnostics.configurations, 18)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["joint", "per-leg"])
def test_calibrate_batch_equals_one_calibration_at_a_time(unseen, unseen_campaigns, method):
    nominal, truth, span, fixed = unseen
    third = sj.simulate_measurements(jax.random.PRNGKey(7), truth, configurations=18,
                                     noise="II", span=span, fixed_lengths=fixed).measurements
    sets = [unseen_campaigns["none"].measurements, unseen_campaigns["V"].measurements, third]
    batch = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *sets)
    out = sj.calibrate_batch(nominal, batch, method=method, pose_noise=None)
    assert len(out) == 3 and out.problems() == [] and not out.failed.any()
    for k, m in enumerate(sets):
        one = sj.calibrate(nominal, m, method=method, predict=False)
        for name in ("base", "plate", "offsets", "scale"):
            np.testing.assert_allclose(getattr(out.geometry, name)[k],
                                       getattr(one.geometry, name), atol=1e-12, err_msg=name)
        np.testing.assert_allclose(out.covariance[k], one.covariance, rtol=1e-6, atol=1e-20)
        # the batch's diagnostics: the final stage's singular values, rank and condition
        d, e = out.diagnostics, one.diagnostics
        np.testing.assert_allclose(d.singular_values[k], e.singular_values, rtol=1e-9)
        np.testing.assert_array_equal(d.rank[k], e.rank)
        np.testing.assert_allclose(d.condition_number[k], e.condition_number, rtol=1e-9)
        if k:  # noise-free, several starts reach the same minimum: either may be kept
            assert tuple(out.start[k]) == one.start
    np.testing.assert_allclose(out.geometry.base[0], truth.base, atol=1e-9)  # noise-free set


def test_calibrate_batch_names_what_it_cannot_do(unseen, unseen_campaigns):
    nominal = unseen[0]
    m = unseen_campaigns["V"].measurements
    with pytest.raises(ValueError, match="leading batch dimension"):
        sj.calibrate_batch(nominal, m)
    batch = jax.tree.map(lambda a: np.stack([np.asarray(a)] * 2), m)
    few = jax.tree.map(lambda a: a[:, np.asarray(m.fixed_leg) != 4][:, 3:], batch)
    with pytest.raises(ValueError, match="data set 0, leg 4: 0 configurations"):
        sj.calibrate_batch(nominal, few, method="per-leg")
    with pytest.raises(ValueError, match="output-error"):
        sj.calibrate_batch(nominal, batch, method="output-error")


def test_padded_row_counts_give_the_unpadded_calibration(unseen, unseen_campaigns):
    """Rows are padded (mask 0) to a few sizes per octave: 107 rows run as 112 and equal
    the independent scipy fit of the 107 rows."""
    from stewart_jax.calibration.kernel import padded_size

    assert [padded_size(n) for n in (1, 8, 9, 15, 16, 17, 100, 108, 129)] == [
        8, 8, 10, 16, 16, 20, 112, 112, 160]  # fmt: skip
    assert all(padded_size(n) >= n and padded_size(n) <= 1.25 * n + 2 for n in range(9, 3000))
    nominal = unseen[0]
    m = unseen_campaigns["V"].measurements
    keep = np.arange(len(np.asarray(m.fixed_leg))) != 5
    sub = jax.tree.map(lambda a: np.asarray(a)[keep], m)
    a = sj.calibrate(nominal, sub, predict=False)
    # the same rows by the scipy reference, on the unpadded data
    ref = _joint_scipy(_x(a.geometry), sub)
    np.testing.assert_allclose(_x(a.geometry), ref, atol=1e-8)


def test_joint_full_covariance_predicts_the_plate_error_its_leg_blocks_overstate(paper):
    """The joint method's six leg fits share each row's pose noise: over repeated noise on
    the same poses, the mean plate position error at the readings is what `predicted`
    (from `full_covariance`) says, where the legs' blocks alone overstate it; with a stated
    noise the full covariance's diagonal blocks are the legs' own (the fit's weights are
    taken at the iterate before the last, hence 1e-4)."""
    truth = sj.perturb_geometry(jax.random.PRNGKey(3), paper, 0.01, 0.005)
    clean = sj.simulate_free_poses(jax.random.PRNGKey(4), truth, 60).measurements
    clean = jax.tree.map(np.asarray, clean)
    sd_rot, sd_pos = 1e-4, 1e-5
    rng = np.random.default_rng(5)
    full, blocks, true = [], [], []
    for _ in range(24):
        w = sd_rot * rng.standard_normal((60, 3))
        rot = np.stack([Rotation.from_rotvec(v).as_matrix() for v in w]) @ clean.rotation
        m = sj.Measurements(fixed_leg=clean.fixed_leg, commands=clean.commands, rotation=rot,
                            translation=clean.translation + sd_pos * rng.standard_normal((60, 3)))
        cal = sj.calibrate(paper, m, method="joint", pose_noise=(sd_rot, sd_pos))
        n = cal.covariance.shape[-1]
        for i in range(6):
            np.testing.assert_allclose(cal.full_covariance[i * n:(i + 1) * n, i * n:(i + 1) * n],
                                       cal.covariance[i], rtol=1e-4, atol=1e-18)
        full.append(cal.predicted["pos_err_mean_m"])
        blocks.append(sj.predicted_pose_error(cal.geometry, cal.covariance, m.commands,
                                              poses=(m.rotation, m.translation))["pos_err_mean_m"])
        true.append(np.mean(np.asarray(sj.pose_errors(truth, cal.geometry, m.commands).position_m)))
    assert 0.8 < np.mean(full) / np.mean(true) < 1.25
    assert np.mean(blocks) / np.mean(true) > 1.4
