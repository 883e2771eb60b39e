"""Small dense solves written on scalars, for batches of tiny systems.

Under `jax.vmap` a LAPACK call runs once per instance; these unrolled forms are pure
elementwise arithmetic, so a batch becomes long vectorised loops.
"""

import jax
import jax.numpy as jnp
from jax import Array


def cholesky_solve_unrolled(a, g):
    """Solve `A x = g` for a symmetric positive definite n x n `A` given as `a[(i, j)]`,
    i >= j, and `g` a list of n scalars, by an unrolled Cholesky factorisation (no pivoting:
    for a positive definite matrix it is backward stable). Returns a list of n scalars; a
    matrix that is not numerically positive definite gives NaN."""
    n = len(g)
    low = {}
    for j in range(n):
        d = a[(j, j)] - sum(low[(j, k)] ** 2 for k in range(j))
        low[(j, j)] = jnp.sqrt(d)
        inv = 1.0 / low[(j, j)]
        for i in range(j + 1, n):
            low[(i, j)] = (a[(i, j)] - sum(low[(i, k)] * low[(j, k)] for k in range(j))) * inv
    y = []
    for i in range(n):
        y.append((g[i] - sum(low[(i, k)] * y[k] for k in range(i))) / low[(i, i)])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[(k, i)] * x[k] for k in range(i + 1, n))) / low[(i, i)]
    return x


def spd_solve(matrix: Array, rhs: Array) -> Array:
    """`matrix⁻¹ rhs` for one symmetric positive definite `(n, n)` matrix and `(n,)` rhs,
    by `cholesky_solve_unrolled` (n small: the code grows as n^3)."""
    n = rhs.shape[0]
    a = {(i, j): matrix[i, j] for i in range(n) for j in range(i + 1)}
    return jnp.stack(cholesky_solve_unrolled(a, [rhs[i] for i in range(n)]))


def symmetric_eigh_jacobi(a: Array, sweeps: int = 8) -> tuple[Array, Array]:
    """Eigenvalues `(n,)` (ascending) and eigenvectors `(n, n)` (columns) of one small
    symmetric matrix by cyclic Jacobi rotations: pure elementwise arithmetic, so a vmapped
    batch runs without a LAPACK call per instance (and never hands LAPACK a NaN). One sweep
    is unrolled (each rotation updates two rows and columns), the sweeps are a loop.
    Converges quadratically; `sweeps` = 8 reaches float64 rounding for n = 6."""
    n = a.shape[0]

    def rotate(p, q, a, v):
        apq = a[p, q]
        tau = (a[q, q] - a[p, p]) / (2.0 * jnp.where(apq == 0, 1.0, apq))
        t = jnp.sign(tau + (tau == 0)) / (jnp.abs(tau) + jnp.sqrt(1.0 + tau * tau))
        t = jnp.where(apq == 0, 0.0, t)
        c = 1.0 / jnp.sqrt(1.0 + t * t)
        s = t * c
        cp, cq = a[:, p], a[:, q]  # A <- A R: columns p, q
        a = a.at[:, p].set(c * cp - s * cq).at[:, q].set(s * cp + c * cq)
        rp, rq = a[p, :], a[q, :]  # A <- Rᵀ A: rows p, q
        a = a.at[p, :].set(c * rp - s * rq).at[q, :].set(s * rp + c * rq)
        vp, vq = v[:, p], v[:, q]
        v = v.at[:, p].set(c * vp - s * vq).at[:, q].set(s * vp + c * vq)
        return a, v

    def sweep(_, state):
        a, v = state
        for p in range(n - 1):
            for q in range(p + 1, n):
                a, v = rotate(p, q, a, v)
        return a, v

    a, v = jax.lax.fori_loop(0, sweeps, sweep, (a, jnp.eye(n, dtype=a.dtype)))
    w = jnp.diagonal(a)
    order = jnp.argsort(w)
    return w[order], v[:, order]
