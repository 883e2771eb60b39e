"""CSV campaigns: full poses (`read_campaign`, `load_measurements`, `save_measurements`),
and point or distance measurements (`read_partial`, `save_point_measurements`,
`save_distance_measurements`)."""

import dataclasses
import os
from pathlib import Path

import jax
import numpy as np

from ...model.rotations import matrix_to_quaternion, quaternion_to_matrix
from ..measurement import (
    MIN_CONFIGURATIONS,
    MIN_JOINT_CONFIGURATIONS,
    DistanceMeasurements,
    Measurements,
    PointMeasurements,
)
from ..tracker import apply_transform, fit_poses
from .parsing import InputError, _csv_rows, _read_table, _unit_quaternions, _units_scale
from .writing import atomic_write_text

MEASUREMENT_COLUMNS = (
    "fixed_leg",
    "l1",
    "l2",
    "l3",
    "l4",
    "l5",
    "l6",
    "x",
    "y",
    "z",
    "qw",
    "qx",
    "qy",
    "qz",
)
PLAN_COLUMNS = MEASUREMENT_COLUMNS[:7]
FIXED_READING_TOLERANCE_M = 1e-9


SESSION_COLUMN = "session"


def _split_sessions(path, numbered, allowed: bool = True):
    """`(numbered rows without the session column, labels (n,) or None)`: the optional
    `session` column holds any label (text, stripped; never empty)."""
    header_row, header = numbered[0]
    if SESSION_COLUMN not in header:
        return numbered, None
    if not allowed:
        raise InputError(f"{path}: row {header_row}: column session: distances have no frame, "
                         "so they have no sessions (the column is for poses and points)")
    if header.count(SESSION_COLUMN) > 1:
        raise InputError(f"{path}: row {header_row}: duplicate column 'session'")
    c = header.index(SESSION_COLUMN)
    labels, rows = [], [(header_row, header[:c] + header[c + 1:])]
    for row, fields in numbered[1:]:
        if len(fields) != len(header):
            raise InputError(f"{path}: row {row}: {len(fields)} fields, expected {len(header)}")
        if not fields[c]:
            raise InputError(f"{path}: row {row}, column session: empty (every row needs its "
                             "session's label)")  # fmt: skip
        labels.append(fields[c])
        rows.append((row, fields[:c] + fields[c + 1:]))
    return rows, np.array(labels, dtype=object)


def _check_groups(path, row_numbers, fixed, commands):
    """Within each fixed-leg group the fixed leg's reading must be one value."""
    for leg in range(1, 7):
        rows_of_leg = np.flatnonzero(fixed == leg)
        if len(rows_of_leg) == 0:
            continue
        reading = commands[rows_of_leg, leg - 1]
        bad = np.flatnonzero(np.abs(reading - reading[0]) > FIXED_READING_TOLERANCE_M)
        if len(bad):
            first, other = row_numbers[rows_of_leg[0]], row_numbers[rows_of_leg[bad[0]]]
            raise InputError(
                f"{path}: leg {leg}: the fixed leg's reading l{leg} varies within its group "
                f"(row {first}: {reading[0]:.12g} m, row {other}: {reading[bad[0]]:.12g} m)"
            )


@dataclasses.dataclass(frozen=True)
class Campaign:
    """A measurements file as read: the measurements (metres, poses in the frame the file's
    poses or points are in, or in {B} after a world-to-base transform), their spreadsheet
    row numbers, and for a target-point file each row's pose-fit RMS residual (m) and the
    rows rejected for a residual above the threshold; with a `session` column, each row's
    session label (else None)."""

    measurements: Measurements
    rows: np.ndarray
    fit_rms_m: np.ndarray | None = None
    rejected_rows: tuple[int, ...] = ()
    sessions: np.ndarray | None = None


def read_campaign(
    path: str | os.PathLike,
    *,
    method: str | None = None,
    units: str = "m",
    targets: np.ndarray | None = None,
    max_fit_residual_m: float | None = None,
    world_to_base: tuple[np.ndarray, np.ndarray] | None = None,
) -> Campaign:
    """Read a measurements CSV of either kind:

    - poses: header `fixed_leg,l1..l6,x,y,z,qw,qx,qy,qz` (any column order);
    - target points: `fixed_leg,l1..l6` and `tk_x,tk_y,tk_z` for each target k = 1..K of
      `targets (K, 3)` (in {P}, metres, from `load_targets`), measured in the tracker frame;
      each row's pose is the SVD rigid fit of the targets to its points, and a row whose fit
      RMS residual exceeds `max_fit_residual_m` is rejected (listed in `rejected_rows`).

    Lengths in the file are in `units` ("m" or "mm"); `fixed_leg` is 1-6 for a fixed-leg
    group, 0 for a free configuration; an optional `session` column labels each row's
    instrument session (`Campaign.sessions`). Checks every value, every quaternion's norm (within
    1e-6 of 1; then normalised), every leg group (the fixed reading constant) and that the
    orientations change (a file with one orientation in every row is refused). Any number
    of rows is read; `method`, the identification the rows are for, adds its minimum, so
    the error names the file: "per-leg", every leg a group of at least 7 rows (Lemma 1);
    "joint", at least 8 rows in all. `world_to_base` `(R, t)` maps the poses into {B}."""
    if method not in (None, "per-leg", "joint"):
        raise ValueError(f"method: expected None, 'per-leg' or 'joint', got {method!r}")
    path = Path(path)
    scale = _units_scale("--units", units)
    numbered, sessions = _split_sessions(path, _csv_rows(path))  # the file is read once
    header = numbered[0][1]
    if targets is None:
        if "t1_x" in header:
            raise InputError(f"{path}: target-point columns (t1_x, ...) need a targets file")
        columns = MEASUREMENT_COLUMNS
    else:
        if "qw" in header:
            raise InputError(f"{path}: pose columns (x, y, z, qw, ...) with a targets file "
                             "given; a targets file is for target-point measurements")  # fmt: skip
        columns = PLAN_COLUMNS + target_columns(len(targets))
    row_numbers, values = _read_table(path, columns, numbered)
    fixed = values[:, 0].astype(np.int64)
    commands = values[:, 1:7] * scale
    _check_groups(path, row_numbers, fixed, commands)
    fit_rms, rejected = None, ()
    if targets is None:
        rotation = quaternion_to_matrix(_unit_quaternions(path, row_numbers, values[:, 10:14]))
        translation = values[:, 7:10] * scale
        _check_orientations(path, rotation, values[0, 10:14])
    else:
        points = values[:, 7:].reshape(len(values), len(targets), 3) * scale
        rotation, translation, fit_rms = fit_poses(targets, points)
        if max_fit_residual_m is not None:
            bad = fit_rms > max_fit_residual_m
            rejected = tuple(int(r) for r in row_numbers[bad])
            keep = ~bad
            row_numbers, fixed, commands = row_numbers[keep], fixed[keep], commands[keep]
            sessions = None if sessions is None else sessions[keep]
            rotation, translation, fit_rms = rotation[keep], translation[keep], fit_rms[keep]
            if not len(row_numbers):
                raise InputError(
                    f"{path}: every row's pose-fit residual exceeds {max_fit_residual_m:g} m"
                )
    if world_to_base is not None:
        rotation, translation = apply_transform(world_to_base, rotation, translation)
    if method == "joint" and len(row_numbers) < MIN_JOINT_CONFIGURATIONS:
        raise InputError(
            f"{path}: {len(row_numbers)} configurations; the joint method needs at least "
            f"{MIN_JOINT_CONFIGURATIONS} (7 parameters a leg)"
        )
    if method == "per-leg":
        for leg in range(1, 7):
            count = int(np.sum(fixed == leg))
            if count < MIN_CONFIGURATIONS:
                raise InputError(
                    f"{path}: leg {leg}: {count} configurations with fixed_leg={leg}"
                    + (" after rejecting rows" if rejected else "")
                    + f"; at least {MIN_CONFIGURATIONS} are needed (Lemma 1)"
                )
    m = Measurements(fixed_leg=fixed, commands=commands, rotation=rotation,
                     translation=translation)  # fmt: skip
    return Campaign(m, row_numbers, fit_rms, rejected, sessions)


def _check_orientations(path, rotation, first_quaternion):
    """Refuse a poses file whose orientation is the same in every row: such poses carry no
    orientation (an instrument that measures positions only writes a placeholder
    quaternion), while calibration needs the plate to turn (eq. 13); the data would fit
    without determining what it seems to. Measured orientations always differ by their
    noise, so the test is exact to rounding."""
    if len(rotation) > 1 and np.max(np.abs(rotation - rotation[0])) <= 1e-12:
        q = ",".join(f"{v:g}" for v in first_quaternion)
        raise InputError(
            f"{path}: columns qw,qx,qy,qz: every row has the same orientation ({q}): the "
            "poses carry no orientation (placeholder quaternions from a position-only "
            "instrument?), and calibration and verification need it; measure three or more "
            "plate targets instead (t1_x, t1_y, t1_z, ... columns, with --targets TARGETS.csv)"
        )


def load_measurements(
    path: str | os.PathLike, *, method: str | None = None, units: str = "m"
) -> Measurements:
    """Read a pose measurements CSV (see `read_campaign`): header
    `fixed_leg,l1..l6,x,y,z,qw,qx,qy,qz`, one configuration a row, readings and position in
    `units`, unit quaternion scalar first; fixed-leg groups and free poses (fixed_leg 0)
    alike. Returns metres. `method` ("per-leg" or "joint") also checks that the rows are
    enough for that identification (else an `InputError` naming the file).

    Conventions:
        - Frame: Pose of {P} in {B} (or in the tracker frame the poses were measured in).
        - Units: The file's `units` (m or mm), returned in metres.
        - Shape: A `Measurements` of N rows (`commands (N, 6)`, ...).
        - Paper: Section 3.1's measurement procedure, one row per configuration.
    """
    return read_campaign(path, method=method, units=units).measurements


def target_columns(count: int) -> tuple[str, ...]:
    """`t1_x, t1_y, t1_z, ..., tK_z` for `count` targets."""
    return tuple(f"t{k}_{c}" for k in range(1, count + 1) for c in "xyz")


def save_measurements(measurements: Measurements, path: str | os.PathLike,
                      sessions=None) -> None:  # fmt: skip
    """Write measurements as CSV (the `load_measurements` format), atomically, with 17
    significant digits so a round trip is exact to the last bit; `sessions` `(N,)` labels
    add the `session` column.

    Conventions:
        - Frame: Pose of {P} in {B} (as measured).
        - Units: Metres; quaternion unitless.
        - Shape: N rows of `fixed_leg,l1..l6,x,y,z,qw,qx,qy,qz`.
        - Paper: Section 3.1's measurement rows.
    """
    fixed = np.asarray(measurements.fixed_leg)
    cmds = np.asarray(measurements.commands, np.float64)
    trans = np.asarray(measurements.translation, np.float64)
    quats = np.asarray(jax.vmap(matrix_to_quaternion)(measurements.rotation), np.float64)
    if not (np.isfinite(cmds).all() and np.isfinite(trans).all() and np.isfinite(quats).all()):
        raise ValueError("measurements contain NaN or infinite values; nothing written")
    lines = [",".join(MEASUREMENT_COLUMNS)]
    for i in range(fixed.shape[0]):
        nums = np.concatenate([cmds[i], trans[i], quats[i]])
        lines.append(f"{int(fixed[i])}," + ",".join(f"{v:.17g}" for v in nums))
    atomic_write_text(path, _with_sessions(lines, sessions))


def _with_sessions(lines: list[str], sessions) -> str:
    """CSV text of `lines` (header first), with a last `session` column when labels are
    given."""
    if sessions is not None:
        lines = [lines[0] + "," + SESSION_COLUMN] + [
            f"{line},{label}" for line, label in zip(lines[1:], sessions)]  # fmt: skip
    return "\n".join(lines) + "\n"


@dataclasses.dataclass(frozen=True)
class PartialCampaign:
    """A target-point or distance file as read for the output-error method: the
    measurements (metres; points in the file's frame, or in {B} after a world-to-base
    transform) and their spreadsheet row numbers."""

    measurements: PointMeasurements | DistanceMeasurements
    rows: np.ndarray
    sessions: np.ndarray | None = None


DISTANCE_COLUMNS = PLAN_COLUMNS + ("d",)


def measurement_kind(path: str | os.PathLike) -> str:
    """"poses", "points" or "distances", from a measurements CSV's header."""
    path = Path(path)
    header = set(_csv_rows(path)[0][1])
    if "d" in header:
        return "distances"
    if "t1_x" in header:
        return "points"
    return "poses"


def read_partial(
    path: str | os.PathLike,
    *,
    units: str = "m",
    targets: int | None = None,
    world_to_base: tuple[np.ndarray, np.ndarray] | None = None,
) -> PartialCampaign:
    """Read, for the output-error method, a target-point CSV (`fixed_leg,l1..l6`,
    `tk_x,tk_y,tk_z` for k = 1..`targets`; points mapped into {B} by `world_to_base`) or,
    with `targets` None, a distance CSV (`fixed_leg,l1..l6,d`). Lengths in `units`; every
    value checked, every leg group's fixed reading constant."""
    path = Path(path)
    scale = _units_scale("--units", units)
    numbered, sessions = _split_sessions(path, _csv_rows(path), allowed=targets is not None)
    columns = DISTANCE_COLUMNS if targets is None else PLAN_COLUMNS + target_columns(targets)
    row_numbers, values = _read_table(path, columns, numbered)
    fixed = values[:, 0].astype(np.int64)
    commands = values[:, 1:7] * scale
    _check_groups(path, row_numbers, fixed, commands)
    if targets is None:
        d = values[:, 7] * scale
        bad = np.flatnonzero(d <= 0)
        if len(bad):
            raise InputError(f"{path}: row {row_numbers[bad[0]]}, column d: distance "
                             f"{values[bad[0], 7]:g} is not positive")  # fmt: skip
        return PartialCampaign(DistanceMeasurements(fixed, commands, d), row_numbers)
    points = values[:, 7:].reshape(len(values), targets, 3) * scale
    if world_to_base is not None:
        r, t = world_to_base
        points = points @ r.T + t
    return PartialCampaign(PointMeasurements(fixed, commands, points), row_numbers, sessions)


def save_distance_measurements(
    fixed_leg, commands, distances, path: str | os.PathLike, units: str = "m"
) -> None:
    """Write a distance measurements CSV (`fixed_leg,l1..l6,d`), lengths in `units`,
    atomically; refuses NaN or infinite values."""
    scale = _units_scale("units", units)
    commands = np.asarray(commands, np.float64) / scale
    distances = np.asarray(distances, np.float64) / scale
    if not (np.isfinite(commands).all() and np.isfinite(distances).all()):
        raise ValueError("measurements contain NaN or infinite values; nothing written")
    lines = [",".join(DISTANCE_COLUMNS)]
    for leg, c, d in zip(np.asarray(fixed_leg), commands, distances):
        lines.append(f"{int(leg)}," + ",".join(f"{v:.17g}" for v in [*c, d]))
    atomic_write_text(path, "\n".join(lines) + "\n")


def save_point_measurements(
    fixed_leg, commands, points, path: str | os.PathLike, units: str = "m", sessions=None
) -> None:
    """Write a target-point measurements CSV (`fixed_leg,l1..l6,t1_x..tK_z`, and `session`
    with `sessions` labels), lengths in `units`, atomically; refuses NaN or infinite
    values."""
    scale = _units_scale("units", units)
    commands = np.asarray(commands, np.float64) / scale
    points = np.asarray(points, np.float64) / scale
    if not (np.isfinite(commands).all() and np.isfinite(points).all()):
        raise ValueError("measurements contain NaN or infinite values; nothing written")
    k = points.shape[1]
    lines = [",".join(PLAN_COLUMNS + target_columns(k))]
    for leg, c, w in zip(np.asarray(fixed_leg), commands, points):
        nums = np.concatenate([c, w.ravel()])
        lines.append(f"{int(leg)}," + ",".join(f"{v:.17g}" for v in nums))
    atomic_write_text(path, _with_sessions(lines, sessions))
