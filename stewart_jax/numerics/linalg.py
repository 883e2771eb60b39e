"""Small dense linear algebra: solves written on scalars and a rolled Jacobi eigensolver, for
batches of tiny systems, and the SVD of a tall Jacobian through its QR.

Under `jax.vmap` a LAPACK call runs once per instance (and a batched one may stall: see
docs/decisions.md); the forms here are pure elementwise arithmetic, so a batch becomes long
vectorised loops.
"""

import jax
import jax.numpy as jnp
import numpy as np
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
    symmetric matrix by cyclic Jacobi rotations, without LAPACK (a vmapped batch never
    makes a batched LAPACK call, and never hands LAPACK a NaN). Rolled: one loop over
    `sweeps` times the n (n - 1) / 2 pairs in cyclic order, each rotation reading and
    rewriting two columns and two rows of A and two columns of V by dynamic slices at the
    pair (unbatched indices: under `vmap` they stay slices), so the program is one small
    loop body whatever n (an unrolled sweep took XLA about 10 s to compile under a batch
    of rows). Converges quadratically; `sweeps` = 8 reaches float64 rounding for n = 6."""
    n = a.shape[0]
    if n < 2:  # no pair to rotate
        return jnp.diagonal(a), jnp.eye(n, dtype=a.dtype)
    pairs = jnp.asarray([(p, q) for p in range(n - 1) for q in range(p + 1, n)], jnp.int32)
    dslice, dupdate = jax.lax.dynamic_slice_in_dim, jax.lax.dynamic_update_slice_in_dim

    def turn(x, p, q, c, s, axis):  # x <- x R (axis 1: columns p, q) or Rᵀ x (axis 0: rows)
        xp, xq = dslice(x, p, 1, axis), dslice(x, q, 1, axis)
        x = dupdate(x, c * xp - s * xq, p, axis)
        return dupdate(x, s * xp + c * xq, q, axis)

    def rotate(k, state):
        a, v = state
        p, q = pairs[k % len(pairs), 0], pairs[k % len(pairs), 1]
        col_p, col_q = dslice(a, p, 1, 1)[:, 0], dslice(a, q, 1, 1)[:, 0]
        app, apq, aqq = dslice(col_p, p, 1, 0)[0], dslice(col_q, p, 1, 0)[0], \
            dslice(col_q, q, 1, 0)[0]  # fmt: skip
        tau = (aqq - app) / (2.0 * jnp.where(apq == 0, 1.0, apq))
        t = jnp.sign(tau + (tau == 0)) / (jnp.abs(tau) + jnp.sqrt(1.0 + tau * tau))
        t = jnp.where(apq == 0, 0.0, t)
        c = 1.0 / jnp.sqrt(1.0 + t * t)
        s = t * c
        return turn(turn(a, p, q, c, s, 1), p, q, c, s, 0), turn(v, p, q, c, s, 1)

    eye = jnp.eye(n, dtype=a.dtype)
    a, v = jax.lax.fori_loop(0, sweeps * len(pairs), rotate, (a, eye))
    w = jnp.diagonal(a)
    order = jnp.argsort(w)
    return w[order], v[:, order]


def tall_svd(a: Array, b: Array | None = None):
    """The singular values `(n,)` and right singular vectors `vt (n, n)` of a tall `(m, n)`
    `a` (m > n), and with `b (m,)` also `uᵀ b` (u the thin left singular vectors), without
    forming u: a QR of `[a | b]` (R only), then the SVD of the small factor. The same values
    and vectors as `jnp.linalg.svd(a, full_matrices=False)` to rounding (Householder QR is
    backward stable), in a quarter of its time for a Jacobian of a thousand rows; a matrix
    with m <= n goes to that SVD directly. Returns `(sv, vt)` or `(sv, vt, uᵀb)`."""
    m, n = a.shape[-2:]
    if m <= n:
        u, sv, vt = jnp.linalg.svd(a, full_matrices=False)
        return (sv, vt) if b is None else (sv, vt, jnp.einsum("...mk,...m->...k", u, b))
    aug = a if b is None else jnp.concatenate([a, b[..., None]], axis=-1)
    r = jnp.linalg.qr(aug, mode="r")
    ur, sv, vt = jnp.linalg.svd(r[..., :n, :n])
    if b is None:
        return sv, vt
    return sv, vt, jnp.einsum("...nk,...n->...k", ur, r[..., :n, n])


def after(x: Array, deps) -> Array:
    """`x`, computed only once the arrays of the pytree `deps` are: `x - 0 * |y|`, with `y`
    a bounded sum of one entry of each (entries beyond 1 in size, NaN and inf count 0), so
    every value of `x` stays as it is, -0.0, NaN and inf included. XLA folds `0 * y` for
    integers only, so the data dependency stays (an optimisation barrier does not survive
    XLA:CPU's passes). It orders LAPACK calls that would otherwise be independent, so that
    XLA:CPU never runs two batched ones side by side (the `ParallelBatchMap` stall of
    docs/decisions.md). `x` must be floating point."""
    if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
        raise TypeError(f"after: x must be floating point, got {jnp.result_type(x)}")
    firsts = [jnp.ravel(a)[:1].astype(x.dtype) for a in jax.tree.leaves(deps)]
    if not firsts:
        return x
    y = jnp.concatenate(firsts)
    return x - 0.0 * jnp.abs(jnp.sum(jnp.where(jnp.abs(y) <= 1.0, y, 0.0)))


def plain_and_equilibrated_svd(a: Array):
    """`((sv, vt), (sv_e, vt_e))`: the singular values and right singular vectors of `a (...,
    m, n)` and of `a` with unit-norm columns (zero columns kept), from one QR and one
    batched SVD call: the column scaling commutes with the QR, `R(a D⁻¹) = R(a) D⁻¹`, so
    both SVDs are of the same small factor (`tall_svd`'s, for m > n)."""
    m, n = a.shape[-2:]
    norms = jnp.linalg.norm(a, axis=-2, keepdims=True)
    scale = jnp.where(norms > 0, norms, 1.0)
    r = jnp.linalg.qr(a / scale, mode="r")[..., :n, :n] if m > n else a / scale
    _, sv, vt = jnp.linalg.svd(jnp.stack([r * scale, r]), full_matrices=False)
    return (sv[0], vt[0]), (sv[1], vt[1])


def tall_svd_np(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`tall_svd` on the host (numpy): `(sv, vt)` of an `(m, n)` matrix from the SVD of its
    QR's small factor when m > n (a third of the full SVD's time at a thousand rows)."""
    a = np.asarray(a, np.float64)
    if a.shape[-2] <= a.shape[-1]:
        _, sv, vt = np.linalg.svd(a, full_matrices=False)
        return sv, vt
    _, sv, vt = np.linalg.svd(np.linalg.qr(a, mode="r"))
    return sv, vt
