"""`stewart-jax compensate`: desired poses in, leg commands out (problem 4), with the stroke
and working-mode checks and the forward-kinematics round trip of every command; and, for a
controller that keeps its own model (`--controller-geometry`), the corrected poses to
command it (`--output-poses`)."""

import math

import jax
import numpy as np

from .._version import __version__
from ..campaign.io.json_files import load_geometry, load_transform
from ..campaign.io.parsing import InputError
from ..campaign.io.poses import (
    length_scale,
    read_poses,
    save_corrected_poses,
    save_leg_commands,
)
from ..campaign.tracker import apply_transform, invert_transform
from ..model.compensation import corrected_poses, leg_commands
from ..model.kinematics import WorkingMode
from .common import _output_file

MAX_LISTED = 10  # rows named in the summary; all are in the CSV


def _rows(rows) -> str:
    listed = ", ".join(str(int(r)) for r in rows[:MAX_LISTED])
    more = f" and {len(rows) - MAX_LISTED} more" if len(rows) > MAX_LISTED else ""
    return ("row " if len(rows) == 1 else "rows ") + listed + more


def _outputs(args):
    """The checked output paths (commands CSV, corrected-poses CSV; None where not asked)."""
    if not args.output and not args.output_poses:
        raise InputError("compensate: give --output (the leg commands CSV) and/or "
                         "--output-poses (with --controller-geometry: the corrected poses)")
    if bool(args.output_poses) != bool(args.controller_geometry):
        given, missing = (("--output-poses", "--controller-geometry") if args.output_poses
                          else ("--controller-geometry", "--output-poses"))  # fmt: skip
        raise InputError(f"{given}: needs {missing} (the corrected poses are the controller "
                         "geometry's FK of the calibrated readings)")  # fmt: skip
    inputs = [args.geometry, args.poses] + [f for f in (args.world_to_base,
                                                         args.controller_geometry) if f]
    paths = [_output_file(f, inputs, args.overwrite) if f else None
             for f in (args.output, args.output_poses)]  # fmt: skip
    if all(paths) and paths[0].resolve() == paths[1].resolve():
        raise InputError(f"{paths[1]}: --output and --output-poses are the same file")
    return paths


def _reasons(commands, corrected) -> list[str]:
    """Why each pose has no corrected pose ('' where it has one): comma-free CSV cells."""
    out = []
    for k in range(len(corrected.ok)):
        why = []
        legs = np.flatnonzero(~np.asarray(commands.in_stroke[k])) + 1
        if len(legs):
            why.append("out of stroke: legs " + " ".join(str(i) for i in legs))
        if not commands.in_mode[k]:
            why.append("outside the working mode")
        if not commands.round_trip_converged[k]:
            why.append("no exact FK round trip under the calibrated geometry")
        if not corrected.solved[k]:
            why.append("no FK solution of the controller geometry in the working mode")
        out.append("; ".join(why))
    return out


def cmd_compensate(args) -> int:
    out, poses_out = _outputs(args)
    scale = length_scale(args.units)
    geometry = load_geometry(args.geometry)
    controller = load_geometry(args.controller_geometry) if args.controller_geometry else None
    poses = read_poses(args.poses, units=args.units, pose_format=args.pose_format)
    rotation, translation = poses.rotation, poses.translation
    world_to_base = None
    if args.world_to_base:
        world_to_base = load_transform(args.world_to_base, units=args.units)
        rotation, translation = apply_transform(world_to_base, rotation, translation)
    stroke = None
    if args.stroke is not None:
        low, high = args.stroke
        if not 0 < low < high:
            raise InputError(f"--stroke: need 0 < MIN < MAX, got {low:g} {high:g}")
        stroke = (low * scale, high * scale)
    for name in ("joint_angle", "max_tilt"):
        if not 0 < getattr(args, name) <= 180:
            raise InputError(f"--{name.replace('_', '-')}: must be in (0, 180] degrees")
    mode = WorkingMode(max_tilt_rad=math.radians(args.max_tilt),
                       max_joint_angle_rad=math.radians(args.joint_angle))  # fmt: skip
    if controller is None:
        commands, corrected = leg_commands(geometry, rotation, translation, stroke, mode=mode), None
    else:
        corrected = jax.device_get(corrected_poses(geometry, controller, rotation, translation,
                                                   stroke, mode=mode))  # fmt: skip
        commands = corrected.needed
    rows = poses.row_numbers
    if out is not None:
        save_leg_commands(out, commands, rows, args.units)
    if corrected is not None:
        r, t = corrected.rotation, corrected.translation
        if world_to_base is not None:  # back in the poses file's frame
            r, t = apply_transform(invert_transform(world_to_base), r, t)
        save_corrected_poses(poses_out, r, t, corrected.ok, corrected.correction_m,
                             corrected.correction_rad, _reasons(commands, corrected), rows,
                             poses.pose_format, args.units, poses.columns)  # fmt: skip
    ok = np.asarray(commands.ok)
    print(f"compensate ({__version__}): {len(rows)} poses of {args.poses} "
          f"({poses.pose_format} columns) -> leg commands under {args.geometry}")  # fmt: skip
    print(f"  {int(ok.sum())} of {len(rows)} in the stroke and the working mode, with an exact "
          "round trip" + ("" if stroke else " (no --stroke: readings not checked for travel)"))
    stroke_rows = rows[~np.asarray(commands.in_stroke).all(axis=-1)]
    if len(stroke_rows):
        print(f"  out of stroke: {_rows(stroke_rows)} of {args.poses}")
    mode_rows = rows[~np.asarray(commands.in_mode)]
    if len(mode_rows):
        print(f"  outside the working mode (tilt {args.max_tilt:g} deg, joint angle "
              f"{args.joint_angle:g} deg): {_rows(mode_rows)}")  # fmt: skip
    trip = np.asarray(commands.round_trip_converged)
    if not trip.all():
        print(f"  forward kinematics from home does not return the pose: {_rows(rows[~trip])}")
    error = np.nanmax(np.where(trip, np.asarray(commands.round_trip_m), np.nan), initial=0.0)
    print(f"  round trip (FK of the commands from home): largest position error "
          f"{error / scale:.2g} {args.units}")  # fmt: skip
    if corrected is not None:
        _say_corrected(args, corrected, rows, scale)
    for path in (out, poses_out):
        if path is not None:
            print(f"wrote {path}")
    return 0


def _say_corrected(args, corrected, rows, scale) -> None:
    ok = np.asarray(corrected.ok)
    print(f"  corrected poses for the controller geometry {args.controller_geometry}: "
          f"{int(ok.sum())} of {len(rows)} ok (through its own kinematics they give the "
          f"calibrated machine's readings; largest leg mismatch "
          f"{np.max(corrected.residual_m[ok], initial=0.0) / scale:.2g} {args.units})")  # fmt: skip
    if ok.any():
        size_m, size_rad = corrected.correction_m[ok], corrected.correction_rad[ok]
        print(f"  correction: median {np.median(size_m) / scale:.3g} {args.units}, largest "
              f"{size_m.max() / scale:.3g} {args.units} and {np.degrees(size_rad.max()):.3g} "
              "deg")  # fmt: skip
    if not ok.all():
        print(f"  not corrected (empty pose cells, the reason in the CSV): {_rows(rows[~ok])} "
              f"of {args.poses}")  # fmt: skip
