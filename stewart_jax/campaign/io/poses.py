"""Desired poses in, leg commands out: the files of `stewart-jax compensate`.

A poses CSV holds one desired plate pose a row, in either convention (any column order):

- `x,y,z,qw,qx,qy,qz`: the measurement CSV's pose columns, the plate origin in the file's
  units and the unit quaternion (scalar first) of R ({P} -> {B});
- `X,Y,Z,A,B,C`: a controller's pose (LinuxCNC's), the plate origin in the file's units and
  the angles in degrees, `R = Rz(C) Ry(B) Rx(A)` (`model.rotations.abc_to_matrix`).

The commands CSV has a row per pose: `pose_row` (its row in the poses CSV), `l1..l6` (the
readings to send), `strut1..strut6` (the strut lengths, a controller's joint coordinates),
`ok` (1: in stroke, in the working mode and the round trip exact), `out_of_stroke` (the legs
whose reading is outside the stroke, e.g. `3;5`), `in_mode`, and the FK round trip's
`round_trip_error` (file units) and `round_trip_error_deg`.
"""

import dataclasses
import os
from pathlib import Path

import numpy as np

from ...model.rotations import abc_to_matrix, quaternion_to_matrix
from .parsing import InputError, _csv_rows, _read_table, _unit_quaternions, _units_scale
from .writing import atomic_write_text

POSE_FORMATS = ("auto", "quaternion", "xyzabc")
QUATERNION_POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
CONTROLLER_POSE_COLUMNS = ("X", "Y", "Z", "A", "B", "C")
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "inch": 0.0254}  # metres per unit (controllers' too)
COMMAND_COLUMNS = (
    ("pose_row",) + tuple(f"l{i}" for i in range(1, 7)) + tuple(f"strut{i}" for i in range(1, 7))
    + ("ok", "out_of_stroke", "in_mode", "round_trip_error", "round_trip_error_deg")
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class DesiredPoses:
    """A poses CSV read: `rotation (n, 3, 3)` ({P} -> {B} as in the file's frame),
    `translation (n, 3)` metres, the file's row numbers and the convention it used."""

    rotation: np.ndarray
    translation: np.ndarray
    row_numbers: np.ndarray
    pose_format: str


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
        else:
            raise InputError(
                f"{path}: row {header_row}: no pose columns (expected "
                f"{','.join(QUATERNION_POSE_COLUMNS)} or {','.join(CONTROLLER_POSE_COLUMNS)})"
            )
    elif pose_format not in POSE_FORMATS:
        raise InputError(f"--pose-format: unknown {pose_format[:20]!r}")
    columns = QUATERNION_POSE_COLUMNS if pose_format == "quaternion" else CONTROLLER_POSE_COLUMNS
    rows, values = _read_table(path, columns, numbered)
    translation = values[:, :3] * scale
    if pose_format == "quaternion":
        rotation = quaternion_to_matrix(_unit_quaternions(path, rows, values[:, 3:7]))
    else:
        rotation = abc_to_matrix(values[:, 3:6])
    return DesiredPoses(rotation, translation, rows, pose_format)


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
