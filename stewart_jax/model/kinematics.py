"""Inverse and forward kinematics (problems 1, 2 and 4 of Zhuang & Roth 1993).

Conventions: `R` maps plate-frame vectors into the base frame, so a plate joint is at
`R p_i + t` in {B}; the leg vector is `v_i = b_i - R p_i - t` and the actual leg length is
`||v_i|| = (1 + s_i) l_i0 + Δl_i` (eqs. 1-2, with the reading scale `s_i` of `Geometry`,
zero in the paper's model), where `l_i0` is the transducer reading ("length" or "command"
below). Metres and radians throughout.

Every public function is a single-instance function batched over leading dimensions with
`jax.vmap`, and jit-compiled.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..numerics.batching import pad_rows, padded_size, vmap_leading
from ..numerics.cache import ONE_SHOT
from ..numerics.linalg import cholesky_solve_unrolled
from ..numerics.store import stored_jit
from .geometry import Geometry, actual_lengths, as_float64, readings_of
from .rotations import matrix_to_quaternion


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WorkingMode:
    """The assembly mode a forward-kinematics solution must be in to count as valid.

    A Stewart platform has up to 40 assembly modes for one set of leg lengths; only the one
    the machine works in is physical. A pose is in the working mode when the plate origin is
    at least `min_height_m` above the base plane, the plate normal is tilted at most
    `max_tilt_rad` from the base normal, and every leg makes at most `max_joint_angle_rad`
    with the base normal at its base joint and with the plate normal at its plate joint.

    The defaults describe the mode itself, not a particular machine's hardware: plate above
    the base, tilt at most 45 degrees, and every leg on the inner side of both the base and
    the plate plane (joint angle below 90 degrees). They reject the mirrored and flipped
    modes and accept the paper's whole campaign (whose plate joints reach 80 degrees). Set
    the ball joints' real cone limits and the machine's tilt limit here.

    Conventions:
        - Frame: Heights and tilts against the base plane and normal of {B}; joint angles against
          the base normal at `b_i` and the plate normal of {P} at `p_i`.
        - Units: Metres (`min_height_m`), radians (`max_tilt_rad`, `max_joint_angle_rad`).
        - Shape: Scalars (traced: one compiled program serves every limit; a pytree of
          three leaves).
        - Paper: Problem 1's assembly modes; not in the paper's equations.
    """

    min_height_m: float = 0.0
    max_tilt_rad: float = math.radians(45.0)
    max_joint_angle_rad: float = math.radians(90.0)

    def __post_init__(self):
        # numbers as Python floats (weakly typed in a program), so that every limit given
        # as a number, numpy's included, shares one compiled program (traced values pass)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (int, float, np.integer, np.floating)):
                object.__setattr__(self, f.name, float(value))


# No working-mode test at all: for FK continued from a known (measured) pose, in any frame
# (e.g. a tracker frame whose z-axis is not the base normal).
ANY_MODE = WorkingMode(min_height_m=-math.inf, max_tilt_rad=math.pi, max_joint_angle_rad=math.pi)
"""A `WorkingMode` that accepts every solution.

Conventions:
    - Frame: None: no working-mode test at all, for FK continued from a known pose in any frame (a
      tracker frame whose z-axis is not the base normal).
    - Units: Metres and radians (its limits are -inf m, pi rad, pi rad).
    - Shape: Scalar limits (a `WorkingMode`).
    - Paper: Not in the paper.
"""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ForwardKinematics:
    """Result of `forward_kinematics`, each field with the leg sets' batch shape `...`.

    Attributes:
        rotation: `(..., 3, 3)` plate orientation R ({P} -> {B}); NaN where not `valid`.
        translation: `(..., 3)` plate origin t in {B}, metres; NaN where not `valid`.
        converged: `(...,)` the Newton solve met the tolerance.
        valid: `(...,)` converged and in the working mode (see `WorkingMode`).
        residual: `(...,)` max over legs of | ||v_i|| - ((1 + s_i) l_i0 + Δl_i) |, metres.
        iterations: `(...,)` Newton iterations used.

    Conventions:
        - Frame: R maps {P} to {B}; t is the plate origin in {B}.
        - Units: Metres (translation, residual), radians implied by R.
        - Shape: `rotation (..., 3, 3)`, `translation (..., 3)`, flags and counts `(...,)`.
        - Paper: Problem 1, solving eq. (2).
    """

    rotation: Array
    translation: Array
    converged: Array
    valid: Array
    residual: Array
    iterations: Array


def _leg_vectors(geometry: Geometry, rotation: Array, translation: Array) -> Array:
    """`(6, 3)` leg vectors `v_i = b_i - R p_i - t` in {B} (eq. 1)."""
    return geometry.base - geometry.plate @ rotation.T - translation


def _inverse_kinematics(geometry: Geometry, rotation: Array, translation: Array) -> Array:
    lengths = jnp.linalg.norm(_leg_vectors(geometry, rotation, translation), axis=-1)
    return readings_of(geometry, lengths)


@functools.partial(jax.jit, inline=True)
def inverse_kinematics(geometry: Geometry, rotation: Array, translation: Array) -> Array:
    """Transducer readings `l_i0` that put the plate at pose (R, t) (problems 2 and 4).

    Closed form from eq. (2): `l_i0 = (||b_i - R p_i - t|| - Δl_i) / (1 + s_i)`. With an identified
    geometry this is the accuracy compensation of problem 4.

    Args:
        geometry: platform parameters.
        rotation: `(..., 3, 3)` R, {P} -> {B}.
        translation: `(..., 3)` t in {B}, metres.
    Returns:
        `(..., 6)` leg commands, metres.

    Conventions:
        - Frame: R maps {P} to {B}; t in {B}.
        - Units: Metres.
        - Shape: `rotation (..., 3, 3)`, `translation (..., 3)` -> `(..., 6)`.
        - Paper: Problems 2 and 4, eq. (2) in closed form.
    """
    geometry = as_float64(geometry)
    return vmap_leading(_inverse_kinematics, (2, 1))(geometry, rotation, translation)


def compensate(geometry: Geometry, rotation: Array, translation: Array) -> Array:
    """Accuracy compensation (problem 4): leg commands that reach the desired pose (R, t)
    under the identified `geometry`. Identical to `inverse_kinematics` (as the paper notes).

    Conventions:
        - Frame: R maps {P} to {B}, t in {B}.
        - Units: Metres.
        - Shape: `rotation (..., 3, 3)`, `translation (..., 3)` -> `(..., 6)`.
        - Paper: Problem 4 (closed form from eq. (2)).
    """
    return inverse_kinematics(geometry, rotation, translation)


def home_pose(geometry: Geometry, lengths: Array) -> tuple[Array, Array]:
    """A starting pose for FK: R = I, plate origin on the base z-axis, at the height whose
    mean squared leg length matches the actual lengths `(1 + scale) lengths + offsets` (6,)."""
    actual = actual_lengths(geometry, lengths)
    d = geometry.base - geometry.plate
    horizontal = jnp.mean(jnp.sum(d[:, :2] ** 2, axis=-1))
    height = jnp.mean(d[:, 2]) + jnp.sqrt(jnp.maximum(jnp.mean(actual**2) - horizontal, 1e-6))
    return jnp.eye(3), jnp.array([0.0, 0.0, 1.0]) * height


def _fk_residual_and_jacobian(geometry, rotation, translation, actual):
    """Residual `||v_i|| - L_i` (6,) and its Jacobian (6, 6) with respect to a local
    rotation-vector increment δ (R <- exp(δ) R) and a translation increment."""
    a = geometry.plate @ rotation.T  # R p_i in {B}
    v = geometry.base - a - translation
    norm = jnp.linalg.norm(v, axis=-1)
    u = v / norm[:, None]
    jac = -jnp.concatenate([jnp.cross(a, u), u], axis=-1)
    return norm - actual, jac


def fk_jacobian(geometry: Geometry, rotation: Array, translation: Array) -> Array:
    """`(6, 6)` Jacobian of the leg lengths `||v_i||` at pose (R, t) with respect to a local
    rotation-vector increment δ (`R <- exp(δ) R`, rad) and a translation increment (m) in {B}:
    row i is `-[R p_i × u_i, u_i]`, `u_i` the unit leg vector. Singular where the platform is."""
    return _fk_residual_and_jacobian(geometry, rotation, translation, jnp.zeros(6))[1]


def in_working_mode(geometry: Geometry, rotation: Array, translation: Array, mode: WorkingMode):
    """Whether pose (R, t) is in the working mode `mode` (single instance)."""
    z_plate = rotation[:, 2]
    tilt_ok = z_plate[2] >= jnp.cos(mode.max_tilt_rad)
    v = _leg_vectors(geometry, rotation, translation)
    leg_dir = -v / jnp.linalg.norm(v, axis=-1, keepdims=True)  # base joint -> plate joint
    cos_limit = jnp.cos(mode.max_joint_angle_rad)
    base_ok = jnp.all(leg_dir[:, 2] >= cos_limit)
    plate_ok = jnp.all(leg_dir @ z_plate >= cos_limit)
    height_ok = translation[2] >= mode.min_height_m
    return tilt_ok & base_ok & plate_ok & height_ok


FK_POOL = 1024  # forward_kinematics solves larger (N, 6) batches in a pool of this many slots
MAX_ROTATION_STEP_RAD = 0.3  # Newton step caps: damping far from the solution
MAX_TRANSLATION_STEP_M = 0.3


def largest_residual(r: Array) -> Array:
    """The largest `|r|`, infinite if one is not finite (XLA's CPU max drops NaN: a NaN
    reading would otherwise meet every tolerance)."""
    return jnp.where(jnp.all(jnp.isfinite(r)), jnp.max(jnp.abs(r)), jnp.inf)


def _capped(step):
    """Scale a (δ_rotation, δ_translation) step `(6, ...)` so neither part exceeds its cap
    (trailing axes: independent steps)."""
    return jnp.minimum(
        1.0,
        jnp.minimum(
            MAX_ROTATION_STEP_RAD / (jnp.linalg.norm(step[:3], axis=0) + 1e-300),
            MAX_TRANSLATION_STEP_M / (jnp.linalg.norm(step[3:], axis=0) + 1e-300),
        ),
    )


def _quaternion_matrix(q):
    w, x, y, z = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _scalar_residual_jacobian(base, plate, actual, q, t):
    """`_fk_residual_and_jacobian` in scalar form, the six legs side by side: `base` and
    `plate` are three `(6,)` coordinate arrays each, `actual` `(6,)`; returns the residuals
    `(6,)` and the Jacobian's six columns, `(6,)` each (one entry a leg). Each operation
    covers the six legs at once: under `vmap` a `(..., 6)` elementwise loop, and a sixth of
    the operations of one scalar a leg: FK compiles in 0.6-0.8x the time, and runs 0.8-1.4x
    as long alone, the study's sampler 0.8-0.9x (benchmarks/fk_compile_results.md)."""
    rot = _quaternion_matrix(q)
    a = [rot[k][0] * plate[0] + rot[k][1] * plate[1] + rot[k][2] * plate[2] for k in range(3)]
    v = [base[k] - a[k] - t[k] for k in range(3)]
    norm = jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    u = [vk / norm for vk in v]
    cross = [a[1] * u[2] - a[2] * u[1], a[2] * u[0] - a[0] * u[2], a[0] * u[1] - a[1] * u[0]]
    return norm - actual, [-c for c in cross] + [-uk for uk in u]


def _newton_update(q, t, r, jac, bad, done):
    """The Newton step from the residuals `r` `(6,)` and Jacobian columns `jac` (six `(6,)`)
    at `(q, t)` (scalars): `(q, t, bad)` after it. A done (converged) or bad solve takes no
    step; a non-finite step makes it bad (and it takes none). Trailing axes on every input
    (`(6, n)` legs, `(n,)` scalars) are independent solves side by side."""
    # the normal equations on one scalar a leg: sums of the legs' slices (a reduction over
    # the legs' axis of 6 ran the solve 1.5-2x slower)
    rows = [[jac[c][k] for c in range(6)] for k in range(6)]
    a = {(i, j): sum(row[i] * row[j] for row in rows) for i in range(6) for j in range(i + 1)}
    g = [-sum(row[i] * r[k] for k, row in enumerate(rows)) for i in range(6)]
    step = jnp.stack(cholesky_solve_unrolled(a, g))
    step = step * _capped(step)
    bad = bad | (~done & ~jnp.all(jnp.isfinite(step), axis=0))
    step = jnp.where(bad | done, 0.0, step)
    theta2 = step[0] ** 2 + step[1] ** 2 + step[2] ** 2
    small = theta2 < 1e-12
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    c = jnp.where(small, 1.0 - theta2 / 8.0, jnp.cos(0.5 * theta))
    sn = jnp.where(small, 0.5 - theta2 / 48.0, jnp.sin(0.5 * theta) / theta)
    hx, hy, hz = sn * step[0], sn * step[1], sn * step[2]
    w, x, y, z = q
    q = (  # exp(step) on the left: (c, h) ⊗ q
        c * w - hx * x - hy * y - hz * z,
        c * x + hx * w + hy * z - hz * y,
        c * y - hx * z + hy * w + hz * x,
        c * z + hx * y - hy * x + hz * w,
    )
    inv = 1.0 / jnp.sqrt(sum(qk * qk for qk in q))
    q = tuple(qk * inv for qk in q)
    t = tuple(t[k] + step[3 + k] for k in range(3))
    return q, t, bad


def _evaluated(base, plate, actual, q, t, tolerance_m):
    """`(r, jac, res, done)` at `(q, t)`: residuals, Jacobian columns (`(6,)` each), the
    largest residual (`largest_residual`), its tolerance met."""
    r, jac = _scalar_residual_jacobian(base, plate, actual, q, t)
    res = largest_residual(r)
    return r, jac, res, res <= tolerance_m


def _scalars(geometry):
    """The joint centres as three `(6,)` coordinate arrays each: `(base, plate)`."""
    return ([geometry.base[:, k] for k in range(3)], [geometry.plate[:, k] for k in range(3)])


def _newton_scalar_form(geometry, actual, rotation0, translation0, max_iterations, tolerance_m):
    """The fast Newton solver: the iterates of `implicit._newton_matrix_form`, on scalars.

    The square Newton step `J⁻¹ r` is computed as `(JᵀJ)⁻¹ Jᵀ r` by an unrolled Cholesky
    (equal for a non-singular J; the FK Jacobian's condition number is about 10 in the working
    mode, so squaring it costs nothing in float64), and the rotation is carried as a unit
    quaternion updated by the exact exponential of the step. Every operation is on scalars
    or on the six legs' `(6,)` arrays, so `vmap` turns the solve into long elementwise loops
    that XLA vectorises (about 10x the matrix form on a CPU). The residual and Jacobian of a
    pose are computed once, carried into the step that uses them: a solve of k steps
    evaluates k + 1 poses and takes k steps. Under `vmap` the loop ends when every solve of
    the batch is done; `_newton_pool` ends each solve's own.
    """
    base, plate = _scalars(geometry)
    q0 = matrix_to_quaternion(rotation0)
    q0 = tuple(q0[k] for k in range(4))
    t0 = tuple(translation0[k] for k in range(3))
    r0, jac0, res0, done0 = _evaluated(base, plate, actual, q0, t0, tolerance_m)

    def cond(state):
        *_, it, bad, done = state
        return (it < max_iterations) & ~done & ~bad

    def body(state):  # the step from the carried evaluation, then the new pose's
        q, t, r, jac, res, it, bad, _ = state
        q1, t1, bad1 = _newton_update(q, t, r, jac, bad, jnp.asarray(False))
        r1, jac1, res1, done1 = _evaluated(base, plate, actual, q1, t1, tolerance_m)
        # a bad (non-finite) step stays where it was; it counts as an iteration
        kept = jax.tree.map(lambda a, b: jnp.where(bad1, b, a), (q1, t1, r1, jac1, res1),
                            (q, t, r, jac, res))  # fmt: skip
        return (*kept, it + 1, bad1, done1)

    # the counter and the flag start batched wherever the pose is (under `vmap`): the loop's
    # batching then settles in one pass over its body instead of three (tracing time only;
    # XLA folds both back to constants)
    it0, bad0 = jnp.where(done0, 0, 0), done0 & False
    init = (q0, t0, r0, jac0, res0, it0, bad0, done0)
    q, t, _, _, res, it, bad, _ = jax.lax.while_loop(cond, body, init)
    rotation = jnp.stack([jnp.stack(row) for row in _quaternion_matrix(q)])
    return rotation, jnp.stack(t), it, res, ~bad


def _newton_pool(geometry, actual, rotation0, translation0, max_iterations, tolerance_m, pool):
    """`_newton_scalar_form` for `(n, 6)` actual lengths (one geometry), each solve ending
    at its own end: `pool` slots iterate at once, and a slot whose solve is done (converged,
    non-finite, or out of iterations) takes the next unsolved one, so a batch costs its
    solves' own iterations rather than its slowest solve's for every solve. The same
    iterates per solve as `_newton_scalar_form` (the same step, elementwise). Each
    iteration evaluates every slot's pose (a solve's first, or the one its last step
    reached), ends and refills the slots whose solve is done, and steps the others. Returns
    `_newton_scalar_form`'s outputs with a leading `(n,)`."""
    n = actual.shape[0]
    slots = min(pool, n)
    base, plate = _scalars(geometry)
    q0 = jax.vmap(matrix_to_quaternion)(rotation0)

    def evaluate(a, q, t):
        r, jac, res, done = _evaluated(base, plate, a, tuple(q), tuple(t), tolerance_m)
        return r, jnp.stack(jac), res, done

    def update(q, t, r, jac, bad, done):
        q, t, bad = _newton_update(tuple(q), tuple(t), r, list(jac), bad, done)
        return jnp.stack(q), jnp.stack(t), bad

    def body(state):
        idx, nxt, q, t, it, bad, out_q, out_t, out_it, out_bad, out_res = state
        active = idx < n
        a = actual[jnp.minimum(idx, n - 1)]
        r, jac, res, done = jax.vmap(evaluate)(a, q, t)
        end = active & (done | bad | (it >= max_iterations))
        at = jnp.where(end, idx, n)  # out of range: dropped
        out_q = out_q.at[at].set(q, mode="drop")
        out_t = out_t.at[at].set(t, mode="drop")
        out_it = out_it.at[at].set(it, mode="drop")
        out_bad = out_bad.at[at].set(bad, mode="drop")
        out_res = out_res.at[at].set(res, mode="drop")
        # the others step; a slot whose step is bad stays where it was, and ends next time
        q1, t1, bad1 = jax.vmap(update)(q, t, r, jac, bad, end)
        stepped = ~end & ~bad1
        q = jnp.where(stepped[:, None], q1, q)
        t = jnp.where(stepped[:, None], t1, t)
        it = jnp.where(end, it, it + 1)  # a bad step counts, as in the scalar form
        bad = bad | (~end & bad1)
        # refill the ended slots with the next solves, in slot order
        new = nxt + jnp.cumsum(end) - 1
        idx = jnp.where(end, jnp.where(new < n, new, n), idx)
        nxt = nxt + jnp.sum(end)
        take = jnp.minimum(idx, n - 1)
        q = jnp.where(end[:, None], q0[take], q)
        t = jnp.where(end[:, None], translation0[take], t)
        it = jnp.where(end, 0, it)
        bad = jnp.where(end, False, bad)
        return idx, nxt, q, t, it, bad, out_q, out_t, out_it, out_bad, out_res

    def cond(state):
        return jnp.any(state[0] < n)

    idx = jnp.arange(slots)
    init = (
        idx, jnp.asarray(slots), q0[:slots], translation0[:slots], jnp.zeros(slots, int),
        jnp.zeros(slots, bool), jnp.zeros((n, 4)), jnp.zeros((n, 3)), jnp.zeros(n, int),
        jnp.zeros(n, bool), jnp.zeros(n),
    )  # fmt: skip
    *_, q, t, it, bad, res = jax.lax.while_loop(cond, body, init)
    rotation = jax.vmap(lambda q: jnp.stack([jnp.stack(row) for row in
                                             _quaternion_matrix(tuple(q))]))(q)  # fmt: skip
    return rotation, t, it, res, ~bad


def _forward_kinematics(
    geometry, lengths, rotation0, translation0, mode, max_iterations, tolerance_m
):
    actual = actual_lengths(geometry, lengths)
    solved = _newton_scalar_form(geometry, actual, rotation0, translation0, max_iterations,
                                 tolerance_m)  # fmt: skip
    return _result(geometry, *solved, mode, tolerance_m)


def _result(geometry, rotation, translation, it, res, finite, mode, tolerance_m):
    converged = (res <= tolerance_m) & finite & jnp.all(jnp.isfinite(rotation))
    valid = converged & in_working_mode(geometry, rotation, translation, mode)
    nan = jnp.nan
    return ForwardKinematics(
        rotation=jnp.where(valid, rotation, nan),
        translation=jnp.where(valid, translation, nan),
        converged=converged,
        valid=valid,
        residual=res,
        iterations=it,
    )


def _pooled_forward_kinematics(geometry, lengths, rotation0, translation0, mode,
                               max_iterations, tolerance_m, pool):  # fmt: skip
    """`_forward_kinematics` of `(n, 6)` lengths by `_newton_pool`."""
    actual = jax.vmap(lambda x: actual_lengths(geometry, x))(lengths)
    solved = _newton_pool(geometry, actual, rotation0, translation0, max_iterations,
                          tolerance_m, pool)  # fmt: skip
    return jax.vmap(lambda *a: _result(geometry, *a, mode, tolerance_m))(*solved)


@functools.partial(jax.jit, static_argnames=("max_iterations", "tolerance_m"), inline=True)
def forward_kinematics(
    geometry: Geometry,
    lengths: Array,
    initial: tuple[Array, Array] | None = None,
    *,
    mode: WorkingMode = WorkingMode(),
    max_iterations: int = 20,
    tolerance_m: float = 1e-13,
) -> ForwardKinematics:
    """Plate pose from transducer readings (problem 1), by damped Newton iteration.

    Solves the six equations `||b_i - R p_i - t|| = (1 + s_i) l_i0 + Δl_i` (eq. 2) for
    (R, t). The
    rotation is updated multiplicatively, `R <- exp(δ) R` with a rotation vector δ: the
    unknown is minimal (6 equations, 6 unknowns, a square Newton system), has no gimbal-lock
    singularity, and R stays exactly orthogonal. Steps are capped at 0.3 rad / 0.3 m.

    Args:
        geometry: platform parameters.
        lengths: `(..., 6)` transducer readings `l_i0`, metres.
        initial: optional `(rotation (..., 3, 3), translation (..., 3))` start; continuation
            from a nearby known pose keeps the solve on its assembly branch. Default: the
            home pose of `home_pose` (R = I, plate above the base).
        mode: the working mode a solution must be in to be `valid`.
        max_iterations: Newton iteration limit.
        tolerance_m: convergence when every leg-length residual is at most this.
    Returns:
        `ForwardKinematics`; poses are NaN where a leg set has no valid solution.

    Conventions:
        - Frame: R maps {P} to {B}; t in {B}.
        - Units: Metres.
        - Shape: `lengths (..., 6)` -> `rotation (..., 3, 3)`, `translation (..., 3)`.
        - Paper: Problem 1, eq. (2).
    """
    geometry = as_float64(geometry)
    lengths = jnp.asarray(lengths, jnp.float64)
    if lengths.shape[-1:] != (6,):
        raise ValueError(f"lengths must have shape (..., 6), got {lengths.shape}")
    if initial is None:
        rotation0, translation0 = vmap_leading(home_pose, (1,))(geometry, lengths)
    else:
        rotation0, translation0 = initial
    solve = functools.partial(
        _forward_kinematics, mode=mode, max_iterations=max_iterations, tolerance_m=tolerance_m
    )
    if lengths.ndim == 2 and lengths.shape[0] > FK_POOL:
        # a pool of FK_POOL solves: each slot takes the next solve when its own is done
        return _pooled_forward_kinematics(geometry, lengths, rotation0, translation0, mode,
                                          max_iterations, tolerance_m, FK_POOL)  # fmt: skip
    return vmap_leading(solve, (1, 2, 1))(geometry, lengths, rotation0, translation0)


# `forward_kinematics` as a top-level program of its own: through the exported-program
# store, compiled for a few runs (`cache.ONE_SHOT`)
_forward_kinematics_program = stored_jit(
    forward_kinematics, static_argnames=("max_iterations", "tolerance_m"),
    compiler_options=ONE_SHOT,
)  # fmt: skip


def forward_kinematics_once(geometry, lengths, initial=None, **options) -> ForwardKinematics:
    """`forward_kinematics` called outside any other program (a calibration's initial frame,
    the output-error fit's FK of every row), as a program of its own: rows `(n, 6)` are
    padded to `padded_size(n)` (copies of the last row), so that campaigns of nearby sizes
    share one compiled program; the result has the `n` rows, as numpy arrays."""
    if isinstance(lengths, jax.core.Tracer) or np.ndim(lengths) != 2 or not len(lengths):
        return _forward_kinematics_program(geometry, lengths, initial, **options)
    n = len(lengths)
    size = padded_size(n)
    initial = None if initial is None else pad_rows(initial, size)
    fk = _forward_kinematics_program(geometry, pad_rows(lengths, size), initial, **options)
    return jax.tree.map(lambda a: np.asarray(a)[:n], fk)
