"""Kinematic identification (problem 3): the per-leg method of Zhuang & Roth (1993).

With leg i held at one length over m configurations, `f_j = ||b_i - R_j p_i - t_j||^2` is
the same for every j (eq. 3-4); the leg's parameters `x_i = [b_i, p_i]` minimise
`J_i = sum_{j<k} (f_j - f_k)^2` (eq. 7, 10), and then `Δl_i` follows by eq. (9).

Since `sum_{j<k} (f_j - f_k)^2 = m sum_j (f_j - f̄)^2`, the solver works on the centred
residual `f_j - f̄` (m rows instead of m(m-1)/2, same minimiser); eq. (10) is kept as
`pairwise_residuals` for reference and tests. All six legs are one vmapped LM solve.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..campaign.measurement import Measurements
from ..numerics.lm import levenberg_marquardt, levenberg_marquardt_pool

RANK_RTOL = 1e-10  # singular values below this fraction of the largest count as zero


def squared_leg_lengths(x: Array, rotation: Array, translation: Array) -> Array:
    """`f_j = ||b - R_j p - t_j||^2` (eq. 4), `(m,)` in m^2, for one leg's `x = [b, p]` (6,)
    and poses `rotation (m, 3, 3)`, `translation (m, 3)` in {B}."""
    b, p = x[:3], x[3:]
    v = b - jnp.sum(rotation * p, axis=-1) - translation  # R_j p as a broadcast sum
    return jnp.sum(v * v, axis=-1)


def pairwise_residuals(x: Array, rotation: Array, translation: Array) -> Array:
    """Eq. (10): `h_a = f_j - f_k` for all pairs j < k, `(m (m - 1) / 2,)` in m^2.

    Conventions:
        - Frame: `b_i` in {B}, `p_i` in {P}, poses in {B}.
        - Units: M^2.
        - Shape: `x (6,)`, `rotation (m, 3, 3)`, `translation (m, 3)` -> `(m (m - 1) / 2,)`.
        - Paper: Eq. (10).
    """
    f = squared_leg_lengths(x, rotation, translation)
    j, k = np.triu_indices(f.shape[0], 1)
    return f[j] - f[k]


def leg_residuals(x: Array, data: tuple[Array, Array, Array]) -> Array:
    """Centred residual `f_j - f̄` (m,), m^2, of one leg; `data = (rotation, translation,
    mask)` with `mask (m,)` 1 for a measured row and 0 for padding.

    `m * sum(leg_residuals**2)` equals eq. (7)'s `J_i` over the masked rows.

    Conventions:
        - Frame: `b_i` in {B}, `p_i` in {P}, poses in {B}.
        - Units: M^2.
        - Shape: `x (6,)`; `data` of m rows -> `(m,)`.
        - Paper: Eq. (7) and (10), centred.
    """
    rotation, translation, mask = data
    f = squared_leg_lengths(x, rotation, translation)
    mean = jnp.sum(mask * f) / jnp.sum(mask)
    return mask * (f - mean)


def leg_jacobian(x: Array, data: tuple[Array, Array, Array]) -> Array:
    """Jacobian `(m, 6)` of `leg_residuals` in closed form (eq. 13 for the centred residual):
    `∂f_j/∂b = 2 v_j`, `∂f_j/∂p = -2 R_jᵀ v_j`, each row minus the masked mean row.

    The fast path of the identification (written as broadcast sums, which stay elementwise
    under `vmap`); tested equal to `jax.jacfwd(leg_residuals)`.
    """
    rotation, translation, mask = data
    b, p = x[:3], x[3:]
    v = b - jnp.sum(rotation * p, axis=-1) - translation
    rows = jnp.concatenate([2.0 * v, -2.0 * jnp.sum(rotation * v[:, :, None], axis=-2)], -1)
    mean = jnp.sum(mask[:, None] * rows, axis=0) / jnp.sum(mask)
    return mask[:, None] * (rows - mean)


def leg_cost(x: Array, rotation: Array, translation: Array) -> Array:
    """Eq. (7): `J_i = sum_{j<k} (f_j - f_k)^2`, m^4, computed in the centred form.

    Conventions:
        - Frame: `b_i` in {B}, `p_i` in {P}, poses in {B}.
        - Units: M^4.
        - Shape: `x (6,)`, `rotation (m, 3, 3)`, `translation (m, 3)` -> scalar.
        - Paper: Eq. (7).
    """
    r = leg_residuals(x, (rotation, translation, jnp.ones(rotation.shape[0])))
    return rotation.shape[0] * jnp.sum(r * r)


def identification_jacobian(x: Array, rotation: Array, translation: Array) -> Array:
    """Eq. (13): the `(m (m - 1) / 2, 6)` identification Jacobian of `pairwise_residuals`,
    by automatic differentiation.

    Conventions:
        - Frame: Derivatives with respect to `b_i` in {B} and `p_i` in {P}.
        - Units: M (entries of d(m^2)/dm).
        - Shape: `(m (m - 1) / 2, 6)` for m configurations.
        - Paper: Eq. (13).
    """
    return jax.jacfwd(pairwise_residuals)(x, rotation, translation)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LegDiagnostics:
    """Per-leg diagnostics of an identification, each field `(6,)` (or `(6, 6)`).

    Attributes:
        configurations: measured configurations used for the leg.
        iterations: LM iterations.
        converged: LM convergence flag.
        cost: eq. (7) `J_i` at the solution, m^4.
        rms_residual: RMS of `f_j - f̄` at the solution, m^2.
        singular_values: `(6, 6)` of the centred identification Jacobian, descending.
        rank: numerical rank (singular values above `RANK_RTOL` times the largest).
        condition_number: largest over smallest singular value.
        history: `(6, max_iterations + 1, 6)` LM iterates `[b_i, p_i]` (row 0 the start), or
            `None` unless requested (for convergence plots, Fig. 4).

    Conventions:
        - Frame: None (scalars per leg); the Jacobian is with respect to `b_i` in {B} and `p_i` in
          {P}.
        - Units: `cost` m^4, `rms_residual` m^2, singular values in m (of eq. (13)'s Jacobian),
          counts unitless.
        - Shape: Every field `(6,)`, `singular_values (6, 6)`, `history (6, max_iterations + 1, 6)`.
        - Paper: Eq. (7) and eq. (13); Fig. 4 from `history`.
    """

    configurations: Array
    iterations: Array
    converged: Array
    cost: Array
    rms_residual: Array
    singular_values: Array
    rank: Array
    condition_number: Array
    history: Array | None = None


def with_singular_values(diag: LegDiagnostics, s: Array) -> LegDiagnostics:
    """`diag` with the singular values `s (..., n)` of its Jacobian, descending, and the rank
    and condition number they give; NaN values (not computed: the kernel decomposes only
    the solution it keeps) give rank -1 and a NaN condition number."""
    rank = jnp.sum(s > RANK_RTOL * s[..., :1], axis=-1)
    return dataclasses.replace(diag, singular_values=s,
                               rank=jnp.where(jnp.isnan(s[..., 0]), -1, rank),
                               condition_number=s[..., 0] / s[..., -1])  # fmt: skip


def _robust_scale(x0, rotation, translation, mask, f_scale_m):
    """One leg's robust margin in its squared-length residual: `f` metres of leg length is
    `2 L f` (1 on padding rows)."""
    f = 2.0 * jnp.sqrt(squared_leg_lengths(x0, rotation, translation)) * f_scale_m
    return jnp.where(mask > 0, f, 1.0)


def _leg_outcome(sol, rotation, translation, mask, fixed_commands, singular_values=True):
    """One leg's `(x, offset, LegDiagnostics)` from its LM solution: eq. (9)'s offset and
    the diagnostics."""
    data = (rotation, translation, mask)
    x = sol.value
    count = jnp.sum(mask)
    r = leg_residuals(x, data)
    s = jnp.full(min(mask.shape[-1], x.shape[-1]), jnp.nan)
    if singular_values:
        s = jnp.linalg.svd(leg_jacobian(x, data), compute_uv=False)
    actual = jnp.sqrt(squared_leg_lengths(x, rotation, translation))
    offset = jnp.sum(mask * (actual - fixed_commands)) / count  # eq. (9)
    diag = LegDiagnostics(
        configurations=count.astype(jnp.int32),
        iterations=sol.iterations,
        converged=sol.converged,
        cost=count * jnp.sum(r * r),
        rms_residual=jnp.sqrt(jnp.sum(r * r) / count),
        singular_values=s,
        rank=jnp.zeros((), jnp.int32),
        condition_number=s[0],
        history=sol.history,
    )
    return x, offset, with_singular_values(diag, s)


def _identify_leg(
    x0, rotation, translation, mask, fixed_commands, f_scale_m, loss, max_iterations,
    record_history, singular_values=True,
):  # fmt: skip
    """One leg: LM on the centred residual, then eq. (9) offset and diagnostics."""
    sol = levenberg_marquardt(
        leg_residuals,
        x0,
        (rotation, translation, mask),
        jacobian=leg_jacobian,
        loss=loss,
        f_scale=_robust_scale(x0, rotation, translation, mask, f_scale_m),
        max_iterations=max_iterations,
        record_history=record_history,
    )
    return _leg_outcome(sol, rotation, translation, mask, fixed_commands, singular_values)


@functools.partial(
    jax.jit,
    static_argnames=("max_iterations", "record_history", "loss", "singular_values", "pool"),
    inline=True,
)
def identify_legs(
    x0: Array,
    rotation: Array,
    translation: Array,
    mask: Array,
    fixed_commands: Array,
    max_iterations: int = 50,
    record_history: bool = False,
    *,
    loss: str = "linear",
    f_scale_m: Array | float = 1.0,
    singular_values: bool = True,
    pool: int | None = None,
) -> tuple[Array, Array, LegDiagnostics]:
    """All six per-leg problems as one vmapped LM solve, or many in a pool (array level,
    jit-compiled).

    The leading axis is the legs' (6), or any number L of independent leg problems (the
    Monte Carlo study solves every trial's, point's and leg's as one flat batch).

    Args:
        x0: `(L, 6)` starting `[b_i, p_i]` per leg (L = 6 for one platform), metres.
        rotation: `(L, M, 3, 3)` poses of each leg's group, padded to M rows.
        translation: `(L, M, 3)` metres.
        mask: `(L, M)` 1 for a measured row, 0 for padding.
        fixed_commands: `(L, M)` the fixed leg's transducer reading in each row, metres.
        loss: a robust loss of `lm.LOSSES` (default least squares) on the centred residual.
        f_scale_m: its soft margin in metres of leg length, scalar or per leg `(L,)`
            (`2 L f` in the squared-length residual).
        singular_values: False leaves the diagnostics' singular values and condition number
            NaN and the rank -1 (for a caller that decomposes only the solution it keeps:
            `with_singular_values`).
        pool: solve the L problems in a pool of this many slots, each slot taking the next
            problem when its own is done (`levenberg_marquardt_pool`: the same solutions to
            rounding, at the cost of each problem's own iterations rather than the slowest
            one's for every problem); None, or L <= pool: one vmapped loop, which runs
            until the slowest is done.
    Returns:
        `(x (L, 6), offsets (L,), LegDiagnostics)` (each field with a leading `(L,)`).

    Conventions:
        - Frame: `b_i` and poses in {B}, `p_i` in {P}.
        - Units: Metres.
        - Shape: `x0 (L, 6)`, `rotation (L, M, 3, 3)`, `translation (L, M, 3)`, `mask`,
          `fixed_commands (L, M)`; L = 6 for one platform's legs.
        - Paper: Eq. (7)-(13) per leg, offsets eq. (9).
    """
    f = jnp.broadcast_to(jnp.asarray(f_scale_m, jnp.float64), x0.shape[:1])
    # L <= pool: the one vmapped program of before, bit for bit (the pool's own fallback
    # would vmap the LM apart from the margins and the outcome: another program)
    if pool is None or x0.shape[0] <= pool:
        solve = functools.partial(
            _identify_leg, loss=loss, max_iterations=max_iterations,
            record_history=record_history, singular_values=singular_values,
        )  # fmt: skip
        return jax.vmap(solve)(x0, rotation, translation, mask, fixed_commands, f)
    sol = levenberg_marquardt_pool(
        leg_residuals, x0, (rotation, translation, mask), pool=pool, jacobian=leg_jacobian,
        loss=loss, f_scale=jax.vmap(_robust_scale)(x0, rotation, translation, mask, f),
        max_iterations=max_iterations, record_history=record_history,
    )  # fmt: skip
    outcome = functools.partial(_leg_outcome, singular_values=singular_values)
    return jax.vmap(outcome)(sol, rotation, translation, mask, fixed_commands)


def group_by_leg(measurements: Measurements):
    """Pad each fixed-leg group to a common length: `(rotation (6, M, 3, 3), translation
    (6, M, 3), mask (6, M), fixed_commands (6, M))` as numpy arrays. Padding repeats the
    group's first row (or identity poses for an empty group) with mask 0. `group_rows`
    gives the row index of each slot."""
    fixed = np.asarray(measurements.fixed_leg)
    rot = np.asarray(measurements.rotation, np.float64)
    trans = np.asarray(measurements.translation, np.float64)
    cmds = np.asarray(measurements.commands, np.float64)
    groups = [np.flatnonzero(fixed == i + 1) for i in range(6)]
    size = max(1, max(len(g) for g in groups))
    out_r = np.broadcast_to(np.eye(3), (6, size, 3, 3)).copy()
    out_t = np.zeros((6, size, 3))
    out_m = np.zeros((6, size))
    out_c = np.zeros((6, size))
    for i, rows in enumerate(groups):
        if len(rows) == 0:
            continue
        idx = np.concatenate([rows, np.full(size - len(rows), rows[0])])
        out_r[i], out_t[i], out_c[i] = rot[idx], trans[idx], cmds[idx, i]
        out_m[i, : len(rows)] = 1.0
    return out_r, out_t, out_m, out_c


def group_rows(fixed_leg) -> np.ndarray:
    """`(6, M)` the measurement row index of each slot of `group_by_leg`'s arrays, -1 for
    padding."""
    fixed = np.asarray(fixed_leg)
    groups = [np.flatnonzero(fixed == i + 1) for i in range(6)]
    size = max(1, max(len(g) for g in groups))
    out = np.full((6, size), -1)
    for i, rows in enumerate(groups):
        out[i, : len(rows)] = rows
    return out
