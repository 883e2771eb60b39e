"""JSON inputs and outputs: the geometry (and an instrument's geometry), targets, the
{W} -> {B} transform and a distance setup."""

import json
import os
from pathlib import Path

import numpy as np

from ...model.geometry import Geometry
from ...model.rotations import quaternion_to_matrix
from ..measurement import DistanceSetup
from ..tracker import target_layout_problem
from .parsing import (
    QUATERNION_NORM_TOLERANCE,
    InputError,
    _float_array,
    _load_json_object,
    _units_scale,
)
from .writing import atomic_write_text

GEOMETRY_KEYS = ("base", "plate", "offsets", "scale", "units", "diagnostics",
                 # written by the output-error method, not part of the geometry:
                 "targets", "pivot", "tool", "world_to_base", "sessions")
MAX_ABS_SCALE = 0.5  # a reading scale error beyond +-50 % is a wrong file, not a drive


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
    3) in {P}, "pivot": (3,) in {B}, "tool": (3,) in {P}, "world_to_base": (R, t),
    "sessions": {label: {"matrix": 4x4}}}` (each session's frame to {B}), each present only
    when the file has it."""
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
    if "sessions" in doc:  # each session's instrument frame to {B}
        if not isinstance(doc["sessions"], dict) or not doc["sessions"]:
            raise InputError(f'{path}: "sessions": expected an object of session labels')
        out["sessions"] = {}
        for label, w in doc["sessions"].items():
            if not isinstance(w, dict):
                raise InputError(f'{path}: "sessions.{label}": expected an object with a '
                                 '"matrix"')  # fmt: skip
            inner = _units_scale(f'{path}: "sessions.{label}.units"', w.get("units", "m"))
            body = {k: v for k, v in w.items() if k != "units"}
            r, t = _transform_from(path, f"sessions.{label}.", body, inner)
            out["sessions"][str(label)] = {"matrix": np.vstack([np.c_[r, t], [0, 0, 0, 1]])}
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


# --- targets and frames ----------------------------------------------------------------

TARGETS_KEYS = ("targets", "units", "tool_to_plate", "noise")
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
        raise InputError(f"{path}: unknown key {json.dumps(prefix + unknown[0][:40])}")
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
    _noise_of(path, doc, scale)  # checked by every method that reads the file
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


DISTANCE_SETUP_KEYS = ("pivot", "tool", "frame", "units", "noise")


def load_noise(path: str | os.PathLike, kind: str, units: str = "m") -> float | None:
    """The instrument's noise an instrument file states, or None: a targets JSON's (`kind`
    "points") or a distance setup JSON's ("distances") optional `"noise"`, the standard
    deviation per coordinate or distance in the file's `"units"` (or `units`). Returns
    metres."""
    path = Path(path)
    keys, required = ((TARGETS_KEYS, ("targets",)) if kind == "points" else
                      (DISTANCE_SETUP_KEYS, ("pivot", "tool")))  # fmt: skip
    doc, scale = _load_json_object(path, keys, required, units)
    return _noise_of(path, doc, scale)


def _noise_of(path, doc: dict, scale: float) -> float | None:
    """An instrument file's `"noise"` in metres (checked), or None."""
    if "noise" not in doc:
        return None
    v = doc["noise"]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
        raise InputError(f'{path}: "noise": expected a standard deviation > 0 (in the file\'s '
                         f"units), got {json.dumps(v)[:40]}")  # fmt: skip
    return float(v) * scale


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
    _noise_of(path, doc, scale)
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
