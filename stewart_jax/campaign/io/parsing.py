"""Reading input files: `InputError` (one line naming the file and the row, column or leg),
numbers, units, JSON objects and CSV tables checked as they are read.

Rows are numbered as in a spreadsheet: the header is row 1, the first configuration row 2."""

import csv
import io as _io
import json
import math
from pathlib import Path

import numpy as np

QUATERNION_NORM_TOLERANCE = 1e-6
MAX_ABS_VALUE = 1e6  # larger numbers in an input file are typos (or would overflow), not data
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


def _units_scale(where, units, table=UNITS) -> float:
    """Metres per unit of `units` in `table` (default the input files' m and mm)."""
    if units not in table:
        *first, last = table
        expected = f"{', '.join(first)} or {last}"
        raise InputError(f"{where}: unknown units {str(units)[:20]!r} (expected {expected})")
    return table[units]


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
        shown = json.dumps(unknown[0][:40])  # escaped: a key may hold a newline
        raise InputError(f'{path}: unknown key {shown} (expected {", ".join(keys)})')
    for key in required:
        if key not in doc:
            raise InputError(f'{path}: missing key "{key}"')
    if "units" in doc and not isinstance(doc["units"], str):
        raise InputError(f'{path}: "units": expected "m" or "mm"')
    return doc, _units_scale(f'{path}: "units"', doc.get("units", units))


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
    """Parse a CSV (or its `_csv_rows`) whose header names exactly `columns` (any order):
    `(row numbers (n,), values (n, len(columns)))` in `columns` order, every value a finite
    number and, where the first column is `fixed_leg`, every `fixed_leg` a leg number 0-6."""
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
        if columns[0] == "fixed_leg" and (leg != int(leg) or not 0 <= leg <= 6):
            raise InputError(
                f"{path}: row {row}, column fixed_leg: {fields[col['fixed_leg']][:40]!r} is "
                "not a leg number 1-6 (or 0 for a free configuration)"
            )
    return np.array([n for n, _ in data]), values


def _unit_quaternions(path, row_numbers, q: np.ndarray) -> np.ndarray:
    """Quaternions `(n, 4)` of a CSV's rows (`qw,qx,qy,qz`), each checked to have norm 1
    within `QUATERNION_NORM_TOLERANCE` (the row named otherwise), then normalised."""
    norms = np.linalg.norm(q, axis=1)
    for row, norm in zip(row_numbers, norms):
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise InputError(
                f"{path}: row {row}, columns qw,qx,qy,qz: quaternion norm {norm:.9g} is "
                f"not 1 (tolerance {QUATERNION_NORM_TOLERANCE:g})"
            )
    return q / norms[:, None]
