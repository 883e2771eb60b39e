"""Plans and what a design optimises: the plan layout of each method, Table II's noise model,
the information of a plan (the identification's Jacobian), and the observability and
predicted-error objectives (`objective_values`)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..calibration.joint import joint_residuals, residual_std
from ..calibration.per_leg import leg_jacobian
from ..model.geometry import Geometry, as_float64, leg_parameters
from ..model.implicit import implicit_forward_kinematics
from ..numerics.cache import ONE_SHOT
from ..numerics.store import stored_jit

OBJECTIVES = ("d-opt", "o3", "o4", "a-opt", "pose")
DESIGN_METHODS = ("per-leg", "joint")


# --- plans and objectives -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Plan:
    """Planned leg commands: `commands (n, 6)` metres and `fixed_leg (n,)` (1-6 for a
    fixed-leg group row, 0 for a free configuration), in the measurements CSV's order.

    Conventions:
        - Frame: None: leg commands are transducer readings.
        - Units: Metres.
        - Shape: `commands (n, 6)`, `fixed_leg (n,)`.
        - Paper: The configurations of section 3.1's procedure (Fig. 2).
    """

    commands: np.ndarray
    fixed_leg: np.ndarray


def plan_layout(method: str, configurations: int) -> np.ndarray:
    """`fixed_leg (n,)` of a plan: six groups of `configurations` rows for the per-leg
    method, `6 * configurations` free rows (0) for the joint method."""
    if method not in DESIGN_METHODS:
        raise ValueError(f"method: {method!r} is not one of {', '.join(DESIGN_METHODS)}")
    if method == "per-leg":
        return np.repeat(np.arange(1, 7), configurations)
    return np.zeros(6 * configurations, np.int64)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Device pose noise as standard deviations per axis: `rotation_rad`, `position_m`."""

    rotation_rad: Array
    position_m: Array


def noise_v() -> NoiseModel:
    """Table II type V as standard deviations (half-width / sqrt 3)."""
    return NoiseModel(jnp.asarray(2e-4 / math.sqrt(3)), jnp.asarray(2e-5 / math.sqrt(3)))


def _leg_covariances_per_leg(x, rotation, translation, noise, mask):
    """`(7, 7)` first-order covariance of one leg's `[b, p, Δl]` from the per-leg method on a
    group's poses `(M, 3, 3)`, `(M, 3)` (rows with `mask` 0 are padding and count for
    nothing): sandwich `A⁻¹ Jᵀ Σ_f J A⁻¹` of the (unweighted) centred least squares with
    `Σ_f` the squared-length noise; `Δl` by eq. (9)."""
    m = jnp.sum(mask)
    jac = leg_jacobian(x, (rotation, translation, mask))
    a_inv = jnp.linalg.inv(jac.T @ jac)
    pn = jnp.stack([noise.rotation_rad, noise.position_m])
    std_l = residual_std(jnp.concatenate([x, jnp.zeros(1)]), rotation, translation, pn)
    v = x[:3] - jnp.sum(rotation * x[3:], axis=-1) - translation
    lengths = jnp.linalg.norm(v, axis=-1)
    std_f = 2.0 * lengths * std_l
    c6 = a_inv @ (jac.T * std_f**2) @ jac @ a_inv
    u = v / lengths[:, None]
    g = jnp.concatenate([jnp.sum(mask[:, None] * u, 0) / m,
                         -jnp.sum(mask[:, None] * jnp.sum(rotation * u[:, :, None], -2), 0) / m])
    cov = jnp.zeros((7, 7)).at[:6, :6].set(c6)
    cov = cov.at[:6, 6].set(c6 @ g).at[6, :6].set(c6 @ g)
    return cov.at[6, 6].set(g @ c6 @ g + jnp.sum(mask * std_l**2) / m / m)


def _joint_jacobian(x7, rotation, translation, noise, mask):
    """Weighted joint Jacobian `(N, 7)` of one leg: the Jacobian of the joint method's own
    residual (`joint_residuals`) with each row divided by its noise std (padding rows,
    `mask` 0, are zero)."""
    pn = jnp.stack([noise.rotation_rad, noise.position_m])
    weights = mask / residual_std(x7, rotation, translation, pn)
    commands = jnp.zeros(rotation.shape[0])  # the readings do not enter the Jacobian
    return jax.jacfwd(joint_residuals)(x7, (rotation, translation, commands, weights))


def _information(nominal, rotation, translation, method, noise, mask):
    """Per leg: the identification Jacobian's Gram matrix `(6, k, k)` (the paper's centred J
    for per-leg, k = 6; the weighted joint J, k = 7) and the `(6, 7, 7)` covariances. Rows
    are in the plan's order (per-leg: six groups of equal size); `mask (n,)` 0 marks
    padding rows (see `padded_layout`)."""
    x = leg_parameters(nominal)  # (6, 6)
    if method == "per-leg":
        m = rotation.shape[0] // 6
        rot_g = rotation.reshape(6, m, 3, 3)
        trans_g = translation.reshape(6, m, 3)
        mask_g = mask.reshape(6, m)
        jac = jax.vmap(leg_jacobian)(x, (rot_g, trans_g, mask_g))
        cov = jax.vmap(lambda x, r, t, w: _leg_covariances_per_leg(x, r, t, noise, w))(
            x, rot_g, trans_g, mask_g)  # fmt: skip
    else:
        x7 = jnp.concatenate([x, nominal.offsets[:, None]], axis=-1)
        jac = jax.vmap(lambda x: _joint_jacobian(x, rotation, translation, noise, mask))(x7)
        cov = jnp.linalg.inv(jnp.einsum("lni,lnj->lij", jac, jac))
    return jnp.einsum("lni,lnj->lij", jac, jac), cov


@stored_jit(compiler_options=ONE_SHOT)  # once a design
def verification_sensitivity(nominal: Geometry, commands: Array) -> Array:
    """`(k, 3, 6, 7)` sensitivity of the plate position at `k` verification poses, the FK
    solutions of the leg commands `commands (k, 6)`, to each leg's `[b_i, p_i, Δl_i]`, by
    the implicit FK derivative at the nominal (constant during a design, so computed
    once)."""
    nominal = as_float64(nominal)
    theta = jnp.concatenate([nominal.base, nominal.plate, nominal.offsets[:, None]], -1)

    def position(theta, c):
        g = Geometry(theta[:, :3], theta[:, 3:6], theta[:, 6])
        return implicit_forward_kinematics(g, c)[1]

    return jax.vmap(lambda c: jax.jacfwd(position)(theta, c))(commands)


def _objectives(nominal, rotation, translation, method, noise, sensitivity, mask):
    gram, cov = _information(nominal, rotation, translation, method, noise, mask)
    eig = jnp.linalg.eigvalsh(gram)  # ascending
    k = gram.shape[-1]
    # predicted position error at the verification poses (legs independent)
    var = jnp.einsum("kali,lij,kalj->k", sensitivity, cov, sensitivity)
    return {
        "d-opt": -jnp.mean(jnp.sum(jnp.log(eig), -1)) / k,
        "o3": -jnp.mean(0.5 * jnp.log(eig[:, 0])),
        "o4": -jnp.mean(jnp.log(eig[:, 0]) - 0.5 * jnp.log(eig[:, -1])),
        "a-opt": jnp.sqrt(jnp.mean(jnp.trace(cov, axis1=-2, axis2=-1) / 7.0)),
        "pose": jnp.sqrt(jnp.mean(var)),
    }


def objective_values(
    nominal: Geometry,
    commands: Array,
    fixed_leg: np.ndarray,
    method: str,
    noise: NoiseModel,
    sensitivity: Array,
    mask: Array | None = None,
) -> dict[str, Array]:
    """Every design objective of a plan `commands (n, 6)` (all to be minimised):

    - `d-opt`: `-mean_legs log det(JᵀJ) / k`, D-optimality per parameter;
    - `o3`: `-mean_legs log O3` (minimum singular value of J);
    - `o4`: `-mean_legs log O4` (noise amplification index `s_min^2 / s_max`);
    - `a-opt`: the predicted RMS identified-parameter error (m) over all 42 `[b, p, Δl]`;
    - `pose`: the predicted RMS post-calibration position error (m) at the verification
      poses whose `verification_sensitivity` is `sensitivity`.

    J is the identification Jacobian of `method` (per-leg: the paper's centred J; joint: the
    noise-weighted J) at the nominal; the errors come from the first-order covariance under
    `noise`. Differentiable in `commands` through the implicit FK. `fixed_leg` is the plan's
    layout (per-leg: six groups of equal size, in order); `mask (n,)`, default all ones,
    marks padding rows with 0: they count for nothing (a padded plan's values are its own).
    """
    nominal = as_float64(nominal)
    mask = jnp.ones(commands.shape[0]) if mask is None else jnp.asarray(mask, jnp.float64)
    rotation, translation = jax.vmap(lambda c: implicit_forward_kinematics(nominal, c))(commands)
    return _objectives(nominal, rotation, translation, method, noise, sensitivity, mask)


def bucket_configurations(configurations: int) -> int:
    """The configurations a leg a design compiles for: `configurations` up to 8, then the
    next of 12, 16, 24, 32, 48, 64, 96, ... (powers of two and 1.5 times them). Designs of
    nearby counts share one set of compiled programs, so a session may design any number
    of plans in bounded memory."""
    m = int(configurations)
    bucket = 8
    while bucket < m:  # 8, 12, 16, 24, 32, 48, 64, ...: at most 1.5x the rows
        bucket = bucket * 3 // 2 if bucket & (bucket - 1) == 0 else bucket * 4 // 3
    return m if m <= 8 else bucket


def padded_layout(method: str, configurations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A plan of `configurations` a leg laid out at its bucket's size (see
    `bucket_configurations`): `(fixed_leg (N,), mask (N,), fill (N,))`, N = 6 x bucket.
    Per-leg: each of the six groups padded at its end; joint: free rows, padded at the end.
    `mask` is 1 on the plan's own rows (`np.flatnonzero(mask)`, in the plan's order) and 0
    on padding; `fill` names the plan row each padded slot holds (`plan[fill]` is the
    padded plan): its own row, or for padding the first row of its group."""
    m = configurations
    b = bucket_configurations(m)
    fixed_leg = plan_layout(method, b)
    slot = np.arange(6 * b)
    if method == "per-leg":
        group, within = slot // b, slot % b
        real = within < m
        fill = group * m + np.where(real, within, 0)
    else:
        real = slot < 6 * m
        fill = np.where(real, slot, 0)
    return fixed_leg, real.astype(np.float64), fill


def _scaled(name, value):
    """The optimised form of objective `name`: the error objectives on a log scale, so that
    every objective's gradient is scale free."""
    return jnp.log(value) if name in ("a-opt", "pose") else value
