"""`stewart-jax simulate`: a simulated campaign (fixed-leg, free poses, a plan; poses,
tracker points or distances) written as the files a real campaign would give."""


import json

import jax
import jax.numpy as jnp
import numpy as np

from ..campaign.frames import (
    compose,
    map_sessions,
    session_index,
    session_report,
    through_world,
    to_base,
    vector_frame,
)
from ..campaign.io.csv_files import (
    save_distance_measurements,
    save_measurements,
    save_point_measurements,
)
from ..campaign.io.json_files import load_distance_setup, load_geometry, load_targets, save_geometry
from ..campaign.io.parsing import InputError
from ..campaign.io.plans import load_plan
from ..campaign.io.writing import atomic_write_text
from ..campaign.measurement import Measurements, measured_distances, noise_half_widths
from ..campaign.simulation import (
    DEFAULT_WORKSPACE,
    measure_commands,
    simulate_free_poses,
    simulate_measurements,
)
from ..campaign.tracker import apply_transform, invert_transform, target_points
from ..model.geometry import perturb_geometry, zhuang_roth_1993
from .common import _campaign_ranges, _given_transform, _output_dir


def cmd_simulate(args) -> int:
    files = ["nominal.json", "truth.json", "measurements.csv"]
    if args.sessions != 1:
        files.append("sessions.json")
    inputs = [p for p in (args.nominal, args.plan, args.targets, args.world_to_base,
                          args.truth, args.distance_setup) if p]  # fmt: skip
    out = _output_dir(args.output_dir, files, inputs, args.overwrite)
    nominal = load_geometry(args.nominal, args.units) if args.nominal else zhuang_roth_1993()
    if args.configurations < 1:
        raise InputError(f"--configurations: must be at least 1, got {args.configurations}")
    ranges = _campaign_ranges(args, nominal)
    if not (np.isfinite(args.scale_perturbation) and 0 <= args.scale_perturbation < 0.5):
        raise InputError(
            f"--scale-perturbation: expected a half-width in [0, 0.5), got "
            f"{args.scale_perturbation}"
        )
    if args.free is not None and args.plan:
        raise InputError("--free and --plan: give one campaign, not both")
    if args.workspace is not None and args.free is None:
        raise InputError("--workspace needs --free N")
    if args.free is not None and args.free < 1:
        raise InputError(f"--free: must be at least 1, got {args.free}")
    if args.workspace is not None and not all(np.isfinite(v) and v >= 0 for v in args.workspace):
        raise InputError(f"--workspace: expected four numbers >= 0, got {args.workspace}")
    key_truth, key_meas = jax.random.split(jax.random.PRNGKey(args.seed))
    if args.truth:  # measure a given platform (e.g. held-back data of an earlier run's)
        truth = load_geometry(args.truth, args.units)
    else:
        truth = perturb_geometry(key_truth, nominal, args.perturbation, args.offset_perturbation,
                                 args.scale_perturbation)  # fmt: skip
    if args.plan:
        measurements, note = _measure_plan(args, key_meas, truth)
    elif args.free is not None:
        measurements, note = _free_campaign(args, key_meas, truth)
    else:
        measurements, note = _random_campaign(args, key_meas, truth)
    labels, moves = _sessions(args, key_meas, len(measurements.commands))
    if moves is not None:  # each session's rows as its moved station measures them
        index, order = session_index(labels)
        measurements = map_sessions(measurements, index, [invert_transform(m) for m in moves])
        note += (f", in {args.sessions} sessions (the instrument moved "
                 f"{args.station_move[0]:g} deg and {args.station_move[1]:g} mm between them)")
    points = distances = None
    if args.targets and args.distance_setup:
        raise InputError("--targets and --distance-setup: give one instrument, not both")
    if args.targets:
        points = _tracker_points(args, key_meas, measurements)
        note += f", {points.shape[1]} targets a row in the tracker frame ({args.units})"
    elif args.distance_setup:
        distances = _distances(args, key_meas, measurements)
        note += f", one distance a row ({args.units})"
    elif args.tracker_noise is not None:
        raise InputError("--tracker-noise needs --targets or --distance-setup")
    elif args.world_to_base:  # poses as a motion-capture system in {W} would give them
        measurements = to_base(measurements, invert_transform(_given_transform(args)))
        note += " (poses in the frame {W} of --world-to-base)"
    out.mkdir(exist_ok=True)
    save_geometry(nominal, out / "nominal.json")
    save_geometry(truth, out / "truth.json")
    if moves is not None:
        truth_frames = session_report(order, index, moves)
        if args.world_to_base:
            truth_frames = through_world(truth_frames, _given_transform(args))
        atomic_write_text(out / "sessions.json", json.dumps(
            {"sessions": truth_frames, "units": "m", "note": "each session's instrument "
             "frame to {B} (matrix), and its move into the first session's frame"},
            indent=2) + "\n")  # fmt: skip
    if distances is not None:
        save_distance_measurements(measurements.fixed_leg, measurements.commands, distances,
                                   out / "measurements.csv", args.units)  # fmt: skip
    elif points is None:
        save_measurements(measurements, out / "measurements.csv", sessions=labels)
    else:
        save_point_measurements(measurements.fixed_leg, measurements.commands, points,
                                out / "measurements.csv", args.units, sessions=labels)  # fmt: skip
    print(f"simulated {note} in {out}/: {', '.join(files)}")
    if args.nominal and not args.plan:
        print(ranges)
    return 0


def _sessions(args, key, rows: int):
    """`(labels (rows,) or None, moves or None)`: `--sessions N` deals the rows to N
    sessions in consecutive blocks (labels s1, s2, ...); each later session's station is
    moved by `--station-move` (a rotation of DEG about a random axis, a shift of MM in a
    random direction) from the one before, `moves[s]` its frame's transform into the
    first's."""
    if args.sessions == 1:
        return None, None
    if args.sessions < 1 or args.sessions > rows:
        raise InputError(f"--sessions: expected 1 to {rows} (the rows), got {args.sessions}")
    if args.distance_setup:
        raise InputError("--sessions: distances have no frame (sessions are for poses and "
                         "target points)")  # fmt: skip
    deg, mm = args.station_move
    if not (np.isfinite(deg) and np.isfinite(mm) and deg >= 0 and mm >= 0):
        raise InputError(f"--station-move: expected DEG MM >= 0, got {deg} {mm}")
    block = np.arange(rows) * args.sessions // rows
    labels = np.array([f"s{b + 1}" for b in block], dtype=object)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel()[-1] + 4049)
    moves = [(np.eye(3), np.zeros(3))]
    for _ in range(1, args.sessions):
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        step = vector_frame(np.r_[np.radians(deg) * axis / np.linalg.norm(axis),
                                  mm * 1e-3 * shift / np.linalg.norm(shift)])  # fmt: skip
        moves.append(compose(step, moves[-1]))
    return labels, moves


def _tracker_points(args, key, measurements):
    """What a tracker in frame {W} would read: each target at `R p_k + t` in {B}, mapped into
    {W} (`--world-to-base` gives {W} -> {B}), plus Gaussian noise `--tracker-noise` (m,
    per coordinate). The pose noise of `--noise` is not added on top."""
    targets = load_targets(args.targets, args.units, for_poses=False)
    sigma = args.tracker_noise or 0.0
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"--tracker-noise: expected a number >= 0, got {args.tracker_noise}")
    if args.noise != "none":
        raise InputError("--noise is for pose measurements; with --targets use --tracker-noise")
    rot, trans = np.asarray(measurements.rotation), np.asarray(measurements.translation)
    if args.world_to_base:
        base_to_world = invert_transform(_given_transform(args))
        rot, trans = apply_transform(base_to_world, rot, trans)
    points = target_points(targets, rot, trans)
    noise = np.asarray(jax.random.normal(jax.random.fold_in(key, 7), points.shape))
    return points + sigma * noise


def _distances(args, key, measurements):
    """What a distance instrument of `--distance-setup` would read (pivot in {B}, or in {W}
    with `--world-to-base`), plus Gaussian noise `--tracker-noise` (m)."""
    setup = load_distance_setup(args.distance_setup, args.units, _given_transform(args))
    sigma = args.tracker_noise or 0.0
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"--tracker-noise: expected a number >= 0, got {args.tracker_noise}")
    if args.noise != "none":
        raise InputError("--noise is for pose measurements; with --distance-setup use "
                         "--tracker-noise")  # fmt: skip
    d = measured_distances(setup, measurements.rotation, measurements.translation)
    return d + sigma * np.asarray(jax.random.normal(jax.random.fold_in(key, 8), d.shape))


def _random_campaign(args, key, truth):
    campaign = simulate_measurements(
        key,
        truth,
        configurations=args.configurations,
        noise=args.noise,
        fixed_lengths=args.fixed_length,
        span=tuple(args.span),
    )
    reach, drawn = np.asarray(campaign.reachable), np.asarray(campaign.drawn)
    for i in range(6):
        if reach[i] < args.configurations:
            raise InputError(
                f"leg {i + 1}: only {reach[i]} reachable command sets in {drawn[i]} random "
                f"draws with leg {i + 1} fixed at {args.fixed_length} m, "
                f"{args.configurations} needed; change --fixed-length or --span"
            )
    note = (
        f"{6 * args.configurations} configurations ({args.configurations} a leg, "
        f"noise {args.noise})"
    )
    return campaign.measurements, note


def _free_campaign(args, key, truth):
    """`--free N` poses drawn uniformly in `--workspace` around the home pose, commanded by
    inverse kinematics under the truth (`fixed_leg` 0)."""
    workspace = tuple(args.workspace) if args.workspace else DEFAULT_WORKSPACE
    campaign = simulate_free_poses(key, truth, args.free, workspace=workspace, noise=args.noise,
                                   span=tuple(args.span))  # fmt: skip
    found, drawn = int(campaign.reachable[0]), int(campaign.drawn[0])
    if found < args.free:
        raise InputError(
            f"--free: only {found} valid poses in {drawn} random draws in the workspace "
            f"{workspace} (m, m, m, deg) with every leg within --span {tuple(args.span)}; "
            "shrink --workspace or widen --span"
        )
    dx, dy, dz, tilt = workspace
    note = (
        f"{found} free poses (workspace +-{dx:g}, {dy:g}, {dz:g} m, tilt {tilt:g} deg, "
        f"{drawn} drawn; noise {args.noise})"
    )
    return campaign.measurements, note


def _measure_plan(args, key, truth):
    """Measure a plan's rows on the simulated platform; rows it cannot reach are left out
    (as on a real campaign) and reported."""
    fixed, commands = load_plan(args.plan)
    rot, trans, reached = measure_commands(
        key, truth, jnp.asarray(commands), noise_half_widths(args.noise)
    )
    reached = np.asarray(reached)
    if not reached.any():
        raise InputError(f"{args.plan}: the simulated platform reaches none of the planned rows")
    keep = np.flatnonzero(reached)
    m = Measurements(fixed[keep], commands[keep], np.asarray(rot)[keep], np.asarray(trans)[keep])
    note = f"{len(keep)} planned configurations (noise {args.noise})"
    if len(keep) < len(fixed):
        missed = ", ".join(str(r + 2) for r in np.flatnonzero(~reached)[:10])
        note += (
            f"; {len(fixed) - len(keep)} rows the platform cannot reach left out (rows {missed})"
        )
    return m, note
