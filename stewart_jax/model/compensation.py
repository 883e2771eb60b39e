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

from ..numerics.batching import row_bucketed, vmap_leading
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


@row_bucketed(rotation=2, translation=1)
@stored_jit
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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CorrectedPoses:
    """Result of `corrected_poses`, each field with the poses' batch shape `...`.

    Attributes:
        rotation: `(..., 3, 3)` the pose to command, R ({P} -> {B}); NaN where not `ok`.
        translation: `(..., 3)` the pose to command, t in {B}, metres; NaN where not `ok`.
        needed: `LegCommands` of the desired poses under the calibrated geometry: the
            readings the machine needs, their stroke, mode and round-trip checks.
        controller_readings: `(..., 6)` the controller's own inverse kinematics (its
            geometry's readings) of the commanded pose, metres: equal to `needed.readings`.
        residual_m: `(...,)` largest `|controller_readings - needed.readings|`, metres.
        correction_m: `(...,)` distance between the desired and the commanded plate origin.
        correction_rad: `(...,)` angle between the desired and the commanded rotation.
        solved: `(...,)` the controller geometry's FK of the needed readings, continued from
            the desired pose, converged in the working mode with `residual_m` at most 1e-9.
        ok: `(...,)` `needed.ok` (stroke, mode, round trip) and `solved`.

    Conventions:
        - Frame: {B}, as the desired poses (R maps {P} to {B}).
        - Units: Metres and radians.
        - Shape: Poses `(..., 3, 3)`, `(..., 3)`; readings `(..., 6)`; the flags `(...,)`.
        - Paper: Problem 4 (accuracy compensation) for a controller with its own model.
    """

    rotation: Array
    translation: Array
    needed: LegCommands
    controller_readings: Array
    residual_m: Array
    correction_m: Array
    correction_rad: Array
    solved: Array
    ok: Array


@row_bucketed(rotation=2, translation=1)
@stored_jit
def corrected_poses(
    calibrated: Geometry,
    controller: Geometry,
    rotation: Array,
    translation: Array,
    stroke: tuple[float, float] | None = None,
    *,
    mode: WorkingMode = WorkingMode(),
) -> CorrectedPoses:
    """The poses to command a controller that keeps its own geometry (`controller`, e.g. the
    factory nominal) so that the calibrated machine reaches the desired poses: for each
    desired pose, the readings the calibrated geometry needs (`leg_commands`: offsets and
    scales applied), then the controller geometry's forward kinematics of those readings,
    continued from the desired pose. Through the controller's own inverse kinematics, the
    commanded pose gives exactly the needed readings.

    Args:
        calibrated: the identified platform (`calibrate`'s result).
        controller: the geometry the controller's kinematics hold.
        rotation: `(..., 3, 3)` desired R, {P} -> {B}.
        translation: `(..., 3)` desired t in {B}, metres.
        stroke: optional `(min, max)` of the readings, metres.
        mode: the working mode the desired pose, the round trip and the commanded pose
            must be in.
    Returns:
        `CorrectedPoses`.

    Conventions:
        - Frame: R maps {P} to {B}; t in {B}; one {B} for both geometries (the controller's).
        - Units: Metres and radians.
        - Shape: `rotation (..., 3, 3)`, `translation (..., 3)` -> fields `(..., 3, 3)`,
          `(..., 3)`, `(..., 6)` or `(...,)`.
        - Paper: Problem 4 (accuracy compensation) with the controller's model in the loop.
    """
    calibrated, controller = as_float64(calibrated), as_float64(controller)
    rotation = jnp.asarray(rotation, jnp.float64)
    translation = jnp.asarray(translation, jnp.float64)
    needed = leg_commands.jitted(calibrated, rotation, translation, stroke, mode=mode)
    fk = forward_kinematics(controller, needed.readings, (rotation, translation), mode=mode)
    struts = vmap_leading(_struts, (2, 1))(controller, fk.rotation, fk.translation)
    controller_readings = readings_of(controller, struts)
    residual = jnp.max(jnp.abs(controller_readings - needed.readings), axis=-1)
    correction_m = jnp.linalg.norm(fk.translation - translation, axis=-1)
    correction_rad = vmap_leading(lambda _, a, b: rotation_angle(a @ b.T), (2, 2))(
        controller, fk.rotation, rotation
    )
    solved = fk.valid & (residual <= ROUND_TRIP_TOLERANCE)
    ok = needed.ok & solved
    return CorrectedPoses(
        rotation=jnp.where(ok[..., None, None], fk.rotation, jnp.nan),
        translation=jnp.where(ok[..., None], fk.translation, jnp.nan),
        needed=needed,
        controller_readings=controller_readings,
        residual_m=residual,
        correction_m=correction_m,
        correction_rad=correction_rad,
        solved=solved,
        ok=ok,
    )
