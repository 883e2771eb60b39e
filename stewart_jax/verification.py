"""Verification of a calibration (section 4.2): pose errors between two geometries.

For each set of leg commands, FK under a reference geometry (the truth, in simulation) and
under the geometry being checked; the position error is the distance between the two plate
origins (metres), the orientation error the angle of the relative rotation (radians).
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import Array

from .batching import vmap_leading
from .geometry import Geometry
from .kinematics import ANY_MODE, WorkingMode, forward_kinematics
from .rotations import rotation_angle


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PoseErrors:
    """Per-command pose errors, each with the commands' batch shape `(...,)`.

    Attributes:
        position_m: `||t_ref - t||`, metres; NaN where not `valid`.
        rotation_rad: angle of `R_refᵀ R`, radians; NaN where not `valid`.
        valid: FK had a valid solution under both geometries.
    """

    position_m: Array
    rotation_rad: Array
    valid: Array


def _pose_error(rotation, translation, valid, geometry, commands, mode):
    b = forward_kinematics(geometry, commands, mode=mode)
    ok = valid & b.valid
    position = jnp.linalg.norm(translation - b.translation)
    angle = rotation_angle(rotation.T @ b.rotation)
    return jnp.where(ok, position, jnp.nan), jnp.where(ok, angle, jnp.nan), ok


@functools.partial(jax.jit, static_argnames=("mode",))
def pose_errors_from(
    rotation: Array,
    translation: Array,
    geometry: Geometry,
    commands: Array,
    *,
    mode: WorkingMode = WorkingMode(),
) -> PoseErrors:
    """Pose errors of `geometry` against known reference poses `(rotation (..., 3, 3),
    translation (..., 3))` reached by `commands (..., 6)`; a NaN reference pose is invalid.
    FK under `geometry` starts from the home pose."""
    valid = jnp.all(jnp.isfinite(translation), axis=-1)
    fn = vmap_leading(lambda g, r, t, v, c: _pose_error(r, t, v > 0, g, c, mode), (2, 1, 0, 1))
    position, angle, ok = fn(geometry, rotation, translation, valid.astype(jnp.float64), commands)
    return PoseErrors(position_m=position, rotation_rad=angle, valid=ok)


@functools.partial(jax.jit, static_argnames=("mode",))
def pose_errors(
    reference: Geometry,
    geometry: Geometry,
    commands: Array,
    *,
    mode: WorkingMode = WorkingMode(),
) -> PoseErrors:
    """Pose errors of `geometry` against `reference` over leg commands `(..., 6)` (metres).

    Both FK solves start from the same home pose, so they stay on the same branch.
    """
    a = forward_kinematics(reference, commands, mode=mode)
    return pose_errors_from(a.rotation, a.translation, geometry, commands, mode=mode)


@jax.jit
def verification_residuals(
    geometry: Geometry, commands: Array, rotation: Array, translation: Array
) -> PoseErrors:
    """How far measured poses `(rotation (n, 3, 3), translation (n, 3))` are from where the
    calibrated `geometry` puts the plate for their leg commands `(n, 6)`: FK under
    `geometry` from each measured pose, then the position distance (m) and the angle of the
    relative rotation (rad). Frame-agnostic: geometry and poses must share a frame."""
    fk = forward_kinematics(
        geometry, commands, (rotation, translation), mode=ANY_MODE
    )  # continued from the measured pose
    position = jnp.linalg.norm(fk.translation - translation, axis=-1)
    angle = jax.vmap(rotation_angle)(jnp.swapaxes(rotation, -1, -2) @ fk.rotation)
    nan = jnp.nan
    return PoseErrors(
        position_m=jnp.where(fk.valid, position, nan),
        rotation_rad=jnp.where(fk.valid, angle, nan),
        valid=fk.valid,
    )
