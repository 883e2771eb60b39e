"""`numerics.linalg.tall_svd`: the SVD of a tall matrix through its QR equals LAPACK's SVD."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stewart_jax.numerics.linalg import tall_svd, tall_svd_np


@pytest.mark.parametrize("shape", [(300, 12), (5, 9), (9, 9)])
def test_tall_svd_equals_the_full_svd(shape):
    rng = np.random.default_rng(1)
    a = rng.normal(size=shape)
    a[:, -1] = a[:, 0] - 2 * a[:, 1]  # an exact null direction: its singular value ~ 0
    b = rng.normal(size=shape[0])
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    sv, vt2, utb = jax.jit(tall_svd)(jnp.asarray(a), jnp.asarray(b))
    np.testing.assert_allclose(sv, s, rtol=0, atol=1e-12 * s[0])
    if shape[0] >= shape[1]:  # the null direction is a zero singular value
        assert sv[-1] < 1e-13 * sv[0]
    kept = s > 1e-8 * s[0]  # singular vectors are defined up to sign (distinct values)
    signs = np.sign(np.sum(vt[kept] * np.asarray(vt2)[kept], axis=1))
    np.testing.assert_allclose(np.asarray(vt2)[kept] * signs[:, None], vt[kept], atol=1e-10)
    np.testing.assert_allclose(np.asarray(utb)[kept] * signs, (u.T @ b)[kept], atol=1e-10)
    sv_np, vt_np = tall_svd_np(a)
    np.testing.assert_allclose(sv_np, s, rtol=0, atol=1e-12 * s[0])
    np.testing.assert_allclose(np.abs(vt_np[kept] @ vt[kept].T), np.eye(int(kept.sum())),
                               atol=1e-10)  # fmt: skip


def test_tall_svd_batches():
    a = np.random.default_rng(2).normal(size=(4, 50, 6))
    sv, vt = jax.jit(tall_svd)(jnp.asarray(a))
    np.testing.assert_allclose(sv, np.linalg.svd(a, compute_uv=False), rtol=1e-12)
    assert vt.shape == (4, 6, 6)
