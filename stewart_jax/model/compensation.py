"""Accuracy compensation for a machine (problem 4): the leg commands for desired poses under
an identified geometry, with what a controller needs before it sends them.

The commands are the closed form of `inverse_kinematics` (the paper's problem 4): transducer
readings `l_i0 = (||b_i - R p_i - t|| - Δl_i) / (1 + s_i)`. Beside them: the strut lengths
`||b_i - R p_i - t||` (the joint coordinates of a controller whose kinematics hold only the
joint centres, such as LinuxCNC's genhexkins: the offsets and scales then live in its joint
settings), a stroke check of every reading, the working-mode check of the pose, and the
forward-kinematics round trip of the commands from the home pose, as the machine's own
controller would solve it: it must return the desired pose.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import Array

from ..numerics.batching import vmap_leading
from ..numerics.store import stored_jit
from .geometry import Geometry, as_float64, readings_of
from .kinematics import WorkingMode, _leg_vectors, forward_kinematics, in_working_mode
from .rotations import rotation_angle


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LegCommands:
    """Result of `leg_commands`, each field with the poses' batch shape `...`.

    Attributes:
        readings: `(..., 6)` the commands: transducer readings `l_i0`, metres.
        struts: `(..., 6)` strut lengths `||b_i - R p_i - t|| = (1 + s_i) l_i0 + Δl_i`,
            metres: a controller's joint coordinates when its kinematics hold only the
            joint centres.
        in_stroke: `(..., 6)` each reading within the stroke (all True without one).
        in_mode: `(...,)` the pose is in the working mode.
        round_trip_m: `(...,)` distance between the desired plate origin and the one the
            forward kinematics of `readings` gives from the home pose, metres.
        round_trip_rad: `(...,)` angle between the desired and the round trip's rotation.
        round_trip_converged: `(...,)` that forward kinematics converged in the mode.
        ok: `(...,)` every reading in the stroke, the pose in the mode and the round trip
            converged to the desired pose (within 1e-9 m and 1e-9 rad).

    Conventions:
        - Frame: The poses were in {B} (R maps {P} to {B}).
        - Units: Metres and radians.
        - Shape: Readings and struts `(..., 6)`; the flags and errors `(...,)`, `in_stroke`
          `(..., 6)`.
        - Paper: Problem 4 (the commands); the checks are beyond the paper.
    """

    readings: Array
    struts: Array
    in_stroke: Array
    in_mode: Array
    round_trip_m: Array
    round_trip_rad: Array
    round_trip_converged: Array
    ok: Array


ROUND_TRIP_TOLERANCE = 1e-9  # metres and radians: FK of the commands returns the pose


def _struts(geometry, rotation, translation):
    return jnp.linalg.norm(_leg_vectors(geometry, rotation, translation), axis=-1)


def _checks(geometry, rotation, translation, fk_rotation, fk_translation, mode):
    in_mode = in_working_mode(geometry, rotation, translation, mode)
    error_m = jnp.linalg.norm(fk_translation - translation)
    error_rad = rotation_angle(fk_rotation @ rotation.T)
    return in_mode, error_m, error_rad


@functools.partial(stored_jit, static_argnames=("mode",))
def leg_commands(
    geometry: Geometry,
    rotation: Array,
    translation: Array,
    stroke: tuple[float, float] | None = None,
    *,
    mode: WorkingMode = WorkingMode(),
) -> LegCommands:
    """The leg commands that put the plate at desired poses under `geometry` (problem 4),
    with the strut lengths, the stroke and working-mode checks and the FK round trip.

    Args:
        geometry: the identified platform (`calibrate`'s result).
        rotation: `(..., 3, 3)` desired R, {P} -> {B}.
        translation: `(..., 3)` desired t in {B}, metres.
        stroke: optional `(min, max)` of the readings, metres; without it no reading is out
            of stroke.
        mode: the working mode the pose and the round trip must be in.
    Returns:
        `LegCommands`.

    Conventions:
        - Frame: R maps {P} to {B}; t in {B}.
        - Units: Metres and radians.
        - Shape: `rotation (..., 3, 3)`, `translation (..., 3)` -> fields `(..., 6)` or `(...,)`.
        - Paper: Problem 4 (closed form from eq. (2)); the checks are beyond the paper.
    """
    geometry = as_float64(geometry)
    rotation = jnp.asarray(rotation, jnp.float64)
    translation = jnp.asarray(translation, jnp.float64)
    struts = vmap_leading(_struts, (2, 1))(geometry, rotation, translation)
    readings = readings_of(geometry, struts)  # inverse_kinematics, from the struts
    fk = forward_kinematics(geometry, readings, mode=mode)
    checks = functools.partial(_checks, mode=mode)
    in_mode, error_m, error_rad = vmap_leading(checks, (2, 1, 2, 1))(
        geometry, rotation, translation, fk.rotation, fk.translation
    )
    if stroke is None:
        in_stroke = jnp.ones(readings.shape, bool)
    else:
        in_stroke = (readings >= stroke[0]) & (readings <= stroke[1])
    converged = fk.valid & (error_m <= ROUND_TRIP_TOLERANCE) & (error_rad <= ROUND_TRIP_TOLERANCE)
    return LegCommands(
        readings=readings,
        struts=struts,
        in_stroke=in_stroke,
        in_mode=in_mode,
        round_trip_m=error_m,
        round_trip_rad=error_rad,
        round_trip_converged=converged,
        ok=jnp.all(in_stroke, axis=-1) & in_mode & converged,
    )
