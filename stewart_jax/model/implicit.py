"""Differentiable forward kinematics (problem 1 of Zhuang & Roth 1993, beyond the paper's
iteration): `implicit_forward_kinematics`, the pose with derivatives by the implicit
function theorem, solved by the matrix form of the Newton loop (`_newton_matrix_form`, the
readable reference that `kinematics`' scalar form is tested against).

Conventions as in `kinematics`: `R` maps {P} into {B}, `t` in {B}; metres and radians.
"""

import functools

import jax
import jax.numpy as jnp
from jax import Array

from .geometry import Geometry, actual_lengths, as_float64
from .kinematics import (
    WorkingMode,
    _capped,
    _fk_residual_and_jacobian,
    _inverse_kinematics,
    _result,
    home_pose,
    largest_residual,
)
from .rotations import skew, so3_exp


def _newton_matrix_form(geometry, actual, rotation0, translation0, max_iterations, tolerance_m):
    """The readable Newton solver: `δ = -J⁻¹ r`, `R <- exp(δ_rot) R`, `t <- t + δ_t`.

    The reference for `_newton_scalar_form`, which computes the same iterates (tested equal).
    Returns `(rotation, translation, iterations, residual, finite)`.
    """

    def cond(state):
        _, _, it, res, bad = state
        return (it < max_iterations) & (res > tolerance_m) & ~bad

    def body(state):
        rotation, translation, it, _, _ = state
        r, jac = _fk_residual_and_jacobian(geometry, rotation, translation, actual)
        step = -jnp.linalg.solve(jac, r)
        step = step * _capped(step)
        bad = ~jnp.all(jnp.isfinite(step))
        step = jnp.where(bad, 0.0, step)
        rotation = so3_exp(step[:3]) @ rotation
        translation = translation + step[3:]
        r, _ = _fk_residual_and_jacobian(geometry, rotation, translation, actual)
        return rotation, translation, it + 1, largest_residual(r), bad

    r0, _ = _fk_residual_and_jacobian(geometry, rotation0, translation0, actual)
    init = (rotation0, translation0, jnp.asarray(0), largest_residual(r0), jnp.asarray(False))
    rotation, translation, it, res, bad = jax.lax.while_loop(cond, body, init)
    return rotation, translation, it, res, ~bad


@jax.custom_jvp
def _implicit_pose(base, plate, offsets, scale, lengths, rotation0, translation0, mode):
    geometry = Geometry(base, plate, offsets, scale)
    # the matrix form: a few hundred HLO lines where the scalar form is thousands, for
    # programs that solve a few hundred poses (calibrations, design's objectives)
    actual = actual_lengths(geometry, lengths)
    solved = _newton_matrix_form(geometry, actual, rotation0, translation0, 20, 1e-13)
    fk = _result(geometry, *solved, mode, 1e-13)
    return fk.rotation, fk.translation


@_implicit_pose.defjvp
def _implicit_pose_jvp(primals, tangents):
    rotation, translation = _implicit_pose(*primals)
    # the start pose has no first-order effect, the working mode (traced) none at all
    theta, theta_dot = primals[:5], tangents[:5]

    def residual(dpose, base, plate, offsets, scale, lengths):  # eq. (2), zero at the solution
        r = so3_exp(dpose[:3]) @ rotation
        g = Geometry(base, plate, offsets, scale)
        return _inverse_kinematics(g, r, translation + dpose[3:]) - lengths

    zero = jnp.zeros(6)
    f_pose = jax.jacfwd(residual)(zero, *theta)
    _, f_dot = jax.jvp(lambda *th: residual(zero, *th), theta, theta_dot)
    d = -jnp.linalg.solve(f_pose, f_dot)  # implicit function theorem
    return (rotation, translation), (skew(d[:3]) @ rotation, d[3:])


@functools.partial(jax.jit, inline=True)
def implicit_forward_kinematics(
    geometry: Geometry,
    lengths: Array,
    initial: tuple[Array, Array] | None = None,
    *,
    mode: WorkingMode = WorkingMode(),
) -> tuple[Array, Array]:
    """Differentiable forward kinematics: the plate pose `(rotation (3, 3), translation (3,))`
    in {B} for one set of readings `lengths (6,)` (metres), as `forward_kinematics` solves it
    (from `initial`, default the home pose; `mode` as there), with derivatives (forward and
    reverse mode) with respect to `lengths` and every geometry field by the implicit function
    theorem: `dpose = -(∂F/∂pose)⁻¹ ∂F/∂θ dθ` for the leg equations `F = IK(pose) - lengths`
    (eq. 2; the rotation tangent is `[ω]× R`). The Newton loop itself is never
    differentiated, and the start pose has no derivative. NaN where the FK has no valid
    solution (then its derivatives are NaN too).

    Continuation: pass the pose of a nearby solution (for example, the nominal's FK at the
    same readings) as `initial` and `mode=ANY_MODE` to stay on its assembly branch in any
    frame.

    Conventions:
        - Frame: R maps {P} to {B}; t in {B}.
        - Units: Metres; derivatives in the units of pose over parameter.
        - Shape: `lengths (6,)` -> `rotation (3, 3)`, `translation (3,)`; vmap for batches.
        - Paper: Problem 1 (eq. (2)), differentiated by the implicit function theorem (beyond the
          paper).
    """
    geometry = as_float64(geometry)
    lengths = jnp.asarray(lengths, jnp.float64)
    if initial is None:
        rotation0, translation0 = home_pose(geometry, lengths)
    else:
        rotation0, translation0 = (jnp.asarray(a, jnp.float64) for a in initial)
    return _implicit_pose(
        geometry.base, geometry.plate, geometry.offsets, geometry.scale, lengths,
        rotation0, translation0, mode,
    )  # fmt: skip
