"""Verification of a calibration (section 4.2): pose errors between two geometries.

For each set of leg commands, FK under a reference geometry (the truth, in simulation) and
under the geometry being checked; the position error is the distance between the two plate
origins (metres), the orientation error the angle of the relative rotation (radians).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..campaign.frames import axis_points, rigid_fit, rotation_vector, to_base
from ..campaign.measurement import (
    DistanceMeasurements,
    DistanceSetup,
    Measurements,
    PointMeasurements,
    measured_distances,
)
from ..campaign.tracker import target_points
from ..model.geometry import Geometry, plate_rms_radius
from ..model.kinematics import ANY_MODE, WorkingMode, forward_kinematics, forward_kinematics_once
from ..model.rotations import rotation_angle
from ..numerics.batching import row_bucketed, vmap_leading
from ..numerics.store import stored_jit


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PoseErrors:
    """Per-command pose errors, each with the commands' batch shape `(...,)`.

    Attributes:
        position_m: `||t_ref - t||`, metres; NaN where not `valid`.
        rotation_rad: angle of `R_refᵀ R`, radians; NaN where not `valid`.
        valid: FK had a valid solution under both geometries.

    Conventions:
        - Frame: Both poses in {B}; the rotation error is the angle of `R_refᵀ R`.
        - Units: Metres, radians.
        - Shape: Each field the commands' batch shape `(...,)`.
        - Paper: Section 4.2's verification (pose error after calibration).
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


def pose_errors_per_row(rotation, translation, geometry, commands, mode: WorkingMode) -> PoseErrors:
    """`pose_errors_from` with one geometry per row: `rotation (N, 3, 3)`, `translation (N,
    3)`, `commands (N, 6)` and `geometry` with a leading `(N,)`, as one flat batch of N FK
    solves (for use inside a program)."""
    rotation, translation, commands = (jnp.asarray(a, jnp.float64)
                                       for a in (rotation, translation, commands))  # fmt: skip
    valid = jnp.all(jnp.isfinite(translation), axis=-1)
    fn = jax.vmap(lambda g, r, t, v, c: _pose_error(r, t, v, g, c, mode))
    position, angle, ok = fn(geometry, rotation, translation, valid, commands)
    return PoseErrors(position_m=position, rotation_rad=angle, valid=ok)


@row_bucketed(rotation=2, translation=1, commands=1)
@stored_jit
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
    FK under `geometry` starts from the home pose.

    Conventions:
        - Frame: Reference and FK poses in {B}.
        - Units: Metres, radians.
        - Shape: `rotation (..., 3, 3)`, `translation (..., 3)`, `commands (..., 6)`.
        - Paper: Section 4.2's verification.
    """
    valid = jnp.all(jnp.isfinite(translation), axis=-1)
    fn = vmap_leading(lambda g, r, t, v, c: _pose_error(r, t, v > 0, g, c, mode), (2, 1, 0, 1))
    position, angle, ok = fn(geometry, rotation, translation, valid.astype(jnp.float64), commands)
    return PoseErrors(position_m=position, rotation_rad=angle, valid=ok)


@row_bucketed(commands=1)
@stored_jit
def pose_errors(
    reference: Geometry,
    geometry: Geometry,
    commands: Array,
    *,
    mode: WorkingMode = WorkingMode(),
) -> PoseErrors:
    """Pose errors of `geometry` against `reference` over leg commands `(..., 6)` (metres).

    Both FK solves start from the same home pose, so they stay on the same branch.

    Conventions:
        - Frame: Both FK poses in {B}.
        - Units: Metres, radians.
        - Shape: `commands (..., 6)` -> `PoseErrors` of shape `(...,)`.
        - Paper: Section 4.2's verification (problem 1 under both geometries).
    """
    a = forward_kinematics(reference, commands, mode=mode)
    return pose_errors_from(a.rotation, a.translation, geometry, commands, mode=mode)


@row_bucketed(commands=1, rotation=2, translation=1)
@stored_jit
def verification_residuals(
    geometry: Geometry, commands: Array, rotation: Array, translation: Array
) -> PoseErrors:
    """How far measured poses `(rotation (n, 3, 3), translation (n, 3))` are from where the
    calibrated `geometry` puts the plate for their leg commands `(n, 6)`: FK under
    `geometry` from each measured pose, then the position distance (m) and the angle of the
    relative rotation (rad). Frame-agnostic: geometry and poses must share a frame. The rows
    are padded to their bucket (`row_bucketed`), so files of nearby sizes share one
    compiled program."""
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


@dataclasses.dataclass(frozen=True)
class Verification:
    """Result of `verify`: how far held-back measurements are from where a geometry puts
    the plate (numpy arrays, one entry per measurement row).

    Attributes:
        kind: "poses", "points" or "distances".
        error_m: `(N,)` metres: the plate position error (poses), the worst target's
            position error of the row (points) or the absolute distance error (distances);
            NaN where the geometry cannot reach the row's readings.
        rotation_rad: `(N,)` orientation error (poses), else None.
        valid: `(N,)` FK of the geometry reached the row.
        quantity: what `error_m` measures, in words.
        nominal: the same for a second geometry (the nominal, uncalibrated), or None.
        target_errors_m: `(N, K)` points: each target's position error (NaN where not
            reached); None for poses and distances.

    Conventions:
        - Frame: The measurements' frame ({B}, or {W} for tracker points with `world_to_base`).
        - Units: Metres, radians.
        - Shape: `error_m`, `rotation_rad`, `valid (N,)` over the N rows.
        - Paper: Section 4.2's verification, on measured data.
    """

    kind: str
    error_m: np.ndarray
    rotation_rad: np.ndarray | None
    valid: np.ndarray
    quantity: str
    nominal: "Verification | None" = None
    target_errors_m: np.ndarray | None = None

    def stats(self) -> dict:
        """Mean, RMS, 95th percentile and maximum over the reached rows of the position
        error (`"error_m"`) and, for poses, of the orientation error (`"rotation_rad"`)."""
        out = {"error_m": _stats(self.error_m[self.valid])}
        if self.rotation_rad is not None:
            out["rotation_rad"] = _stats(self.rotation_rad[self.valid])
        return out


def _stats(x: np.ndarray) -> dict:
    if not len(x):
        return {"mean": None, "rms": None, "p95": None, "max": None}
    return {"mean": float(x.mean()), "rms": float(np.sqrt(np.mean(x**2))),
            "p95": float(np.percentile(x, 95)), "max": float(x.max())}  # fmt: skip


QUANTITIES = {
    "poses": "plate position error",
    "points": "target position error (worst target of the row)",
    "distances": "distance error",
}


def verify(
    geometry: Geometry,
    measurements: Measurements | PointMeasurements | DistanceMeasurements,
    *,
    targets: np.ndarray | None = None,
    world_to_base: tuple[np.ndarray, np.ndarray] | None = None,
    distance_setup: DistanceSetup | None = None,
    nominal: Geometry | None = None,
) -> Verification:
    """Score `geometry` on held-back measured configurations (section 4.2, on measurements):
    FK of the geometry at each row's leg readings, compared with what was measured.

    Args:
        geometry: the calibrated geometry, in the frame of the measurements.
        measurements: `Measurements` (full poses: FK continued from each measured pose, any
            frame), `PointMeasurements` (target points; FK from the home pose) or
            `DistanceMeasurements`.
        targets: `(K, 3)` the targets in {P}, metres, for point measurements.
        world_to_base: `(R, t)` {W} -> {B} for poses or points measured in a frame {W}
            (a calibration's `world_to_base`, or the instrument's): poses are mapped into
            {B}, point predictions into {W}; None when the measurements are in {B}.
            Distances have no frame (their setup's pivot is in {B}).
        distance_setup: the pivot and tool point, for distance measurements.
        nominal: a second geometry scored the same way (`Verification.nominal`), to show
            what the calibration gained.
    Returns:
        `Verification`.

    Conventions:
        - Frame: The geometry in {B}; the measurements in {B}, or in {W} with `world_to_base`
          (errors of points in {W}, of poses in {B}: a rigid map keeps their lengths).
        - Units: Metres, radians.
        - Shape: Rows `(N, ...)` -> `Verification` of `(N,)` fields.
        - Paper: Section 4.2's verification, on measured data.
    """
    if isinstance(measurements, PointMeasurements):
        kind = "points"
        if targets is None:
            raise ValueError("verify: point measurements need the targets (K, 3) in {P}")
    elif isinstance(measurements, DistanceMeasurements):
        kind = "distances"
        if distance_setup is None:
            raise ValueError("verify: distance measurements need the distance setup")
    else:
        kind = "poses"
    m = measurements
    targets_err = None
    if kind == "poses":
        if world_to_base is not None:
            m = to_base(m, world_to_base)
        e = verification_residuals(geometry, m.commands, m.rotation, m.translation)
        ok = np.asarray(e.valid)
        err, rot = np.asarray(e.position_m), np.asarray(e.rotation_rad)
    else:
        fk = forward_kinematics(geometry, jnp.asarray(m.commands))
        ok = np.asarray(fk.valid)
        r, t = np.asarray(fk.rotation), np.asarray(fk.translation)
        rot = None
        if kind == "distances":
            err = np.abs(measured_distances(distance_setup, r, t) - np.asarray(m.distances))
        else:
            pred = target_points(np.asarray(targets), r, t)
            if world_to_base is not None:  # {B} -> {W}: x_W = Rᵀ (x_B - t)
                pred = (pred - world_to_base[1]) @ world_to_base[0]
            per_target = np.linalg.norm(pred - np.asarray(m.points), axis=-1)
            targets_err = np.where(ok[:, None], per_target, np.nan)
            err = per_target.max(axis=1)
        err = np.where(ok, err, np.nan)
    base = None
    if nominal is not None:
        base = verify(geometry=nominal, measurements=measurements, targets=targets,
                      world_to_base=world_to_base, distance_setup=distance_setup)  # fmt: skip
    return Verification(kind=kind, error_m=err, rotation_rad=rot, valid=ok,
                        quantity=QUANTITIES[kind], nominal=base,
                        target_errors_m=targets_err)  # fmt: skip


FRAME_FOLDS = 5  # the cross-fit of a verification's frame change


def frame_change(geometry: Geometry, measurements: Measurements,
                 folds: int = FRAME_FOLDS) -> dict:  # fmt: skip
    """The rigid frame change that best maps held-back poses onto where `geometry` puts
    the plate, and the errors it leaves, cross-fitted so that they are not flattered.

    Each row's pose is FK of the geometry at its readings (continued from the measured
    pose). The change `(R, t)` is the least-squares rigid fit of the measured poses'
    origin and three axis points (at the plate's RMS joint radius) onto the FK poses'.
    Cross-fit: the reached rows are dealt to `folds` folds in turn; each fold's rows are
    scored under the change fitted on the other folds.

    Returns `{"rotation_rad", "rotation_vector_rad", "translation_m", "folds", "rows",
    "position_m" (N,), "rotation_error_rad" (N,)}`: the change fitted on every reached
    row (it maps the measurements' frame onto the geometry's), and each row's position and
    orientation errors after its cross-fitted change (NaN where FK did not reach the row).
    With fewer than `2 folds` reached rows it is fitted and scored on all of them.

    Conventions:
        - Frame: The measurements and the geometry in {B} (as `verify` maps them).
        - Units: Metres, radians.
        - Shape: `N` rows -> per-row `(N,)` errors.
        - Paper: Beyond the paper (an instrument moved between calibration and verification).
    """
    rotation = np.asarray(measurements.rotation, np.float64)
    translation = np.asarray(measurements.translation, np.float64)
    fk = forward_kinematics_once(geometry, np.asarray(measurements.commands, np.float64),
                                 (rotation, translation), mode=ANY_MODE)  # fmt: skip
    ok = np.asarray(fk.valid)
    length = float(plate_rms_radius(geometry))
    measured = axis_points(rotation, translation, length)
    predicted = axis_points(np.asarray(fk.rotation), np.asarray(fk.translation), length)
    rows = np.flatnonzero(ok)
    if len(rows) < 2:
        raise ValueError(f"a frame change needs at least 2 reached rows, got {len(rows)}")
    whole = rigid_fit(measured[rows], predicted[rows])
    k = folds if len(rows) >= 2 * folds else 1
    fold_of = np.arange(len(rows)) % k
    position = np.full(len(ok), np.nan)
    angle = np.full(len(ok), np.nan)
    for f in range(k):
        train = rows[fold_of != f] if k > 1 else rows
        test = rows[fold_of == f]
        r, t = rigid_fit(measured[train], predicted[train])
        position[test] = np.linalg.norm(translation[test] @ r.T + t
                                        - np.asarray(fk.translation)[test], axis=-1)  # fmt: skip
        relative = np.swapaxes(r @ rotation[test], -1, -2) @ np.asarray(fk.rotation)[test]
        angle[test] = np.asarray(jax.vmap(rotation_angle)(jnp.asarray(relative)))
    vector = rotation_vector(whole[0])
    return {"rotation_rad": float(np.linalg.norm(vector)), "rotation_vector_rad": vector.tolist(),
            "translation_m": np.asarray(whole[1]).tolist(), "folds": k, "rows": int(len(rows)),
            "position_m": position, "rotation_error_rad": angle}  # fmt: skip
