"""`stewart-jax` command line: simulate, calibrate, verify, design, reproduce. It only
wires.

Bad input exits with status 2 and one line on stderr naming the file and the row, column or
leg; nothing is written then, and no input is ever overwritten.
"""

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import __version__
from .calibration import LIFT_CONDITION_LIMIT, METHODS, Calibration, calibrate
from .geometry import perturb_geometry, zhuang_roth_1993
from .io import (
    UNITS,
    InputError,
    atomic_write_text,
    load_geometry,
    load_plan,
    load_targets,
    load_transform,
    read_campaign,
    save_geometry,
    save_measurements,
    save_plan,
    save_point_measurements,
)
from .measurement import (
    NOISE_TYPES,
    PAPER_FIXED_LENGTH_M,
    PAPER_SPAN_M,
    Measurements,
    measure_commands,
    noise_half_widths,
    simulate_measurements,
)
from .planning import DESIGN_METHODS, OBJECTIVES, DesignConstraints, design
from .tracker import apply_transform, invert_transform, target_points
from .verification import verification_residuals


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage as well)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _output_file(path: str, inputs: list[str]) -> Path:
    out = Path(path)
    if not out.parent.is_dir():
        raise InputError(f"{out}: output directory {out.parent} does not exist")
    if out.is_dir():
        raise InputError(f"{out}: is a directory, expected a file path")
    for src in inputs:
        if Path(src).resolve() == out.resolve():
            raise InputError(f"{out}: output path is the same as the input {src}")
    return out


def _output_dir(path: str, files: list[str], inputs: list[str]) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    if not out.exists() and not out.parent.is_dir():
        raise InputError(f"{out}: parent directory {out.parent} does not exist")
    for name in files:
        for src in inputs:
            if Path(src).resolve() == (out / name).resolve():
                raise InputError(f"{out / name}: output would overwrite the input {src}")
    return out


def _finite(x):
    """A float for JSON, or None for NaN / infinity (never written as NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _diagnostics_dict(cal: Calibration) -> dict:
    d = jax.tree.map(np.asarray, cal.diagnostics)
    obs = cal.observability()
    std = cal.std
    cost_unit = (
        "m4" if cal.method == "per-leg" else ("chi2" if cal.chi_square is not None else "m2")
    )
    out = {
        "method": cal.method,
        "units": "m",
        "stewart_jax_version": __version__,
        "legs": [
            {
                "leg": i + 1,
                "configurations": int(d.configurations[i]),
                "iterations": int(d.iterations[i]),
                "converged": bool(d.converged[i]),
                f"cost_{cost_unit}": float(d.cost[i]),
                "rank": int(d.rank[i]),
                "condition_number": float(d.condition_number[i]),
                "singular_values": d.singular_values[i].tolist(),
                "observability": {k: float(v[i]) for k, v in obs.items()},
                "start": cal.start[i],
                "lift_condition_number": _finite(cal.lift_condition[i]),
                "std_base_m": std[i, :3].tolist(),
                "std_plate_m": std[i, 3:6].tolist(),
                "std_offset_m": float(std[i, 6]),
                "covariance_m2": cal.covariance[i].tolist(),
                "normalised_chi_square": (
                    None if cal.chi_square is None else float(cal.chi_square[i])
                ),
            }
            for i in range(6)
        ],
    }
    if cal.chi_square is not None:
        lo, hi = cal.chi_square_bounds
        out["chi_square_consistent_range"] = [lo, hi]
        out["noise_consistent"] = bool(np.all((cal.chi_square >= lo) & (cal.chi_square <= hi)))
    if cal.predicted is not None:
        out["predicted_pose_error_at_measured_commands"] = cal.predicted
    if cal.method == "joint" and cal.per_leg_diagnostics is not None:
        per_leg = cal.observability("per-leg")
        out["per_leg_problem_observability"] = [
            {k: float(v[i]) for k, v in per_leg.items()} for i in range(6)
        ]
    return out


def _summary(cal: Calibration) -> str:
    d = jax.tree.map(np.asarray, cal.diagnostics)
    off = np.asarray(cal.geometry.offsets)
    std = cal.std
    lines = [
        f"method {cal.method}",
        "leg  configs  iters  converged  rank  condition  start    max std b,p m  "
        "offset m (std)" + ("  chi2/dof" if cal.chi_square is not None else ""),
    ]
    for i in range(6):
        lines.append(
            f"{i + 1:>3}  {d.configurations[i]:>7}  {d.iterations[i]:>5}  "
            f"{'yes' if d.converged[i] else 'NO':>9}  {d.rank[i]:>4}  "
            f"{d.condition_number[i]:>9.3g}  {cal.start[i]:<7}  {std[i, :6].max():>13.2e}  "
            f"{off[i]:>+9.6f} ({std[i, 6]:.1e})"
            + (f"  {cal.chi_square[i]:>8.3f}" if cal.chi_square is not None else "")
        )
    if cal.chi_square is not None:
        lo, hi = cal.chi_square_bounds
        ok = np.all((cal.chi_square >= lo) & (cal.chi_square <= hi))
        lines.append(
            f"residuals {'are' if ok else 'are NOT'} consistent with the given pose noise "
            f"(99 % range of chi2/dof: {lo:.3f}-{hi:.3f})"
        )
    ill = np.flatnonzero(cal.lift_condition >= LIFT_CONDITION_LIMIT)
    if ill.size:
        lines.append(
            f"closed-form start ill-conditioned for legs {', '.join(str(i + 1) for i in ill)} "
            f"(condition number up to {np.nanmax(cal.lift_condition):.2g}): not used"
        )
    p = cal.predicted
    if p and p.get("poses"):
        lines.append(
            f"predicted pose error at the {p['poses']} measured commands: position mean "
            f"{p['pos_err_mean_m']:.2e} m (95 %: {p['pos_err_p95_m']:.2e} m), orientation mean "
            f"{p['rot_err_mean_rad']:.2e} rad (95 %: {p['rot_err_p95_rad']:.2e} rad)"
        )
    return "\n".join(lines)


def _data_inputs(args) -> list[str]:
    return [p for p in (args.measurements, args.targets, args.world_to_base) if p]


def _read_data(args, require_groups: bool):
    """The measurements of `--measurements` (poses, or target points with `--targets`), in
    metres, mapped into {B} with `--world-to-base`; prints the rows a pose fit rejected."""
    if args.max_fit_residual is not None and not args.max_fit_residual > 0:
        raise InputError(f"--max-fit-residual: must be positive, got {args.max_fit_residual}")
    targets = load_targets(args.targets, args.units) if args.targets else None
    transform = load_transform(args.world_to_base, args.units) if args.world_to_base else None
    campaign = read_campaign(
        args.measurements, require_groups=require_groups, units=args.units, targets=targets,
        max_fit_residual_m=args.max_fit_residual, world_to_base=transform,
    )  # fmt: skip
    if campaign.fit_rms_m is not None:
        print(
            f"pose fits of {len(campaign.rows)} rows to {len(targets)} targets: RMS residual "
            f"median {np.median(campaign.fit_rms_m):.3g} m, max {campaign.fit_rms_m.max():.3g} m"
        )
    if campaign.rejected_rows:
        rows = ", ".join(str(r) for r in campaign.rejected_rows[:20])
        more = " ..." if len(campaign.rejected_rows) > 20 else ""
        print(
            f"rejected {len(campaign.rejected_rows)} rows with a pose-fit residual above "
            f"{args.max_fit_residual:g} m: rows {rows}{more}"
        )
    return campaign


def _fit_dict(campaign) -> dict:
    """Per-row pose-fit residuals of a target-point file, for the JSON outputs."""
    return {
        "rows": [int(r) for r in campaign.rows],
        "rms_residual_m": [_finite(v) for v in campaign.fit_rms_m],
        "rejected_rows": list(campaign.rejected_rows),
    }


def cmd_calibrate(args) -> int:
    inputs = _data_inputs(args) + ([args.nominal] if args.nominal else [])
    out = _output_file(args.output, inputs)
    nominal = load_geometry(args.nominal, args.units) if args.nominal else None
    campaign = _read_data(args, require_groups=args.method == "per-leg")
    measurements = campaign.measurements
    if args.pose_noise is not None and not all(np.isfinite(v) and v >= 0 for v in args.pose_noise):
        raise InputError(f"--pose-noise: expected two numbers >= 0, got {args.pose_noise}")
    try:
        cal = calibrate(
            nominal, measurements, method=args.method, max_iterations=args.max_iterations,
            pose_noise=None if args.pose_noise is None else tuple(args.pose_noise),
        )  # fmt: skip
    except ValueError as e:  # e.g. no nominal and too few configurations for the lift
        raise InputError(f"{args.measurements}: {e}") from None
    problems = cal.problems()
    if problems:
        raise InputError(f"{args.measurements}: " + "; ".join(problems))
    g = cal.geometry
    if not all(np.isfinite(np.asarray(v)).all() for v in (g.base, g.plate, g.offsets)):
        raise InputError(f"{args.measurements}: identification produced non-finite values")
    diagnostics = _diagnostics_dict(cal)
    if campaign.fit_rms_m is not None:
        diagnostics["pose_fit"] = _fit_dict(campaign)
    save_geometry(cal.geometry, out, diagnostics=diagnostics)
    print(_summary(cal))
    print(f"wrote {out}")
    return 0


def cmd_verify(args) -> int:
    inputs = [args.geometry] + _data_inputs(args)
    out = _output_file(args.output, inputs) if args.output else None
    geometry = load_geometry(args.geometry, args.units)
    campaign = _read_data(args, require_groups=False)
    m = campaign.measurements
    errors = verification_residuals(geometry, m.commands, m.rotation, m.translation)
    ok = np.asarray(errors.valid)
    pos, rot = np.asarray(errors.position_m), np.asarray(errors.rotation_rad)
    rows = campaign.rows
    if not ok.any():
        raise InputError(
            f"{args.measurements}: the geometry {args.geometry} reaches none of the measured "
            "configurations (wrong frame or units?)"
        )

    def stats(x):
        x = x[ok]
        return {"mean": float(x.mean()), "rms": float(np.sqrt(np.mean(x**2))),
                "p95": float(np.percentile(x, 95)), "max": float(x.max())}  # fmt: skip

    report = {
        "units": "m, rad",
        "rows": int(len(rows)),
        "unreachable_rows": [int(r) for r in rows[~ok]],
        "position_m": stats(pos),
        "rotation_rad": stats(rot),
        "per_row": [
            {
                "row": int(r),
                "fixed_leg": int(f),
                "position_m": _finite(p),
                "rotation_rad": _finite(q),
            }  # fmt: skip
            for r, f, p, q in zip(rows, np.asarray(m.fixed_leg), pos, rot)
        ],
    }
    if campaign.fit_rms_m is not None:
        report["pose_fit"] = _fit_dict(campaign)
    worst = np.argsort(np.where(ok, pos, -np.inf))[::-1][:5]
    p, q = report["position_m"], report["rotation_rad"]
    print(f"verified {args.geometry} on {ok.sum()} of {len(rows)} configurations of "
          f"{args.measurements}")  # fmt: skip
    print(f"  position error:    mean {p['mean']:.3g} m, RMS {p['rms']:.3g} m, "
          f"95 % {p['p95']:.3g} m, max {p['max']:.3g} m")  # fmt: skip
    print(f"  orientation error: mean {q['mean']:.3g} rad, RMS {q['rms']:.3g} rad, "
          f"95 % {q['p95']:.3g} rad, max {q['max']:.3g} rad")  # fmt: skip
    print("  worst rows (position): " + ", ".join(f"row {rows[i]} {pos[i]:.3g} m" for i in worst))
    if not ok.all():
        print(f"  {int((~ok).sum())} rows the geometry cannot reach: rows "
              + ", ".join(str(r) for r in rows[~ok][:20]))  # fmt: skip
    if out is not None:
        atomic_write_text(out, json.dumps(report, indent=2, allow_nan=False) + "\n")
        print(f"wrote {out}")
    return 0


def cmd_simulate(args) -> int:
    files = ["nominal.json", "truth.json", "measurements.csv"]
    inputs = [
        p for p in (args.nominal, args.plan, args.targets, args.world_to_base, args.truth) if p
    ]
    out = _output_dir(args.output_dir, files, inputs)
    nominal = load_geometry(args.nominal, args.units) if args.nominal else zhuang_roth_1993()
    if args.configurations < 1:
        raise InputError(f"--configurations: must be at least 1, got {args.configurations}")
    if not args.span[0] < args.span[1]:
        raise InputError(f"--span: low {args.span[0]} must be below high {args.span[1]}")
    key_truth, key_meas = jax.random.split(jax.random.PRNGKey(args.seed))
    if args.truth:  # measure a given platform (e.g. held-back data of an earlier run's)
        truth = load_geometry(args.truth, args.units)
    else:
        truth = perturb_geometry(key_truth, nominal, args.perturbation, args.offset_perturbation)
    if args.plan:
        measurements, note = _measure_plan(args, key_meas, truth)
    else:
        measurements, note = _random_campaign(args, key_meas, truth)
    points = None
    if args.targets:
        points = _tracker_points(args, key_meas, measurements)
        note += f", {points.shape[1]} targets a row in the tracker frame ({args.units})"
    elif args.tracker_noise is not None or args.world_to_base:
        raise InputError("--tracker-noise and --world-to-base need --targets")
    out.mkdir(exist_ok=True)
    save_geometry(nominal, out / "nominal.json")
    save_geometry(truth, out / "truth.json")
    if points is None:
        save_measurements(measurements, out / "measurements.csv")
    else:
        save_point_measurements(measurements.fixed_leg, measurements.commands, points,
                                out / "measurements.csv", args.units)  # fmt: skip
    print(f"simulated {note} in {out}/: {', '.join(files)}")
    return 0


def _tracker_points(args, key, measurements):
    """What a tracker in frame {W} would read: each target at `R p_k + t` in {B}, mapped into
    {W} (`--world-to-base` gives {W} -> {B}), plus Gaussian noise `--tracker-noise` (m,
    per coordinate). The pose noise of `--noise` is not added on top."""
    targets = load_targets(args.targets, args.units)
    sigma = args.tracker_noise or 0.0
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"--tracker-noise: expected a number >= 0, got {args.tracker_noise}")
    if args.noise != "none":
        raise InputError("--noise is for pose measurements; with --targets use --tracker-noise")
    rot, trans = np.asarray(measurements.rotation), np.asarray(measurements.translation)
    if args.world_to_base:
        base_to_world = invert_transform(load_transform(args.world_to_base, args.units))
        rot, trans = apply_transform(base_to_world, rot, trans)
    points = target_points(targets, rot, trans)
    noise = np.asarray(jax.random.normal(jax.random.fold_in(key, 7), points.shape))
    return points + sigma * noise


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


def cmd_design(args) -> int:
    inputs = [args.nominal] if args.nominal else []
    out = _output_file(args.output, inputs)
    nominal = load_geometry(args.nominal) if args.nominal else zhuang_roth_1993()
    for name in ("restarts", "steps"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name}: must be at least 1, got {getattr(args, name)}")
    try:
        constraints = DesignConstraints(
            stroke=tuple(args.stroke),
            joint_angle_rad=math.radians(args.joint_angle),
            max_tilt_rad=math.radians(args.max_tilt),
            max_fk_condition=args.max_condition,
            robust_m=args.margin,
        )
        result = design(
            jax.random.PRNGKey(args.seed), nominal, args.configurations, method=args.method,
            objective=args.objective, constraints=constraints, restarts=args.restarts,
            steps=args.steps, progress=True,
        )  # fmt: skip
    except ValueError as e:
        raise InputError(str(e)) from None
    save_plan(result.plan.fixed_leg, result.plan.commands, out)
    v, v0 = result.values, result.start_values
    print(
        f"designed {len(result.plan.fixed_leg)} configurations ({args.method}, objective "
        f"{args.objective}): {v0[args.objective]:.4g} at the random start -> "
        f"{v[args.objective]:.4g}; predicted RMS parameter error {v0['a-opt']:.3g} -> "
        f"{v['a-opt']:.3g} m, RMS position error {v0['pose']:.3g} -> {v['pose']:.3g} m "
        "(Table II noise V)"
    )
    print(f"wrote {out}")
    return 0


REPRODUCE_FILES = [
    "table1.md",
    "fig4_convergence.png",
    "fig5_noise.png",
    "fig6_configurations.png",
    "report.json",
    "report.md",
]


def cmd_reproduce(args) -> int:
    from . import plots
    from .paper import report_markdown, reproduce, table1_markdown

    out = _output_dir(args.output_dir, REPRODUCE_FILES, [])
    if args.trials is not None and args.trials < 1:
        raise InputError(f"--trials: must be at least 1, got {args.trials}")
    trials = args.trials or (32 if args.quick else 1000)
    report = reproduce(trials, seed=args.seed, chunk=min(trials, 250))
    out.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out) as tmp:  # figures: written, then renamed
        tmp = Path(tmp)
        plots.fig4_convergence(report, tmp / "fig4_convergence.png")
        plots.fig5_noise(report, tmp / "fig5_noise.png")
        plots.fig6_configurations(report, tmp / "fig6_configurations.png")
        for name in ("fig4_convergence.png", "fig5_noise.png", "fig6_configurations.png"):
            os.replace(tmp / name, out / name)
    atomic_write_text(out / "table1.md", table1_markdown(report))
    atomic_write_text(out / "report.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    text = report_markdown(report)
    atomic_write_text(out / "report.md", text)
    for c in report["claims"]:
        print(f"[{'holds' if c['holds'] else 'DOES NOT HOLD'}] {c['claim']}: {c['measured']}")
    print(f"wrote {', '.join(REPRODUCE_FILES)} in {out}/ ({report['settings']['elapsed_s']:.0f} s)")
    return 0


def _data_arguments(p) -> None:
    p.add_argument("--targets", help="targets JSON: the measurements are target points")
    p.add_argument("--units", default="m", choices=list(UNITS),
                   help="lengths in the input files (outputs are in metres)")  # fmt: skip
    p.add_argument("--world-to-base", help="transform JSON {W} -> {B} for the measured poses")
    p.add_argument("--max-fit-residual", type=float, metavar="M",
                   help="reject rows whose pose-fit RMS residual exceeds this, m")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="stewart-jax",
        description="Kinematic calibration of Stewart platforms (Zhuang & Roth 1993) in JAX.",
    )
    parser.add_argument("--version", action="version", version=f"stewart-jax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("calibrate", help="identify the geometry from measured configurations")
    p.add_argument(
        "--nominal",
        help="nominal geometry JSON (a start of the LM; optional when the data allow a "
        "closed-form start)",
    )
    p.add_argument("--measurements", required=True, help="measurements CSV")
    p.add_argument("--output", required=True, help="identified geometry JSON to write")
    p.add_argument("--method", default="joint", choices=list(METHODS))
    p.add_argument(
        "--pose-noise",
        type=float,
        nargs=2,
        metavar=("ROT_RAD", "POS_M"),
        help="device pose noise, standard deviations per axis: weight the joint residuals",
    )
    p.add_argument("--max-iterations", type=int, default=100)
    _data_arguments(p)
    p.set_defaults(run=cmd_calibrate)

    p = sub.add_parser("verify", help="score a calibration on held-back measured configurations")
    p.add_argument("--geometry", required=True, help="calibrated geometry JSON")
    p.add_argument("--measurements", required=True, help="measurements CSV (poses or points)")
    p.add_argument("--output", help="JSON report to write (per row and summarised)")
    _data_arguments(p)
    p.set_defaults(run=cmd_verify)

    p = sub.add_parser("simulate", help="simulate a fixed-leg measurement campaign")
    p.add_argument("--output-dir", required=True, help="directory for the three files")
    p.add_argument("--nominal", help="nominal geometry JSON (default: the paper's)")
    p.add_argument("--noise", default="none", choices=list(NOISE_TYPES), help="Table II type")
    p.add_argument("--configurations", type=int, default=18, help="configurations per leg")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--perturbation", type=float, default=0.03, help="joint error half-width, m")
    p.add_argument("--offset-perturbation", type=float, default=0.01, help="offset half-width, m")
    p.add_argument("--fixed-length", type=float, default=PAPER_FIXED_LENGTH_M, help="m")
    p.add_argument("--span", type=float, nargs=2, default=PAPER_SPAN_M, metavar=("LOW", "HIGH"))
    p.add_argument(
        "--plan", help="plan CSV (stewart-jax design): measure these configurations instead"
    )
    p.add_argument("--truth", help="true geometry JSON to measure (default: a perturbed nominal)")
    p.add_argument("--targets", help="targets JSON: write target points as a tracker would")
    p.add_argument("--tracker-noise", type=float, help="tracker point noise, m (std, per axis)")
    p.add_argument("--world-to-base", help="transform JSON {W} -> {B}: where the tracker is")
    p.add_argument("--units", default="m", choices=list(UNITS), help="lengths in the files")
    p.set_defaults(run=cmd_simulate)

    p = sub.add_parser("design", help="design the calibration configurations (a plan CSV)")
    p.add_argument("--nominal", help="nominal geometry JSON (default: the paper's)")
    p.add_argument(
        "--configurations", type=int, required=True,
        help="configurations per leg group (per-leg), or 6 M free ones (joint)",
    )  # fmt: skip
    p.add_argument("--method", default="per-leg", choices=list(DESIGN_METHODS))
    p.add_argument("--objective", default="a-opt", choices=list(OBJECTIVES))
    p.add_argument("--stroke", type=float, nargs=2, metavar=("MIN", "MAX"),
                   default=DesignConstraints().stroke, help="leg stroke, m")  # fmt: skip
    p.add_argument("--joint-angle", type=float, default=80.0, help="ball-joint cone limit, deg")
    p.add_argument("--max-tilt", type=float, default=45.0, help="plate tilt limit, deg")
    p.add_argument("--max-condition", type=float, default=DesignConstraints().max_fk_condition,
                   help="FK Jacobian condition number limit")  # fmt: skip
    p.add_argument("--margin", type=float, default=DesignConstraints().robust_m,
                   help="reachability margin: platforms this far off reach it, m")  # fmt: skip
    p.add_argument("--restarts", type=int, default=8)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--output", required=True, help="plan CSV to write")
    p.set_defaults(run=cmd_design)

    p = sub.add_parser("reproduce", help="the paper's simulation study on its geometry")
    p.add_argument("--output-dir", default="reproduce_output")
    p.add_argument("--trials", type=int, help="trials per point (default 1000; --quick 32)")
    p.add_argument("--quick", action="store_true", help="a small, fast run (for tests)")
    p.add_argument("--seed", type=int, default=1993)
    p.set_defaults(run=cmd_reproduce)
    return parser


def _enable_compilation_cache() -> None:
    """JAX's persistent compilation cache in the user's cache directory, so that a second
    run of a command skips most compilation; `STEWART_JAX_NO_CACHE=1` turns it off and
    `STEWART_JAX_CACHE_DIR` moves it."""
    if os.environ.get("STEWART_JAX_NO_CACHE", "") not in ("", "0"):
        return
    default = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "stewart_jax"
    path = Path(os.environ.get("STEWART_JAX_CACHE_DIR", default))
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # an unwritable home: run without the cache
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _enable_compilation_cache()
    try:
        return args.run(args)
    except InputError as e:
        print(f"stewart-jax: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `stewart-jax verify ... | head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
