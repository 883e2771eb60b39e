"""Gradient-based design of the measurement configurations (beyond the paper).

The paper leaves "the selection of optimal configurations" open. Here the design variables
are the commanded leg lengths of every calibration configuration; poses follow by forward
kinematics under the nominal geometry, with the gradient through the FK solve given by the
implicit function theorem (`implicit_forward_kinematics`: the Newton loop is never
differentiated). The objective is an observability index or the predicted post-calibration
error of the identification the plan will feed, and optax's Adam runs several vmapped random
restarts at once.

Plans:
- per-leg method: six fixed-leg groups of M configurations; group i holds leg i at one
  length (a design variable) and moves the other five.
- joint method: `6 M` free configurations (`fixed_leg` 0), six lengths each.

Constraints (all checked exactly on every iterate and at the end, see `feasible`): leg
stroke (a box, by projection), ball-joint cone angles at base and plate and the plate tilt
(via the working mode of the FK), and FK solvability (condition number of the FK Jacobian).
Each is tightened by a margin, so that a real platform, which differs from its nominal by
millimetres, still reaches every planned configuration. A log barrier keeps the iterates off
the tightened boundary, and an update that would leave the feasible set is refused row by
row, so every iterate is feasible.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array
from tqdm import tqdm

from .geometry import Geometry, as_float64, leg_parameters, perturb_geometry
from .identification import identify_legs, leg_jacobian
from .joint import identify_joint, joint_residuals, residual_std
from .kinematics import (
    WorkingMode,
    fk_jacobian,
    forward_kinematics,
    home_pose,
    implicit_forward_kinematics,
    inverse_kinematics,
)
from .linalg import spd_solve, symmetric_eigh_jacobi
from .measurement import measure_commands, noise_half_widths
from .rotations import so3_exp

OBJECTIVES = ("d-opt", "o3", "o4", "a-opt", "pose")
DESIGN_METHODS = ("per-leg", "joint")


# --- constraints ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DesignConstraints:
    """What a real hexapod allows (hashable: a static argument).

    Attributes:
        stroke: `(min, max)` transducer readings, metres (default: the span of the paper's
            campaign, its fixed leg at 1 m and free legs up to 1.325 m).
        joint_angle_rad: ball-joint cone limit: the largest angle between a leg and the base
            normal at its base joint and the plate normal at its plate joint.
        max_tilt_rad: largest angle between plate and base normals.
        max_fk_condition: largest condition number of the 6x6 FK Jacobian (solvability:
            distance from singular configurations and from the workspace boundary).
        stroke_margin_m, angle_margin_rad: how far inside the stroke and angle limits every
            planned configuration stays.
        robust_m, robust_platforms: the margin M: every planned configuration must stay
            valid (inside the tightened cone and tilt limits and the FK condition limit) on
            every platform whose joints and offsets are anywhere within `± robust_m` of the
            nominal, to first order (`robust_slacks`: worst-case slack losses through the
            implicit FK derivative), and FK from the home pose must converge inside the
            limits on `robust_platforms` fixed platforms at that distance (a nonlinear
            check); `plan_validity` checks it by Monte Carlo.

    Conventions:
        - Frame: Angles against the base normal (z of {B}) at the base joints and the plate normal
          (z of {P}) at the plate joints.
        - Units: Metres (`stroke`, `stroke_margin_m`, `robust_m`), radians (angles), unitless
          (`max_fk_condition`, `robust_platforms`).
        - Shape: Scalars; `stroke (2,)` = `(min, max)`.
        - Paper: Section 3.1's procedure with ≥ 7 configurations a leg (Lemma 1); the limits are
          beyond the paper (section 3.2 expects roll-pitch angles of at most about ±15 degrees).
    """

    stroke: tuple[float, float] = (1.0, 1.325)
    joint_angle_rad: float = math.radians(80.0)
    max_tilt_rad: float = math.radians(45.0)
    max_fk_condition: float = 30.0
    stroke_margin_m: float = 0.002
    angle_margin_rad: float = math.radians(1.0)
    robust_m: float = 0.003
    robust_platforms: int = 4

    def __post_init__(self):
        lo, hi = self.stroke
        if not lo + 2 * self.stroke_margin_m < hi:
            raise ValueError(f"stroke: min {lo} must be below max {hi} (with margins)")
        for name in ("joint_angle_rad", "max_tilt_rad"):
            value = getattr(self, name)
            if not self.angle_margin_rad < value <= math.pi / 2:
                raise ValueError(f"{name}: {value} must be in (margin, pi/2]")
        if not self.max_fk_condition > 1:
            raise ValueError(f"max_fk_condition: {self.max_fk_condition} must exceed 1")

    @property
    def box(self) -> tuple[float, float]:
        return self.stroke[0] + self.stroke_margin_m, self.stroke[1] - self.stroke_margin_m

    def mode(self, tightened: bool = True) -> WorkingMode:
        m = self.angle_margin_rad if tightened else 0.0
        return WorkingMode(max_tilt_rad=self.max_tilt_rad - m,
                           max_joint_angle_rad=self.joint_angle_rad - m)  # fmt: skip


def _angle_slacks(geometry, rotation, translation, constraints):
    """`(13,)` cosines of the joint (base, plate) and tilt angles above their tightened
    limits, each positive inside."""
    mode = constraints.mode()
    v = geometry.base - geometry.plate @ rotation.T - translation
    d = -v / jnp.linalg.norm(v, axis=-1, keepdims=True)
    z = rotation[:, 2]
    cos_joint = math.cos(mode.max_joint_angle_rad)
    return jnp.concatenate([d[:, 2] - cos_joint, d @ z - cos_joint,
                            jnp.array([z[2] - math.cos(mode.max_tilt_rad)])])  # fmt: skip


def _condition_slack(singular_values, constraints):
    return singular_values[-1] / singular_values[0] - 1.0 / constraints.max_fk_condition


def _slacks(geometry, rotation, translation, constraints):
    """`(14,)` constraint slacks of one pose, each positive inside the tightened limits:
    cosines of the joint and tilt angles above their tightened limits, and the FK
    Jacobian's inverse condition number above its limit's inverse."""
    jac = fk_jacobian(geometry, rotation, translation)
    finite = jnp.all(jnp.isfinite(jac))  # LAPACK's SVD may not return on NaN input
    s = jnp.linalg.svd(jnp.where(finite, jac, jnp.eye(6)), compute_uv=False)
    s = jnp.where(finite, s, jnp.nan)
    return jnp.concatenate([_angle_slacks(geometry, rotation, translation, constraints),
                            _condition_slack(s, constraints)[None]])  # fmt: skip


def robust_slacks(geometry, rotation, translation, constraints):
    """`(14,)` the slacks of `_slacks` that hold, to first order, on every platform whose
    joints and offsets are anywhere within `± robust_m` of `geometry` (the leg readings
    fixed, the pose moving with the platform by the implicit function theorem, `dpose/dθ =
    -(∂F/∂pose)⁻¹ ∂F/∂θ` for the leg equations F):

    - angle slacks minus their worst-case loss `robust_m Σ_θ |ds/dθ|` over the 42
      `[b_i, p_i, Δl_i]` (the tilt also with its angle grown by the worst-case plate
      rotation `robust_m Σ_θ |dω/dθ|`, since its cosine is flat at zero tilt);
    - the inverse condition number from the extreme singular values moved by their
      worst-case first-order change, `robust_m Σ_θ |u_iᵀ (dJ/dθ) v_i|` (u_i, v_i the
      singular vectors of the FK Jacobian J).
    """
    theta0 = jnp.concatenate([geometry.base, geometry.plate, geometry.offsets[:, None]], -1)

    def at(theta, dpose):
        g = Geometry(theta[:, :3], theta[:, 3:6], theta[:, 6], geometry.scale)
        return g, so3_exp(dpose[:3]) @ rotation, translation + dpose[3:]

    def legs(theta, dpose):  # leg length minus offset: (1 + s) l, fixed by the readings
        g, r, t = at(theta, dpose)
        return jnp.linalg.norm(g.base - g.plate @ r.T - t, axis=-1) - g.offsets

    def total(fn):  # d fn / d theta along the platform's FK solution, (..., 42)
        f_theta = jax.jacfwd(fn, argnums=0)(theta0, zero)
        f_pose = jax.jacfwd(fn, argnums=1)(theta0, zero)
        return f_theta.reshape(f_theta.shape[:-2] + (42,)) + f_pose @ dpose

    zero = jnp.zeros(6)
    f_pose = jax.jacfwd(legs, argnums=1)(theta0, zero)
    f_theta = jax.jacfwd(legs, argnums=0)(theta0, zero).reshape(6, 42)
    # No LAPACK here (a batched LAPACK call in this graph stalled on some batches): the
    # implicit-function solve by unrolled Cholesky of the normal equations, the singular
    # values and vectors by unrolled Jacobi rotations of JᵀJ.
    normal = f_pose.T @ f_pose
    dpose = -jax.vmap(lambda col: spd_solve(normal, col), in_axes=1, out_axes=1)(
        f_pose.T @ f_theta
    )  # (6, 42)
    m = constraints.robust_m
    angles = _angle_slacks(geometry, rotation, translation, constraints)
    d_angles = total(lambda th, dp: _angle_slacks(*at(th, dp), constraints))
    jac = fk_jacobian(geometry, rotation, translation)
    d_jac = total(lambda th, dp: fk_jacobian(*at(th, dp)))  # (6, 6, 42)
    eigenvalues, v = symmetric_eigh_jacobi(jax.lax.stop_gradient(jac.T @ jac))
    s = jnp.sqrt(jnp.maximum(eigenvalues[jnp.array([-1, 0])], 0.0))  # largest, smallest
    v = v[:, jnp.array([-1, 0])]
    u = (jac @ v) / jnp.where(s > 0, s, 1.0)
    ds = jnp.einsum("ik,ijp,jk->kp", u, d_jac, v)  # (2, 42): dσ = uᵀ dJ v
    delta = m * jnp.sum(jnp.abs(ds), axis=-1)
    moved = jnp.stack([s[0] + delta[0], s[1] - delta[1]])
    robust_angles = angles - m * jnp.sum(jnp.abs(d_angles), axis=-1)
    # the tilt's cosine has no first-order change at zero tilt: bound the tilt angle by the
    # worst-case plate rotation instead, tilt + M Σ_θ |dω/dθ|
    tilt = jnp.arccos(jnp.clip(rotation[2, 2], -1.0, 1.0))
    turn = m * jnp.sum(jnp.linalg.norm(dpose[:3], axis=0))
    cos_limit = math.cos(constraints.mode().max_tilt_rad)
    tilt_slack = jnp.cos(jnp.minimum(tilt + turn, jnp.pi)) - cos_limit
    robust_angles = robust_angles.at[12].set(jnp.minimum(robust_angles[12], tilt_slack))
    return jnp.concatenate([robust_angles, _condition_slack(moved, constraints)[None]])


def _row_feasible(geometry, commands, rotation, translation, valid, constraints):
    lo, hi = constraints.box
    in_box = jnp.all((commands >= lo - 1e-12) & (commands <= hi + 1e-12))
    # an unreachable row's (NaN) pose is replaced by the home pose: no NaN reaches LAPACK
    home_r, home_t = home_pose(geometry, commands)
    rotation = jnp.where(valid, rotation, home_r)
    translation = jnp.where(valid, translation, home_t)
    if constraints.robust_m > 0:  # inside the tightened limits on every platform of the margin
        slack = robust_slacks(geometry, rotation, translation, constraints)
    else:
        slack = _slacks(geometry, rotation, translation, constraints)
    return valid & in_box & jnp.all(slack > 0)


def _robust_platforms(geometry, constraints):
    """The nominal and `robust_platforms` fixed perturbed copies, stacked (a batched pytree)."""
    copies = [geometry] + [
        perturb_geometry(
            jax.random.PRNGKey(i), geometry, constraints.robust_m, constraints.robust_m
        )  # fmt: skip
        for i in range(constraints.robust_platforms)
    ]
    return jax.tree.map(lambda *a: jnp.stack(a), *copies)


@functools.partial(jax.jit, static_argnames=("constraints",))
def feasible(geometry: Geometry, commands: Array, constraints: DesignConstraints) -> Array:
    """`(n,)` whether each leg-command set `(n, 6)` satisfies every constraint under
    `geometry`: the tightened stroke box; a valid FK solution whose joint angles, tilt and
    FK condition number are inside the tightened limits; and a valid FK solution inside the
    untightened cone and tilt limits on each of the `robust_platforms` perturbed copies of
    `geometry`."""
    geometry = as_float64(geometry)
    platforms = _robust_platforms(geometry, constraints)
    fk = jax.vmap(lambda g: forward_kinematics(g, commands, mode=constraints.mode(False)))(
        platforms
    )  # one FK solve over every platform
    ok = jax.vmap(lambda c, r, t, v: _row_feasible(geometry, c, r, t, v, constraints))(
        commands, fk.rotation[0], fk.translation[0], fk.valid[0]
    )
    return ok & jnp.all(fk.valid[1:], axis=0)


@functools.partial(jax.jit, static_argnames=("constraints", "platforms"))
def plan_validity(
    key: Array,
    nominal: Geometry,
    commands: Array,
    constraints: DesignConstraints,
    platforms: int = 1000,
) -> dict[str, Array]:
    """Monte Carlo check of a plan's margin: on `platforms` random true platforms whose
    joints and offsets are uniform within `± constraints.robust_m` of `nominal`, whether each
    planned configuration `(n, 6)` is valid: FK converges, in the working mode of the
    untightened cone and tilt limits, with the FK Jacobian's condition number within its
    limit. Checked twice: FK from the home pose, and continued from the nominal's FK pose.

    Returns `{"home": (platforms, n), "continued": (platforms, n)}` bool arrays."""
    nominal = as_float64(nominal)
    margin = constraints.robust_m
    truths = jax.vmap(lambda k: perturb_geometry(k, nominal, margin, margin))(
        jax.random.split(key, platforms)
    )
    start = forward_kinematics(nominal, commands, mode=constraints.mode(False))
    r0 = jnp.where(start.valid[:, None, None], start.rotation, jnp.eye(3))
    t0 = jnp.where(start.valid[:, None], start.translation, 0.0)
    mode = constraints.mode(False)

    def valid(g, fk):
        def condition_ok(r, t):
            jac = fk_jacobian(g, r, t)
            s = jnp.linalg.svd(jac, compute_uv=False)
            return s[0] <= constraints.max_fk_condition * s[-1]

        safe_r = jnp.where(fk.valid[:, None, None], fk.rotation, jnp.eye(3))
        safe_t = jnp.where(fk.valid[:, None], fk.translation, 0.0)
        return fk.valid & jax.vmap(condition_ok)(safe_r, safe_t)

    def one(g):
        home = forward_kinematics(g, commands, mode=mode)
        continued = forward_kinematics(g, commands, (r0, t0), mode=mode)
        return valid(g, home), valid(g, continued) & start.valid

    home, continued = jax.vmap(one)(truths)
    return {"home": home, "continued": continued}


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


def _tie(commands, fixed_leg):
    """Project onto the fixed-leg structure: within group i, column i is the group mean."""
    onehot = (fixed_leg[:, None] == jnp.arange(1, 7)).astype(commands.dtype)  # (n, 6)
    counts = jnp.maximum(jnp.sum(onehot, axis=0), 1.0)
    means = jnp.sum(onehot * commands, axis=0) / counts  # (6,) group i's column i
    return jnp.where(onehot > 0, means, commands)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Device pose noise as standard deviations per axis: `rotation_rad`, `position_m`."""

    rotation_rad: Array
    position_m: Array


def noise_v() -> NoiseModel:
    """Table II type V as standard deviations (half-width / sqrt 3)."""
    return NoiseModel(jnp.asarray(2e-4 / math.sqrt(3)), jnp.asarray(2e-5 / math.sqrt(3)))


def _leg_covariances_per_leg(x, rotation, translation, noise):
    """`(7, 7)` first-order covariance of one leg's `[b, p, Δl]` from the per-leg method on a
    group's poses `(M, 3, 3)`, `(M, 3)`: sandwich `A⁻¹ Jᵀ Σ_f J A⁻¹` of the (unweighted)
    centred least squares with `Σ_f` the squared-length noise; `Δl` by eq. (9)."""
    m = rotation.shape[0]
    ones = jnp.ones(m)
    jac = leg_jacobian(x, (rotation, translation, ones))
    a_inv = jnp.linalg.inv(jac.T @ jac)
    pn = jnp.stack([noise.rotation_rad, noise.position_m])
    std_l = residual_std(jnp.concatenate([x, jnp.zeros(1)]), rotation, translation, pn)
    v = x[:3] - jnp.sum(rotation * x[3:], axis=-1) - translation
    lengths = jnp.linalg.norm(v, axis=-1)
    std_f = 2.0 * lengths * std_l
    c6 = a_inv @ (jac.T * std_f**2) @ jac @ a_inv
    u = v / lengths[:, None]
    g = jnp.concatenate([jnp.mean(u, 0), -jnp.mean(jnp.sum(rotation * u[:, :, None], -2), 0)])
    cov = jnp.zeros((7, 7)).at[:6, :6].set(c6)
    cov = cov.at[:6, 6].set(c6 @ g).at[6, :6].set(c6 @ g)
    return cov.at[6, 6].set(g @ c6 @ g + jnp.mean(std_l**2) / m)


def _joint_jacobian(x7, rotation, translation, noise):
    """Weighted joint Jacobian `(N, 7)` of one leg: the Jacobian of the joint method's own
    residual (`joint_residuals`) with each row divided by its noise std."""
    pn = jnp.stack([noise.rotation_rad, noise.position_m])
    weights = 1.0 / residual_std(x7, rotation, translation, pn)
    commands = jnp.zeros(rotation.shape[0])  # the readings do not enter the Jacobian
    return jax.jacfwd(joint_residuals)(x7, (rotation, translation, commands, weights))


def _information(nominal, rotation, translation, fixed_leg, method, noise):
    """Per leg: the identification Jacobian's Gram matrix `(6, k, k)` (the paper's centred J
    for per-leg, k = 6; the weighted joint J, k = 7) and the `(6, 7, 7)` covariances."""
    x = leg_parameters(nominal)  # (6, 6)
    if method == "per-leg":
        m = rotation.shape[0] // 6
        rot_g = rotation.reshape(6, m, 3, 3)
        trans_g = translation.reshape(6, m, 3)
        jac = jax.vmap(lambda x, r, t: leg_jacobian(x, (r, t, jnp.ones(m))))(x, rot_g, trans_g)
        cov = jax.vmap(lambda x, r, t: _leg_covariances_per_leg(x, r, t, noise))(x, rot_g, trans_g)
    else:
        x7 = jnp.concatenate([x, nominal.offsets[:, None]], axis=-1)
        jac = jax.vmap(lambda x: _joint_jacobian(x, rotation, translation, noise))(x7)
        cov = jnp.linalg.inv(jnp.einsum("lni,lnj->lij", jac, jac))
    return jnp.einsum("lni,lnj->lij", jac, jac), cov


def verification_sensitivity(nominal: Geometry, poses: tuple[Array, Array]) -> Array:
    """`(k, 3, 6, 7)` sensitivity of the plate position at `k` verification poses to each
    leg's `[b_i, p_i, Δl_i]`, by the implicit FK derivative at the nominal (constant during
    a design, so computed once)."""
    nominal = as_float64(nominal)
    lengths = inverse_kinematics(nominal, *poses)
    theta = jnp.concatenate([nominal.base, nominal.plate, nominal.offsets[:, None]], -1)

    def position(theta, c):
        g = Geometry(theta[:, :3], theta[:, 3:6], theta[:, 6])
        return implicit_forward_kinematics(g, c)[1]

    return jax.vmap(lambda c: jax.jacfwd(position)(theta, c))(lengths)


def _objectives(nominal, rotation, translation, fixed_leg, method, noise, sensitivity):
    gram, cov = _information(nominal, rotation, translation, fixed_leg, method, noise)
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
    `noise`. Differentiable in `commands` through the implicit FK.
    """
    nominal = as_float64(nominal)
    rotation, translation = jax.vmap(lambda c: implicit_forward_kinematics(nominal, c))(commands)
    return _objectives(nominal, rotation, translation, fixed_leg, method, noise, sensitivity)


def _scaled(name, value):
    """The optimised form of objective `name`: the error objectives on a log scale, so that
    every objective's gradient is scale free."""
    return jnp.log(value) if name in ("a-opt", "pose") else value


# --- random feasible plans ----------------------------------------------------------------


FEASIBILITY_CHUNK = 8192  # rows per feasibility call when sampling (one compiled shape)


def _feasible_rows(nominal, rows, constraints):
    """`feasible` over any number of rows `(K, 6)`, in fixed-size padded chunks."""
    out = []
    for start in range(0, len(rows), FEASIBILITY_CHUNK):
        part = rows[start : start + FEASIBILITY_CHUNK]
        pad = np.broadcast_to(part[:1], (FEASIBILITY_CHUNK - len(part), 6))
        ok = feasible(nominal, jnp.asarray(np.concatenate([part, pad])), constraints)
        out.append(np.asarray(ok)[: len(part)])
    return np.concatenate(out) if out else np.zeros(0, bool)


def random_plans(
    key: Array,
    nominal: Geometry,
    configurations: int,
    method: str = "per-leg",
    constraints: DesignConstraints = DesignConstraints(),
    count: int = 1,
    *,
    candidates: int = 16,
    max_rounds: int = 40,
) -> np.ndarray:
    """`count` plans of uniformly random feasible configurations, `(count, n, 6)`, by
    rejection sampling: each row's free legs uniform in the tightened stroke box, each
    group's shared fixed length uniform in it too (per-leg), a row kept when `feasible`
    (the first feasible of its candidates, round by round). Deterministic for a given key.
    Raises `ValueError` when the constraints leave too little room.

    Conventions:
        - Frame: None: leg commands are readings.
        - Units: Metres.
        - Shape: `(count, n, 6)`.
        - Paper: Section 4.2's random configurations, constrained.
    """
    layout = plan_layout(method, configurations)
    nominal = as_float64(nominal)
    lo, hi = constraints.box
    n = len(layout)
    k_fixed, k_rows = jax.random.split(key)
    fixed_len = np.asarray(jax.random.uniform(k_fixed, (count, 6), minval=lo, maxval=hi))
    onehot = layout[:, None] == np.arange(1, 7)  # (n, 6) the row's fixed leg
    held = np.where(onehot[None], fixed_len[:, None, :], np.nan)  # (count, n, 6)
    plans = np.full((count, n, 6), np.nan)
    have = np.zeros((count, n), bool)
    for round_ in range(max_rounds):
        if have.all():
            break
        todo = np.argwhere(~have)
        draws = jax.random.uniform(jax.random.fold_in(k_rows, round_), (count, n, candidates, 6),
                                   minval=lo, maxval=hi)  # fmt: skip
        cand = np.asarray(draws)[todo[:, 0], todo[:, 1]]  # (k, C, 6)
        fixed = held[todo[:, 0], todo[:, 1]][:, None, :]
        cand = np.where(np.isnan(fixed), cand, fixed)
        ok = _feasible_rows(nominal, cand.reshape(-1, 6), constraints).reshape(cand.shape[:2])
        hit = ok.any(axis=1)
        first = np.argmax(ok, axis=1)
        sel = todo[hit]
        plans[sel[:, 0], sel[:, 1]] = cand[hit, first[hit]]
        have[sel[:, 0], sel[:, 1]] = True
    if not have.all():
        plan, row = np.argwhere(~have)[0]
        leg = layout[row]
        where = (
            f"leg {leg}'s group (held at {fixed_len[plan, leg - 1]:.4f} m)" if leg else "a free row"
        )
        raise ValueError(
            f"no feasible configuration found for {where} in {max_rounds * candidates} "
            "random draws: widen the stroke or the joint-angle limit"
        )
    return plans


def random_plan(
    key: Array,
    nominal: Geometry,
    configurations: int,
    method: str = "per-leg",
    constraints: DesignConstraints = DesignConstraints(),
) -> Plan:
    """One plan of uniformly random feasible configurations (see `random_plans`)."""
    commands = random_plans(key, nominal, configurations, method, constraints)[0]
    return Plan(commands=commands, fixed_leg=plan_layout(method, configurations))


def verification_poses(
    key: Array, nominal: Geometry, constraints: DesignConstraints, count: int = 64
) -> tuple[Array, Array]:
    """`count` random feasible poses (rotation, translation) under `nominal`: the workspace
    sample over which the `pose` objective averages the predicted error."""
    plan = random_plan(key, nominal, count, "joint", constraints)
    fk = forward_kinematics(as_float64(nominal), jnp.asarray(plan.commands[:count]))
    return fk.rotation, fk.translation


# --- the optimiser ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DesignResult:
    """Outcome of `design`.

    Attributes:
        plan: the best restart's plan (every row feasible, checked exactly).
        objective: its objective value (unscaled, see `objective_values`).
        start_objective: the objective of that restart's random start.
        values: every objective of the designed plan; `start_values` of its start.
        trace: `(steps + 1, restarts)` each restart's objective before each step and at
            the end (log scale for the error objectives), the convergence trace.
        restart: index of the restart kept.
        feasible_share: `(restarts,)` mean share of rows that moved in a step (a move that
            would leave the feasible set is cut back, or refused).

    Conventions:
        - Frame: The plan's leg commands are transducer readings (no frame); the objectives are
          errors of the plate pose in {B}.
        - Units: Plan in metres; objectives as `objective_values` reports them (m, rad, or unitless
          for condition numbers).
        - Shape: `trace (steps + 1, restarts)`, `feasible_share (restarts,)`, scalars otherwise.
        - Paper: Not in the paper (section 3.2 calls the selection of configurations an open
          problem).
    """

    plan: Plan
    objective: float
    start_objective: float
    values: dict
    start_values: dict
    trace: np.ndarray
    restart: int
    feasible_share: np.ndarray


BARRIER_WEIGHT = 1e-3


def _penalised(commands, nominal, layout, method, objective, noise, sensitivity, constraints):
    """Scaled objective plus the log barrier on the tightened constraints' slacks;
    returns `(penalised, scaled objective)`."""
    rotation, translation = jax.vmap(lambda c: implicit_forward_kinematics(nominal, c))(commands)
    values = _objectives(nominal, rotation, translation, layout, method, noise, sensitivity)
    slack = jax.vmap(lambda r, t: _slacks(nominal, r, t, constraints))(rotation, translation)
    barrier = -jnp.mean(jnp.sum(jnp.log(jnp.maximum(slack, 1e-300)), axis=-1))
    scaled = _scaled(objective, values[objective])
    return scaled + BARRIER_WEIGHT * barrier, scaled


BACKTRACK = (1.0, 0.5, 0.25, 0.125)


def _backtrack(nominal, commands, deltas, blocks, constraints):
    """For each move `k` (`deltas[k] (n, 6)`, rows grouped by `blocks[k] (n,)`, block
    indices below n): move each block by the largest `α deltas[k]`, α in `BACKTRACK`, that
    keeps all its rows feasible, or not at all. `commands` is feasible, so every result is.
    All candidates go through one feasibility call. Returns `[(new commands, (n,) whether
    the block moved)]` per move."""
    n = commands.shape[0]
    alphas = jnp.asarray(BACKTRACK)
    cands = commands + alphas[None, :, None, None] * jnp.stack(deltas)[:, None]  # (k, a, n, 6)
    ok = feasible(nominal, cands.reshape(-1, 6), constraints).reshape(cands.shape[:3])
    out = []
    for k, block in enumerate(blocks):
        segment = functools.partial(jax.ops.segment_min, segment_ids=block, num_segments=n)
        block_ok = jax.vmap(segment)(ok[k].astype(jnp.int32)) > 0  # (a, n blocks)
        first = jnp.argmax(block_ok, axis=0)  # largest feasible α per block
        moved = jnp.any(block_ok, axis=0)
        row_alpha = jnp.where(moved[block], alphas[first[block]], 0.0)
        out.append((commands + row_alpha[:, None] * deltas[k], moved))
    return out


def _optimizer(learning_rate, steps):
    return optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.01))


@functools.partial(
    jax.jit,
    static_argnames=("layout_key", "method", "objective", "constraints", "learning_rate",
                     "total_steps", "chunk"),
)  # fmt: skip
def _run_chunk(commands, opt_state, nominal, noise, sensitivity, layout_key, method, objective,
               constraints, learning_rate, total_steps, chunk, steps):  # fmt: skip
    """`steps` (traced, at most `chunk`) projected Adam steps of one restart; every iterate
    stays feasible. The scan has the static length `chunk` and leaves the state unchanged
    after `steps`, so a last, shorter chunk does not compile a second program."""
    layout = np.asarray(layout_key)
    optimizer = _optimizer(learning_rate, total_steps)
    lo, hi = constraints.box
    value_and_grad = jax.value_and_grad(_penalised, has_aux=True)
    onehot = layout[:, None] == np.arange(1, 7)

    def step(carry, active):
        commands, opt_state, moved = carry
        (_, scaled), grad = value_and_grad(commands, nominal, layout, method, objective,
                                           noise, sensitivity, constraints)  # fmt: skip
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        updates, opt_state = optimizer.update(grad, opt_state, commands)
        proposal = jnp.clip(_tie(commands + updates, layout), lo, hi)
        delta = proposal - commands
        rows = np.arange(len(layout))
        if method == "per-leg":
            # a group's shared length moves only as far as every row of the group stays
            # feasible; a group that cannot move its shared length moves its rows' five
            # free legs, each row on its own
            (by_group, taken), (by_row, _) = _backtrack(
                nominal, commands, [delta, jnp.where(onehot, 0.0, delta)], [layout - 1, rows],
                constraints,
            )  # fmt: skip
            new = jnp.where(taken[layout - 1][:, None], by_group, by_row)
        else:
            ((new, _),) = _backtrack(nominal, commands, [delta], [rows], constraints)
        new_moved = moved + jnp.mean(jnp.any(new != commands, axis=-1))
        out = (new, opt_state, new_moved)
        return jax.tree.map(lambda a, b: jnp.where(active, a, b), out, carry), scaled

    (commands, opt_state, moved), trace = jax.lax.scan(
        step, (commands, opt_state, jnp.zeros(())), jnp.arange(chunk) < steps
    )
    return commands, opt_state, trace, moved


def design(
    key: Array,
    nominal: Geometry,
    configurations: int,
    *,
    method: str = "per-leg",
    objective: str = "a-opt",
    constraints: DesignConstraints = DesignConstraints(),
    noise: NoiseModel | None = None,
    restarts: int = 8,
    steps: int = 300,
    learning_rate: float = 0.01,
    progress: bool = False,
) -> DesignResult:
    """Design a calibration plan by gradient descent (Adam, cosine-decayed step) from
    `restarts` random feasible starts, vmapped; the best feasible result is kept.

    Args:
        key: PRNG key (the result is deterministic for a given key).
        nominal: the nominal geometry the plan is designed on.
        configurations: M, configurations per leg group (per-leg) or `6 M` free ones (joint).
        method: `"per-leg"` (the paper's) or `"joint"`, the identification the plan feeds.
        objective: one of `OBJECTIVES` (see `objective_values`).
        constraints: stroke, cone, tilt and FK-condition limits with margins.
        noise: device pose noise (standard deviations) for the error objectives and the
            joint weighting; default Table II type V.
        restarts: random feasible starts, optimised at once (vmapped); the best is kept.
        steps: Adam steps a restart.
        learning_rate: Adam's first step, metres of leg length (cosine-decayed).
        progress: show a progress bar.

    Conventions:
        - Frame: The nominal's: `b_i` in {B}, `p_i` in {P}; commands are readings.
        - Units: Metres (plan, steps), radians (limits).
        - Shape: A `Plan` of `commands (n, 6)`, n = 6 M rows.
        - Paper: Lemma 1's minimum of 7 configurations a leg; configuration selection is beyond the
          paper (section 3.2 calls it open).
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: {objective!r} is not one of {', '.join(OBJECTIVES)}")
    minimum = 7 if method == "per-leg" else 2
    if configurations < minimum:
        raise ValueError(
            f"configurations: {configurations} is too few for the {method} method "
            f"(at least {minimum})"
        )
    if restarts < 1 or steps < 1:
        raise ValueError("restarts and steps must be at least 1")
    nominal = as_float64(nominal)
    noise = noise or noise_v()
    layout = plan_layout(method, configurations)
    layout_key = tuple(int(i) for i in layout)
    k_verify, k_starts = jax.random.split(key)
    sensitivity = verification_sensitivity(
        nominal, verification_poses(k_verify, nominal, constraints)
    )
    starts = np.stack([
        random_plan(k, nominal, configurations, method, constraints).commands
        for k in jax.random.split(k_starts, restarts)
    ])  # fmt: skip
    commands = jnp.asarray(starts)
    opt_state = jax.vmap(_optimizer(learning_rate, steps).init)(commands)
    chunk = min(steps, 25)

    def run(commands, opt_state, n):
        return jax.vmap(
            lambda c, o: _run_chunk(
                c,
                o,
                nominal,
                noise,
                sensitivity,
                layout_key,
                method,
                objective,
                constraints,
                learning_rate,
                steps,
                chunk,
                n,
            )  # fmt: skip
        )(commands, opt_state)

    trace, moved, done = [], np.zeros(restarts), 0
    with tqdm(total=steps, desc="design", unit="step", disable=not progress) as bar:
        while done < steps:
            n = min(chunk, steps - done)
            commands, opt_state, values, m = run(commands, opt_state, n)
            trace.append(np.asarray(values).T[:n])
            moved += np.asarray(m)
            done += n
            bar.update(n)
    # the final objective of each restart through the one compiled `_values_jit` (also used
    # for the reported values), not a second, vmapped program
    final = np.array([float(_scaled(objective, _values_dict(
        nominal, c, layout_key, method, noise, sensitivity)[objective])) for c in commands])
    trace = np.concatenate(trace + [final[None]], axis=0)
    # the random starts' compiled feasibility shape: no second compile
    rows_ok = _feasible_rows(nominal, np.asarray(commands).reshape(-1, 6), constraints)
    rows_ok = rows_ok.reshape(restarts, -1)
    score = np.where(rows_ok.all(axis=1) & np.isfinite(final), final, np.inf)
    if not np.isfinite(score).any():
        raise RuntimeError("no restart ended feasible (a bug: every iterate stays feasible)")
    best = int(np.argmin(score))
    plan = Plan(commands=np.asarray(commands[best]), fixed_leg=layout)
    values = _values_dict(nominal, plan.commands, layout_key, method, noise, sensitivity)
    start_values = _values_dict(nominal, starts[best], layout_key, method, noise, sensitivity)
    return DesignResult(
        plan=plan,
        objective=values[objective],
        start_objective=start_values[objective],
        values=values,
        start_values=start_values,
        trace=trace,
        restart=best,
        feasible_share=moved / steps,
    )


@functools.partial(jax.jit, static_argnames=("layout_key", "method"))
def _values_jit(commands, nominal, layout_key, method, noise, sensitivity):
    return objective_values(nominal, commands, np.asarray(layout_key), method, noise,
                            sensitivity)  # fmt: skip


def _values_dict(nominal, commands, layout_key, method, noise, sensitivity):
    v = _values_jit(jnp.asarray(commands), nominal, layout_key, method, noise, sensitivity)
    return {k: float(x) for k, x in v.items()}


# --- Monte Carlo evaluation of a plan ---------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("method", "configurations"))
def _plan_trials(keys, nominal, commands, method, configurations, noise_half_widths,
                 perturbation):  # fmt: skip
    """Per trial (one key each, one plan `commands (T, n, 6)` each): perturb the nominal into
    a true platform, measure the plan on it (FK, Table II-style uniform noise), identify by
    `method` from the nominal and return the RMS error over the 42 `[b, p, Δl]` and the
    share of planned rows the true platform reached."""
    x_nom = jnp.concatenate([leg_parameters(nominal), nominal.offsets[:, None]], -1)

    def one(key, commands):
        k_truth, k_noise = jax.random.split(key)
        truth = perturb_geometry(k_truth, nominal, perturbation[0], perturbation[1])
        rot, trans, reached = measure_commands(k_noise, truth, commands, noise_half_widths)
        mask = reached.astype(jnp.float64)
        if method == "per-leg":
            m = configurations
            rows = commands.reshape(6, m, 6)
            fixed = rows[jnp.arange(6), :, jnp.arange(6)]  # (6, m) group i's leg i
            x, offsets, _ = identify_legs(
                x_nom[:, :6], rot.reshape(6, m, 3, 3), trans.reshape(6, m, 3),
                mask.reshape(6, m), fixed,
            )  # fmt: skip
            x = jnp.concatenate([x, offsets[:, None]], -1)
        else:
            x = identify_joint(x_nom, rot, trans, commands, mask)[0]
        x_true = jnp.concatenate([leg_parameters(truth), truth.offsets[:, None]], -1)
        return jnp.sqrt(jnp.mean((x - x_true) ** 2)), jnp.mean(mask)

    return jax.vmap(one)(keys, commands)


def plan_parameter_errors(
    key: Array,
    nominal: Geometry,
    commands: Array,
    method: str,
    *,
    noise: str | tuple[float, float] = "V",
    perturbation: tuple[float, float] = (0.03, 0.01),
    chunk: int = 250,
) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo of calibrating with plans: `commands (T, n, 6)`, one plan per trial
    (repeat one plan for a fixed design, or draw a random plan per trial). Each trial draws
    a true platform (`perturbation` = joint and offset half-widths, m), measures the plan on
    it with Table II `noise` and identifies by `method` from the nominal. Returns per trial
    the RMS error over the 42 identified `[b, p, Δl]` (m) and the share of rows reached."""
    nominal = as_float64(nominal)
    commands = np.asarray(commands, np.float64)
    trials, n = commands.shape[:2]
    configurations = n // 6
    widths = noise_half_widths(noise)
    keys = jax.random.split(key, trials)
    errors, reached = [], []
    for start in range(0, trials, chunk):
        e, r = _plan_trials(
            keys[start : start + chunk], nominal, jnp.asarray(commands[start : start + chunk]),
            method, configurations, widths, perturbation,
        )  # fmt: skip
        errors.append(np.asarray(e))
        reached.append(np.asarray(r))
    return np.concatenate(errors), np.concatenate(reached)


def compare_with_random(
    key: Array,
    nominal: Geometry,
    configurations: int,
    *,
    method: str = "per-leg",
    objective: str = "a-opt",
    constraints: DesignConstraints = DesignConstraints(),
    trials: int = 1000,
    noise: str = "V",
    perturbation: tuple[float, float] = (0.002, 0.002),
    restarts: int = 8,
    steps: int = 300,
    progress: bool = False,
) -> dict:
    """Design a plan, then Monte Carlo it against uniformly random feasible plans with the
    same configuration count and constraints (a fresh random plan per trial): per trial a
    true platform (`perturbation`, m), Table II `noise`, identification by `method`.

    Returns the designed result, the per-trial RMS parameter errors of both, and summary
    numbers: RMS over trials (trials whose identification failed are counted and left out),
    the ratio random / designed, medians, and the share of planned rows reached."""
    k_design, k_random, k_mc = jax.random.split(key, 3)
    result = design(k_design, nominal, configurations, method=method, objective=objective,
                    constraints=constraints, restarts=restarts, steps=steps,
                    progress=progress)  # fmt: skip
    random = random_plans(k_random, nominal, configurations, method, constraints, trials)
    designed = np.broadcast_to(result.plan.commands, (trials,) + result.plan.commands.shape)
    err_d, reach_d = plan_parameter_errors(k_mc, nominal, designed, method, noise=noise,
                                           perturbation=perturbation)  # fmt: skip
    err_r, reach_r = plan_parameter_errors(k_mc, nominal, random, method, noise=noise,
                                           perturbation=perturbation)  # fmt: skip

    def rms(e):
        ok = np.isfinite(e)
        return float(np.sqrt(np.mean(e[ok] ** 2))), int((~ok).sum())

    (rms_d, failed_d), (rms_r, failed_r) = rms(err_d), rms(err_r)
    validity = {}
    if constraints.robust_m > 0:  # the margin, checked on random platforms within it
        k_valid = jax.random.fold_in(key, 5)
        v_d = plan_validity(k_valid, nominal, jnp.asarray(result.plan.commands), constraints)
        v_r = plan_validity(k_valid, nominal, jnp.asarray(random[0]), constraints)
        validity = {
            "margin_m": constraints.robust_m,
            "designed_rows_valid_home": float(np.mean(v_d["home"])),
            "designed_rows_valid_continued": float(np.mean(v_d["continued"])),
            "designed_worst_row_valid": float(np.min(np.mean(v_d["home"], axis=0))),
            "random_rows_valid_home": float(np.mean(v_r["home"])),
        }
    return {
        "result": result,
        "designed_errors": err_d,
        "random_errors": err_r,
        "summary": {
            "method": method,
            "objective": objective,
            "configurations": int(len(result.plan.fixed_leg)),
            "trials": trials,
            "noise": noise,
            "perturbation_m": list(perturbation),
            "designed_rms_m": rms_d,
            "random_rms_m": rms_r,
            "ratio": rms_r / rms_d,
            "designed_median_m": float(np.nanmedian(err_d)),
            "random_median_m": float(np.nanmedian(err_r)),
            "designed_failed_trials": failed_d,
            "random_failed_trials": failed_r,
            "designed_rows_reached": float(reach_d.mean()),
            "random_rows_reached": float(reach_r.mean()),
            "predicted_designed_rms_m": result.values["a-opt"],
            "predicted_start_rms_m": result.start_values["a-opt"],
            **validity,
        },
    }
