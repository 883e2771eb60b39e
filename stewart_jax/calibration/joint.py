"""Joint all-pose identification: every configuration constrains every leg.

Beyond the paper (its section 5 suggests it): leg i's actual length in configuration j is
`l_ij0 + Δl_i = ||b_i - R_j p_i - t_j||`, for every row j, fixed-leg or free. The residual
`r_ij = ||b_i - R_j p_i - t_j|| - l_ij0 - Δl_i` (metres) has 7 unknowns per leg (8 with the
reading scale: `- (1 + s_i) l_ij0`) and the problem separates by leg: one vmapped LM over
six legs, started from the per-leg or closed-form estimates.

Weighted (maximum-likelihood) form: with device pose noise of standard deviation
`σ_rot` (rad, per axis, applied in {B}) and `σ_pos` (m, per axis), the residual's
variance is, to first order, `σ_pos^2 + σ_rot^2 |R_j p_i × u_ij|^2` (u the unit leg vector),
and each residual is divided by its standard deviation.
"""

import functools

import jax
import jax.numpy as jnp
from jax import Array

from ..campaign.frames import frame_stack
from ..numerics.cache import ONE_SHOT
from ..numerics.lm import levenberg_marquardt, robust_weights
from ..numerics.store import stored_jit
from .per_leg import LegDiagnostics, with_singular_values


def joint_residuals(x: Array, data: tuple[Array, Array, Array, Array]) -> Array:
    """Weighted residuals `w_j (||b - R_j p - t_j|| - (1 + s) l_j - Δl)` (N,) of one leg;
    `x = [b, p, Δl]` (7,) or, with the reading scale, `[b, p, Δl, s]` (8,); `data =
    (rotation (N, 3, 3), translation (N, 3), commands (N,), weights (N,))` (weight 0 for
    padding).

    Conventions:
        - Frame: `b` in {B}, `p` in {P}, poses in {B}.
        - Units: Metres (weighted: divided by their std when weights are 1/σ).
        - Shape: `x (7,)` or `(8,)` -> `(N,)`.
        - Paper: Eq. (2)'s leg-length residual; the joint fit is beyond the paper.
    """
    return joint_linearisation(x, data)[0]  # (its Jacobian is dropped by the compiler)


def joint_linearisation(x: Array, data) -> tuple[Array, Array, tuple]:
    """`joint_residuals` and their Jacobian `(N, n)` in closed form, for LM's
    `linearisation`: with `u` the unit leg vector along `b - R p - t`, `∂r/∂b = w u`,
    `∂r/∂p = -w Rᵀ u`, `∂r/∂Δl = -w`, `∂r/∂s = -w l` (tested against `jax.jacfwd` of the
    residuals). Padding (weight 0) gives exact zeros whatever its values."""
    rotation, translation, commands, weights = data
    v = x[:3] - jnp.einsum("nij,j->ni", rotation, x[3:6]) - translation
    length = jnp.linalg.norm(v, axis=-1)
    reading = commands * (1.0 + x[7]) if x.shape[0] == 8 else commands
    used = weights > 0  # padding gives exact zeros whatever its values, as there
    u = v / jnp.where(length > 0, length, 1.0)[:, None]
    columns = [u, -jnp.einsum("nij,ni->nj", rotation, u), -jnp.ones_like(length[:, None])]
    if x.shape[0] == 8:
        columns.append(-commands[:, None])
    jac = jnp.where(used[:, None], weights[:, None] * jnp.concatenate(columns, axis=-1), 0.0)
    return jnp.where(used, weights * (length - reading - x[6]), 0.0), jac, ()


def residual_std(x: Array, rotation: Array, translation: Array, pose_noise: Array) -> Array:
    """First-order standard deviation (N,) of one leg's residual under pose noise
    `(σ_rot rad, σ_pos m)` per axis."""
    a = jnp.einsum("nij,j->ni", rotation, x[3:6])
    v = x[:3] - a - translation
    u = v / jnp.linalg.norm(v, axis=-1, keepdims=True)
    lever = jnp.sum(jnp.cross(a, u) ** 2, axis=-1)
    return jnp.sqrt(pose_noise[1] ** 2 + pose_noise[0] ** 2 * lever)


def _identify_joint_leg(
    x0, rotation, translation, commands, mask, pose_noise, f_scale_m, loss, max_iterations,
    singular_values=True,
):  # fmt: skip
    weighted = pose_noise is not None

    def weights_at(x):
        if not weighted:
            return mask
        return mask / residual_std(x, rotation, translation, pose_noise)

    def solve(x, w):
        # the robust margin is in metres of leg residual: per row, in the weighted unit
        f = jnp.where(w > 0, w * f_scale_m, 1.0)
        return levenberg_marquardt(
            joint_residuals, x, (rotation, translation, commands, w), loss=loss, f_scale=f,
            max_iterations=max_iterations, linearisation=joint_linearisation,
        )  # fmt: skip

    w = weights_at(x0)
    sol = solve(x0, w)
    if weighted:  # the weights depend on x: re-solve once with them at the estimate
        w = weights_at(sol.value)
        sol = solve(sol.value, w)
    r, jac, _ = joint_linearisation(sol.value, (rotation, translation, commands, w))
    metres = joint_residuals(sol.value, (rotation, translation, commands, mask))
    irls = robust_weights(loss, metres, f_scale_m) * mask
    root = jnp.sqrt(irls)
    # the final IRLS weights: what the covariance and the diagnostics see
    r, jac = root * r, root[:, None] * jac
    s = jnp.full(min(jac.shape), jnp.nan)
    if singular_values:
        s = jnp.linalg.svd(jac, compute_uv=False)
    count = jnp.sum(mask)
    diag = LegDiagnostics(
        configurations=count.astype(jnp.int32),
        iterations=sol.iterations,
        converged=sol.converged,
        cost=jnp.sum(r * r),
        rms_residual=jnp.sqrt(jnp.sum(r * r) / count),
        singular_values=s,
        rank=jnp.zeros((), jnp.int32),
        condition_number=s[0],
    )
    return sol.value, with_singular_values(diag, s), jac, r, metres


@functools.partial(
    jax.jit, static_argnames=("loss", "max_iterations", "singular_values"), inline=True
)
def identify_joint(
    x0: Array,
    rotation: Array,
    translation: Array,
    commands: Array,
    mask: Array,
    pose_noise: Array | None = None,
    max_iterations: int = 100,
    *,
    loss: str = "linear",
    f_scale_m: Array | float = 1.0,
    singular_values: bool = True,
):
    """All six joint problems as one vmapped LM solve.

    Args:
        x0: `(6, 7)` starting `[b_i, p_i, Δl_i]`, metres, or `(6, 8)` `[b_i, p_i, Δl_i, s_i]`
            to identify the reading scales too.
        rotation: `(N, 3, 3)` every measured orientation.
        translation: `(N, 3)` every measured plate origin, metres.
        commands: `(N, 6)` transducer readings.
        mask: `(N,)` 1 for a row to use.
        pose_noise: optional `(σ_rot rad, σ_pos m)`: weight residuals by their propagated
            standard deviation (then the cost is a chi-square).
        loss: a robust loss of `lm.LOSSES` (default least squares).
        f_scale_m: its soft margin, metres of leg residual; scalar or one per leg `(6,)`.
        singular_values: False leaves the diagnostics' singular values and condition number
            NaN and the rank -1 (`per_leg.with_singular_values` fills them).
    Returns:
        `(x (6, n), LegDiagnostics, jacobian (6, N, n), residuals (6, N), residuals_m (6,
        N))`: the Jacobian and residuals as weighted in the fit (device noise and final
        robust weights), their `cost` the sum of squares; `residuals_m` the unweighted leg
        residuals in metres (masked rows 0).

    Conventions:
        - Frame: `b_i` and poses in {B} (the measurements' frame), `p_i` in {P}.
        - Units: Metres; scales dimensionless.
        - Shape: `x0 (6, 7)` or `(6, 8)`; `rotation (N, 3, 3)`, `translation (N, 3)`, `commands (N,
          6)`, `mask (N,)`.
        - Paper: Eq. (2) fitted over all poses (the joint refinement, beyond the paper).
    """
    solve = functools.partial(
        _identify_joint_leg, pose_noise=pose_noise, loss=loss, max_iterations=max_iterations,
        singular_values=singular_values,
    )
    f = jnp.broadcast_to(jnp.asarray(f_scale_m, jnp.float64), x0.shape[:1])
    return jax.vmap(
        lambda x, c, f: solve(x, rotation, translation, c, mask, f_scale_m=f),
        in_axes=(0, 1, 0),
    )(x0, commands, f)


def _session_residuals(x: Array, data) -> Array:
    """Every leg's joint residual `(6 N,)` with the later sessions' frames as unknowns: `x =
    [the six legs' parameters (6 n), each later session's [rotation vector, translation]]`;
    a row of session s is mapped by its frame into the first session's before the
    residual. `data = (rotation, translation, commands (N, 6), session (N,), mask (N,),
    legs (6, n) as a template for n)`."""
    rotation, translation, commands, session, mask, template = data
    n = template.shape[1]
    legs = x[: 6 * n].reshape(6, n)
    frames_r, frames_t = frame_stack(x[6 * n :].reshape(-1, 6))
    r_s, t_s = frames_r[session], frames_t[session]
    rot = r_s @ rotation
    trans = jnp.einsum("nij,nj->ni", r_s, translation) + t_s
    per_leg = jax.vmap(lambda xi, c: joint_residuals(xi, (rot, trans, c, mask)), in_axes=(0, 1))
    return per_leg(legs, commands).ravel()


@functools.partial(stored_jit, static_argnames=("max_iterations",), compiler_options=ONE_SHOT)
def identify_joint_sessions(x0: Array, frames0: Array, rotation: Array, translation: Array,
                            commands: Array, session: Array, mask: Array,
                            max_iterations: int = 100):  # fmt: skip
    """The joint method's leg residuals over the six legs and the later sessions' frames at
    once (the frames couple the legs): one LM on `6 n + 6 (S - 1)` unknowns.

    Args:
        x0: `(6, n)` the legs' start; frames0: `(S - 1, 6)` each later session's start
            `[rotation vector, translation]` into the first session's frame.
        rotation, translation, commands: the rows as measured, each in its session's frame.
        session: `(N,)` each row's session, 0 the first; mask: `(N,)` 1 for a row to use.
    Returns:
        `(legs (6, n), frames (S - 1, 6), converged, jacobian (6 N, P), residuals (6 N,))`.
    """
    data = (rotation, translation, commands, session, mask, x0)
    x = jnp.concatenate([x0.ravel(), frames0.ravel()])
    sol = levenberg_marquardt(_session_residuals, x, data, max_iterations=max_iterations,
                              solver="min-norm")  # fmt: skip
    jac = jax.jacfwd(_session_residuals)(sol.value, data)
    n = x0.size
    return (sol.value[:n].reshape(x0.shape), sol.value[n:].reshape(frames0.shape),
            sol.converged, jac, _session_residuals(sol.value, data))  # fmt: skip
