"""Closed-form (non-iterative) starting points: linear least squares on lifted unknowns.

Per-leg problem (fixed-leg groups, eq. 7). Expanding `f_j = ||b - R_j p - t_j||^2`,
`|b|^2` and `|R_j p|^2 = |p|^2` are the same for every j, so the centred condition
`f_j - f̄ = 0` is linear in `Z = b pᵀ` (9), `b` (3) and `p` (3):

    -2 <R_j - R̄, Z> - 2 bᵀ(t_j - t̄) + 2 pᵀ(R_jᵀ t_j - mean(Rᵀt)) = -(|t_j|^2 - mean|t|^2)

15 unknowns, one centring constraint: m >= 16 configurations.

Joint problem (every row, 7 parameters): `(l_j + Δl)^2 = ||b - R_j p - t_j||^2` is linear in
`Z`, `b`, `p`, `Δl` and `c = |b|^2 + |p|^2 - Δl^2`:

    -2 <R_j, Z> - 2 bᵀ t_j + 2 pᵀ R_jᵀ t_j - 2 l_j Δl + c = l_j^2 - |t_j|^2

17 unknowns: N >= 17 rows. Both need no nominal; `b`, `p` (and `Δl`) are read off the linear
part. Small orientation changes make `R_j - R̄` nearly skew and the lift ill-conditioned: the
returned condition number says so.
"""

import jax.numpy as jnp
from jax import Array

MIN_PER_LEG_LIFT = 16
MIN_JOINT_LIFT = 17


def _solve(a, rhs, weights):
    """Weighted least squares by SVD, columns scaled to unit norm; returns (z, condition)."""
    a = a * weights[:, None]
    rhs = rhs * weights
    scale = jnp.linalg.norm(a, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0)
    u, s, vt = jnp.linalg.svd(a / scale, full_matrices=False)
    z = (vt.T @ ((u.T @ rhs) / s)) / scale
    return z, s[0] / s[-1]


def per_leg_lift(rotation: Array, translation: Array, mask: Array) -> tuple[Array, Array]:
    """Closed-form `[b, p]` (6,) of one leg from its fixed-leg group (rows with mask 1) and
    the lifted system's condition number (column-scaled)."""
    w = mask / jnp.sum(mask)
    r_mean = jnp.einsum("m,mij->ij", w, rotation)
    t_mean = w @ translation
    rt = jnp.einsum("mji,mj->mi", rotation, translation)
    a = jnp.concatenate(
        [
            -2.0 * (rotation - r_mean).reshape(-1, 9),
            -2.0 * (translation - t_mean),
            2.0 * (rt - w @ rt),
        ],
        axis=1,
    )
    tt = jnp.sum(translation**2, axis=1)
    z, cond = _solve(a, -(tt - w @ tt), mask)
    return z[9:15], cond


def joint_lift(
    rotation: Array, translation: Array, commands: Array, mask: Array
) -> tuple[Array, Array]:
    """Closed-form `[b, p, Δl]` (7,) of one leg from every configuration (rows with mask
    1; `commands` that leg's readings) and the lifted system's condition number."""
    rt = jnp.einsum("mji,mj->mi", rotation, translation)
    a = jnp.concatenate(
        [
            -2.0 * rotation.reshape(-1, 9),
            -2.0 * translation,
            2.0 * rt,
            -2.0 * commands[:, None],
            jnp.ones_like(commands)[:, None],
        ],
        axis=1,
    )
    z, cond = _solve(a, commands**2 - jnp.sum(translation**2, axis=1), mask)
    return z[9:16], cond


__all__ = ["MIN_JOINT_LIFT", "MIN_PER_LEG_LIFT", "joint_lift", "per_leg_lift"]
