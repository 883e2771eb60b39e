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
from ..numerics.batching import row_bucketed
from ..numerics.cache import ONE_SHOT
from ..numerics.lm import robust_weights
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
    s2 = _residual_variance(residuals, dof_rows, jacobian.shape[-1], known_noise)
    return s2 * jnp.linalg.pinv(jacobian.T @ jacobian)


def _residual_variance(residuals, dof_rows, n, known_noise):
    return 1.0 if known_noise else jnp.sum(residuals**2) / jnp.maximum(dof_rows - n, 1)


def covariance_from_svd(sv: Array, vt: Array, residuals: Array, dof_rows: Array,
                        known_noise: bool) -> Array:  # fmt: skip
    """`covariance` from the Jacobian's singular values `sv` and right vectors `vt` (one
    leg): `s^2 V diag(1 / sv^2) Vᵀ`, with `pinv`'s cutoff on `JᵀJ`'s eigenvalues `sv^2` (10
    n eps of the largest), so that the kernel needs no LAPACK call beyond its one SVD. The
    same as `covariance` where J is well conditioned; more accurate where it is not
    (forming JᵀJ squares the condition number: tested against numpy's `pinv(J)`)."""
    n = vt.shape[-1]
    s2 = _residual_variance(residuals, dof_rows, n, known_noise)
    lam = sv**2
    inverse = jnp.where(lam > 10.0 * n * jnp.finfo(lam.dtype).eps * lam[0], 1.0 / lam, 0.0)
    return s2 * (vt.T * inverse) @ vt


def leg_vectors(geometry, rotation: np.ndarray, translation: np.ndarray) -> tuple:
    """`(a, u, length)` of every row and leg (numpy): `a = R_j p_i` `(n, 6, 3)` the plate
    joints from the plate origin in {B}, `u` `(n, 6, 3)` the unit leg vector along
    `b_i - R_j p_i - t_j`, `length` `(n, 6)` its norm, metres."""
    a = np.einsum("nij,kj->nki", rotation, np.asarray(geometry.plate, np.float64))
    v = np.asarray(geometry.base, np.float64)[None] - a - translation[:, None]
    length = np.linalg.norm(v, axis=-1)
    return a, v / length[..., None], length


def leg_residual_std(geometry, rotation, translation, noise) -> np.ndarray:
    """`(n, 6)` first-order standard deviation of each leg residual under pose noise
    `(σ_rot rad, σ_pos m)` per axis (numpy; `joint.residual_std` is one leg's, traceable):
    `√(σ_pos² + σ_rot² |R p × u|²)`."""
    a, u, _ = leg_vectors(geometry, rotation, translation)
    lever = np.sum(np.cross(a, u) ** 2, axis=-1)
    return np.sqrt(noise[1] ** 2 + noise[0] ** 2 * lever)


def leg_pose_jacobian(a: np.ndarray, u: np.ndarray) -> np.ndarray:
    """`(n, 6 legs, 6)` each leg length's derivative in the pose increment `[δt, δω]` (m,
    rad; the rotation applied in {B}, `R -> exp(δω) R`), from `leg_vectors`."""
    return np.concatenate([-u, np.cross(u, a)], -1)


def shared_noise_covariance(geometry, rotation, translation, commands, leg_scale: bool,
                            pose_noise=None, robust=None) -> np.ndarray:  # fmt: skip
    """`(6 n, 6 n)` first-order covariance of the joint method's six leg fits together, the
    legs' `[b, p, Δl(, s)]` stacked, at the rows given (the rows the fit used, in {B}).

    The six legs are fitted apart, but a row's six leg residuals share its pose's noise:
    `Cov = Σ_j M_j S_j M_jᵀ` (the sandwich of the separate fits), `M_j` the legs'
    influences `A_i⁺ g_ij ω_ij` (`A_i = Σ_j ω_ij g_ij g_ijᵀ`, `g_ij` leg i's residual
    gradient at row j, `ω_ij` the fit's weight: `1 / var` with a stated pose noise, else
    1, times the final robust weight) and `S_j = H_j Σ_pose H_jᵀ` the six residuals'
    covariance (`leg_pose_jacobian`). With no stated noise, `σ_pos` and `σ_rot` are
    estimated from the residuals' second moments, `E h² = σ_pos² + σ_rot² |u × a|²` (the
    dof corrected). The diagonal blocks are each leg's own covariance (with a stated
    noise, `(Σ ω g gᵀ)⁻¹` exactly); the others are the legs' correlation.

    `robust`: `(loss, f_scale_m (6,))` for the final IRLS weights, or None (least squares).
    """
    rotation, translation, commands = (np.asarray(x, np.float64)
                                       for x in (rotation, translation, commands))  # fmt: skip
    a, u, length = leg_vectors(geometry, rotation, translation)
    scale = np.asarray(geometry.scale, np.float64)
    h = length - (1.0 + scale) * commands - np.asarray(geometry.offsets, np.float64)
    rows, cols = len(h), 8 if leg_scale else 7
    grad = np.concatenate([u, -np.einsum("nki,nij->nkj", u, rotation), -np.ones((rows, 6, 1))]
                          + ([-commands[..., None]] if leg_scale else []), -1)  # fmt: skip
    hmat = leg_pose_jacobian(a, u)
    if pose_noise is None:  # the residuals' moments: E h² = σ_pos² + σ_rot² |u × a|²
        lever = np.sum(np.cross(u, a) ** 2, axis=-1)
        h2 = h.ravel() ** 2 * (h.size / max(h.size - 6 * cols, 1))
        design = np.stack([np.ones(h.size), lever.ravel()], 1)
        coef = np.maximum(np.linalg.lstsq(design, h2, rcond=None)[0], 0.0)
        sd_pos, sd_rot = np.sqrt(coef)
        weights = np.ones_like(h)
    else:
        sd_rot, sd_pos = (float(x) for x in pose_noise)
        weights = leg_residual_std(geometry, rotation, translation, pose_noise) ** -2.0
    if robust is not None and robust[0] != "linear":
        weights = weights * np.asarray(robust_weights(robust[0], h, np.asarray(robust[1])))
    pose = np.array([sd_pos**2] * 3 + [sd_rot**2] * 3)
    shared = np.einsum("nka,a,nla->nkl", hmat, pose, hmat)  # (n, 6, 6) the legs' noise
    info = np.einsum("nka,nk,nkb->kab", grad, weights, grad)
    inverse = np.stack([np.linalg.pinv(m, rcond=1e-12, hermitian=True) for m in info])
    influence = np.einsum("kab,nkb,nk->nka", inverse, grad, weights)
    cov = np.einsum("nka,nkl,nlb->kalb", influence, shared, influence)
    return cov.reshape(6 * cols, 6 * cols)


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


def _block_diagonal(blocks: np.ndarray) -> np.ndarray:
    """`(6 n, 6 n)` of the legs' blocks `(6, n, n)` (numpy: no program of its own)."""
    k, n = blocks.shape[0], blocks.shape[-1]
    out = np.zeros((k * n, k * n))
    for i in range(k):
        out[i * n:(i + 1) * n, i * n:(i + 1) * n] = blocks[i]
    return out


def _draws_at(geometry, covariances, commands, rotation, translation, valid, key, samples):
    # (6 n, 6 n): `predicted_pose_error` gives the legs' blocks as one matrix
    pose_cov = _pose_covariances(geometry, covariances, commands, rotation, translation, valid)
    z = jax.random.normal(key, (samples, 6))
    chol = jnp.linalg.cholesky(pose_cov + 1e-30 * jnp.eye(6))
    draws = jnp.einsum("kij,sj->ksi", chol, z)  # (k, samples, 6)
    rot = jnp.linalg.norm(draws[..., :3], axis=-1)
    pos = jnp.linalg.norm(draws[..., 3:], axis=-1)
    return valid, pos, rot


@row_bucketed(commands=1)
@functools.partial(stored_jit, static_argnames=("samples",))
def _pose_error_draws(geometry, covariances, commands, key, samples, mode):
    fk = forward_kinematics(geometry, commands, mode=mode)
    return _draws_at(geometry, covariances, commands, fk.rotation, fk.translation, fk.valid,
                     key, samples)  # fmt: skip


@row_bucketed(commands=1, rotation=2, translation=1)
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
    parameter covariances `(6, 7, 7)` (`[b, p, Δl]`) or `(6, 8, 8)` (`[b, p, Δl, s]`), legs
    independent, or one `(6 n, 6 n)` over the legs' stacked parameters (with the cross-leg
    terms: `Calibration.full_covariance`): mean,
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
        - Shape: `commands (n, 6)`, covariances `(6, k, k)` or `(6 k, 6 k)` (k = 7 or 8).
        - Paper: Section 4.2's verification error, predicted (beyond the paper).
    """
    if key is None:  # PRNGKey(0); for the default generator without a dispatch
        threefry = jax.config.jax_default_prng_impl == "threefry2x32"
        key = np.zeros(2, np.uint32) if threefry else jax.random.PRNGKey(0)
    covariances = np.asarray(covariances, np.float64)
    if covariances.ndim == 3:  # one program for every method: the (6 n, 6 n) form
        covariances = _block_diagonal(covariances)
    commands = np.asarray(commands, np.float64)
    if poses is None:  # the programs pad their rows to the bucket (`row_bucketed`)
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


@row_bucketed(rotation=2, translation=1)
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
        covariance = _block_diagonal(covariance)
    pos, rot = _pose_error_rms(geometry, covariance, np.asarray(rotation, np.float64),
                               np.asarray(translation, np.float64))  # fmt: skip
    return np.asarray(pos), np.asarray(rot)
