import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from tests import reference as ref

pose_strategy = st.tuples(
    st.lists(st.floats(-0.25, 0.25), min_size=3, max_size=3),  # rotation vector, rad
    st.lists(st.floats(-0.12, 0.12), min_size=2, max_size=2),  # x, y, m
    st.floats(0.95, 1.25),  # z, m
)


def _pose(p):
    w, xy, z = p
    return Rotation.from_rotvec(w).as_matrix(), np.array([*xy, z])


def _arrays(g):
    return np.asarray(g.base), np.asarray(g.plate), np.asarray(g.offsets)


def test_ik_matches_numpy_reference(unseen):
    _, truth, _, _ = unseen
    rng = np.random.default_rng(0)
    Rs = ref.random_rotations(rng, 20, 0.4)
    ts = rng.uniform(-0.1, 0.1, (20, 3)) + [0, 0, 1.0]
    got = sj.inverse_kinematics(truth, Rs, ts)
    want = np.array([ref.ik(*_arrays(truth), R, t) for R, t in zip(Rs, ts)])
    np.testing.assert_allclose(got, want, atol=1e-15)


@pytest.mark.slow
@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_ik_accepts_leading_batch_dims(paper, batch):
    R = np.broadcast_to(np.eye(3), batch + (3, 3))
    t = np.broadcast_to([0.0, 0.0, 1.1], batch + (3,))
    assert sj.inverse_kinematics(paper, R, t).shape == batch + (6,)
    fk = sj.forward_kinematics(paper, np.full(batch + (6,), 1.2))
    assert fk.rotation.shape == batch + (3, 3) and fk.valid.shape == batch


@settings(max_examples=60, deadline=None)
@given(pose_strategy)
def test_fk_of_ik_is_the_pose(pose):
    g = sj.zhuang_roth_1993()
    R, t = _pose(pose)
    fk = sj.forward_kinematics(g, sj.inverse_kinematics(g, R, t))
    assert bool(fk.valid)
    np.testing.assert_allclose(fk.rotation, R, atol=1e-12)
    np.testing.assert_allclose(fk.translation, t, atol=1e-12)
    assert float(fk.residual) <= 1e-13


# lengths whose working-mode pose is 0.32 m and 66 degrees from home: Newton from home stalls
# at a residual of 0.1 m (found by hypothesis); it reports no solution, never a wrong pose
FAR_FROM_HOME = [1.09375, 1.3203125, 1.15625, 1.3125, 1.25, 1.25]


def test_fk_finds_a_pose_exactly_where_the_reference_does():
    """300 random leg-length sets in the paper's stroke, each judged against scipy's FK from
    the same start: a valid solution is the reference's pose, in the working mode, and its
    IK gives back the lengths; where the reference has no solution in the working mode
    there is none; where FK from home misses one (rare: far from home) it says so, NaN and
    not converged."""
    g = sj.zhuang_roth_1993()
    lengths = np.r_[[FAR_FROM_HOME], np.random.default_rng(7).uniform(1.075, 1.325, (299, 6))]
    fk = jax.device_get(sj.forward_kinematics(g, lengths))
    base, plate, offsets = (np.asarray(a) for a in (g.base, g.plate, g.offsets))
    home = np.asarray(sj.forward_kinematics(g, np.full(6, 1.2)).translation)
    missed = []
    for j, length in enumerate(lengths):
        R, t, worst = ref.fk_scipy(base, plate, offsets, length, np.r_[0.0, 0.0, 0.0, home])
        found = worst < 1e-9 and ref.in_working_mode(base, plate, R, t)
        if fk.valid[j]:
            assert found, (j, worst, t)
            np.testing.assert_allclose(fk.rotation[j], R, atol=1e-9)
            np.testing.assert_allclose(fk.translation[j], t, atol=1e-9)
            np.testing.assert_allclose(
                sj.inverse_kinematics(g, fk.rotation[j], fk.translation[j]), length, atol=1e-13
            )
        else:
            assert np.all(np.isnan(fk.translation[j])) and np.all(np.isnan(fk.rotation[j]))
            if found:  # missed: not converged, so no pose is claimed
                assert fk.residual[j] > 1e-9, (j, fk.residual[j])
                missed.append(j)
    assert 0 in missed and len(missed) <= 6, missed  # at most 2 %
    assert 0.4 < np.mean(fk.valid) < 0.8  # both branches are exercised


@pytest.mark.slow
def test_fk_with_offsets_matches_scipy(unseen):
    _, truth, span, _ = unseen
    rng = np.random.default_rng(5)
    lengths = rng.uniform(*span, (30, 6))
    fk = sj.forward_kinematics(truth, lengths)
    assert np.mean(fk.valid) > 0.5
    for i in np.flatnonzero(fk.valid)[:10]:
        R, t, res = ref.fk_scipy(*_arrays(truth), lengths[i], np.r_[0, 0, 0, 0, 0, 0.9])
        assert res < 1e-12
        np.testing.assert_allclose(fk.translation[i], t, atol=1e-11)
        np.testing.assert_allclose(fk.rotation[i], R, atol=1e-11)


@pytest.mark.slow
def test_fk_vmap_equals_python_loop(paper):
    rng = np.random.default_rng(2)
    lengths = rng.uniform(1.1, 1.3, (8, 6))
    batched = sj.forward_kinematics(paper, lengths)
    for i in range(8):
        one = sj.forward_kinematics(paper, lengths[i])
        np.testing.assert_array_equal(one.valid, batched.valid[i])
        # a few ulps: both solves stop within FK's 1e-13 m residual tolerance, and XLA may
        # order the batched program's sums differently (seen: 1.1e-15 m)
        np.testing.assert_allclose(one.translation, batched.translation[i], rtol=0, atol=1e-14)


@pytest.mark.slow
def test_unreachable_lengths_are_flagged(paper):
    fk = sj.forward_kinematics(paper, np.array([[0.5, 2.0, 0.5, 2.0, 0.5, 2.0], [0.1] * 6]))
    assert not np.any(fk.converged) and not np.any(fk.valid)
    assert np.all(np.isnan(fk.rotation)) and np.all(np.isnan(fk.translation))
    assert np.all(fk.residual > 1e-3)


@pytest.mark.slow
def test_mirrored_assembly_mode_is_not_valid(paper):
    lengths = np.full(6, 1.2)
    below = sj.forward_kinematics(paper, lengths, initial=(jnp.eye(3), jnp.array([0, 0, -1.1])))
    assert bool(below.converged) and not bool(below.valid)
    assert np.all(np.isnan(below.translation))
    flipped = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    upside = sj.forward_kinematics(paper, lengths, initial=(flipped, jnp.array([0, 0, 1.1])))
    assert not bool(upside.valid)
    # the same leg lengths from home give the working-mode pose
    home = sj.forward_kinematics(paper, lengths)
    assert bool(home.valid) and float(home.translation[2]) > 0


def test_working_mode_limits_are_applied(paper):
    R = Rotation.from_rotvec([0.35, 0, 0]).as_matrix()  # 20 degrees of tilt
    lengths = sj.inverse_kinematics(paper, R, np.array([0, 0, 1.1]))
    assert bool(sj.forward_kinematics(paper, lengths).valid)
    strict = sj.WorkingMode(max_tilt_rad=np.radians(15))
    assert not bool(sj.forward_kinematics(paper, lengths, mode=strict).valid)
    before = sj.forward_kinematics._cache_size()
    loose = sj.WorkingMode(max_tilt_rad=np.radians(25), max_joint_angle_rad=1.5, min_height_m=1)
    assert bool(sj.forward_kinematics(paper, lengths, mode=loose).valid)
    assert not bool(sj.forward_kinematics(paper, lengths, mode=sj.WorkingMode(
        min_height_m=1.2)).valid)  # fmt: skip
    # the limits are traced: every working mode given shares one compiled program
    assert sj.forward_kinematics._cache_size() == before


def test_compensation_reaches_the_desired_pose(unseen):
    _, truth, _, _ = unseen
    R = Rotation.from_rotvec([0.05, -0.1, 0.02]).as_matrix()
    t = np.array([0.02, -0.03, 0.92])
    commands = sj.compensate(truth, R, t)
    fk = sj.forward_kinematics(truth, commands)
    np.testing.assert_allclose(fk.translation, t, atol=1e-12)
    np.testing.assert_allclose(fk.rotation, R, atol=1e-12)


def test_second_call_does_not_recompile(paper):
    rng = np.random.default_rng(3)
    sj.forward_kinematics(paper, rng.uniform(1.1, 1.3, (5, 6)))
    sj.inverse_kinematics(paper, np.eye(3), np.array([0, 0, 1.0]))
    before = (sj.forward_kinematics._cache_size(), sj.inverse_kinematics._cache_size())
    sj.forward_kinematics(paper, rng.uniform(1.1, 1.3, (5, 6)))
    sj.inverse_kinematics(paper, np.eye(3), np.array([0.1, 0, 1.0]))
    after = (sj.forward_kinematics._cache_size(), sj.inverse_kinematics._cache_size())
    assert before == after


@pytest.mark.slow
def test_fast_newton_equals_the_readable_matrix_form(paper):
    """The scalar-form solver behind forward_kinematics computes the same solutions as the
    readable matrix-form Newton iteration."""
    import jax

    from stewart_jax.model.implicit import _newton_matrix_form
    from stewart_jax.model.kinematics import _newton_scalar_form, home_pose

    rng = np.random.default_rng(7)
    lengths = rng.uniform(1.075, 1.325, (400, 6))
    lengths[:, 0] = 1.0

    def solve(fn):
        def one(lg):
            r0, t0 = home_pose(paper, lg)
            return fn(paper, lg, r0, t0, 20, 1e-13)

        return jax.vmap(one)(lengths)

    rm, tm, im, resm, fm = solve(_newton_matrix_form)
    rs, ts, is_, ress, fs = solve(_newton_scalar_form)
    both = (np.asarray(resm) <= 1e-13) & (np.asarray(ress) <= 1e-13)
    assert both.sum() > 50
    np.testing.assert_array_equal(np.asarray(resm) <= 1e-13, np.asarray(ress) <= 1e-13)
    np.testing.assert_array_equal(np.asarray(fm), np.asarray(fs))
    assert np.abs(np.asarray(im)[both] - np.asarray(is_)[both]).max() <= 1
    np.testing.assert_allclose(np.asarray(ts)[both], np.asarray(tm)[both], atol=1e-12)
    np.testing.assert_allclose(np.asarray(rs)[both], np.asarray(rm)[both], atol=1e-12)
    # a NaN reading, from the pose of the five others: both forms say not finite, with an
    # infinite residual (XLA's CPU max drops NaN: its five residuals met the tolerance)
    r, t = np.eye(3), np.array([0.0, 0.0, 1.05])
    lg = np.array(sj.inverse_kinematics(paper, r, t))
    lg[2] = np.nan
    for fn in (_newton_matrix_form, _newton_scalar_form):
        *_, res, finite = fn(paper, jnp.asarray(lg), jnp.asarray(r), jnp.asarray(t), 20, 1e-13)
        assert float(res) == np.inf and not bool(finite)


@pytest.mark.parametrize("case", ["half unreachable", "working poses", "4 iterations"])
def test_pooled_newton_equals_one_loop_per_solve(paper, case):
    """A batch above FK_POOL goes through the pool (each slot takes the next solve when its
    own ends): the same validity flags, poses to 1e-12 and iteration counts within one
    (rounding at the tolerance) as every solve in its own loop; for random sets (half of
    them unreachable), for working poses (all ending together), and under an iteration
    limit (where a residual ends at the tolerance itself, rounding may decide its flag)."""
    import jax

    from stewart_jax.model import kinematics

    rng = np.random.default_rng(11)
    n = kinematics.FK_POOL * 3 + 17
    lengths = rng.uniform(1.075, 1.325, (n, 6))
    lengths[::2, 0] = 1.0  # half the sets unreachable: slots end at different times
    if case == "working poses":
        r, t = _poses_near_home(n, 12)
        lengths = np.asarray(sj.inverse_kinematics(paper, r, t))
    options = {"max_iterations": 4} if case == "4 iterations" else {}
    pooled = sj.forward_kinematics(paper, lengths, **options)
    alone = jax.jit(jax.vmap(lambda lg: sj.forward_kinematics(paper, lg, **options)))(lengths)
    valid = np.array(alone.valid)
    if case == "working poses":
        assert valid.all()
    elif options:  # about 5 % of the random sets converge in 4 steps, a few at the
        # tolerance itself, where rounding decides
        assert 0.01 < valid.mean() < 0.9 and np.asarray(pooled.iterations).max() == 4
        agree = np.asarray(pooled.valid) == valid
        assert agree.mean() > 0.999
        valid &= agree
    else:
        assert 0.1 < valid.mean() < 0.9
    if not options:
        np.testing.assert_array_equal(np.asarray(pooled.valid), valid)
        np.testing.assert_array_equal(np.asarray(pooled.converged), np.asarray(alone.converged))
    np.testing.assert_allclose(np.asarray(pooled.translation)[valid],
                               np.asarray(alone.translation)[valid], atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(np.asarray(pooled.rotation)[valid],
                               np.asarray(alone.rotation)[valid], atol=1e-12)  # fmt: skip
    it_p, it_a = np.asarray(pooled.iterations), np.asarray(alone.iterations)
    assert np.abs(it_p - it_a).max() <= 1 and (it_p == it_a).mean() > 0.99


def test_non_finite_readings_are_flagged_on_every_path(paper):
    """A leg set with a NaN or an infinite reading has no solution: not converged, not
    valid, NaN poses, and one iteration (its first step is not finite, and counts), solved
    alone, in a vmapped batch and in the pool (more than FK_POOL rows), and NaN poses from
    the differentiable FK (its matrix form); the rows beside it reach their poses as
    without it."""
    import jax

    from stewart_jax.model import kinematics

    r, t = _poses_near_home(kinematics.FK_POOL + 40, 5)
    lengths = np.array(sj.inverse_kinematics(paper, r, t))
    lengths[3, 2], lengths[7, 0] = np.nan, np.inf
    bad = np.zeros(len(lengths), bool)
    bad[[3, 7]] = True
    for row in (3, 7):
        one = sj.forward_kinematics(paper, lengths[row])
        assert not bool(one.converged) and not bool(one.valid) and int(one.iterations) == 1
        assert np.isnan(np.asarray(one.translation)).all() and float(one.residual) == np.inf
        # from its own pose the five finite legs meet the tolerance at once: still not a
        # solution (XLA's max dropped the NaN residual, and this start came back valid)
        start = sj.forward_kinematics(paper, lengths[row], initial=(r[row], t[row]))
        assert not bool(start.converged) and not bool(start.valid)
        # the differentiable FK's matrix form, from home and from the pose
        for initial in (None, (r[row], t[row])):
            rot, trans = sj.implicit_forward_kinematics(paper, lengths[row], initial)
            assert np.isnan(np.asarray(trans)).all() and np.isnan(np.asarray(rot)).all()
    pooled = sj.forward_kinematics(paper, lengths)
    alone = jax.jit(jax.vmap(lambda lg: sj.forward_kinematics(paper, lg)))(lengths)
    for fk in (pooled, alone):
        np.testing.assert_array_equal(np.asarray(fk.valid), ~bad)
        np.testing.assert_array_equal(np.asarray(fk.converged), ~bad)
        np.testing.assert_array_equal(np.asarray(fk.iterations)[bad], 1)
        assert np.isnan(np.asarray(fk.translation)[bad]).all()
        assert np.isnan(np.asarray(fk.rotation)[bad]).all()
        np.testing.assert_allclose(np.asarray(fk.translation)[~bad], t[~bad], atol=1e-10)
        np.testing.assert_allclose(np.asarray(fk.rotation)[~bad], r[~bad], atol=1e-10)


def _poses_near_home(n, seed):
    rng = np.random.default_rng(seed)
    return ref.random_rotations(rng, n, 0.15), rng.uniform(-0.08, 0.08, (n, 3)) + [0, 0, 1.05]


@pytest.mark.slow
def test_implicit_fk_derivative_equals_finite_differences(paper):
    r0, t0 = _poses_near_home(1, 0)
    lengths = jnp.asarray(sj.inverse_kinematics(paper, r0[0], t0[0]))

    def pose(c):  # (12,): rotation's first two columns and translation
        r, t = sj.implicit_forward_kinematics(paper, c)
        return jnp.concatenate([r[:, 0], r[:, 1], t])

    fwd = jax.jacfwd(pose)(lengths)
    rev = jax.jacrev(pose)(lengths)
    # central differences of step 1e-6 m: truncation ~1e-12, rounding ~1e-10
    np.testing.assert_allclose(fwd, ref.central_difference(pose, lengths), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(rev, fwd, rtol=1e-12, atol=1e-13)

    def position_of(theta):  # every geometry field: base, plate, offsets, scale
        g = sj.Geometry(theta[:18].reshape(6, 3), theta[18:36].reshape(6, 3), theta[36:42],
                        theta[42:])  # fmt: skip
        return sj.implicit_forward_kinematics(g, lengths)[1]

    theta0 = np.concatenate([np.ravel(paper.base), np.ravel(paper.plate), paper.offsets,
                             np.full(6, 1e-3)])  # fmt: skip
    np.testing.assert_allclose(
        jax.jacfwd(position_of)(jnp.asarray(theta0)),
        ref.central_difference(position_of, theta0),
        rtol=1e-6,
        atol=1e-8,
    )


@pytest.mark.slow
def test_implicit_fk_primal_is_the_fk_solution_and_continues_from_a_start(paper):
    r0, t0 = _poses_near_home(5, 1)
    lengths = sj.inverse_kinematics(paper, r0, t0)
    r, t = jax.vmap(lambda c: sj.implicit_forward_kinematics(paper, c))(lengths)
    np.testing.assert_allclose(sj.inverse_kinematics(paper, r, t), lengths, atol=1e-12)
    # continued from a start 1 cm and 0.02 rad away, with no working-mode test
    start = (np.einsum("ij,njk->nik", Rotation.from_rotvec([0.02, 0, 0]).as_matrix(), r0),
             t0 + 0.01)  # fmt: skip
    rc, tc = jax.vmap(
        lambda c, a, b: sj.implicit_forward_kinematics(paper, c, (a, b), mode=sj.ANY_MODE)
    )(lengths, *start)
    np.testing.assert_allclose(rc, r0, atol=1e-12)
    np.testing.assert_allclose(tc, t0, atol=1e-12)
    # the start pose carries no derivative
    d_start = jax.jacfwd(
        lambda b: sj.implicit_forward_kinematics(paper, lengths[0], (start[0][0], b))[1]
    )(jnp.asarray(start[1][0]))
    np.testing.assert_array_equal(d_start, 0.0)
