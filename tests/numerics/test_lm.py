import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.numerics.lm import levenberg_marquardt_pool


def _linear(x, args):
    a, b = args
    return a @ x - b


def _rosenbrock(x, args):
    return jnp.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def test_linear_least_squares_matches_lstsq():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(20, 4)), rng.normal(size=20)
    sol = sj.levenberg_marquardt(_linear, jnp.zeros(4), (a, b))
    np.testing.assert_allclose(sol.value, np.linalg.lstsq(a, b, rcond=None)[0], atol=1e-12)
    assert bool(sol.converged)


def test_rosenbrock_converges_from_far():
    sol = sj.levenberg_marquardt(_rosenbrock, jnp.array([-1.2, 1.0]), None, max_iterations=100)
    np.testing.assert_allclose(sol.value, [1.0, 1.0], atol=1e-10)
    assert bool(sol.converged) and int(sol.iterations) < 100


def test_iteration_limit_is_reported_as_not_converged():
    sol = sj.levenberg_marquardt(_rosenbrock, jnp.array([-1.2, 1.0]), None, max_iterations=2)
    assert int(sol.iterations) == 2 and not bool(sol.converged)


def test_history_records_every_iterate():
    sol = sj.levenberg_marquardt(
        _rosenbrock, jnp.array([-1.2, 1.0]), None, max_iterations=60, record_history=True
    )
    h = np.asarray(sol.history)
    assert h.shape == (61, 2)
    np.testing.assert_array_equal(h[0], [-1.2, 1.0])
    np.testing.assert_array_equal(
        h[int(sol.iterations) :], np.broadcast_to(sol.value, h[int(sol.iterations) :].shape)
    )


def _starts(n, seed=0):
    """`n` Rosenbrock starts at different distances: solves of 3 to 100 iterations."""
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(-2.0, 2.0, (n, 2)) * rng.uniform(0.1, 3.0, (n, 1)))


def _vmapped(x0, args=None, **options):
    return jax.vmap(lambda x, a: sj.levenberg_marquardt(_rosenbrock, x, a, **options))(x0, args)


def _assert_same(pooled, alone):
    np.testing.assert_array_equal(pooled.iterations, alone.iterations)
    np.testing.assert_array_equal(pooled.converged, alone.converged)
    np.testing.assert_allclose(pooled.value, alone.value, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(pooled.cost, alone.cost, rtol=1e-12, atol=1e-20)
    if alone.history is not None:
        np.testing.assert_allclose(pooled.history, alone.history, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("pool", [1, 7, 36])
def test_pool_equals_each_solve_alone(pool):
    # 37 problems (not a multiple of the pool) whose solves end at different iterations,
    # the limit reached by some; to rounding (another program than the vmapped loop's)
    x0 = _starts(37)
    options = dict(max_iterations=40, record_history=True)
    pooled = levenberg_marquardt_pool(_rosenbrock, x0, None, pool=pool, **options)
    alone = _vmapped(x0, **options)
    its = np.asarray(alone.iterations)
    assert its.min() < 20 and its.max() == 40  # the solves do end at their own iterations
    _assert_same(pooled, alone)


def test_pool_with_robust_loss_data_and_scales_per_problem():
    rng = np.random.default_rng(3)
    a = jnp.asarray(rng.normal(size=(23, 30, 4)))
    b = jnp.asarray(rng.normal(size=(23, 30)) + 5.0 * (rng.uniform(size=(23, 30)) < 0.1))
    f = jnp.asarray(rng.uniform(0.5, 2.0, (23, 30)))
    x0 = jnp.zeros((23, 4))
    pooled = levenberg_marquardt_pool(_linear, x0, (a, b), pool=5, loss="huber", f_scale=f)
    alone = jax.vmap(lambda x, d, s: sj.levenberg_marquardt(_linear, x, d, loss="huber",
                                                            f_scale=s))(x0, (a, b), f)  # fmt: skip
    _assert_same(pooled, alone)
    assert np.all(np.asarray(pooled.converged))


def test_a_pool_as_large_as_the_batch_is_the_vmapped_loop():
    x0 = _starts(37)
    pooled = levenberg_marquardt_pool(_rosenbrock, x0, None, pool=37, max_iterations=40)
    alone = _vmapped(x0, max_iterations=40)
    for field in ("value", "iterations", "converged", "cost"):
        np.testing.assert_array_equal(getattr(pooled, field), getattr(alone, field))


@pytest.mark.parametrize("case, match", [
    ("no slot", "pool must be at least 1"),
    ("one start", "x0 must be"),
    ("short data", "args.* leading axis of the 5 problems"),
    ("shared scale", "f_scale must have a leading axis"),
])  # fmt: skip
def test_pool_refuses_what_it_would_misread(case, match):
    a, b = jnp.ones((5, 4, 2)), jnp.ones((5, 4))
    call = {
        "no slot": lambda: levenberg_marquardt_pool(_linear, jnp.zeros((5, 2)), (a, b), pool=0),
        "one start": lambda: levenberg_marquardt_pool(_linear, jnp.zeros(2), (a, b), pool=2),
        "short data": lambda: levenberg_marquardt_pool(_linear, jnp.zeros((5, 2)),
                                                       (a[:3], b), pool=2),
        "shared scale": lambda: levenberg_marquardt_pool(_linear, jnp.zeros((5, 2)), (a, b),
                                                         pool=2, f_scale=jnp.ones(4)),
    }[case]  # fmt: skip
    with pytest.raises(ValueError, match=match):
        call()
