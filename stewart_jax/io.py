"""Files: geometry, targets and transform JSON; measurement and plan CSV. Checks name what
is wrong.

Every problem with an input raises `InputError` (a `ValueError`) whose message is one line
naming the file and the row, column or leg. Rows are numbered as in a spreadsheet: the
header is row 1, the first configuration row 2. Outputs are written atomically (a temporary
file in the same directory, then a rename), so an interrupted write leaves no partial file.
"""

import csv
import dataclasses
import io as _io
import json
import math
import os
import tempfile
from pathlib import Path

import jax
import numpy as np

from .geometry import Geometry
from .measurement import (
    MIN_CONFIGURATIONS,
    MIN_JOINT_CONFIGURATIONS,
    DistanceMeasurements,
    DistanceSetup,
    Measurements,
    PointMeasurements,
)
from .rotations import matrix_to_quaternion, quaternion_to_matrix
from .tracker import apply_transform, fit_poses, target_layout_problem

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
QUATERNION_NORM_TOLERANCE = 1e-6
MAX_ABS_VALUE = 1e6  # larger numbers in an input file are typos (or would overflow), not data
FIXED_READING_TOLERANCE_M = 1e-9
GEOMETRY_KEYS = ("base", "plate", "offsets", "scale", "units", "diagnostics",
                 # written by the output-error method, not part of the geometry:
                 "targets", "pivot", "tool", "world_to_base")
MAX_ABS_SCALE = 0.5  # a reading scale error beyond +-50 % is a wrong file, not a drive
UNITS = {"m": 1.0, "mm": 1e-3}  # metres per unit of an input file


class InputError(ValueError):
    """An input file (or argument) is unusable; the message is one line for the user.

    Conventions:
        - Frame: No frame (an exception).
        - Units: No units.
        - Shape: No shape: a one-line message naming the file, row, column or leg.
        - Paper: No equation.
    """


def _read_text(path: Path) -> str:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    if not path.is_file():
        raise InputError(f"{path}: not a regular file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not UTF-8 text (byte {e.start})") from None
    if "\x00" in text:
        raise InputError(f"{path}: binary data (NUL byte), not a text file")
    if not text.strip():
        raise InputError(f"{path}: file is empty")
    return text


# --- geometry ---------------------------------------------------------------------------


def _float_array(path, key, value, shape):
    name = f'{path}: "{key}"'
    if not isinstance(value, list):
        raise InputError(f"{name}: expected a list of shape {shape}, got {type(value).__name__}")
    if len(shape) == 2:
        if len(value) != shape[0]:
            raise InputError(f"{name}: expected {shape[0]} points, got {len(value)}")
        rows = value
    else:
        rows = [value]
    out = []
    for i, row in enumerate(rows):
        where = f"{name}[{i}]" if len(shape) == 2 else name
        if not isinstance(row, list) or len(row) != shape[-1]:
            n = len(row) if isinstance(row, list) else type(row).__name__
            raise InputError(f"{where}: expected {shape[-1]} numbers, got {n}")
        for j, v in enumerate(row):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"{where}[{j}]: not a number: {json.dumps(v)[:40]}")
            if abs(v) > MAX_ABS_VALUE:  # before isfinite: a huge int cannot become a float
                what = "not finite" if isinstance(v, float) and not math.isfinite(v) else (
                    "out of range (|value| > 1e6)")  # fmt: skip
                raise InputError(f"{where}[{j}]: {str(v)[:20]} is {what}")
        out.append([float(v) for v in row])
    arr = np.array(out, dtype=np.float64)
    return arr if len(shape) == 2 else arr[0]


def _finite_constant(token: str):
    raise ValueError(token)


def _units_scale(where, units) -> float:
    if units not in UNITS:
        raise InputError(f"{where}: unknown units {str(units)[:20]!r} (expected m or mm)")
    return UNITS[units]


def _load_json_object(path: Path, keys: tuple[str, ...], required: tuple[str, ...], units: str):
    """A JSON object with only `keys`, all of `required`; returns `(doc, metres per unit)`,
    the unit from the file's own `"units"` if present, else `units`."""
    text = _read_text(path)
    try:
        doc = json.loads(text, parse_constant=_finite_constant)
    except json.JSONDecodeError as e:
        raise InputError(
            f"{path}: invalid JSON at line {e.lineno}, column {e.colno}: {e.msg}"
        ) from None
    except ValueError as e:
        raise InputError(f"{path}: invalid JSON: {e} is not a finite number") from None
    except RecursionError:
        raise InputError(f"{path}: invalid JSON: nested too deeply") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object with {', '.join(required)}")
    unknown = sorted(set(doc) - set(keys))
    if unknown:
        raise InputError(f'{path}: unknown key "{unknown[0][:40]}" (expected {", ".join(keys)})')
    for key in required:
        if key not in doc:
            raise InputError(f'{path}: missing key "{key}"')
    if "units" in doc and not isinstance(doc["units"], str):
        raise InputError(f'{path}: "units": expected "m" or "mm"')
    return doc, _units_scale(f'{path}: "units"', doc.get("units", units))


def load_geometry(path: str | os.PathLike, units: str = "m") -> Geometry:
    """Read a geometry JSON: `{"base": 6x[x,y,z], "plate": 6x[x,y,z], "offsets": [6],
    "scale": [6]}` (`offsets` and the dimensionless reading `scale` errors optional, default
    0; a `"diagnostics"` object is ignored) in the file's `"units"` ("m" or "mm"), or
    `units` when it names none. Returns metres.

    Conventions:
        - Frame: `base` in {B}, `plate` in {P}.
        - Units: The file's (m or mm), returned in metres.
        - Shape: A `Geometry`: `base (6, 3)`, `plate (6, 3)`, `offsets (6,)`, `scale (6,)`.
        - Paper: The parameters of eq. (1)-(2).
    """
    path = Path(path)
    doc, unit = _load_json_object(path, GEOMETRY_KEYS, ("base", "plate"), units)
    base = _float_array(path, "base", doc["base"], (6, 3))
    plate = _float_array(path, "plate", doc["plate"], (6, 3))
    offsets = (
        _float_array(path, "offsets", doc["offsets"], (6,)) if "offsets" in doc else np.zeros(6)
    )
    scale = _float_array(path, "scale", doc["scale"], (6,)) if "scale" in doc else np.zeros(6)
    bad = np.flatnonzero(np.abs(scale) >= MAX_ABS_SCALE)
    if len(bad):
        raise InputError(
            f'{path}: "scale"[{bad[0]}]: {scale[bad[0]]:g} is out of range (a reading scale '
            f"error, dimensionless: |s| < {MAX_ABS_SCALE:g})"
        )
    return Geometry(base=base * unit, plate=plate * unit, offsets=offsets * unit, scale=scale)


def load_instrument(path: str | os.PathLike, units: str = "m") -> dict:
    """The output-error method's additions to a geometry JSON, in metres: `{"targets": (K,
    3) in {P}, "pivot": (3,) in {B}, "tool": (3,) in {P}, "world_to_base": (R, t)}`, each
    present only when the file has it."""
    path = Path(path)
    doc, scale = _load_json_object(path, GEOMETRY_KEYS, ("base", "plate"), units)
    out = {}
    if "targets" in doc:
        out["targets"] = _point_list(path, "targets", doc["targets"]) * scale
    for key in ("pivot", "tool"):
        if key in doc:
            out[key] = _float_array(path, key, doc[key], (3,)) * scale
    if "world_to_base" in doc:
        w = doc["world_to_base"]
        inner = _units_scale(f'{path}: "world_to_base.units"', w.get("units", "m")) if (
            isinstance(w, dict)) else scale  # fmt: skip
        body = {k: v for k, v in w.items() if k != "units"} if isinstance(w, dict) else w
        out["world_to_base"] = _transform_from(path, "world_to_base.", body, inner)
    return out


def geometry_to_dict(geometry: Geometry, leg_scale: bool | None = None) -> dict:
    """The geometry JSON object (metres, said in `"units"`) of `geometry`; `"scale"` is
    written when `leg_scale` is True, or (None) when any scale is non-zero."""
    scale = np.asarray(geometry.scale, np.float64)
    doc = {
        "units": "m",
        "base": np.asarray(geometry.base, np.float64).tolist(),
        "plate": np.asarray(geometry.plate, np.float64).tolist(),
        "offsets": np.asarray(geometry.offsets, np.float64).tolist(),
    }
    if leg_scale or (leg_scale is None and np.any(scale != 0)):
        doc["scale"] = scale.tolist()
    return doc


def save_geometry(
    geometry: Geometry,
    path: str | os.PathLike,
    diagnostics: dict | None = None,
    leg_scale: bool | None = None,
    extra: dict | None = None,
) -> None:
    """Write `geometry` as JSON (metres), atomically, with an optional diagnostics object;
    the reading scales are written with `leg_scale` (or, by default, when non-zero). `extra`
    adds top-level keys of `GEOMETRY_KEYS` (the output-error method's "targets", "pivot",
    "tool", "world_to_base"; metres).

    Conventions:
        - Frame: `base` in {B}, `plate` in {P}.
        - Units: Metres.
        - Shape: A `Geometry`'s `(6, 3)` and `(6,)` fields as JSON lists.
        - Paper: The parameters of eq. (1)-(2).
    """
    doc = geometry_to_dict(geometry, leg_scale)
    doc.update(extra or {})
    if diagnostics is not None:
        doc["diagnostics"] = diagnostics
    atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


# --- measurements -----------------------------------------------------------------------


def _parse_number(path, row, column, token):
    where = f"{path}: row {row}, column {column}"
    if token == "":
        raise InputError(f"{where}: empty value")
    try:
        value = float(token)
    except ValueError:
        raise InputError(f"{where}: not a number: {token[:40]!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{where}: not a finite number: {token[:40]!r}")
    if abs(value) > MAX_ABS_VALUE:
        raise InputError(f"{where}: {token[:40]!r} is out of range (|value| > {MAX_ABS_VALUE:g})")
    return value


def _csv_rows(path: Path) -> list[tuple[int, list[str]]]:
    """The non-blank rows of a CSV file as `(spreadsheet row number, stripped fields)`; the
    first is the header."""
    text = _read_text(path)
    try:
        rows = list(csv.reader(_io.StringIO(text, newline="")))
    except csv.Error as e:
        raise InputError(f"{path}: malformed CSV: {e}") from None
    numbered = [(i + 1, [f.strip() for f in r]) for i, r in enumerate(rows)]
    numbered = [(n, r) for n, r in numbered if any(r)]
    if not numbered:
        raise InputError(f"{path}: file is empty")
    return numbered


def _read_table(
    path: Path, columns: tuple[str, ...], numbered: list[tuple[int, list[str]]] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Parse a CSV (or its `_csv_rows`) whose header names exactly `columns` (any order; the
    first is `fixed_leg`): `(row numbers (n,), values (n, len(columns)))` in `columns`
    order, every value a finite number and every `fixed_leg` a leg number 0-6."""
    numbered = _csv_rows(path) if numbered is None else numbered
    header_row, header = numbered[0]
    seen = set()
    for name in header:
        if name in seen:
            raise InputError(f"{path}: row {header_row}: duplicate column {name[:40]!r}")
        seen.add(name)
    for name in header:
        if name not in columns:
            raise InputError(
                f"{path}: row {header_row}: unexpected column {name[:40]!r} (expected "
                + ",".join(columns)
                + ")"
            )
    for name in columns:
        if name not in seen:
            raise InputError(f"{path}: row {header_row}: missing column {name!r}")
    data = numbered[1:]
    if not data:
        raise InputError(f"{path}: no configuration rows after the header")
    col = {name: header.index(name) for name in columns}
    values = np.empty((len(data), len(columns)))
    for r, (row, fields) in enumerate(data):
        if len(fields) != len(header):
            raise InputError(f"{path}: row {row}: {len(fields)} fields, expected {len(header)}")
        for c, name in enumerate(columns):
            values[r, c] = _parse_number(path, row, name, fields[col[name]])
        leg = values[r, 0]
        if leg != int(leg) or not 0 <= leg <= 6:
            raise InputError(
                f"{path}: row {row}, column fixed_leg: {fields[col['fixed_leg']][:40]!r} is "
                "not a leg number 1-6 (or 0 for a free configuration)"
            )
    return np.array([n for n, _ in data]), values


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
    rows rejected for a residual above the threshold."""

    measurements: Measurements
    rows: np.ndarray
    fit_rms_m: np.ndarray | None = None
    rejected_rows: tuple[int, ...] = ()


def read_campaign(
    path: str | os.PathLike,
    *,
    require_groups: bool = True,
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
    group, 0 for a free configuration. Checks every value, every quaternion's norm (within
    1e-6 of 1; then normalised) and every leg group (the fixed reading constant). With
    `require_groups` (the per-leg method), every leg needs a group of at least 7 rows
    (Lemma 1); otherwise (the joint method) at least 8 rows in all. `world_to_base` `(R, t)`
    maps the poses into {B}."""
    path = Path(path)
    scale = _units_scale("--units", units)
    numbered = _csv_rows(path)  # the file is read once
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
        for r, row in enumerate(row_numbers):
            norm = float(np.linalg.norm(values[r, 10:14]))
            if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
                raise InputError(
                    f"{path}: row {row}, columns qw,qx,qy,qz: quaternion norm {norm:.9g} is "
                    f"not 1 (tolerance {QUATERNION_NORM_TOLERANCE:g})"
                )
        quats = values[:, 10:14] / np.linalg.norm(values[:, 10:14], axis=1, keepdims=True)
        rotation = quaternion_to_matrix(quats)
        translation = values[:, 7:10] * scale
    else:
        points = values[:, 7:].reshape(len(values), len(targets), 3) * scale
        rotation, translation, fit_rms = fit_poses(targets, points)
        if max_fit_residual_m is not None:
            bad = fit_rms > max_fit_residual_m
            rejected = tuple(int(r) for r in row_numbers[bad])
            keep = ~bad
            row_numbers, fixed, commands = row_numbers[keep], fixed[keep], commands[keep]
            rotation, translation, fit_rms = rotation[keep], translation[keep], fit_rms[keep]
            if not len(row_numbers):
                raise InputError(
                    f"{path}: every row's pose-fit residual exceeds {max_fit_residual_m:g} m"
                )
    if world_to_base is not None:
        rotation, translation = apply_transform(world_to_base, rotation, translation)
    if not require_groups and len(row_numbers) < MIN_JOINT_CONFIGURATIONS:
        raise InputError(
            f"{path}: {len(row_numbers)} configurations; the joint method needs at least "
            f"{MIN_JOINT_CONFIGURATIONS} (7 parameters a leg)"
        )
    if require_groups:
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
    return Campaign(m, row_numbers, fit_rms, rejected)


def load_measurements(
    path: str | os.PathLike, *, require_groups: bool = True, units: str = "m"
) -> Measurements:
    """Read a pose measurements CSV (see `read_campaign`): header
    `fixed_leg,l1..l6,x,y,z,qw,qx,qy,qz`, one configuration a row, readings and position in
    `units`, unit quaternion scalar first. Returns metres.

    Conventions:
        - Frame: Pose of {P} in {B} (or in the tracker frame the poses were measured in).
        - Units: The file's `units` (m or mm), returned in metres.
        - Shape: A `Measurements` of N rows (`commands (N, 6)`, ...).
        - Paper: Section 3.1's measurement procedure, one row per configuration.
    """
    return read_campaign(path, require_groups=require_groups, units=units).measurements


def target_columns(count: int) -> tuple[str, ...]:
    """`t1_x, t1_y, t1_z, ..., tK_z` for `count` targets."""
    return tuple(f"t{k}_{c}" for k in range(1, count + 1) for c in "xyz")


def save_measurements(measurements: Measurements, path: str | os.PathLike) -> None:
    """Write measurements as CSV (the `load_measurements` format), atomically, with 17
    significant digits so a round trip is exact to the last bit.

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
    atomic_write_text(path, "\n".join(lines) + "\n")


# --- targets and frames ----------------------------------------------------------------

TARGETS_KEYS = ("targets", "units", "tool_to_plate")
TRANSFORM_KEYS = ("matrix", "quaternion", "translation", "units")
ORTHONORMAL_TOLERANCE = 1e-6


def _point_list(path, key, value):
    if not isinstance(value, list) or not value:
        raise InputError(f'{path}: "{key}": expected a list of [x, y, z] points')
    return _float_array(path, key, value, (len(value), 3))


def load_transform(path: str | os.PathLike, units: str = "m") -> tuple[np.ndarray, np.ndarray]:
    """Read a rigid transform JSON, `{"matrix": 4x4}` (homogeneous, rotation part
    orthonormal with determinant +1, last row 0 0 0 1) or `{"quaternion": [w, x, y, z],
    "translation": [x, y, z]}`, translation in the file's `"units"` or `units`. Returns
    `(R (3, 3), t (3,))` with t in metres; it maps a point `x` to `R x + t`."""
    path = Path(path)
    doc, scale = _load_json_object(path, TRANSFORM_KEYS, (), units)
    return _transform_from(path, "", doc, scale)


def _transform_from(path, prefix, doc, scale):
    if not isinstance(doc, dict):
        raise InputError(f'{path}: "{prefix.rstrip(".")}": expected an object with "matrix" or '
                         '"quaternion" and "translation"')  # fmt: skip
    unknown = sorted(set(doc) - set(TRANSFORM_KEYS))
    if unknown:
        raise InputError(f'{path}: unknown key "{prefix}{unknown[0][:40]}"')
    if "matrix" in doc:
        if "quaternion" in doc or "translation" in doc:
            raise InputError(f'{path}: give "{prefix}matrix" or "{prefix}quaternion" and '
                             f'"{prefix}translation", not both')  # fmt: skip
        m = _float_array(path, prefix + "matrix", doc["matrix"], (4, 4))
        if np.abs(m[3] - [0, 0, 0, 1]).max() > 0:
            raise InputError(f'{path}: "{prefix}matrix": last row must be 0, 0, 0, 1')
        r, t = m[:3, :3], m[:3, 3]
        if np.abs(r.T @ r - np.eye(3)).max() > ORTHONORMAL_TOLERANCE or np.linalg.det(r) < 0:
            raise InputError(
                f'{path}: "{prefix}matrix": the 3x3 part is not a rotation (orthonormal, '
                f"determinant +1, tolerance {ORTHONORMAL_TOLERANCE:g})"
            )
    elif "quaternion" in doc and "translation" in doc:
        q = _float_array(path, prefix + "quaternion", doc["quaternion"], (4,))
        t = _float_array(path, prefix + "translation", doc["translation"], (3,))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise InputError(f'{path}: "{prefix}quaternion": norm {norm:.9g} is not 1')
        r = quaternion_to_matrix(q / norm)
    else:
        raise InputError(f'{path}: expected "{prefix}matrix", or "{prefix}quaternion" and '
                         f'"{prefix}translation"')  # fmt: skip
    return r, t * scale


def load_targets(
    path: str | os.PathLike, units: str = "m", for_poses: bool = True
) -> np.ndarray:
    """Read a targets JSON: `{"targets": [[x, y, z], ...]}`, the positions of the plate's
    measured targets in {P} (with `for_poses`, at least 3, not collinear: a pose is fitted
    to each row; else any number, for the output-error method), in the file's `"units"` or
    `units`; with `"tool_to_plate"` (a transform object as in `load_transform`, translation
    in the same units) the targets are given in a tool frame {T} and mapped into {P}.
    Returns `(K, 3)` metres."""
    path = Path(path)
    doc, scale = _load_json_object(path, TARGETS_KEYS, ("targets",), units)
    targets = _point_list(path, "targets", doc["targets"]) * scale
    if "tool_to_plate" in doc:
        r, t = _transform_from(path, "tool_to_plate.", doc["tool_to_plate"], scale)
        targets = targets @ r.T + t
    problem = target_layout_problem(targets) if for_poses else None
    if problem:
        raise InputError(
            f'{path}: "targets": {problem} to fit a pose to each row; --method output-error '
            "calibrates from any number of targets"
        )
    return targets


DISTANCE_SETUP_KEYS = ("pivot", "tool", "frame", "units")


def load_distance_setup(
    path: str | os.PathLike,
    units: str = "m",
    world_to_base: tuple[np.ndarray, np.ndarray] | None = None,
) -> DistanceSetup:
    """Read a distance-instrument setup JSON: `{"pivot": [x, y, z], "tool": [x, y, z],
    "frame": "base" | "world"}`: the fixed pivot in {B} (or, with `"frame": "world"`, in
    the tracker frame {W}, mapped into {B} by `world_to_base`, then required) and the tool
    point in {P}, in the file's `"units"` or `units`. Returns metres."""
    path = Path(path)
    doc, scale = _load_json_object(path, DISTANCE_SETUP_KEYS, ("pivot", "tool"), units)
    pivot = _float_array(path, "pivot", doc["pivot"], (3,)) * scale
    tool = _float_array(path, "tool", doc["tool"], (3,)) * scale
    frame = doc.get("frame", "base")
    if frame not in ("base", "world"):
        raise InputError(f'{path}: "frame": expected "base" or "world", got {str(frame)[:40]!r}')
    if frame == "world":
        if world_to_base is None:
            raise InputError(f'{path}: "frame": "world" needs --world-to-base (the pivot is '
                             "given in the tracker frame)")  # fmt: skip
        r, t = world_to_base
        pivot = r @ pivot + t
    return DistanceSetup(pivot=pivot, tool=tool)


@dataclasses.dataclass(frozen=True)
class PartialCampaign:
    """A target-point or distance file as read for the output-error method: the
    measurements (metres; points in the file's frame, or in {B} after a world-to-base
    transform) and their spreadsheet row numbers."""

    measurements: PointMeasurements | DistanceMeasurements
    rows: np.ndarray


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
    numbered = _csv_rows(path)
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
    return PartialCampaign(PointMeasurements(fixed, commands, points), row_numbers)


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
    fixed_leg, commands, points, path: str | os.PathLike, units: str = "m"
) -> None:
    """Write a target-point measurements CSV (`fixed_leg,l1..l6,t1_x..tK_z`), lengths in
    `units`, atomically; refuses NaN or infinite values."""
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
    atomic_write_text(path, "\n".join(lines) + "\n")


# --- plans -------------------------------------------------------------------------------


def load_plan(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a plan CSV, header `fixed_leg,l1..l6` (the measurements CSV's first columns):
    `(fixed_leg (n,), commands (n, 6))`, readings in metres, every one positive, the fixed
    reading constant within each group."""
    path = Path(path)
    row_numbers, values = _read_table(path, PLAN_COLUMNS)
    fixed, commands = values[:, 0].astype(np.int64), values[:, 1:]
    bad = np.argwhere(commands <= 0)
    if len(bad):
        r, c = bad[0]
        raise InputError(
            f"{path}: row {row_numbers[r]}, column l{c + 1}: leg reading {commands[r, c]:g} m "
            "is not positive"
        )
    _check_groups(path, row_numbers, fixed, commands)
    return fixed, commands


def save_plan(fixed_leg: np.ndarray, commands: np.ndarray, path: str | os.PathLike) -> None:
    """Write a plan CSV (the `load_plan` format), atomically, 17 significant digits."""
    commands = np.asarray(commands, np.float64)
    if not np.isfinite(commands).all():
        raise ValueError("plan contains NaN or infinite values; nothing written")
    lines = [",".join(PLAN_COLUMNS)]
    for leg, row in zip(np.asarray(fixed_leg), commands):
        lines.append(f"{int(leg)}," + ",".join(f"{v:.17g}" for v in row))
    atomic_write_text(path, "\n".join(lines) + "\n")


# --- writing ----------------------------------------------------------------------------


def check_output_directory(path: str | os.PathLike) -> Path:
    """`path` as a Path when files can be written in it: an existing directory, or a new
    one whose parent exists; else an `InputError` naming it."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    if not out.exists() and not out.parent.is_dir():
        raise InputError(f"{out}: parent directory {out.parent} does not exist")
    return out


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` (UTF-8) to `path` via a temporary file in the same directory and a
    rename."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` via a temporary file in the same directory and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, _file_mode(path))  # mkstemp makes 0600; give a normal file's mode
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _file_mode(path: Path) -> int:
    """The mode for a new version of `path`: the old file's, or 0666 less the umask."""
    try:
        return path.stat().st_mode & 0o777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask
