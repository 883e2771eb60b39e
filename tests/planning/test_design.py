"""Configuration design: implicit FK derivative, objectives, feasibility, the optimiser."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.campaign.io.plans import load_plan, save_plan
from stewart_jax.cli import main
from stewart_jax.planning.constraints import (
    DesignConstraints,
    _slacks,
    feasible,
    plan_validity,
    robust_slacks,
)
from stewart_jax.planning.monte_carlo import plan_parameter_errors
from stewart_jax.planning.objectives import (
    DESIGN_METHODS,
    OBJECTIVES,
    bucket_configurations,
    noise_v,
    objective_values,
    padded_layout,
    plan_layout,
    verification_sensitivity,
)
from stewart_jax.planning.optimiser import design
from stewart_jax.planning.sampling import random_plan, random_plans, verification_commands
from tests import reference as ref
from tests.cli.flag_table import design_limits

CONSTRAINTS = DesignConstraints()


@pytest.fixture(scope="module")
def nominal():
    return sj.zhuang_roth_1993()


@pytest.fixture(scope="module")
def small_design(nominal):
    """8 a leg, 2 restarts, 30 steps (one chunk of 25 and one of 5): the size of the design
    notebook's and the design guide's small runs, so the suite compiles their programs once."""
    kw = dict(objective="a-opt", restarts=2, steps=30)
    return design(jax.random.PRNGKey(3), nominal, 8, **kw), kw


@pytest.mark.slow
def test_d_optimality_is_log_det_of_the_paper_jacobian(nominal):
    """The objective against an independent numpy computation from eq. (13)."""
    plan = random_plan(jax.random.PRNGKey(4), nominal, 8)
    fk = sj.forward_kinematics(nominal, plan.commands)
    sens = jnp.zeros((1, 3, 6, 7))
    v = objective_values(nominal, plan.commands, plan.fixed_leg, "per-leg", noise_v(), sens)
    x = np.asarray(sj.model.geometry.leg_parameters(nominal))
    logdets, smin = [], []
    for leg in range(6):
        rows = slice(8 * leg, 8 * leg + 8)
        jac = ref.eq13(x[leg], np.asarray(fk.rotation[rows]), np.asarray(fk.translation[rows]))
        # the centred residual's Gram matrix is the pairwise one divided by m
        gram = jac.T @ jac / 8
        logdets.append(np.linalg.slogdet(gram)[1])
        smin.append(np.sqrt(np.linalg.eigvalsh(gram)[0]))
    np.testing.assert_allclose(float(v["d-opt"]), -np.mean(logdets) / 6, rtol=1e-9)
    np.testing.assert_allclose(float(v["o3"]), -np.mean(np.log(smin)), rtol=1e-9)


@pytest.mark.slow
def test_predicted_parameter_error_matches_monte_carlo(nominal):
    """a-opt's first-order covariance against the spread of actual per-leg identifications
    of noisy measurements of one plan (noise V, 400 draws)."""
    plan = random_plan(jax.random.PRNGKey(5), nominal, 10)
    sens = jnp.zeros((1, 3, 6, 7))
    v = objective_values(nominal, plan.commands, plan.fixed_leg, "per-leg", noise_v(), sens)
    trials = 400
    commands = np.broadcast_to(plan.commands, (trials,) + plan.commands.shape)
    errors, reached = plan_parameter_errors(
        jax.random.PRNGKey(6), nominal, commands, "per-leg", perturbation=(0.0, 0.0)
    )
    assert reached.min() == 1.0
    measured = np.sqrt(np.mean(errors**2))
    assert 0.85 < measured / float(v["a-opt"]) < 1.15


@pytest.mark.slow
def test_random_plans_are_feasible_structured_and_deterministic(nominal):
    a = random_plans(jax.random.PRNGKey(7), nominal, 7, "per-leg", CONSTRAINTS, count=3)
    b = random_plans(jax.random.PRNGKey(7), nominal, 7, "per-leg", CONSTRAINTS, count=3)
    np.testing.assert_array_equal(a, b)
    layout = plan_layout("per-leg", 7)
    for plan in a:
        assert np.asarray(feasible(nominal, plan, CONSTRAINTS)).all()
        for leg in range(1, 7):
            held = plan[layout == leg, leg - 1]
            assert np.all(held == held[0])


@pytest.mark.slow
def test_a_joint_plans_first_rows_do_not_depend_on_its_size(nominal):
    """Each free row is drawn from its own place in the key's streams and checked on its
    own, so a joint plan's first rows are those of any larger plan: the verification
    commands come from ceil(count / 6) configurations, not count (6 count rows)."""
    key = jax.random.PRNGKey(11)
    small = random_plan(key, nominal, 3, "joint", CONSTRAINTS).commands
    large = random_plan(key, nominal, 11, "joint", CONSTRAINTS).commands
    np.testing.assert_array_equal(small, large[:18])
    # what the verification commands were before: the first rows of a plan of `count`
    before = random_plan(key, nominal, 17, "joint", CONSTRAINTS).commands[:17]
    np.testing.assert_array_equal(verification_commands(key, nominal, CONSTRAINTS, count=17),
                                  before)  # fmt: skip


@pytest.mark.slow
def test_feasibility_agrees_with_a_direct_check(nominal):
    """`feasible` against numpy: angles and tilt from the FK pose, stroke box, condition
    number, and reachability within the (untightened) limits on the perturbed platforms."""
    # robust_m = 0: the plain constraints (the margin's robust slacks are checked against
    # perturbed platforms in test_robust_slacks_bound_the_slacks_of_perturbed_platforms)
    c = DesignConstraints(joint_angle_rad=math.radians(70), max_tilt_rad=math.radians(20),
                            robust_m=0.0)  # fmt: skip
    lo, hi = 0.99, 1.335  # some rows outside the tightened box
    rows = np.asarray(jax.random.uniform(jax.random.PRNGKey(8), (3000, 6), minval=lo, maxval=hi))
    ok = np.asarray(feasible(nominal, rows, c))
    fk = sj.forward_kinematics(nominal, rows)
    R, t, valid = np.asarray(fk.rotation), np.asarray(fk.translation), np.asarray(fk.valid)
    base, plate = np.asarray(nominal.base), np.asarray(nominal.plate)
    expect = valid & np.all((rows >= c.box[0]) & (rows <= c.box[1]), axis=1)
    margin = c.angle_margin_rad
    for k in np.flatnonzero(expect):
        leg = (R[k] @ plate.T).T + t[k] - base  # base joint -> plate joint
        d = leg / np.linalg.norm(leg, axis=1, keepdims=True)
        z = R[k][:, 2]
        angles = np.concatenate([np.arccos(d[:, 2]), np.arccos(d @ z)])
        tilt = np.arccos(z[2])
        u = -d
        jac = -np.concatenate([np.cross((R[k] @ plate.T).T, u), u], axis=1)
        expect[k] = (
            angles.max() < c.joint_angle_rad - margin
            and tilt < c.max_tilt_rad - margin
            and np.linalg.cond(jac) < c.max_fk_condition
        )
    for i in range(c.robust_platforms):
        other = sj.perturb_geometry(jax.random.PRNGKey(i), nominal, c.robust_m, c.robust_m)
        limits = sj.WorkingMode(max_tilt_rad=c.max_tilt_rad, max_joint_angle_rad=c.joint_angle_rad)
        expect &= np.asarray(sj.forward_kinematics(other, rows, mode=limits).valid)
    assert 0.05 < expect.mean() < 0.95  # the check is not trivially all or nothing
    np.testing.assert_array_equal(ok, expect)


@pytest.mark.slow
def test_two_pass_feasibility_answers_as_feasible(nominal):
    """The samplers' two passes (FK on every platform for all rows, then the margin's
    robust slacks only for the rows every platform reached) give `feasible`'s answer, row
    for row, over a batch that spans several padded calls of each pass."""
    from stewart_jax.planning.constraints import LIMITS_CHUNK, _feasible_rows

    c = DesignConstraints()
    rows = np.asarray(jax.random.uniform(jax.random.PRNGKey(9), (3000, 6), minval=c.box[0],
                                         maxval=c.box[1]))  # fmt: skip
    ok = _feasible_rows(nominal, rows, c)
    assert ok.sum() > LIMITS_CHUNK  # the second pass takes more than one call
    assert 0.05 < ok.mean() < 0.95
    np.testing.assert_array_equal(ok, np.asarray(feasible(nominal, rows, c)))


@pytest.mark.slow  # the optimiser's first design compiles ~40 programs (~3 min)
def test_design_returns_a_feasible_plan_better_than_its_start(nominal, small_design):
    result, _ = small_design
    plan = result.plan
    assert plan.commands.shape == (48, 6)
    assert np.asarray(feasible(nominal, plan.commands, CONSTRAINTS)).all()
    lo, hi = CONSTRAINTS.box
    assert plan.commands.min() >= lo and plan.commands.max() <= hi
    for leg in range(1, 7):
        held = plan.commands[plan.fixed_leg == leg, leg - 1]
        assert np.all(held == held[0])
    assert result.objective < 0.7 * result.start_objective
    assert result.trace.shape == (31, 2) and np.all(np.isfinite(result.trace))
    # the kept restart's trace ends at the reported objective (log scale for a-opt)
    np.testing.assert_allclose(np.exp(result.trace[-1, result.restart]), result.objective)


# design's programs, stored (`stored_jit`): a later process loads them, tracing none
DESIGN_PROGRAMS = {"_run_restarts", "_reached_everywhere", "_within_limits", "_values_jit",
                   "verification_sensitivity"}  # fmt: skip


@pytest.mark.slow
def test_design_is_deterministic_for_a_key_and_a_later_process_traces_none_of_it(
    nominal, small_design
):
    """The same key, the same plan and trace, in a later "process" (the store's memory
    and JAX's caches dropped: the suite's store on disk) that traces none of design's
    programs."""
    from stewart_jax.numerics import store

    assert store.store_directory() is not None  # the suite's cache is on (conftest)
    result, kw = small_design
    store.forget_loaded()
    jax.clear_caches()
    TRACED.clear()
    loaded = store.ACTIVITY.loaded
    again = design(jax.random.PRNGKey(3), nominal, 8, **kw)
    assert not DESIGN_PROGRAMS & TRACED, TRACED
    assert store.ACTIVITY.loaded - loaded == len(DESIGN_PROGRAMS)
    np.testing.assert_array_equal(again.plan.commands, result.plan.commands)
    np.testing.assert_array_equal(again.trace, result.trace)


@pytest.mark.slow
def test_designed_plan_beats_random_plans_in_monte_carlo(nominal, small_design):
    """The point of the design: identified parameters closer to the truth (a small Monte
    Carlo here; benchmarks/design.py runs 1000 trials)."""
    result, _ = small_design
    trials = 200
    designed = np.broadcast_to(result.plan.commands, (trials,) + result.plan.commands.shape)
    random = random_plans(jax.random.PRNGKey(9), nominal, 8, "per-leg", CONSTRAINTS, trials)
    e_d, r_d = plan_parameter_errors(jax.random.PRNGKey(10), nominal, designed, "per-leg",
                                       perturbation=(0.002, 0.002))  # fmt: skip
    e_r, _ = plan_parameter_errors(jax.random.PRNGKey(10), nominal, random, "per-leg",
                                     perturbation=(0.002, 0.002))  # fmt: skip
    assert r_d.mean() > 0.99
    ok_d, ok_r = np.isfinite(e_d), np.isfinite(e_r)
    assert ok_d.mean() > 0.95
    assert np.sqrt(np.mean(e_d[ok_d] ** 2)) * 3 < np.sqrt(np.mean(e_r[ok_r] ** 2))


def test_plan_csv_round_trip_and_errors(tmp_path):
    """The file format (the sampler is tested above): a plan of the per-leg layout, each
    group's fixed leg held at one length, written and read back bit for bit."""
    rng = np.random.default_rng(11)
    layout = plan_layout("per-leg", 7)
    commands = rng.uniform(*CONSTRAINTS.box, (len(layout), 6))
    held = rng.uniform(*CONSTRAINTS.box, 6)
    commands[np.arange(len(layout)), layout - 1] = held[layout - 1]
    plan = sj.Plan(commands=commands, fixed_leg=layout)
    path = tmp_path / "plan.csv"
    save_plan(plan.fixed_leg, plan.commands, path)
    fixed, commands = load_plan(path)
    np.testing.assert_array_equal(fixed, plan.fixed_leg)
    np.testing.assert_array_equal(commands, plan.commands)
    lines = path.read_text().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([lines[0], lines[1].replace(lines[1].split(",")[3], "-1")]) + "\n")
    with pytest.raises(sj.InputError, match=r"bad.csv: row 2, column l3: .* not positive"):
        load_plan(bad)
    bad.write_text("\n".join([lines[0], lines[1], "1" + lines[2][1:].replace(",1.", ",0.9", 1)]))
    with pytest.raises(sj.InputError, match=r"leg 1: the fixed leg's reading l1 varies"):
        load_plan(bad)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--configurations", "5"], "too few for the per-leg method"),
        (["--configurations", "7", "--stroke", "1.3", "1.0"], "stroke: min 1.3 must be below"),
        (["--configurations", "7", "--joint-angle", "100"], "joint_angle_rad"),
        (["--configurations", "7", "--steps", "0"], "--steps: must be at least 1"),
    ],
)
def test_cli_design_bad_arguments_exit_2_with_one_line(tmp_path, capsys, extra, message):
    out = tmp_path / "plan.csv"
    assert main(["design", "--output", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow
def test_margin_holds_on_a_thousand_random_platforms(nominal, small_design):
    """Issue 11: every planned row stays valid (converged, in the working mode, FK condition
    within its limit) on random true platforms whose joints and offsets are anywhere within
    the margin: >= 99.5 % of rows on 1000 platforms, for a design (default 3 mm margin) and
    for a random plan at a 1 cm margin."""
    result, _ = small_design
    v = plan_validity(jax.random.PRNGKey(11), nominal, jnp.asarray(result.plan.commands),
                        CONSTRAINTS)  # fmt: skip
    assert np.mean(v["home"]) >= 0.995 and np.mean(v["continued"]) >= 0.995
    wide = DesignConstraints(stroke=(1.075, 1.325), robust_m=0.01)
    plan = random_plan(jax.random.PRNGKey(4), nominal, 8, "per-leg", wide)
    v = plan_validity(jax.random.PRNGKey(12), nominal, jnp.asarray(plan.commands), wide)
    assert v["home"].shape == (1000, 48)
    assert np.mean(v["home"]) >= 0.995 and np.mean(v["continued"]) >= 0.995


@pytest.mark.slow
def test_robust_slacks_bound_the_slacks_of_perturbed_platforms(nominal):
    """The first-order worst case over the margin box is below every slack seen on random
    platforms inside it (up to second order: 1 cm moves a slack by ~1e-4 beyond first order),
    and strictly below the nominal slack."""
    wide = DesignConstraints(stroke=(1.075, 1.325), robust_m=0.01)
    plan = random_plan(jax.random.PRNGKey(5), nominal, 4, "joint", wide)
    fk = sj.forward_kinematics(nominal, plan.commands)

    @jax.jit  # one program (eagerly, every operation of the slacks compiles on its own)
    def slacks(r, t):
        robust = jax.vmap(lambda r, t: robust_slacks(nominal, r, t, wide))(r, t)
        plain = jax.vmap(lambda r, t: _slacks(nominal, r, t, wide))(r, t)
        truths = jax.vmap(lambda k: sj.perturb_geometry(k, nominal, 0.01, 0.01))(
            jax.random.split(jax.random.PRNGKey(6), 200)
        )

        def slacks_on(g):
            f = sj.forward_kinematics(g, plan.commands, (r, t))
            return jax.vmap(lambda r, t: _slacks(g, r, t, wide))(f.rotation, f.translation)

        return robust, plain, jax.vmap(slacks_on)(truths)  # seen: (200, rows, 14)

    robust, plain, seen = (np.asarray(a) for a in slacks(fk.rotation, fk.translation))
    assert np.all(robust <= plain)  # tilt: zero first order at R = I
    assert np.all(robust[:, :12] < plain[:, :12])
    assert np.all(seen.min(axis=0) >= robust - 1e-3)


def _robust_slacks_directly(geometry, rotation, translation, c):
    """The robust slacks' first-order losses by derivatives over all 42 parameters at once
    (`jax.jacfwd` of the whole platform, the implicit pose derivative by a dense solve),
    and the FK Jacobian's largest and smallest singular values: the form the package's
    leg-by-leg derivatives must equal."""
    from stewart_jax.model.rotations import so3_exp
    from stewart_jax.planning.constraints import _angle_slacks

    theta0 = jnp.concatenate([geometry.base, geometry.plate, geometry.offsets[:, None]], -1)

    def at(theta, dpose):
        g = sj.Geometry(theta[:, :3], theta[:, 3:6], theta[:, 6], geometry.scale)
        return g, so3_exp(dpose[:3]) @ rotation, translation + dpose[3:]

    def legs(theta, dpose):
        g, r, t = at(theta, dpose)
        return jnp.linalg.norm(g.base - g.plate @ r.T - t, axis=-1) - g.offsets

    def jacobian(theta, dpose):
        g, r, t = at(theta, dpose)
        v = g.base - g.plate @ r.T - t
        u = v / jnp.linalg.norm(v, axis=-1, keepdims=True)
        return -jnp.concatenate([jnp.cross(g.plate @ r.T, u), u], axis=-1)

    zero = jnp.zeros(6)
    f_pose = jax.jacfwd(legs, 1)(theta0, zero)
    dpose = -jnp.linalg.solve(f_pose, jax.jacfwd(legs, 0)(theta0, zero).reshape(6, 42))

    def total(fn):
        f_theta = jax.jacfwd(fn, 0)(theta0, zero)
        return f_theta.reshape(f_theta.shape[:-2] + (42,)) + jax.jacfwd(fn, 1)(theta0, zero) @ dpose

    d_angles = total(lambda th, dp: _angle_slacks(*at(th, dp), c))
    jac = jacobian(theta0, zero)
    w, v = jnp.linalg.eigh(jac.T @ jac)
    s = jnp.sqrt(w[jnp.array([-1, 0])])
    v = v[:, jnp.array([-1, 0])]
    ds = jnp.einsum("ik,ijp,jk->kp", jac @ v / s, total(jacobian), v)
    loss_angles = c.robust_m * jnp.sum(jnp.abs(d_angles), axis=-1)
    turn = c.robust_m * jnp.sum(jnp.linalg.norm(dpose[:3], axis=0))
    return loss_angles, c.robust_m * jnp.sum(jnp.abs(ds), axis=-1), turn, s


@pytest.mark.slow
def test_robust_slacks_leg_by_leg_equal_the_derivatives_over_all_parameters(nominal):
    """Each leg's equation, cones and Jacobian row depend on its own seven parameters and the
    pose, so the package takes their derivatives leg by leg: its slack losses (angles, the
    extreme singular values, the tilt's plate turn) equal those of derivatives over all 42
    parameters at once, on tilted and shifted poses."""
    from stewart_jax.model.rotations import so3_exp
    from stewart_jax.planning.constraints import _robust_and_plain_slacks

    wide = DesignConstraints(stroke=(1.075, 1.325), robust_m=0.01)
    k1, k2 = jax.random.split(jax.random.PRNGKey(21))
    rotation = jax.vmap(so3_exp)(jax.random.uniform(k1, (16, 3), minval=-0.2, maxval=0.2))
    translation = jnp.array([0.0, 0.0, 1.0]) + 0.05 * jax.random.normal(k2, (16, 3))

    @jax.jit
    def both(r, t):
        ours = jax.vmap(lambda r, t: _robust_and_plain_slacks(nominal, r, t, wide))(r, t)
        return ours, jax.vmap(lambda r, t: _robust_slacks_directly(nominal, r, t, wide))(r, t)

    (robust, plain), (loss_angles, loss_sigma, turn, sigma) = both(rotation, translation)
    robust, plain = np.asarray(robust), np.asarray(plain)
    np.testing.assert_allclose(plain[:, :12] - robust[:, :12], loss_angles[:, :12], atol=1e-12)
    tilt = np.arccos(np.clip(np.asarray(rotation)[:, 2, 2], -1, 1))
    tilt_slack = np.cos(tilt + np.asarray(turn)) - np.cos(wide.mode().max_tilt_rad)
    expected_tilt = np.minimum(plain[:, 12] - np.asarray(loss_angles)[:, 12], tilt_slack)
    np.testing.assert_allclose(robust[:, 12], expected_tilt, atol=1e-12)
    s_max, s_min = np.asarray(sigma).T
    loss_sigma = np.asarray(loss_sigma)
    moved = (s_min - loss_sigma[:, 1]) / (s_max + loss_sigma[:, 0])
    np.testing.assert_allclose(robust[:, 13], moved - 1 / wide.max_fk_condition, atol=1e-12)
    assert np.all(loss_sigma > 0) and np.all(np.asarray(loss_angles)[:, :12] > 0)


@pytest.mark.slow
def test_a_step_whose_move_fails_takes_the_next_tier_block_by_block(nominal):
    """`_verified` keeps, for each row, the first tier whose block passes its robust check:
    rows 0 and 1 (one block in the first tier, which fails on row 0) take the second
    tier's half step; row 2 keeps the first; a row that fails every tier stays put with its
    old margin loss."""
    from stewart_jax.planning.constraints import _robust_and_plain_slacks
    from stewart_jax.planning.optimiser import _verified

    # four rows about the middle of the stroke, inside every limit
    commands = 1.16 + 0.02 * jnp.asarray(np.random.default_rng(8).uniform(-1, 1, (4, 6)))
    delta = 0.004 * jnp.asarray([[1.0, -1, 1, -1, 1, -1]])
    loss = jnp.full((4, 14), -0.5)

    @jax.jit  # one program (eagerly, every operation compiles on its own)
    def step(commands, loss):
        start = sj.forward_kinematics(nominal, commands)

        def tier(new, valid, block):
            fk = sj.forward_kinematics(nominal, new, (start.rotation, start.translation))
            poses = (jnp.asarray(valid) & fk.valid, fk.rotation, fk.translation)
            return new, poses, jnp.asarray(block)

        tiers = [tier(commands + delta, [False, True, True, False], [0, 0, 2, 3]),
                 tier(commands + delta / 2, [True, True, True, False], [0, 1, 2, 3])]
        new, new_loss = _verified(nominal, commands, tiers, jnp.ones(4), loss, CONSTRAINTS)
        return new, new_loss, jax.vmap(lambda r, t: _robust_and_plain_slacks(
            nominal, r, t, CONSTRAINTS))(tiers[1][1][1], tiers[1][1][2])  # fmt: skip

    new, new_loss, (robust, plain) = step(commands, loss)
    np.testing.assert_array_equal(new[:2], (commands + delta / 2)[:2])
    np.testing.assert_array_equal(new[2], (commands + delta)[2])
    np.testing.assert_array_equal(new[3], commands[3])
    np.testing.assert_array_equal(new_loss[3], loss[3])
    np.testing.assert_allclose(new_loss[:2], (robust - plain)[:2], atol=1e-12)
    assert np.all(robust[:3] > 0)  # the half step passes on its own rows


def test_configuration_buckets():
    assert [bucket_configurations(m) for m in (2, 7, 8, 9, 12, 13, 17, 25, 33, 48, 49, 97)] \
        == [2, 7, 8, 12, 12, 16, 24, 32, 48, 48, 64, 128]  # fmt: skip
    fixed_leg, mask, fill = padded_layout("per-leg", 9)
    assert fixed_leg.shape == (72,) and mask.sum() == 54
    groups = mask.reshape(6, 12)
    assert np.all(groups[:, :9] == 1) and np.all(groups[:, 9:] == 0)
    plan = plan_layout("per-leg", 9)
    np.testing.assert_array_equal(plan[fill], fixed_leg)  # padding is of its own group
    np.testing.assert_array_equal(fill[mask > 0], np.arange(54))
    fixed_leg, mask, fill = padded_layout("joint", 9)
    assert np.all(fixed_leg == 0) and mask[:54].all() and not mask[54:].any()


@pytest.mark.slow
@pytest.mark.parametrize("method", DESIGN_METHODS)
def test_every_objective_has_a_finite_gradient_and_a_padded_plan_scores_as_its_own_rows(
    nominal, method
):
    """Every objective of a plan and its gradient are finite, the gradient not zero; the
    plan padded to its bucket (as `design` runs it) has the same objectives and gradients
    (to 1e-10) and its padding rows get no gradient. Each layout is one compiled program of
    every objective and its Jacobian."""
    plan = random_plan(jax.random.PRNGKey(8), nominal, 9, method)
    commands = verification_commands(jax.random.PRNGKey(0), nominal, CONSTRAINTS, count=8)
    sens = verification_sensitivity(nominal, jnp.asarray(commands))
    fixed_leg, mask, fill = padded_layout(method, 9)

    def scored(layout, row_mask):
        def values(c):
            v = objective_values(nominal, c, layout, method, noise_v(), sens, row_mask)
            return jnp.stack([v[name] for name in OBJECTIVES])

        return jax.jit(lambda c: (values(c), jax.jacrev(values)(c)))

    c = jnp.asarray(plan.commands)
    a, ga = (np.asarray(x) for x in scored(plan.fixed_leg, None)(c))
    b, gb = (np.asarray(x) for x in scored(fixed_leg, mask)(c[fill]))
    for k, name in enumerate(OBJECTIVES):
        assert np.isfinite(a[k]) and np.all(np.isfinite(ga[k])) and np.any(ga[k] != 0), name
        # equal but for the order of the sums (inverses of Gram matrices of condition
        # about 1e4 amplify that to 1e-12)
        np.testing.assert_allclose(b[k], a[k], rtol=1e-10, err_msg=name)
        np.testing.assert_allclose(gb[k][mask > 0], ga[k], rtol=1e-8,
                                   atol=1e-10 * np.abs(ga[k]).max(), err_msg=name)  # fmt: skip
        assert np.all(gb[k][mask == 0] == 0), name


COMPILED = [0]
TRACED = set()  # the functions traced (by name)


def _count_compile(event, seconds, fun_name=None, **_):
    if event == "/jax/core/compile/backend_compile_duration":
        COMPILED[0] += 1
    if event == "/jax/core/compile/jaxpr_trace_duration":
        TRACED.add(fun_name)


jax.monitoring.register_event_duration_secs_listener(_count_compile)


@pytest.mark.slow
def test_designs_share_their_programs(nominal, small_design):
    """A design of another objective, step size and step count, one of other limits and
    margins (the same number of robust platforms), and one of another count in the same
    bucket, compile nothing new: a session may design without limit."""
    result, _ = small_design  # 8 a leg, a-opt, 30 steps: its programs are compiled
    before = COMPILED[0]
    again = design(jax.random.PRNGKey(4), nominal, 8, objective="pose", restarts=2, steps=20,
                   learning_rate=0.02)  # fmt: skip
    assert COMPILED[0] == before
    assert again.plan.commands.shape == (48, 6) and again.trace.shape == (21, 2)
    assert np.asarray(feasible(nominal, again.plan.commands, CONSTRAINTS)).all()
    tight = DesignConstraints(stroke=(1.0, 1.3), joint_angle_rad=np.radians(75.0),
                              max_tilt_rad=np.radians(30.0), max_fk_condition=28.0,
                              stroke_margin_m=0.003, robust_m=0.002)  # fmt: skip
    before = COMPILED[0]
    limited = design(jax.random.PRNGKey(4), nominal, 8, constraints=tight, restarts=2, steps=20)
    assert COMPILED[0] == before  # the limits are traced
    assert np.asarray(feasible(nominal, limited.plan.commands, tight)).all()
    assert not np.array_equal(limited.plan.commands, again.plan.commands)
    # the joint designs of the CLI's design flag case (its limits, restarts, bucket and
    # chunk): the first loads what that case stored, or stores it for that case
    limits = design_limits()
    design(jax.random.PRNGKey(5), nominal, 10, method="joint", constraints=limits, restarts=2,
           steps=5)  # fmt: skip
    before = COMPILED[0]
    other = design(jax.random.PRNGKey(6), nominal, 11, method="joint", objective="d-opt",
                   constraints=limits, restarts=2, steps=6)  # fmt: skip
    assert COMPILED[0] == before  # 10 and 11 a leg: both in the bucket of 12
    assert other.plan.commands.shape == (66, 6)
    assert np.asarray(feasible(nominal, other.plan.commands, limits)).all()


@pytest.mark.slow  # the optimiser's first design compiles ~40 programs (~3 min)
def test_a_block_that_fails_the_exact_check_goes_back(nominal, small_design, monkeypatch):
    """The steps check candidates on the nominal only; each chunk's end checks every
    platform, and a group with a failing row returns to its last checked state (here: group
    3 made to fail every check, so it ends where its random start put it)."""
    from stewart_jax.planning import optimiser
    from stewart_jax.planning.sampling import random_plan

    result, kw = small_design
    real = optimiser._checked_rows

    def group_3_fails(geometry, rows, constraints):
        ok, loss = real(geometry, rows, constraints)
        ok = ok.reshape(kw["restarts"], 48)
        ok[:, 16:24] = False  # group 3's rows of each restart
        return ok.ravel(), loss

    monkeypatch.setattr(optimiser, "_checked_rows", group_3_fails)
    held = design(jax.random.PRNGKey(3), nominal, 8, **kw)
    np.testing.assert_array_equal(held.reverted, [2, 2])  # 2 chunks (25 + 5 steps) a restart
    _, k_starts = jax.random.split(jax.random.PRNGKey(3))
    start = random_plan(jax.random.split(k_starts, kw["restarts"])[held.restart], nominal, 8,
                        "per-leg", CONSTRAINTS).commands  # fmt: skip
    group = held.plan.fixed_leg == 3
    np.testing.assert_array_equal(held.plan.commands[group], start[group])
    assert np.abs(held.plan.commands[~group] - start[~group]).max() > 1e-3  # the rest moved
    assert not np.array_equal(held.plan.commands, result.plan.commands)
    assert np.asarray(feasible(nominal, held.plan.commands, CONSTRAINTS)).all()
