"""`stewart-jax compensate`: desired poses in, leg commands out (problem 4), with the stroke
and working-mode checks and the forward-kinematics round trip of every command."""

import math

import numpy as np

from .._version import __version__
from ..campaign.io.json_files import load_geometry, load_transform
from ..campaign.io.parsing import InputError
from ..campaign.io.poses import length_scale, read_poses, save_leg_commands
from ..campaign.tracker import apply_transform
from ..model.compensation import leg_commands
from ..model.kinematics import WorkingMode
from .common import _output_file

MAX_LISTED = 10  # rows named in the summary; all are in the CSV


def _rows(rows) -> str:
    listed = ", ".join(str(int(r)) for r in rows[:MAX_LISTED])
    more = f" and {len(rows) - MAX_LISTED} more" if len(rows) > MAX_LISTED else ""
    return ("row " if len(rows) == 1 else "rows ") + listed + more


def cmd_compensate(args) -> int:
    inputs = [args.geometry, args.poses] + ([args.world_to_base] if args.world_to_base else [])
    out = _output_file(args.output, inputs, args.overwrite)
    scale = length_scale(args.units)
    geometry = load_geometry(args.geometry)
    poses = read_poses(args.poses, units=args.units, pose_format=args.pose_format)
    rotation, translation = poses.rotation, poses.translation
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
    commands = leg_commands(geometry, rotation, translation, stroke, mode=mode)
    save_leg_commands(out, commands, poses.row_numbers, args.units)
    rows = poses.row_numbers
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
    print(f"wrote {out}")
    return 0
