import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.model.rotations import rotation_angle


@pytest.fixture(scope="module")
def truth(paper):
    return sj.perturb_geometry(jax.random.PRNGKey(0), paper, 0.03, 0.01)


@pytest.mark.slow
def test_campaign_follows_the_fixed_leg_procedure(truth):
    c = sj.simulate_measurements(jax.random.PRNGKey(1), truth, configurations=9)
    m = c.measurements
    assert np.all(c.complete) and np.all(np.asarray(c.reachable) >= 9)
    np.testing.assert_array_equal(m.fixed_leg, np.repeat(np.arange(1, 7), 9))
    cmds = np.asarray(m.commands)
    for leg in range(6):
        rows = cmds[leg * 9 : (leg + 1) * 9]
        np.testing.assert_array_equal(rows[:, leg], 1.0)
        others = np.delete(rows, leg, axis=1)
        assert others.min() >= 1.075 and others.max() <= 1.325
    # noise-free poses are the true poses, and reproduce the commands under the truth
    np.testing.assert_array_equal(m.translation, c.true_translation)
    np.testing.assert_allclose(
        sj.inverse_kinematics(truth, m.rotation, m.translation), cmds, atol=1e-12
    )


@pytest.mark.slow
def test_campaign_is_deterministic_for_a_key(truth):
    a = sj.simulate_measurements(jax.random.PRNGKey(7), truth, configurations=8, noise="V")
    b = sj.simulate_measurements(jax.random.PRNGKey(7), truth, configurations=8, noise="V")
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
@pytest.mark.parametrize("noise", ["I", "II", "III", "IV", "V"])
def test_table2_noise_bounds(truth, noise):
    rot_w, pos_w = sj.NOISE_TYPES[noise]
    c = sj.simulate_measurements(jax.random.PRNGKey(2), truth, configurations=10, noise=noise)
    m = c.measurements
    dt = np.asarray(m.translation) - np.asarray(c.true_translation)
    assert np.abs(dt).max() <= pos_w
    assert (np.abs(dt).max() > 0.5 * pos_w) if pos_w else np.all(dt == 0)
    rel = np.einsum("nij,nkj->nik", np.asarray(m.rotation), np.asarray(c.true_rotation))
    angles = np.asarray(jax.vmap(rotation_angle)(rel))
    assert angles.max() <= np.sqrt(3) * rot_w + 1e-15
    assert (angles.max() > 0.5 * rot_w) if rot_w else angles.max() < 1e-15


def test_unknown_noise_type_is_an_error(truth):
    with pytest.raises(ValueError, match="unknown noise type"):
        sj.simulate_measurements(jax.random.PRNGKey(0), truth, noise="VI")


@pytest.mark.slow
def test_unreachable_campaign_is_flagged(truth):
    c = sj.simulate_measurements(
        jax.random.PRNGKey(0), truth, configurations=7, fixed_lengths=0.2, max_draws=64
    )
    assert not np.any(c.complete) and np.all(np.asarray(c.reachable) == 0)


@pytest.mark.slow
def test_sample_commands_are_reachable(truth):
    cmds, R, t, reachable = sj.sample_commands(jax.random.PRNGKey(3), truth, 30)
    assert int(reachable) >= 30 and np.isfinite(t).all()
    np.testing.assert_allclose(sj.inverse_kinematics(truth, R, t), cmds, atol=1e-12)


def _items(truth, n_items, need):
    geos = jax.tree.map(lambda a: np.stack([np.asarray(a)] * 2), truth)
    keys = jax.random.split(jax.random.PRNGKey(11), n_items)
    index = np.arange(n_items) % 2
    fixed_leg = np.arange(n_items) % 7 - 1  # -1 (none) and legs 0..5
    return keys, geos, index, fixed_leg, np.full(n_items, 1.0), np.full(n_items, need)


@pytest.mark.slow
def test_sampler_keeps_the_first_valid_draws_of_each_stream(truth):
    keys, geos, index, fixed_leg, fixed_length, need = _items(truth, 3, 4)
    d = sj.sample_reachable(keys, geos, index, fixed_leg, fixed_length, need, capacity=4,
                            span=(1.075, 1.325), max_draws=400, slots=64,
                            mode=sj.WorkingMode())  # fmt: skip
    for g in range(3):  # brute force: walk the item's stream one draw at a time
        kept, j = [], 0
        while len(kept) < 4:
            c = np.array(jax.random.uniform(jax.random.fold_in(keys[g], j), (6,),
                                            minval=1.075, maxval=1.325))  # fmt: skip
            if fixed_leg[g] >= 0:
                c[fixed_leg[g]] = 1.0
            if bool(sj.forward_kinematics(truth, c).valid):
                kept.append(c)
            j += 1
        np.testing.assert_array_equal(d.commands[g], np.array(kept))
        assert int(d.found[g]) == 4 and int(d.drawn[g]) == j  # up to the 4th kept draw


@pytest.mark.slow
def test_an_item_that_cannot_fill_its_need_counts_every_draw(truth):
    """`drawn` is the draws an item took: up to its need-th kept draw, or all `max_draws`
    when it found fewer (here a fixed leg too short for any pose beside an item that
    fills)."""
    keys, geos, index, fixed_leg, _, need = _items(truth, 2, 3)
    d = sj.sample_reachable(keys, geos, index, np.array([0, 0]), np.array([1.0, 0.3]), need,
                            capacity=3, span=(1.075, 1.325), max_draws=300, slots=64,
                            mode=sj.WorkingMode())  # fmt: skip
    assert int(d.found[0]) == 3 and 3 <= int(d.drawn[0]) < 300
    assert int(d.found[1]) == 0 and int(d.drawn[1]) == 300
    assert np.isnan(np.asarray(d.commands[1])).all()


@pytest.mark.slow
def test_sampler_result_does_not_depend_on_batching(truth):
    keys, geos, index, fixed_leg, fixed_length, need = _items(truth, 8, 5)
    kw = dict(capacity=5, span=(1.075, 1.325), max_draws=500, mode=sj.WorkingMode())
    together = sj.sample_reachable(keys, geos, index, fixed_leg, fixed_length, need,
                                   slots=256, **kw)  # fmt: skip
    for g in range(8):
        one = slice(g, g + 1)
        alone = sj.sample_reachable(keys[one], geos, index[one], fixed_leg[one],
                                    fixed_length[one], need[one], slots=32, **kw)  # fmt: skip
        np.testing.assert_array_equal(alone.commands[0], together.commands[g])
        np.testing.assert_array_equal(alone.translation[0], together.translation[g])
        assert int(alone.found[0]) == int(together.found[g])
        assert int(alone.drawn[0]) == int(together.drawn[g])  # the item's own count


@pytest.mark.slow
@pytest.mark.parametrize("count", [1024, 1040])  # FK vmapped; FK in a pool (above FK_POOL)
def test_free_pose_candidates_the_closed_form_conditions_reject_are_not_solved(truth, count):
    """A free-pose round solves FK from home only for the candidates in the rotation ball,
    the span and the working mode; the others start at their own pose and take no Newton
    step. Its valid set and poses are those of solving every candidate from home (the
    round's rule before), on a workspace wide enough for every condition to reject some."""
    import jax.numpy as jnp

    from stewart_jax.campaign import simulation
    from stewart_jax.campaign.measurement import PAPER_SPAN_M
    from stewart_jax.model.kinematics import WorkingMode, in_working_mode

    geometry = sj.model.geometry.as_float64(truth)
    span = jnp.asarray(PAPER_SPAN_M)
    centre = simulation.free_pose_centre(geometry, PAPER_SPAN_M)
    half, tilt, mode = jnp.array([0.08, 0.08, 0.08]), np.deg2rad(40.0), WorkingMode()
    key = jax.random.PRNGKey(7)
    cmds, rot, t, valid = simulation._free_pose_round(key, geometry, centre, half, tilt, span,
                                                      count, mode)  # fmt: skip
    fk = sj.forward_kinematics(geometry, cmds, mode=mode)  # every candidate from home
    w = jax.random.uniform(jax.random.split(key)[1], (count, 3), minval=-1.0, maxval=1.0)
    in_ball = np.sum(np.asarray(w) ** 2, axis=-1) <= 1.0
    in_span = np.all((np.asarray(cmds) >= span[0]) & (np.asarray(cmds) <= span[1]), axis=-1)
    mode_ok = np.asarray(jax.vmap(lambda r, x: in_working_mode(geometry, r, x, mode))(rot, t))
    back = (np.max(np.abs(np.asarray(fk.translation) - np.asarray(t)), axis=-1) <= 1e-9) & (
        np.max(np.abs(np.asarray(fk.rotation) - np.asarray(rot)), axis=(-2, -1)) <= 1e-9)
    reference = in_ball & in_span & mode_ok & np.asarray(fk.valid) & back
    np.testing.assert_array_equal(np.asarray(valid), reference)
    counts = [int(r.sum()) for r in (~in_ball, ~in_span, ~mode_ok, ~np.asarray(fk.converged))]
    assert min(counts) >= 5, counts  # each condition rejects some
    assert reference.sum() >= 5, reference.sum()
