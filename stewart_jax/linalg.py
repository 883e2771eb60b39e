"""Small dense solves written on scalars, for batches of tiny systems.

Under `jax.vmap` a LAPACK call runs once per instance; these unrolled forms are pure
elementwise arithmetic, so a batch becomes long vectorised loops.
"""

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
