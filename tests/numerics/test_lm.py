import jax.numpy as jnp
import numpy as np

import stewart_jax as sj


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
