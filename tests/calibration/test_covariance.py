"""`uncertainty.covariance_from_svd` (the kernel's covariance, from its one SVD) against
numpy: `s^2 J⁺ J⁺ᵀ` from numpy's SVD-based pseudo-inverse of J itself."""

import jax.numpy as jnp
import numpy as np
import pytest

from stewart_jax.calibration.uncertainty import covariance, covariance_from_svd
from stewart_jax.numerics.linalg import plain_and_equilibrated_svd


def _numpy(j, res, known):
    n = j.shape[1]
    s2 = 1.0 if known else np.sum(res**2) / (len(res) - n)
    pinv = np.linalg.pinv(j, rcond=1e-12)
    return s2 * pinv @ pinv.T


@pytest.mark.parametrize("case", ["conditioned", "rank 6", "condition 1e6"])
def test_covariance_from_the_svd_equals_numpys_pseudo_inverse(case):
    rng = np.random.default_rng(5)
    j, res = rng.normal(size=(30, 7)), rng.normal(size=30)
    if case == "rank 6":
        j[:, 6] = j[:, 0] + j[:, 1]  # one direction the rows cannot see: dropped
    if case == "condition 1e6":
        u, _, vt = np.linalg.svd(j, full_matrices=False)
        j = u @ np.diag(np.logspace(0, -6, 7)) @ vt
    (sv, vt), _ = plain_and_equilibrated_svd(jnp.asarray(j))
    for known in (False, True):
        got = np.asarray(covariance_from_svd(sv, vt, jnp.asarray(res), 30, known))
        ref = _numpy(j, res, known)
        np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())
        normal = np.asarray(covariance(jnp.asarray(j), jnp.asarray(res), 30, known))
        if case == "condition 1e6":  # JᵀJ squares the condition: the old form is off
            assert np.abs(normal - ref).max() > 10 * np.abs(got - ref).max()
        else:
            np.testing.assert_allclose(normal, got, rtol=1e-7, atol=1e-9 * np.abs(ref).max())
