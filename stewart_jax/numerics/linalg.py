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
    """`matrix⁻¹ rhs` for one symmetric positive definite `(n, n)` matrix and an `(n,)` or
    `(n, k)` rhs (its k columns through one factorisation), by `cholesky_solve_unrolled` (n
    small: the code grows as n^3)."""
    n = rhs.shape[0]
    a = {(i, j): matrix[i, j] for i in range(n) for j in range(i + 1)}
    return jnp.stack(cholesky_solve_unrolled(a, [rhs[i] for i in range(n)]))


def symmetric_eigh_jacobi(a: Array, sweeps: int = 8) -> tuple[Array, Array]:
    """Eigenvalues `(n,)` (ascending) and eigenvectors `(n, n)` (columns) of one small
    symmetric matrix by cyclic Jacobi rotations: pure elementwise arithmetic on the
    matrix's entries held as scalars (no gather or scatter), so a vmapped batch runs as long
    vectorised loops, without a LAPACK call per instance (and never hands LAPACK a NaN).
    One sweep is unrolled (each rotation updates two rows and columns), the sweeps are a
    loop. Converges quadratically; `sweeps` = 8 reaches float64 rounding for n = 6."""
    n = a.shape[0]

    def rotate(p, q, a, v):
        apq = a[p][q]
        tau = (a[q][q] - a[p][p]) / (2.0 * jnp.where(apq == 0, 1.0, apq))
        t = jnp.sign(tau + (tau == 0)) / (jnp.abs(tau) + jnp.sqrt(1.0 + tau * tau))
        t = jnp.where(apq == 0, 0.0, t)
        c = 1.0 / jnp.sqrt(1.0 + t * t)
        s = t * c
        a = [list(row) for row in a]
        for i in range(n):  # A <- A R: columns p, q
            cp, cq = a[i][p], a[i][q]
            a[i][p], a[i][q] = c * cp - s * cq, s * cp + c * cq
        for j in range(n):  # A <- Rᵀ A: rows p, q
            rp, rq = a[p][j], a[q][j]
            a[p][j], a[q][j] = c * rp - s * rq, s * rp + c * rq
        v = [list(row) for row in v]
        for i in range(n):
            vp, vq = v[i][p], v[i][q]
            v[i][p], v[i][q] = c * vp - s * vq, s * vp + c * vq
        return a, v

    def sweep(_, state):
        a, v = state
        for p in range(n - 1):
            for q in range(p + 1, n):
                a, v = rotate(p, q, a, v)
        return a, v

    entries = [[a[i, j] for j in range(n)] for i in range(n)]
    eye = [[jnp.asarray(float(i == j), a.dtype) for j in range(n)] for i in range(n)]
    entries, v = jax.lax.fori_loop(0, sweeps, sweep, (entries, eye))
    w = jnp.stack([entries[i][i] for i in range(n)])
    v = jnp.stack([jnp.stack(row) for row in v])
    order = jnp.argsort(w)
    return w[order], v[:, order]
