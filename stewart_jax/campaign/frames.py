"""The frame of the measurements, and the {W} -> {B} transform (beyond the paper).

One rule for every method and instrument:

- Full poses and target points are in the base frame {B} unless said otherwise: the
  geometry is identified in their frame.
- Measurements in another frame {W} (a tracker's, a motion-capture room's) come with the
  {W} -> {B} transform, given or estimated. They are mapped into {B} before any fit; the
  transform is part of the result and of the geometry JSON, and `verify` maps held-back
  measurements of the same frame with it.
- An estimated transform fixes the one thing the data cannot see, where {B} lies in {W}, on
  the base joints: {B} is the frame in which the identified base joints' least-squares
  rigid fit to the nominal's is the identity (same centroid, no rotation). A rigid motion of
  the base frame changes no prediction in {W}, so this choice moves nothing the data see.
- Distances have no frame: the pivot of a distance setup is in {B} (a setup given in {W}
  is mapped by a given transform when it is read).

Estimation (`estimate_world_to_base`): a first transform from the rigid fit of the
nominal's predictions (its FK poses at the rows' readings) to the measurements; a fit of
the geometry in that frame; the rigid fit of the identified base joints onto the nominal's,
composed with it. The caller then fits once more with the data mapped by the result, so
every reported quantity is in the final {B}.
"""

import dataclasses

import numpy as np

from ..model.geometry import Geometry, plate_rms_radius
from ..model.kinematics import forward_kinematics_once
from ..model.rotations import rotation_angle
from .measurement import DistanceMeasurements, PointMeasurements
from .tracker import apply_transform, fit_poses, invert_transform, target_points

FRAMES = ("base", "world")
Transform = tuple[np.ndarray, np.ndarray]


def compose(outer: Transform, inner: Transform) -> Transform:
    """`outer ∘ inner`: `x -> R_o (R_i x + t_i) + t_o`."""
    (ro, to), (ri, ti) = outer, inner
    return ro @ ri, ro @ ti + to


def to_base(measurements, world_to_base: Transform | None):
    """Poses or target points in {W} mapped into {B} by `world_to_base` `(R, t)` (x_B =
    R x_W + t); unchanged when it is None. Distances have no frame (refused)."""
    if world_to_base is None:
        return measurements
    r, t = (np.asarray(a, np.float64) for a in world_to_base)
    if isinstance(measurements, DistanceMeasurements):
        raise ValueError("distances have no frame: map the distance setup's pivot into {B} "
                         "instead")  # fmt: skip
    if isinstance(measurements, PointMeasurements):
        return dataclasses.replace(measurements, points=np.asarray(measurements.points) @ r.T + t)
    rot, trans = apply_transform((r, t), np.asarray(measurements.rotation),
                                 np.asarray(measurements.translation))  # fmt: skip
    return dataclasses.replace(measurements, rotation=rot, translation=trans)


def rotation_deg(r: np.ndarray) -> float:
    """The angle of a rotation matrix, degrees (`rotations.rotation_angle`: exact near 0)."""
    return float(np.degrees(rotation_angle(np.asarray(r, np.float64))))


def _axis_points(rotation, translation, length):
    """Points that fix a pose: its origin and three axis points at `length`, `(n, 4, 3)`."""
    return target_points(np.vstack([np.zeros(3), length * np.eye(3)]), rotation, translation)


def initial_world_to_base(nominal: Geometry, measurements, targets=None) -> Transform:
    """{W} -> {B} from the rigid fit of the nominal's predictions (FK at the rows' readings,
    from the home pose) to the measured poses or points (rows the nominal cannot reach are
    left out)."""
    fk = forward_kinematics_once(nominal, np.asarray(measurements.commands, np.float64))
    ok = np.array(fk.valid, bool)
    if isinstance(measurements, PointMeasurements):
        measured = np.asarray(measurements.points, np.float64)
        ok &= np.isfinite(measured).all(axis=(1, 2))
        predicted = target_points(targets, np.asarray(fk.rotation), np.asarray(fk.translation))
    else:
        length = plate_rms_radius(nominal)
        predicted = _axis_points(np.asarray(fk.rotation), np.asarray(fk.translation), length)
        measured = _axis_points(np.asarray(measurements.rotation, np.float64),
                                np.asarray(measurements.translation, np.float64), length)
        ok &= np.isfinite(measured).all(axis=(1, 2))
    if ok.sum() < 3:
        raise ValueError(
            f"the nominal's forward kinematics reaches {int(ok.sum())} of {len(ok)} rows: too "
            "few to start the {W} -> {B} estimate (check the units and the nominal)"
        )
    r, t, _ = fit_poses(predicted[ok].reshape(-1, 3), measured[ok].reshape(1, -1, 3))
    return invert_transform((r[0], t[0]))  # the fit maps {B} to {W}


def base_alignment(base: np.ndarray, nominal_base: np.ndarray) -> Transform:
    """The rigid motion `(R, t)` whose image of the identified base joints `(6, 3)` fits the
    nominal's best (least squares, Kabsch)."""
    r, t, _ = fit_poses(np.asarray(base, np.float64), np.asarray(nominal_base, np.float64)[None])
    return r[0], t[0]


def estimate_world_to_base(nominal: Geometry, measurements, fit, targets=None) -> Transform:
    """The {W} -> {B} transform of measurements in {W} (see the module): `fit(measurements
    in a frame near {B})` returns the identified geometry."""
    first = initial_world_to_base(nominal, measurements, targets)
    geometry = fit(to_base(measurements, first))
    return compose(base_alignment(geometry.base, nominal.base), first)


def frame_report(source: str | None, world_to_base: Transform | None,
                 distances: bool = False) -> dict:
    """The frame entry of a calibration's JSON and summary: `{"measurements": "base" |
    "world", "world_to_base": None | "given" | "estimated", "geometry", "transform"}`
    (`distances`: a distance campaign's, which has no frame of its own)."""
    if distances:
        return {"measurements": "base", "world_to_base": None, "transform": None,
                "geometry": "{B}: the frame of the distance setup's pivot; the rotation "
                "about the pivot, which no distance sees, is fixed closest to the nominal"}
    if source is None:
        return {"measurements": "base", "world_to_base": None,
                "geometry": "{B}: the measurements' frame", "transform": None}  # fmt: skip
    r, t = world_to_base
    geometry = ("{B}: the measurements mapped by the given {W} -> {B} transform"
                if source == "given" else
                "{B}: the frame in which the identified base joints' rigid fit to the "
                "nominal's is the identity (same centroid, no rotation)")  # fmt: skip
    return {"measurements": "world", "world_to_base": source, "geometry": geometry,
            "transform": {"rotation_deg": rotation_deg(r),
                          "translation_m": np.asarray(t, np.float64).tolist()}}  # fmt: skip


def frame_line(frame: dict, distances: bool = False) -> str:
    """One summary line on the frames of a calibration (`frame_report`; `distances`: of a
    distance campaign)."""
    if distances:
        return ("frame: distances have no frame; the geometry and the pivot are in {B}, its "
                "rotation about the pivot fixed closest to the nominal")
    if frame["measurements"] == "base":
        return "frame: measurements in {B}; the geometry is in their frame"
    tr = frame["transform"]
    moved = (f"rotation {tr['rotation_deg']:.4f} deg, translation "
             f"{np.round(tr['translation_m'], 6).tolist()} m")  # fmt: skip
    if frame["world_to_base"] == "given":
        return (f"frame: measurements in {{W}}, mapped into {{B}} by the given transform "
                f"({moved}); written with the geometry, verify uses it")  # fmt: skip
    return (f"frame: measurements in {{W}}; estimated {{W}} -> {{B}}: {moved}; {{B}} is where "
            "the identified base joints fit the nominal's (same centroid, no rotation); "
            "written with the geometry, verify uses it")  # fmt: skip
