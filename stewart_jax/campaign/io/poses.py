"""Desired poses in, leg commands out: the files of `stewart-jax compensate`.

A poses CSV holds one desired plate pose a row, in either convention (any column order):

- `x,y,z,qw,qx,qy,qz`: the measurement CSV's pose columns, the plate origin in the file's
  units and the unit quaternion (scalar first) of R ({P} -> {B});
- `X,Y,Z,A,B,C`: a controller's pose (LinuxCNC's), the plate origin in the file's units and
  the angles in degrees, `R = Rz(C) Ry(B) Rx(A)` (`model.rotations.abc_to_matrix`);
- `X,Y,Z,U,V,W`: a PI hexapod's pose (GCS), the plate origin (PI's pivot point) in the
  file's units and the angles in degrees, `R = Rx(U) Ry(V) Rz(W)` (axes that move with the
  platform, U then V then W: `model.rotations.uvw_to_matrix`).

The commands CSV has a row per pose: `pose_row` (its row in the poses CSV), `l1..l6` (the
readings to send), `strut1..strut6` (the strut lengths, a controller's joint coordinates),
`ok` (1: in stroke, in the working mode and the round trip exact), `out_of_stroke` (the legs
whose reading is outside the stroke, e.g. `3;5`), `in_mode`, and the FK round trip's
`round_trip_error` (file units) and `round_trip_error_deg`.

The corrected-poses CSV (`compensate --output-poses`, for a controller that keeps its own
model) has the poses file's own pose columns (in its order), convention and units, then
`pose_row`, `ok` (1: the calibrated machine's readings are in stroke, the pose in the
working mode, and the controller geometry's FK of them solved exactly), `correction` (file
units: how far the commanded plate origin is from the desired one), `correction_deg` and
`reason` (why a row is not ok). A row that is not ok has empty pose and correction cells: a
desired pose is never passed through as if it were corrected.
"""

import dataclasses
import os
from pathlib import Path

import jax
import numpy as np

from ...model.rotations import (
    abc_to_matrix,
    matrix_to_abc,
    matrix_to_quaternion,
    matrix_to_uvw,
    quaternion_to_matrix,
    uvw_to_matrix,
)
from .parsing import InputError, _csv_rows, _read_table, _unit_quaternions, _units_scale
from .writing import atomic_write_text

POSE_FORMATS = ("auto", "quaternion", "xyzabc", "xyzuvw")
QUATERNION_POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
CONTROLLER_POSE_COLUMNS = ("X", "Y", "Z", "A", "B", "C")
PI_POSE_COLUMNS = ("X", "Y", "Z", "U", "V", "W")
POSE_COLUMNS = {"quaternion": QUATERNION_POSE_COLUMNS, "xyzabc": CONTROLLER_POSE_COLUMNS,
                "xyzuvw": PI_POSE_COLUMNS}  # fmt: skip
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "inch": 0.0254}  # metres per unit (controllers' too)
COMMAND_COLUMNS = (
    ("pose_row",) + tuple(f"l{i}" for i in range(1, 7)) + tuple(f"strut{i}" for i in range(1, 7))
    + ("ok", "out_of_stroke", "in_mode", "round_trip_error", "round_trip_error_deg")
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class DesiredPoses:
    """A poses CSV read: `rotation (n, 3, 3)` ({P} -> {B} as in the file's frame),
    `translation (n, 3)` metres, the file's row numbers, the convention it used and its
    pose columns in the file's order."""

    rotation: np.ndarray
    translation: np.ndarray
    row_numbers: np.ndarray
    pose_format: str
    columns: tuple[str, ...] = ()


def length_scale(units: str) -> float:
    """Metres per unit of `units`: m, mm or inch."""
    return _units_scale("--units", units, LENGTH_UNITS)


def read_poses(path: str | os.PathLike, *, units: str = "m", pose_format: str = "auto"):
    """Read a poses CSV (see the module): `DesiredPoses`. `pose_format` "auto" takes the
    convention from the header; every value is checked, and every quaternion's norm (within
    1e-6 of 1; then normalised)."""
    path = Path(path)
    scale = length_scale(units)
    numbered = _csv_rows(path)
    header_row, header = numbered[0]
    if pose_format == "auto":
        if "qw" in header:
            pose_format = "quaternion"
        elif "A" in header:
            pose_format = "xyzabc"
        elif "U" in header:
            pose_format = "xyzuvw"
        else:
            raise InputError(
                f"{path}: row {header_row}: no pose columns (expected "
                f"{','.join(QUATERNION_POSE_COLUMNS)}, {','.join(CONTROLLER_POSE_COLUMNS)} or "
                f"{','.join(PI_POSE_COLUMNS)})"
            )
    elif pose_format not in POSE_FORMATS:
        raise InputError(f"--pose-format: unknown {pose_format[:20]!r}")
    columns = POSE_COLUMNS[pose_format]
    rows, values = _read_table(path, columns, numbered)
    translation = values[:, :3] * scale
    if pose_format == "quaternion":
        rotation = quaternion_to_matrix(_unit_quaternions(path, rows, values[:, 3:7]))
    elif pose_format == "xyzuvw":
        rotation = uvw_to_matrix(values[:, 3:6])
    else:
        rotation = abc_to_matrix(values[:, 3:6])
    order = tuple(c for c in header if c in columns)
    return DesiredPoses(rotation, translation, rows, pose_format, order)


def save_leg_commands(path: str | os.PathLike, commands, row_numbers, units: str = "m") -> None:
    """Write a commands CSV (see the module) of `commands` (a `LegCommands` of n poses) in
    `units`, atomically, 17 significant digits; `pose_row` is the poses file's row."""
    scale = length_scale(units)
    readings = np.asarray(commands.readings) / scale
    struts = np.asarray(commands.struts) / scale
    lines = [",".join(COMMAND_COLUMNS)]
    for k in range(len(readings)):
        stroke = ";".join(str(i + 1) for i in np.flatnonzero(~np.asarray(commands.in_stroke[k])))
        lines.append(",".join([
            str(int(row_numbers[k])), *(f"{v:.17g}" for v in readings[k]),
            *(f"{v:.17g}" for v in struts[k]), str(int(commands.ok[k])), stroke,
            str(int(commands.in_mode[k])), f"{float(commands.round_trip_m[k]) / scale:.3g}",
            f"{np.degrees(float(commands.round_trip_rad[k])):.3g}",
        ]))  # fmt: skip
    atomic_write_text(path, "\n".join(lines) + "\n")


CORRECTED_COLUMNS = ("pose_row", "ok", "correction", "correction_deg", "reason")


def save_corrected_poses(path: str | os.PathLike, rotation, translation, ok, correction_m,
                         correction_rad, reasons, row_numbers, pose_format: str,
                         units: str = "m", columns: tuple[str, ...] = ()) -> None:  # fmt: skip
    """Write a corrected-poses CSV (see the module) atomically, 17 significant digits:
    `rotation (n, 3, 3)`, `translation (n, 3)` metres in the poses file's frame, in the
    convention of `pose_format` ("quaternion", "xyzabc" or "xyzuvw"), its pose `columns` in that
    order (default the convention's), and `units`; rows not `ok` get empty pose cells and
    their `reasons` (comma-free)."""
    scale = length_scale(units)
    canonical = POSE_COLUMNS[pose_format]
    pose_columns = tuple(columns) or canonical
    order = [canonical.index(c) for c in pose_columns]
    ok = np.asarray(ok, bool)
    safe = np.where(ok[:, None, None], np.asarray(rotation), np.eye(3))
    if pose_format == "quaternion":
        angles = np.asarray(jax.vmap(matrix_to_quaternion)(safe))
    else:
        angles = (matrix_to_uvw if pose_format == "xyzuvw" else matrix_to_abc)(safe)
    values = np.concatenate([np.asarray(translation) / scale, angles], axis=-1)[:, order]
    lines = [",".join(pose_columns + CORRECTED_COLUMNS)]
    for k in range(len(row_numbers)):
        pose = [f"{v:.17g}" for v in values[k]] if ok[k] else [""] * len(pose_columns)
        size = ([f"{float(correction_m[k]) / scale:.6g}",
                 f"{np.degrees(float(correction_rad[k])):.6g}"] if ok[k] else ["", ""])  # fmt: skip
        lines.append(",".join([*pose, str(int(row_numbers[k])), str(int(bool(ok[k]))), *size,
                               reasons[k].replace(",", ";")]))  # fmt: skip
    atomic_write_text(path, "\n".join(lines) + "\n")
