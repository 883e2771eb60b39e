"""Checks of a campaign against the geometry before any fit: numpy, well under a second.

A campaign in the wrong units, or measured on another machine, makes the fit run for seconds
and fail far from the cause ("the forward kinematics has no solution at the estimate"). Its
readings say so at once:

- the actual leg lengths the readings give under the nominal, `(1 + s) l + Δl`, are the
  size of the machine (between `1 / SIZE_FACTOR` and `SIZE_FACTOR` times its joint circles'
  radius);
- full poses in {B} imply leg lengths by inverse kinematics: the readings agree with them
  to a fraction of the machine's size (`LENGTH_FRACTION` of the joint radius, for the
  median row; a nominal centimetres off stays far inside it);
- plate positions (poses and target points in {B}) lie within `REACH_FACTOR` joint radii
  of the base, the median row and every row;
- and no single row's readings are `ROW_LENGTH_FACTOR` joint radii off its pose's (a row
  typed wrong).

A failure is one `InputError` line naming the file, the row (spreadsheet numbering) and the
column, and `--units` where a factor of 1000 would explain it. Data in a frame {W} whose
transform is estimated are checked by their readings only."""

import json
from pathlib import Path

import numpy as np

from .io.parsing import InputError
from .measurement import DistanceMeasurements, Measurements, PointMeasurements

SIZE_FACTOR = 30.0
LENGTH_FRACTION = 0.5
REACH_FACTOR = 20.0
ROW_LENGTH_FACTOR = 2.0  # one row's readings this many joint radii off its pose
UNIT_FACTORS = {"mm": 1e-3, "m": 1e3}  # a file in mm read as m is 1000x too large


def _joint_radius(nominal) -> float:
    base = np.asarray(nominal.base, np.float64)
    plate = np.asarray(nominal.plate, np.float64)
    r = [np.sqrt(np.mean(np.sum((a - a.mean(0)) ** 2, -1))) for a in (base, plate)]
    return float(max(r))


def _declared_units(path) -> str | None:
    """The `"units"` a geometry JSON declares, if it is readable and has one."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    u = doc.get("units") if isinstance(doc, dict) else None
    return u if isinstance(u, str) else None


def _units_hint(ratio: float, units: str, nominal_path) -> str:
    """The `--units` hint when the data are about 1000x off the geometry's size."""
    declared = _declared_units(nominal_path) if nominal_path else None
    where = f" ({nominal_path} declares \"units\": \"{declared}\")" if declared else ""
    if ratio > 100 and units == "m":
        return (f"; the file is probably in mm, read as m: pass --units mm{where}")
    if ratio < 1e-2 and units == "mm":
        return f"; the file is probably in m, read as mm: pass --units m{where}"
    return f"; check --units and that the geometry is this machine's{where}"


def check_campaign(measurements, nominal, *, path, rows, units: str = "m",
                   nominal_path=None, in_base: bool = True):  # fmt: skip
    """`measurements` (metres, as read) checked against the `nominal` geometry (see the
    module): returns them, or raises `InputError` naming `path`, the row and the column.
    `rows`: the spreadsheet row numbers; `in_base`: the poses or points are in {B} (else
    only the readings are checked)."""
    if nominal is None:
        return measurements
    size = _joint_radius(nominal)
    cmds = np.asarray(measurements.commands, np.float64)
    scale, offsets = np.asarray(nominal.scale), np.asarray(nominal.offsets)
    lengths = (1.0 + scale) * cmds + offsets
    ok = np.isfinite(lengths).all(1)
    if not ok.any():
        return measurements
    typical = float(np.median(np.abs(lengths[ok])))
    ratio = typical / size
    if not (1 / SIZE_FACTOR <= ratio <= SIZE_FACTOR):
        j, c = np.unravel_index(np.nanargmax(np.abs(np.log(np.abs(lengths) / size + 1e-300))),
                                lengths.shape)  # fmt: skip
        raise InputError(
            f"{path}: row {int(rows[j])}: column l{c + 1}: the readings give leg lengths of "
            f"{typical:.4g} m (median) on a machine whose joint circles are {size:.3g} m in "
            f"radius ({ratio:.3g}x){_units_hint(ratio, units, nominal_path)}"
        )
    if not in_base:
        return measurements
    if isinstance(measurements, Measurements):
        _check_poses(measurements, nominal, lengths, size, path, rows, units, nominal_path)
    elif isinstance(measurements, PointMeasurements):
        pts = np.asarray(measurements.points, np.float64)
        far = np.linalg.norm(pts - np.asarray(nominal.base).mean(0), axis=-1) / size
        median = float(np.nanmedian(far)) if np.isfinite(far).any() else 0.0
        if median > REACH_FACTOR:
            j, k = np.unravel_index(np.nanargmax(far), far.shape)
            hint = _units_hint(median, units, nominal_path)
            raise InputError(
                f"{path}: row {int(rows[j])}: column t{k + 1}_x: target points "
                f"{median * size:.4g} m (median) from the base's centre, beyond "
                f"{REACH_FACTOR:g} joint radii ({size:.3g} m){hint}"
            )
    elif not isinstance(measurements, DistanceMeasurements):
        raise TypeError(f"unknown measurements {type(measurements).__name__}")
    return measurements


def _check_poses(m, nominal, lengths, size, path, rows, units, nominal_path) -> None:
    t = np.asarray(m.translation, np.float64)
    r = np.asarray(m.rotation, np.float64)
    reach = np.linalg.norm(t - np.asarray(nominal.base).mean(0), axis=-1) / size
    fine = np.isfinite(reach)
    median = float(np.median(reach[fine])) if fine.any() else 0.0
    if median > REACH_FACTOR:
        j = int(np.nanargmax(reach))
        hint = _units_hint(median, units, nominal_path)
        raise InputError(
            f"{path}: row {int(rows[j])}: column x: plate positions {median * size:.4g} m "
            f"(median) from the base's centre, beyond {REACH_FACTOR:g} joint radii "
            f"({size:.3g} m){hint}"
        )
    far = np.flatnonzero(fine & (reach > REACH_FACTOR))
    if far.size:  # one row typed wrong, where the others are the machine's
        j = int(far[np.argmax(reach[far])])
        raise InputError(
            f"{path}: row {int(rows[j])}: column x: the plate position ({t[j, 0]:.4g}, "
            f"{t[j, 1]:.4g}, {t[j, 2]:.4g}) m is {reach[j] * size:.4g} m from the base's "
            f"centre, beyond {REACH_FACTOR:g} joint radii ({size:.3g} m) where the median row "
            f"is {median * size:.3g} m: check the row"
        )
    v = (np.asarray(nominal.base)[None] - np.einsum("nij,kj->nki", r, np.asarray(nominal.plate))
         - t[:, None])  # fmt: skip
    implied = np.linalg.norm(v, axis=-1)
    off = np.abs(lengths - implied)  # (n, 6)
    worst = np.nanmax(off, axis=1)
    fine = np.isfinite(worst)
    gross = np.flatnonzero(fine & (worst > ROW_LENGTH_FACTOR * size))
    if gross.size and np.median(worst[fine]) <= LENGTH_FRACTION * size:
        j = int(gross[np.argmax(worst[gross])])
        c = int(np.nanargmax(off[j]))
        raise InputError(
            f"{path}: row {int(rows[j])}: column l{c + 1}: the reading gives a leg length "
            f"{lengths[j, c]:.4g} m where the row's pose needs {implied[j, c]:.4g} m under the "
            f"nominal, more than {ROW_LENGTH_FACTOR:g} joint radii off where the median row "
            f"is off by {np.median(worst[fine]):.3g} m: check the row's readings and pose"
        )
    if fine.any() and np.median(worst[fine]) > LENGTH_FRACTION * size:
        j = int(np.nanargmax(worst))
        c = int(np.nanargmax(off[j]))
        ratio = float(np.nanmedian(lengths / implied))
        hint = (_units_hint(ratio, units, nominal_path) if not 0.1 < ratio < 10 else
                "; check that the poses are in {B} (--world-to-base, --measurement-frame "
                "world), the reading columns and the machine's geometry")  # fmt: skip
        raise InputError(
            f"{path}: row {int(rows[j])}: column l{c + 1}: the reading gives a leg length "
            f"{lengths[j, c]:.4g} m where the row's pose needs {implied[j, c]:.4g} m under the "
            f"nominal (median row off by {np.median(worst[fine]):.3g} m, the machine's joint "
            f"radius {size:.3g} m){hint}"
        )
