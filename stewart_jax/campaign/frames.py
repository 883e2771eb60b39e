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

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..model.geometry import Geometry, plate_rms_radius
from ..model.kinematics import forward_kinematics_once
from ..model.rotations import rotation_angle, so3_exp
from .measurement import DistanceMeasurements, PointMeasurements, take_rows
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


def axis_points(rotation, translation, length):
    """Points that fix a pose: its origin and three axis points at `length`, `(n, 4, 3)`."""
    return target_points(np.vstack([np.zeros(3), length * np.eye(3)]), rotation, translation)


def rigid_fit(source: np.ndarray, target: np.ndarray) -> Transform:
    """The rigid motion `(R, t)` with `target ≈ R source + t` for corresponding points
    `(..., 3)` (least squares, Kabsch: `tracker.fit_poses`)."""
    r, t, _ = fit_poses(np.asarray(source, np.float64).reshape(-1, 3),
                        np.asarray(target, np.float64).reshape(1, -1, 3))  # fmt: skip
    return r[0], t[0]


def initial_world_to_base(nominal: Geometry, measurements, targets=None, fk=None) -> Transform:
    """{W} -> {B} from the rigid fit of the nominal's predictions (FK at the rows' readings,
    from the home pose; `fk` those already solved, numpy) to the measured poses or points
    (rows the nominal cannot reach are left out)."""
    if fk is None:
        fk = forward_kinematics_once(nominal, np.asarray(measurements.commands, np.float64))
    ok = np.array(fk.valid, bool)
    if isinstance(measurements, PointMeasurements):
        measured = np.asarray(measurements.points, np.float64)
        ok &= np.isfinite(measured).all(axis=(1, 2))
        predicted = target_points(targets, np.asarray(fk.rotation), np.asarray(fk.translation))
    else:
        length = plate_rms_radius(nominal)
        predicted = axis_points(np.asarray(fk.rotation), np.asarray(fk.translation), length)
        measured = axis_points(np.asarray(measurements.rotation, np.float64),
                               np.asarray(measurements.translation, np.float64), length)
        ok &= np.isfinite(measured).all(axis=(1, 2))
    if ok.sum() < 3:
        raise ValueError(
            f"the nominal's forward kinematics reaches {int(ok.sum())} of {len(ok)} rows: too "
            "few to start the {W} -> {B} estimate (check the units and the nominal)"
        )
    return invert_transform(rigid_fit(predicted[ok], measured[ok]))  # the fit maps {B} to {W}


def base_alignment(base: np.ndarray, nominal_base: np.ndarray) -> Transform:
    """The rigid motion `(R, t)` whose image of the identified base joints `(6, 3)` fits the
    nominal's best (least squares, Kabsch)."""
    return rigid_fit(base, nominal_base)


def estimate_world_to_base(nominal: Geometry, measurements, fit, targets=None,
                           first_rows=None) -> Transform:  # fmt: skip
    """The {W} -> {B} transform of measurements in {W} (see the module): `fit(measurements
    in a frame near {B})` returns the identified geometry. `first_rows` `(N,)` bool: the
    rows in {W} itself (the first session's), which alone start the estimate."""
    start = measurements if first_rows is None else take_rows(measurements, first_rows)
    first = initial_world_to_base(nominal, start, targets)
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


# --- sessions: one instrument frame a session -------------------------------------------
#
# A campaign measured in several sessions (the tracker moved between stations, the motion
# capture recalibrated) has one instrument frame a session. The first session's frame (in
# file order) is the frame of the calibration, as for one session: {B}, or mapped to {B}
# by the {W} -> {B} transform. Each later session s has its own transform `(R_s, t_s)`
# into the first session's frame, estimated with the geometry (`calibrate(sessions=...)`):
# the measurement's row, mapped by it, is where the geometry predicts it.


def session_index(labels) -> tuple[np.ndarray, tuple[str, ...]]:
    """`(index (N,), labels)`: each row's session as 0, 1, ... in order of first appearance
    (the first session is 0: the calibration's frame), and the labels in that order."""
    labels = [str(v) for v in labels]
    order = list(dict.fromkeys(labels))
    lookup = {label: k for k, label in enumerate(order)}
    return np.array([lookup[v] for v in labels], np.int64), tuple(order)


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """Rotation vectors `(..., 3)` (axis times angle, rad) of rotation matrices `(..., 3,
    3)`: the angle from both its sine (the skew part) and cosine (the trace), so exact near
    0; any angle below pi."""
    r = np.asarray(r, np.float64)
    v = 0.5 * np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                        r[..., 1, 0] - r[..., 0, 1]], axis=-1)  # fmt: skip
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    c = 0.5 * (np.trace(r, axis1=-2, axis2=-1)[..., None] - 1.0)
    angle = np.arctan2(s, c)
    return np.where(s > 0, v * angle / np.where(s > 0, s, 1.0), v)


def frame_vector(transform: Transform) -> np.ndarray:
    """`(6,)` `[rotation vector, translation]` of a transform: the unknowns of a session."""
    r, t = transform
    return np.concatenate([rotation_vector(r), np.asarray(t, np.float64)])


def vector_frame(v: np.ndarray) -> Transform:
    """The transform `(R, t)` of a session's unknowns `[rotation vector, translation]` (6,)
    (`frame_vector`'s inverse)."""
    v = np.asarray(v, np.float64)
    return np.asarray(so3_exp(jnp.asarray(v[:3]))), v[3:]


def frame_stack(v: Array) -> tuple[Array, Array]:
    """`(rotations (S, 3, 3), translations (S, 3))` of every session into the first's from
    the later sessions' unknowns `v (S - 1, 6)` (the first's the identity); traceable."""
    rotations = jnp.concatenate([jnp.eye(3)[None], jax.vmap(so3_exp)(v[:, :3])])
    return rotations, jnp.concatenate([jnp.zeros((1, 3)), v[:, 3:]])


def map_sessions(measurements, index: np.ndarray, frames: list[Transform]):
    """Poses or target points with each row mapped by its session's transform `frames[s]`
    (session 0's is the identity), into the first session's frame."""
    out = measurements
    for s in range(1, len(frames)):
        rows = np.asarray(index) == s
        if not rows.any():
            continue
        moved = to_base(measurements, frames[s])
        out = dataclasses.replace(out, **{
            f: np.where(rows.reshape((-1,) + (1,) * (np.ndim(getattr(out, f)) - 1)),
                        np.asarray(getattr(moved, f)), np.asarray(getattr(out, f)))
            for f in (("points",) if isinstance(out, PointMeasurements)
                      else ("rotation", "translation"))})  # fmt: skip
    return out


def initial_session_frames(nominal: Geometry, measurements, index: np.ndarray,
                           targets=None) -> list[Transform]:  # fmt: skip
    """A first transform of every session into the first's: each session's rigid fit to
    the nominal's predictions (`initial_world_to_base` on its rows), composed with the
    inverse of the first session's, so that the nominal's own error, common to the
    sessions, cancels to first order. `[identity, (R_1, t_1), ...]`."""
    count = int(np.max(index)) + 1
    # one FK of every row (the campaign's bucket), not one a session (a program keyed by
    # where the sessions split)
    fk = forward_kinematics_once(nominal, np.asarray(measurements.commands, np.float64))
    fits = [initial_world_to_base(nominal, take_rows(measurements, index == s), targets,
                                  jax.tree.map(lambda a, s=s: np.asarray(a)[index == s], fk))
            for s in range(count)]  # fmt: skip
    back = invert_transform(fits[0])
    return [(np.eye(3), np.zeros(3))] + [compose(back, fits[s]) for s in range(1, count)]


MIN_SESSION_ROWS = 3


def check_sessions(index: np.ndarray, labels: tuple[str, ...], kind: str) -> list[str]:
    """What makes the sessions unusable, one line each: a session of fewer than
    `MIN_SESSION_ROWS` rows has too few to fix its frame against the geometry, and
    distances have no frame."""
    if kind == "distances":
        return ["distances have no frame: a session column is for poses and target points"]
    lines = []
    for s, label in enumerate(labels):
        n = int(np.sum(index == s))
        if n < MIN_SESSION_ROWS:
            lines.append(f"session {label!r} has {n} row{'s' if n != 1 else ''}: too few to fix "
                         f"its frame (at least {MIN_SESSION_ROWS})")  # fmt: skip
    return lines


def session_report(labels, index, frames: list[Transform], std=None) -> dict:
    """The `sessions` entry of a fit in {B}: per label, in file order, `{"rows",
    "rotation_deg", "translation_m"` (the move into the first session's frame), `"matrix"`
    (4x4, the session's instrument frame to {B}: the move; `through_world` composes it
    with a {W} -> {B} transform), `"units": "m"`, and with `std` `(S, 6)` the standard
    deviations of the move `"std_rotation_rad"`, `"std_translation_m"`}."""
    out = {}
    for s, label in enumerate(labels):
        r, t = (np.asarray(a, np.float64) for a in frames[s])
        entry = {"rows": int(np.sum(np.asarray(index) == s)), "rotation_deg": rotation_deg(r),
                 "rotation_rad": float(np.radians(rotation_deg(r))),
                 "translation_m": t.tolist(),
                 "matrix": np.vstack([np.c_[r, t], [0, 0, 0, 1]]).tolist(),
                 "units": "m"}  # fmt: skip
        if std is not None and s > 0:
            entry["std_rotation_rad"] = np.asarray(std[s][:3], np.float64).tolist()
            entry["std_translation_m"] = np.asarray(std[s][3:], np.float64).tolist()
        out[label] = entry
    return out


def through_world(sessions: dict, world_to_base: Transform) -> dict:
    """A session report of a fit in {B} (each "matrix" the session's move into the first
    session's frame) with each session's frame to {B} through the {W} -> {B} transform the
    rows were first mapped by (`session_report`'s `world_to_base`)."""
    out = {}
    for label, e in sessions.items():
        to_b = compose(session_transform(sessions, label), world_to_base)
        out[label] = {**e, "matrix": np.vstack([np.c_[to_b[0], to_b[1]], [0, 0, 0, 1]]).tolist()}
    return out


def session_lines(sessions: dict) -> list[str]:
    """Summary lines: each session's rows and its frame change into the first's."""
    lines = []
    for k, (label, e) in enumerate(sessions.items()):
        if k == 0:
            lines.append(f"session {label!r}: {e['rows']} rows, the calibration's frame")
            continue
        t = np.asarray(e["translation_m"])
        text = (f"session {label!r}: {e['rows']} rows, frame change {e['rotation_deg']:.4f} "
                f"deg, {np.linalg.norm(t) * 1e3:.3f} mm (translation "
                f"{np.round(t, 6).tolist()} m)")  # fmt: skip
        if "std_rotation_rad" in e:
            text += (f"; std {np.degrees(np.linalg.norm(e['std_rotation_rad'])):.2g} deg, "
                     f"{np.linalg.norm(e['std_translation_m']) * 1e3:.2g} mm")
        lines.append(text)
    return lines


def session_transform(sessions: dict, label: str) -> Transform:
    """A session's instrument frame to {B}, `(R, t)`, from a session report or a geometry
    JSON's "sessions" (its "matrix", metres)."""
    m = np.asarray(sessions[label]["matrix"], np.float64)
    return m[:3, :3], m[:3, 3]


def measurements_in_base(measurements, world_to_base: Transform | None,
                         sessions: dict | None = None, labels=None):  # fmt: skip
    """Poses or points as measured, mapped into {B}: by each row's session's transform to
    {B} where the calibration has sessions (`labels (N,)` each row's), else by
    `world_to_base` (unchanged when it is None)."""
    if not sessions or labels is None:
        return to_base(measurements, world_to_base)
    index, order = session_index(labels)
    out = to_base(measurements, session_transform(sessions, order[0]))
    frames = [(np.eye(3), np.zeros(3))] + [
        compose(session_transform(sessions, label),
                invert_transform(session_transform(sessions, order[0])))
        for label in order[1:]]  # fmt: skip
    return map_sessions(out, index, frames)
