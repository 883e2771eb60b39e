"""`numerics.linalg`: the SVDs of a tall matrix through its QR equal LAPACK's SVD; `after`
orders without changing values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stewart_jax.numerics.linalg import after, plain_and_equilibrated_svd, tall_svd, tall_svd_np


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


def test_rolled_jacobi_equals_lapack_eigh_under_vmap():
    """`symmetric_eigh_jacobi` (rolled, no LAPACK): the eigenvalues of numpy's `eigh`
    to float64 rounding, orthonormal eigenvectors that diagonalise the matrix, for random
    6x6 Gram matrices, a diagonal one, an exactly singular one and zero."""
    from stewart_jax.numerics.linalg import symmetric_eigh_jacobi

    rng = np.random.default_rng(3)
    m = rng.normal(size=(64, 6, 6))
    a = m @ np.swapaxes(m, 1, 2)
    a[0] = np.diag([6.0, 1.0, 5.0, 2.0, 4.0, 3.0])
    a[1] = a[1] - np.linalg.eigvalsh(a[1])[0] * np.eye(6)  # smallest eigenvalue ~1e-15
    a[2] = 0.0
    w, v = jax.jit(jax.vmap(symmetric_eigh_jacobi))(jnp.asarray(a))
    w, v = np.asarray(w), np.asarray(v)
    scale = np.abs(a).max(axis=(1, 2), keepdims=True)[:, :, 0].clip(1e-300)
    np.testing.assert_allclose(w / scale, np.linalg.eigvalsh(a) / scale, rtol=0, atol=1e-14)
    assert np.all(np.diff(w, axis=1) >= 0)  # ascending
    np.testing.assert_allclose(np.swapaxes(v, 1, 2) @ v, np.broadcast_to(np.eye(6), v.shape),
                               atol=1e-13)  # fmt: skip
    recon = v @ (w[:, :, None] * np.swapaxes(v, 1, 2))
    np.testing.assert_allclose(recon / scale[:, :, None], a / scale[:, :, None], atol=1e-13)
    np.testing.assert_array_equal(w[0], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # no rotation taken
    w1, v1 = jax.jit(symmetric_eigh_jacobi)(jnp.asarray(a[3]))  # unbatched: the same
    np.testing.assert_allclose(w1, w[3], rtol=1e-14)
    w0, v0 = symmetric_eigh_jacobi(jnp.asarray([[2.5]]))  # n = 1: no pair to rotate
    assert float(w0[0]) == 2.5 and float(v0[0, 0]) == 1.0


@pytest.mark.parametrize("shape", [(40, 7), (5, 7)])
def test_plain_and_equilibrated_svd_from_one_qr_equal_numpys_svds(shape):
    """Both SVDs of the kernel's one decomposition: of `a` and of `a` with unit columns (a
    zero column kept as it is), batched."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(3,) + shape) * np.array([1e-3, 1.0, 10.0, 1.0, 1.0, 2.0, 1.0])
    a[1, :, 3] = 0.0  # a parameter the rows cannot see
    (sv, vt), (sv_e, vt_e) = jax.jit(plain_and_equilibrated_svd)(jnp.asarray(a))
    norms = np.linalg.norm(a, axis=-2, keepdims=True)
    for got, got_vt, ref in ((sv, vt, a), (sv_e, vt_e, a / np.where(norms > 0, norms, 1))):
        _, s, v = np.linalg.svd(ref, full_matrices=False)
        np.testing.assert_allclose(got, s, rtol=0, atol=1e-12 * s.max())
        for k in range(3):  # vectors up to sign, where the values are apart from zero
            kept = s[k] > 1e-8 * s[k, 0]
            np.testing.assert_allclose(np.abs(np.sum(np.asarray(got_vt)[k][kept] * v[k][kept],
                                                     axis=-1)), 1.0, atol=1e-9)  # fmt: skip


def test_after_leaves_every_value_and_adds_the_dependency():
    x = jnp.array([1.5, -0.0, jnp.nan, jnp.inf, -jnp.inf])
    deps = (jnp.array([jnp.nan, 2.0]), jnp.array([jnp.inf]), jnp.array([True]), (),
            jnp.array([1e308]), jnp.array([1e308]), jnp.array([-0.7]))  # fmt: skip
    got = np.asarray(jax.jit(after)(x, deps))
    np.testing.assert_array_equal(got, np.asarray(x))  # NaN where NaN
    assert np.signbit(got[1])  # -0.0 stays -0.0
    assert after(x, ()) is x
    text = jax.jit(after).lower(x, deps).compile().as_text()
    assert "multiply" in text  # the 0 * |y| that carries the dependency is not folded away
    with pytest.raises(TypeError, match="floating"):
        after(jnp.arange(3), deps)
