"""Files: geometry JSON and measurement CSV, with checks that name what is wrong.

Every problem with an input raises `InputError` (a `ValueError`) whose message is one line
naming the file and the row, column or leg. Rows are numbered as in a spreadsheet: the
header is row 1, the first configuration row 2. Outputs are written atomically (a temporary
file in the same directory, then a rename), so an interrupted write leaves no partial file.
"""

import csv
import io as _io
import json
import math
import os
import tempfile
from pathlib import Path

import jax
import numpy as np

from .geometry import Geometry
from .identification import MIN_CONFIGURATIONS, MIN_JOINT_CONFIGURATIONS
from .measurement import Measurements
from .rotations import matrix_to_quaternion, quaternion_to_matrix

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
QUATERNION_NORM_TOLERANCE = 1e-6
FIXED_READING_TOLERANCE_M = 1e-9
GEOMETRY_KEYS = ("base", "plate", "offsets", "diagnostics")


class InputError(ValueError):
    """An input file (or argument) is unusable; the message is one line for the user."""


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
            if not math.isfinite(v):
                raise InputError(f"{where}[{j}]: not finite: {v}")
        out.append([float(v) for v in row])
    arr = np.array(out, dtype=np.float64)
    return arr if len(shape) == 2 else arr[0]


def _finite_constant(token: str):
    raise ValueError(token)


def load_geometry(path: str | os.PathLike) -> Geometry:
    """Read a geometry JSON: `{"base": 6x[x,y,z], "plate": 6x[x,y,z], "offsets": [6]}`
    (metres; `offsets` optional, default 0; a `"diagnostics"` object is ignored)."""
    path = Path(path)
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
        raise InputError(f'{path}: expected a JSON object with "base" and "plate"')
    unknown = sorted(set(doc) - set(GEOMETRY_KEYS))
    if unknown:
        raise InputError(
            f'{path}: unknown key "{unknown[0]}" (expected {", ".join(GEOMETRY_KEYS)})'
        )
    for key in ("base", "plate"):
        if key not in doc:
            raise InputError(f'{path}: missing key "{key}"')
    base = _float_array(path, "base", doc["base"], (6, 3))
    plate = _float_array(path, "plate", doc["plate"], (6, 3))
    offsets = (
        _float_array(path, "offsets", doc["offsets"], (6,)) if "offsets" in doc else np.zeros(6)
    )
    return Geometry(base=base, plate=plate, offsets=offsets)


def geometry_to_dict(geometry: Geometry) -> dict:
    """The geometry JSON object (metres) of `geometry`."""
    return {
        "base": np.asarray(geometry.base, np.float64).tolist(),
        "plate": np.asarray(geometry.plate, np.float64).tolist(),
        "offsets": np.asarray(geometry.offsets, np.float64).tolist(),
    }


def save_geometry(
    geometry: Geometry, path: str | os.PathLike, diagnostics: dict | None = None
) -> None:
    """Write `geometry` as JSON (metres), atomically, with an optional diagnostics object."""
    doc = geometry_to_dict(geometry)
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
    return value


def _read_table(path: Path, columns: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Parse a CSV whose header names exactly `columns` (any order; the first is
    `fixed_leg`): `(row numbers (n,), values (n, len(columns)))` in `columns` order, every
    value a finite number and every `fixed_leg` a leg number 0-6."""
    text = _read_text(path)
    try:
        rows = list(csv.reader(_io.StringIO(text, newline="")))
    except csv.Error as e:
        raise InputError(f"{path}: malformed CSV: {e}") from None
    numbered = [(i + 1, [f.strip() for f in r]) for i, r in enumerate(rows)]
    numbered = [(n, r) for n, r in numbered if any(r)]
    if not numbered:
        raise InputError(f"{path}: file is empty")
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


def load_measurements(path: str | os.PathLike, *, require_groups: bool = True) -> Measurements:
    """Read a measurements CSV with header `fixed_leg,l1..l6,x,y,z,qw,qx,qy,qz` (any column
    order): one configuration a row, readings and position in metres, unit quaternion scalar
    first; `fixed_leg` 1-6 for a fixed-leg group, 0 for a free configuration. Checks every
    value, every quaternion's norm (within 1e-6 of 1; then normalised) and every leg group
    (the fixed reading constant). With `require_groups` (the per-leg method), every leg needs
    a group of at least 7 rows (Lemma 1); otherwise (the joint method) the file needs at least
    8 rows in all."""
    path = Path(path)
    row_numbers, values = _read_table(path, MEASUREMENT_COLUMNS)
    for r, row in enumerate(row_numbers):
        q = values[r, 10:14]
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise InputError(
                f"{path}: row {row}, columns qw,qx,qy,qz: quaternion norm {norm:.9g} is not 1 "
                f"(tolerance {QUATERNION_NORM_TOLERANCE:g})"
            )
    fixed = values[:, 0].astype(np.int64)
    commands = values[:, 1:7]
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
                    f"{path}: leg {leg}: {count} configurations with fixed_leg={leg}; "
                    f"at least {MIN_CONFIGURATIONS} are needed (Lemma 1)"
                )
    _check_groups(path, row_numbers, fixed, commands)
    quats = values[:, 10:14] / np.linalg.norm(values[:, 10:14], axis=1, keepdims=True)
    rotation = np.asarray(jax.vmap(quaternion_to_matrix)(quats))
    return Measurements(
        fixed_leg=fixed, commands=commands, rotation=rotation, translation=values[:, 7:10]
    )


def save_measurements(measurements: Measurements, path: str | os.PathLike) -> None:
    """Write measurements as CSV (the `load_measurements` format), atomically, with 17
    significant digits so a round trip is exact to the last bit."""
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


# --- plans -------------------------------------------------------------------------------

PLAN_COLUMNS = MEASUREMENT_COLUMNS[:7]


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


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` via a temporary file in the same directory and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, _file_mode(path))  # mkstemp makes 0600; give a normal file's mode
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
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
