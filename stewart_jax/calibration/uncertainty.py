"""Uncertainty of an identification: covariance, predicted pose error, observability.

- Covariance of each leg's parameters from the final Jacobian `J` of its residuals:
  `s^2 (JᵀJ)⁻¹`, with `s^2` the residual variance `cost / (N - n)` (or 1 when the residuals
  are weighted by a known device noise). Legs are independent.
- Predicted pose error: the pose error that this covariance causes, propagated through FK by
  the implicit function theorem with autodiff Jacobians (`dpose/dx = -(∂F/∂pose)⁻¹ ∂F/∂x`).
- Observability indices of an identification Jacobian with singular values s_1 >= ... >= s_n:
  O1 = s_1 s_2 ... s_n (product), O2 = s_1 / s_n (condition number), O3 = s_n (minimum
  singular value), O4 = s_n^2 / s_1 (noise amplification index, Nahvi & Hollerbach 1996).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..model.geometry import Geometry, from_joint_parameters, joint_parameters
from ..model.kinematics import WorkingMode, forward_kinematics, inverse_kinematics
from ..model.rotations import so3_exp
from ..numerics.cache import ONE_SHOT
from ..numerics.store import stored_jit


def observability(singular_values: Array) -> dict[str, Array]:
    """O1-O4 of singular values `(..., n)` sorted descending.

    Conventions:
        - Frame: None (singular values of an identification Jacobian).
        - Units: The singular values' (m for eq. (13)'s Jacobian).
        - Shape: `singular_values (..., n)` -> each index `(...,)`.
        - Paper: The condition number O2 is section 3.2's concern (eq. (13)); O1, O3, O4 are beyond
          the paper.
    """
    s = singular_values
    xp = np if isinstance(s, np.ndarray) else jnp
    return {
        "O1": xp.prod(s, axis=-1),
        "O2": s[..., 0] / s[..., -1],
        "O3": s[..., -1],
        "O4": s[..., -1] ** 2 / s[..., 0],
    }


def covariance(jacobian: Array, residuals: Array, dof_rows: Array, known_noise: bool) -> Array:
    """`(n, n)` parameter covariance `s^2 (JᵀJ)⁻¹` from one leg's Jacobian `(N, n)` and
    residuals `(N,)`; `dof_rows` is the number of independent rows (N, or m - 1 for the
    centred per-leg residual)."""
    n = jacobian.shape[-1]
    s2 = 1.0 if known_noise else jnp.sum(residuals**2) / jnp.maximum(dof_rows - n, 1)
    return s2 * jnp.linalg.pinv(jacobian.T @ jacobian)


def chi_square_bounds(dof: float, level: float = 0.99) -> tuple[float, float]:
    """Two-sided `level` interval of a chi-square with `dof` degrees of freedom
    (Wilson-Hilferty approximation), divided by dof: the range of a consistent normalised
    chi-square."""
    z = {0.95: 1.959964, 0.99: 2.575829}[level]
    k = 2.0 / (9.0 * dof)
    return tuple(max(0.0, (1 - k + sign * z * math.sqrt(k)) ** 3) for sign in (-1.0, 1.0))


def _pose_sensitivity(geometry, lengths, rotation, translation, n=7):
    """`(6, 6 n)` d(pose)/d(x) at one FK solution: pose as (δrotation, δt) in {B}, x the
    legs' `[b_i, p_i, Δl_i]` (n = 7) or `[b_i, p_i, Δl_i, s_i]` (n = 8) stacked (6 x n)."""
    x = joint_parameters(geometry, leg_scale=n == 8)

    def residual(dpose, x):  # eq. (2) at the perturbed pose, zero at the solution
        r = so3_exp(dpose[:3]) @ rotation
        return inverse_kinematics(from_joint_parameters(x), r, translation + dpose[3:]) - lengths

    zero = jnp.zeros(6)
    f_pose = jax.jacfwd(residual, argnums=0)(zero, x)  # (6, 6)
    f_x = jax.jacfwd(residual, argnums=1)(zero, x).reshape(6, 6 * n)
    return -jnp.linalg.solve(f_pose, f_x)


def _pose_covariances(geometry, big, commands, rotation, translation, valid):
    """`(k, 6, 6)` pose covariances (δrotation, δt) at k poses from the `(6 n, 6 n)`
    covariance `big` of the legs' stacked parameters (first order)."""
    safe_r = jnp.where(valid[:, None, None], rotation, jnp.eye(3))
    safe_t = jnp.where(valid[:, None], translation, 0.0)
    n = big.shape[-1] // 6
    sens = jax.vmap(lambda c, r, t: _pose_sensitivity(geometry, c, r, t, n))(
        commands, safe_r, safe_t
    )
    return sens @ big @ jnp.swapaxes(sens, -1, -2)


def _draws_at(geometry, covariances, commands, rotation, translation, valid, key, samples):
    big = jax.scipy.linalg.block_diag(*covariances)  # (6 n, 6 n), legs independent
    pose_cov = _pose_covariances(geometry, big, commands, rotation, translation, valid)
    z = jax.random.normal(key, (samples, 6))
    chol = jnp.linalg.cholesky(pose_cov + 1e-30 * jnp.eye(6))
    draws = jnp.einsum("kij,sj->ksi", chol, z)  # (k, samples, 6)
    rot = jnp.linalg.norm(draws[..., :3], axis=-1)
    pos = jnp.linalg.norm(draws[..., 3:], axis=-1)
    return valid, pos, rot


@functools.partial(stored_jit, static_argnames=("samples",))
def _pose_error_draws(geometry, covariances, commands, key, samples, mode):
    fk = forward_kinematics(geometry, commands, mode=mode)
    return _draws_at(geometry, covariances, commands, fk.rotation, fk.translation, fk.valid,
                     key, samples)  # fmt: skip


@functools.partial(stored_jit, static_argnames=("samples",), compiler_options=ONE_SHOT)
def _pose_error_draws_at(geometry, covariances, commands, rotation, translation, key, samples):
    valid = jnp.all(jnp.isfinite(translation), axis=-1)
    return _draws_at(geometry, covariances, commands, rotation, translation, valid, key,
                     samples)  # fmt: skip


def predicted_pose_error(
    geometry: Geometry,
    covariances: Array,
    commands: Array,
    *,
    key: Array | None = None,
    samples: int = 2000,
    mode: WorkingMode = WorkingMode(),
    poses: tuple[Array, Array] | None = None,
) -> dict:
    """Predicted verification error of `geometry` at leg commands `(n, 6)` given per-leg
    parameter covariances `(6, 7, 7)` (`[b, p, Δl]`) or `(6, 8, 8)` (`[b, p, Δl, s]`): mean,
    RMS and 95 % bound of the position error (m) and of the orientation error (rad), by sampling
    the propagated pose covariance
    (`samples` Gaussian draws per command set, a fixed key by default).

    The sensitivities are taken at the FK poses of `geometry` (in `mode`), or, given
    `poses (rotation (n, 3, 3), translation (n, 3))`, at those: the measured poses, which
    are within the device noise of the FK poses (the result is first order anyway), work in
    any frame and cost no FK solve.

    Conventions:
        - Frame: Poses in {B} (or the measurements' frame with `poses`).
        - Units: Metres, radians.
        - Shape: `commands (n, 6)`, covariances `(6, 7, 7)` or `(6, 8, 8)`.
        - Paper: Section 4.2's verification error, predicted (beyond the paper).
    """
    if key is None:  # PRNGKey(0); for the default generator without a dispatch
        threefry = jax.config.jax_default_prng_impl == "threefry2x32"
        key = np.zeros(2, np.uint32) if threefry else jax.random.PRNGKey(0)
    covariances = np.asarray(covariances, np.float64)
    commands = np.asarray(commands, np.float64)
    if poses is None:
        valid, pos, rot = _pose_error_draws(geometry, covariances, commands, key, samples, mode)
    else:
        rotation, translation = (np.asarray(a, np.float64) for a in poses)
        valid, pos, rot = _pose_error_draws_at(geometry, covariances, commands, rotation,
                                               translation, key, samples)  # fmt: skip
    ok = np.asarray(valid)
    if not ok.any():
        return {"poses": 0}
    pos, rot = np.asarray(pos)[ok], np.asarray(rot)[ok]
    return {
        "poses": int(ok.sum()),
        "pos_err_mean_m": float(pos.mean()),
        "pos_err_p95_m": float(np.percentile(pos, 95)),
        "pos_err_rms_m": float(np.sqrt(np.mean(pos**2))),
        "rot_err_mean_rad": float(rot.mean()),
        "rot_err_p95_rad": float(np.percentile(rot, 95)),
        "rot_err_rms_rad": float(np.sqrt(np.mean(rot**2))),
    }


@stored_jit
def _pose_error_rms(geometry, big, rotation, translation):
    commands = inverse_kinematics(geometry, rotation, translation)
    valid = jnp.all(jnp.isfinite(commands), axis=-1)
    cov = _pose_covariances(geometry, big, commands, rotation, translation, valid)
    rot = jnp.sqrt(jnp.trace(cov[:, :3, :3], axis1=-2, axis2=-1))
    pos = jnp.sqrt(jnp.trace(cov[:, 3:, 3:], axis1=-2, axis2=-1))
    return jnp.where(valid, pos, jnp.nan), jnp.where(valid, rot, jnp.nan)


def pose_error_rms(
    geometry: Geometry, covariance: Array, rotation: Array, translation: Array
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted RMS position error (m) and RMS orientation error (rad) `(k,)` of the plate
    at k desired poses `(rotation (k, 3, 3), translation (k, 3))` commanded through the
    identified `geometry` (accuracy compensation, problem 4), from its parameter covariance:
    per leg `(6, n, n)` (legs independent, `Calibration.covariance`) or `(6 n, 6 n)` over
    the legs' stacked `[b, p, Δl(, s)]` (cross-leg terms, e.g. the output-error method's
    geometric block). First order and deterministic: `sqrt(trace)` of the position and
    orientation blocks of the propagated pose covariance (RMS of the error norm; the mean
    of `predicted_pose_error` is a little smaller).

    Conventions:
        - Frame: Poses: R maps {P} to {B}, t in {B}.
        - Units: Metres, radians.
        - Shape: `rotation (k, 3, 3)`, `translation (k, 3)` -> two `(k,)`.
        - Paper: Problem 4's commands; error propagation beyond the paper.
    """
    covariance = np.asarray(covariance, np.float64)
    if covariance.ndim == 3:
        covariance = np.asarray(jax.scipy.linalg.block_diag(*covariance))
    pos, rot = _pose_error_rms(geometry, covariance, np.asarray(rotation, np.float64),
                               np.asarray(translation, np.float64))  # fmt: skip
    return np.asarray(pos), np.asarray(rot)
