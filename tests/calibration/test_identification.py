import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.calibration.per_leg import group_by_leg
from tests import reference as ref


def _leg_data(seed=0, m=12, max_angle=0.3):
    rng = np.random.default_rng(seed)
    Rs = ref.random_rotations(rng, m, max_angle)
    ts = rng.uniform(-0.1, 0.1, (m, 3)) + [0, 0, 1.1]
    x = np.r_[rng.uniform(-1, 1, 3), rng.uniform(-0.6, 0.6, 3)]
    return x, Rs, ts


def test_pairwise_residuals_are_eq10():
    x, Rs, ts = _leg_data()
    np.testing.assert_allclose(sj.pairwise_residuals(x, Rs, ts), ref.eq10(x, Rs, ts), atol=1e-14)


def test_centred_cost_equals_eq7():
    x, Rs, ts = _leg_data(1)
    np.testing.assert_allclose(sj.leg_cost(x, Rs, ts), ref.eq7(x, Rs, ts), rtol=1e-12)


def test_autodiff_jacobian_is_eq13():
    x, Rs, ts = _leg_data(2)
    np.testing.assert_allclose(
        sj.identification_jacobian(x, Rs, ts), ref.eq13(x, Rs, ts), rtol=1e-12, atol=1e-13
    )


def test_closed_form_centred_jacobian_equals_autodiff_with_padding():
    x, Rs, ts = _leg_data(3, m=11)
    mask = jnp.asarray([1.0] * 9 + [0.0] * 2)  # two padded rows
    data = (jnp.asarray(Rs), jnp.asarray(ts), mask)
    np.testing.assert_allclose(
        sj.calibration.per_leg.leg_jacobian(jnp.asarray(x), data),
        jax.jacfwd(sj.leg_residuals)(jnp.asarray(x), data),
        rtol=1e-12,
        atol=1e-13,
    )


@pytest.mark.slow
def test_lm_with_closed_form_jacobian_matches_autodiff_lm():
    truth = sj.perturb_geometry(jax.random.PRNGKey(4), sj.zhuang_roth_1993(), 0.03, 0.01)
    m = _campaign(truth, 14, noise="V", seed=4).measurements
    rot, trans, mask, _ = group_by_leg(m)
    x0 = sj.model.geometry.leg_parameters(sj.zhuang_roth_1993())
    for leg in range(6):
        data = (rot[leg], trans[leg], mask[leg])
        fast = sj.levenberg_marquardt(
            sj.leg_residuals, x0[leg], data, jacobian=sj.calibration.per_leg.leg_jacobian
        )
        plain = sj.levenberg_marquardt(sj.leg_residuals, x0[leg], data)
        assert bool(fast.converged) and bool(plain.converged)
        np.testing.assert_allclose(fast.value, plain.value, atol=1e-10)


@pytest.mark.parametrize("m", range(2, 10))
def test_lemma1_rank_is_min_m_minus_1_and_6(m):
    x, Rs, ts = _leg_data(m, m=m, max_angle=0.5)
    jac = np.asarray(sj.identification_jacobian(x, Rs, ts))
    assert np.linalg.matrix_rank(jac, tol=1e-9 * np.linalg.norm(jac, 2)) == min(m - 1, 6)
    # the centred Jacobian the solver uses has the same rank
    cj = jax.jacfwd(sj.leg_residuals)(jnp.asarray(x), (Rs, ts, jnp.ones(m)))
    assert np.linalg.matrix_rank(np.asarray(cj), tol=1e-9 * np.linalg.norm(cj, 2)) == min(m - 1, 6)


def _campaign(truth, m, noise="none", seed=0, **kw):
    c = sj.simulate_measurements(
        jax.random.PRNGKey(seed), truth, configurations=m, noise=noise, **kw
    )
    assert np.all(c.complete)
    return c


def _param_error(a, b):
    return max(
        np.abs(np.asarray(a.base) - np.asarray(b.base)).max(),
        np.abs(np.asarray(a.plate) - np.asarray(b.plate)).max(),
    )


@pytest.mark.slow
def test_table1_leg1_noise_free_converges_fast(paper):
    t1 = sj.table1_leg1()["actual"]
    truth = sj.Geometry(
        base=paper.base.at[0].set(t1[:3]),
        plate=paper.plate.at[0].set(t1[3:]),
        offsets=jnp.zeros(6),
    )
    cal = sj.calibrate(paper, _campaign(truth, 7).measurements, method="per-leg")
    leg1 = np.r_[cal.geometry.base[0], cal.geometry.plate[0]]
    assert np.max(np.abs(leg1 - t1)) <= 1e-10
    assert int(cal.diagnostics.iterations[0]) <= 5
    assert bool(cal.diagnostics.converged[0])


@pytest.mark.slow
def test_noise_free_recovery_on_unseen_geometry(unseen, unseen_campaigns):
    nominal, truth, _, _ = unseen
    cal = sj.calibrate(nominal, unseen_campaigns["none"].measurements, method="per-leg")
    assert _param_error(cal.geometry, truth) <= 1e-9
    np.testing.assert_allclose(cal.geometry.offsets, truth.offsets, atol=1e-9)  # eq. (9)
    assert cal.problems() == []
    d = cal.diagnostics
    assert np.all(d.converged) and np.all(d.rank == 6)
    np.testing.assert_array_equal(d.configurations, 18)


def test_noisy_matches_independent_scipy_per_leg(unseen, unseen_campaigns):
    nominal, truth, span, _ = unseen
    m = unseen_campaigns["V"].measurements
    cal = sj.calibrate(nominal, m, method="per-leg")
    base, plate, offsets = ref.per_leg_scipy(
        np.asarray(nominal.base),
        np.asarray(nominal.plate),
        np.asarray(m.fixed_leg),
        np.asarray(m.commands),
        np.asarray(m.rotation),
        np.asarray(m.translation),
    )
    # both minimise the same cost; the minimiser is well-conditioned (cond ~ 50), so the
    # two agree far below the noise-induced error (~1e-3 m)
    np.testing.assert_allclose(cal.geometry.base, base, atol=1e-8)
    np.testing.assert_allclose(cal.geometry.plate, plate, atol=1e-8)
    np.testing.assert_allclose(cal.geometry.offsets, offsets, atol=1e-8)
    assert 1e-5 < _param_error(cal.geometry, truth) < 0.02  # noise really acted


@pytest.mark.slow
def test_unequal_group_sizes_equal_separate_solves(unseen, unseen_campaigns):
    nominal, _, _, _ = unseen
    m = unseen_campaigns["V"].measurements
    keep = np.ones(len(m.fixed_leg), bool)
    keep[np.flatnonzero(np.asarray(m.fixed_leg) == 3)[:8]] = False  # leg 3 gets 10 rows
    sub = jax.tree.map(lambda a: np.asarray(a)[keep], m)
    cal = sj.calibrate(nominal, sub, method="per-leg")
    assert int(cal.diagnostics.configurations[2]) == 10
    sel = np.asarray(sub.fixed_leg) == 3
    x0 = jnp.r_[nominal.base[2], nominal.plate[2]]
    data = (jnp.asarray(sub.rotation)[sel], jnp.asarray(sub.translation)[sel], jnp.ones(10))
    alone = sj.levenberg_marquardt(sj.leg_residuals, x0, data)
    np.testing.assert_allclose(
        np.r_[cal.geometry.base[2], cal.geometry.plate[2]], alone.value, atol=1e-12
    )


@pytest.mark.slow
def test_vmapped_six_legs_equal_loop_of_single_legs(unseen, unseen_campaigns):
    nominal, _, _, _ = unseen
    rot, trans, mask, fixed = group_by_leg(unseen_campaigns["V"].measurements)
    x0 = jnp.concatenate([nominal.base, nominal.plate], axis=1)
    x, offsets, _ = sj.identify_legs(x0, rot, trans, mask, fixed)
    for i in range(6):
        xi, oi, _ = sj.identify_legs(
            x0[i : i + 1], rot[i : i + 1], trans[i : i + 1], mask[i : i + 1], fixed[i : i + 1]
        )
        np.testing.assert_allclose(x[i], xi[0], atol=1e-13)
        np.testing.assert_allclose(offsets[i], oi[0], atol=1e-13)


def test_pure_translations_are_rank_deficient(paper):
    rng = np.random.default_rng(4)
    m = 12
    ts = rng.uniform(-0.05, 0.05, (6 * m, 3)) + [0, 0, 1.1]
    meas = sj.Measurements(
        fixed_leg=np.repeat(np.arange(1, 7), m),
        commands=np.full((6 * m, 6), 1.2),
        rotation=np.broadcast_to(np.eye(3), (6 * m, 3, 3)),
        translation=ts,
    )
    jac = sj.identification_jacobian(
        np.r_[paper.base[0], paper.plate[0]], meas.rotation[:m], ts[:m]
    )
    assert np.linalg.matrix_rank(np.asarray(jac)) == 3  # the b and p columns cancel (eq. 13)
    cal = sj.calibrate(paper, meas, method="per-leg")
    assert np.all(np.asarray(cal.diagnostics.rank) < 6)
    problems = cal.problems()
    assert len(problems) == 6 and "leg 1" in problems[0] and "rank-deficient" in problems[0]


@pytest.mark.slow
def test_fewer_than_seven_configurations_is_an_error(paper):
    c = _campaign(paper, 6)
    with pytest.raises(ValueError, match="leg 1: 6 configurations.*Lemma 1"):
        sj.calibrate(paper, c.measurements, method="per-leg")


def test_calibrate_does_not_recompile(unseen, unseen_campaigns):
    nominal, _, _, _ = unseen
    sj.calibrate(nominal, unseen_campaigns["none"].measurements, method="per-leg")
    before = sj.identify_legs._cache_size()
    sj.calibrate(nominal, unseen_campaigns["V"].measurements, method="per-leg")
    assert sj.identify_legs._cache_size() == before


@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_pooled_identification_equals_vmapped(unseen, unseen_campaigns, loss):
    # the six legs' groups cut to 7..18 rows: 72 problems of different lengths of solve,
    # in a pool of 10 slots (not a divisor), with the iterates recorded
    nominal, _, _, _ = unseen
    rot, trans, mask, fixed = group_by_leg(unseen_campaigns["V"].measurements)
    ms = np.repeat(np.arange(7, 19), 6)
    legs = np.tile(np.arange(6), 12)
    cut = jnp.asarray((np.arange(mask.shape[1]) < ms[:, None]) * np.asarray(mask)[legs])
    x0 = jnp.concatenate([nominal.base, nominal.plate], axis=1)[legs] + 0.01
    args = (x0, rot[legs], trans[legs], cut, fixed[legs], 50, True)
    robust = dict(loss=loss, f_scale_m=2e-5)  # (huber: the noise V's position scale)
    x, offsets, diag = sj.identify_legs(*args, **robust)
    xp, offsets_p, diag_p = sj.identify_legs(*args, pool=10, **robust)
    assert len(set(np.asarray(diag.iterations).tolist())) > 1
    # each solve takes the vmapped solve's steps, in another program, which XLA vectorises
    # otherwise: a last step within rounding of the tolerance may go either way
    its, its_p = np.asarray(diag.iterations), np.asarray(diag_p.iterations)
    assert np.all(np.abs(its_p - its) <= 1) and np.mean(its_p == its) > 0.95
    np.testing.assert_array_equal(diag_p.rank, diag.rank)
    np.testing.assert_allclose(xp, x, rtol=0, atol=1e-12)  # metres
    np.testing.assert_allclose(offsets_p, offsets, rtol=0, atol=1e-12)
    # the same iterates, to rounding, where they took as many steps (their early steps far
    # from the solution amplify it: 6e-12 m at 10 slots, 2e-11 m at one)
    same = its_p == its
    np.testing.assert_allclose(np.asarray(diag_p.history)[same], np.asarray(diag.history)[same],
                               rtol=0, atol=1e-10)  # fmt: skip
    np.testing.assert_allclose(diag_p.singular_values, diag.singular_values, rtol=1e-10)
