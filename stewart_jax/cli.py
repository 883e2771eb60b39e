"""`stewart-jax` command line: simulate, calibrate, verify, design, study, reproduce. It
only wires.

Bad input exits with status 2 and one line on stderr naming the file and the row, column or
leg; nothing is written then, and no input is ever overwritten.
"""

import argparse
import dataclasses
import importlib.resources
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import __version__
from .cache import use_compilation_cache
from .calibration import (
    LIFT_CONDITION_LIMIT,
    METHODS,
    Calibration,
    calibrate,
    compare_models,
)
from .frames import FRAMES, frame_line, to_base
from .geometry import perturb_geometry, zhuang_roth_1993
from .io import (
    UNITS,
    InputError,
    atomic_write_bytes,
    atomic_write_text,
    check_output_directory,
    geometry_to_dict,
    load_distance_setup,
    load_geometry,
    load_instrument,
    load_plan,
    load_targets,
    load_transform,
    measurement_kind,
    read_campaign,
    read_partial,
    save_distance_measurements,
    save_geometry,
    save_measurements,
    save_plan,
    save_point_measurements,
)
from .lm import LOSSES
from .measurement import (
    DEFAULT_WORKSPACE,
    NOISE_TYPES,
    PAPER_FIXED_LENGTH_M,
    PAPER_SPAN_M,
    DistanceSetup,
    Measurements,
    measure_commands,
    measured_distances,
    noise_half_widths,
    simulate_free_poses,
    simulate_measurements,
)
from .outliers import MAX_REJECT_FRACTION
from .planning import DESIGN_METHODS, OBJECTIVES, DesignConstraints, design
from .reports import report, report_files
from .tracker import apply_transform, invert_transform, target_points
from .verification import Verification, verify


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
    out = check_output_directory(path)
    for name in files:
        for src in inputs:
            if Path(src).resolve() == (out / name).resolve():
                raise InputError(f"{out / name}: output would overwrite the input {src}")
    return out


def _report_dir(args, kind: str, inputs: list[str]) -> Path | None:
    """The `--report` directory, checked before any work: a directory or a new one in an
    existing parent, whose files would overwrite no input and not the `--output` file."""
    if not getattr(args, "report", None):
        return None
    try:
        d = check_output_directory(args.report)
    except InputError as e:
        raise InputError(f"--report {e}") from None
    outputs = [args.output] if getattr(args, "output", None) else []
    for name in report_files(kind):
        for src in inputs + outputs:
            if Path(src).resolve() == (d / name).resolve():
                raise InputError(f"--report {d / name}: would overwrite {src}")
    return d


def _write_report(args, result, directory, timings, **kw) -> None:
    """Build and write the report of `result`; its own stages are timed in it."""
    sources = {"command": "stewart-jax " + " ".join(args.argv)}
    r = report(result, directory, sources=sources, timings_s=timings, progress=True, **kw)
    print(f"wrote {directory / 'index.html'} ({len(r.figures)} figures, report.json)")


class _Clock:
    """Wall-clock seconds of named stages, in order."""

    def __init__(self):
        self.stages, self._t = {}, time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + now - self._t
        self._t = now


def _finite(x):
    """A float for JSON, or None for NaN / infinity (never written as NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _row_list(indices, rows) -> list[int]:
    """Spreadsheet row numbers of measurement row indices."""
    return [int(rows[i]) for i in indices]


def _diagnostics_dict(cal: Calibration, rows: np.ndarray) -> dict:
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
                **({"scale": float(np.asarray(cal.geometry.scale)[i]),
                    "std_scale": float(std[i, 7])} if cal.leg_scale else {}),  # fmt: skip
                "covariance_m2": cal.covariance[i].tolist(),
                "robust_residual_std_m": float(cal.robust_std_m[i]),
                "f_scale_m": None if cal.f_scale_m is None else float(cal.f_scale_m[i]),
                "normalised_chi_square": (
                    None if cal.chi_square is None else float(cal.chi_square[i])
                ),
            }
            for i in range(6)
        ],
    }
    out["model"] = "leg scale" if cal.leg_scale else "geometric"
    out["parameters"] = list(cal.parameter_names)
    out["loss"] = cal.loss
    out["outlier_threshold"] = cal.outlier_threshold
    out["outlier_rows"] = _row_list(cal.outliers, rows)
    out["rejected_rows"] = _row_list(cal.rejected, rows)
    out["rows_used"] = int(len(rows) - len(cal.rejected))
    out["undetermined"] = [dict(u) for u in cal.undetermined]
    out["problems"] = cal.problems()
    out["warnings"] = _warnings(cal, rows)
    if cal.cross_validation is not None:
        out["cross_validation"] = cal.cross_validation
    if cal.chi_square is not None:
        lo, hi = cal.chi_square_bounds
        out["chi_square_consistent_range"] = [lo, hi]
        out["noise_consistent"] = bool(np.all((cal.chi_square >= lo) & (cal.chi_square <= hi)))
    if cal.predicted is not None:
        out["predicted_pose_error_at_measured_commands"] = {
            **cal.predicted, "rows": out["rows_used"],
            "outliers_in_fit": bool(cal.outliers),
        }  # fmt: skip
    if cal.method == "joint" and cal.per_leg_diagnostics is not None:
        per_leg = cal.observability("per-leg")
        out["per_leg_problem_observability"] = [
            {k: float(v[i]) for k, v in per_leg.items()} for i in range(6)
        ]
    return out


def _warnings(cal: Calibration, rows: np.ndarray) -> list[str]:
    """`Calibration.warnings()` with the outlier rows named by spreadsheet row number."""
    lines = [w for w in cal.warnings() if "suspected outlier rows" not in w]
    if cal.outliers:
        names = ", ".join(str(r) for r in _row_list(cal.outliers, rows)[:20])
        more = " ..." if len(cal.outliers) > 20 else ""
        lines.append(
            f"rows {names}{more}: suspected outliers (a leg residual beyond "
            f"{cal.outlier_threshold:g} robust standard deviations); they are in the fit, so "
            "the covariance and the predicted pose error assume they are not outliers "
            "(--reject-outliers refits without them, --loss huber bounds their influence)"
        )
    return lines


def _summary(cal: Calibration, rows: np.ndarray) -> str:
    d = jax.tree.map(np.asarray, cal.diagnostics)
    off = np.asarray(cal.geometry.offsets)
    scale = np.asarray(cal.geometry.scale)
    std = cal.std
    model = "leg-scale model (8 parameters a leg)" if cal.leg_scale else "geometric model"
    loss = "" if cal.loss == "linear" else f", {cal.loss} loss"
    lines = [
        f"method {cal.method}, {model}{loss}, {len(rows) - len(cal.rejected)} of {len(rows)} "
        "rows used",
        "leg  configs  iters  converged  rank  condition  start    max std b,p m  "
        "offset m (std)" + ("  scale (std)      " if cal.leg_scale else "")
        + ("  chi2/dof" if cal.chi_square is not None else ""),
    ]
    for i in range(6):
        lines.append(
            f"{i + 1:>3}  {d.configurations[i]:>7}  {d.iterations[i]:>5}  "
            f"{'yes' if d.converged[i] else 'NO':>9}  {d.rank[i]:>4}  "
            f"{d.condition_number[i]:>9.3g}  {cal.start[i]:<7}  {std[i, :6].max():>13.2e}  "
            f"{off[i]:>+9.6f} ({std[i, 6]:.1e})"
            + (f"  {scale[i]:>+9.6f} ({std[i, 7]:.1e})" if cal.leg_scale else "")
            + (f"  {cal.chi_square[i]:>8.3f}" if cal.chi_square is not None else "")
        )
    lines.append(frame_line(cal.frame))
    if cal.loss != "linear":
        lines.append(
            f"{cal.loss} loss, soft margin f per leg {np.min(cal.f_scale_m):.2e}-"
            f"{np.max(cal.f_scale_m):.2e} m"
        )
    if cal.rejected:
        names = ", ".join(str(r) for r in _row_list(cal.rejected, rows)[:20])
        lines.append(
            f"rejected {len(cal.rejected)} outlier rows (beyond {cal.outlier_threshold:g} "
            f"robust standard deviations) and refitted without them: rows {names}"
            + (" ..." if len(cal.rejected) > 20 else "")
        )
    cv = cal.cross_validation
    if cv is not None:
        if "skipped" in cv:
            lines.append(f"cross-validation skipped: {cv['skipped']}")
        else:
            lines.append(
                f"cross-validated RMS leg residual ({cv['folds']} folds): {cv['rms_m']:.3e} m"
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
            f"predicted pose error at the {p['poses']} measured commands used: position mean "
            f"{p['pos_err_mean_m']:.2e} m (95 %: {p['pos_err_p95_m']:.2e} m), orientation mean "
            f"{p['rot_err_mean_rad']:.2e} rad (95 %: {p['rot_err_p95_rad']:.2e} rad)"
            + (" -- assuming no outliers" if cal.outliers else "")
        )
    if not cal.outliers:
        lines.append(
            f"no suspected outlier rows (threshold {cal.outlier_threshold:g} robust standard "
            "deviations)"
        )
    lines += [f"WARNING: {w}" for w in _warnings(cal, rows)]
    return "\n".join(lines)


def _data_inputs(args) -> list[str]:
    return [p for p in (args.measurements, args.targets, args.world_to_base) if p]


def _given_transform(args):
    """`--world-to-base`, read, or None."""
    return load_transform(args.world_to_base, args.units) if args.world_to_base else None


def _check_frame_flags(args, kind: str) -> None:
    """The frame flags that contradict each other or the measurements, refused."""
    if kind == "distances" and args.measurement_frame == "world":
        raise InputError(f"--measurement-frame world: {args.measurements} holds distances, "
                         "which have no frame (a distance setup in {W} needs \"frame\": "
                         "\"world\" and --world-to-base)")  # fmt: skip
    if args.measurement_frame == "base" and args.world_to_base:
        raise InputError("--measurement-frame base and --world-to-base: the transform says the "
                         "measurements are in {W}; give one of them")  # fmt: skip


def _calibration_frame(args, kind: str) -> tuple:
    """`(transform, estimate)` for `calibrate`: the measurements are in {B} unless
    `--measurement-frame world` or `--world-to-base` says they are in {W}; then the transform
    is the file's or, without one, estimated. A `--nominal` JSON with a stored transform
    makes it the default, as `verify` does with its geometry's. Distances have no frame:
    `--world-to-base` only places a distance setup given in {W}."""
    _check_frame_flags(args, kind)
    frame = args.measurement_frame
    if kind == "distances":
        return None, False
    if args.world_to_base:
        return _given_transform(args), False
    stored = load_instrument(args.nominal, args.units).get("world_to_base") if (
        args.nominal and frame is None) else None  # fmt: skip
    if stored is not None:
        print(f"frame: {args.measurements} is in {{W}}, mapped into {{B}} by the transform "
              f"stored in {args.nominal} (--measurement-frame base if it is in {{B}}, world "
              "to estimate it anew)")  # fmt: skip
        return stored, False
    return None, frame == "world"


def _verification_frame(args, instrument: dict, kind: str) -> tuple:
    """`(transform, line)`: the {W} -> {B} transform of held-back poses or points for
    `verify`, the same for every kind, and a line saying which: `--world-to-base` when given,
    else the one stored with the geometry (its calibration data were in {W}: held-back data
    of that instrument are too), else None (the data are in {B}). `--measurement-frame
    base` says the data are in {B} whatever is stored; `--measurement-frame world` with no
    transform to use is refused. Distances have no frame (None)."""
    _check_frame_flags(args, kind)
    stored = instrument.get("world_to_base")
    frame = args.measurement_frame
    if kind == "distances":
        return None, "frame: distances have no frame; the pivot is in {B}"
    if frame == "base" or (frame is None and stored is None and not args.world_to_base):
        return None, f"frame: {args.measurements} is in {{B}}"
    if args.world_to_base:
        given = _given_transform(args)
        line = f"frame: {args.measurements} mapped into {{B}} by --world-to-base"
        if stored is not None and not all(np.allclose(a, b, rtol=0, atol=1e-12)
                                          for a, b in zip(given, stored)):  # fmt: skip
            line += f", not by the transform stored in {args.geometry}"
        return given, line
    if stored is None:
        raise InputError(f"--measurement-frame world: no {{W}} -> {{B}} transform; give "
                         f"--world-to-base ({args.geometry} stores none: its calibration data "
                         "were in {B})")  # fmt: skip
    return stored, (f"frame: {args.measurements} is in {{W}}, mapped into {{B}} by the "
                    f"transform stored in {args.geometry} (--measurement-frame base if it is "
                    "in {B})")  # fmt: skip


def _read_data(args, require_groups: bool, transform=None):
    """The measurements of `--measurements` (poses, or target points with `--targets`), in
    metres, mapped into {B} with `transform`; prints the rows a pose fit rejected."""
    if args.max_fit_residual is not None and not args.max_fit_residual > 0:
        raise InputError(f"--max-fit-residual: must be positive, got {args.max_fit_residual}")
    targets = load_targets(args.targets, args.units) if args.targets else None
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


def _check_calibrate_arguments(args) -> None:
    """The calibrate options' values, before any file is read."""
    if args.pose_noise is not None and not all(np.isfinite(v) and v >= 0 for v in args.pose_noise):
        raise InputError(f"--pose-noise: expected two numbers >= 0, got {args.pose_noise}")
    if args.f_scale is not None and not (np.isfinite(args.f_scale) and args.f_scale > 0):
        raise InputError(f"--f-scale: must be a positive number of metres, got {args.f_scale}")
    if args.f_scale is not None and args.loss == "linear":
        raise InputError("--f-scale: needs a robust --loss (huber, soft-l1 or cauchy)")
    if not (np.isfinite(args.outlier_threshold) and args.outlier_threshold > 0):
        raise InputError(
            f"--outlier-threshold: must be a positive number, got {args.outlier_threshold}"
        )
    if args.folds and args.folds < 2:
        raise InputError(f"--folds: must be 0 (none) or at least 2, got {args.folds}")
    if args.method != "output-error":
        for flag, given in (("--distance-setup", args.distance_setup),
                            ("--estimate-targets", args.estimate_targets)):  # fmt: skip
            if given:
                raise InputError(f"{flag}: needs --method output-error")
    elif args.compare_models:
        raise InputError("--compare-models: compares the joint method's two models; with "
                         "--method output-error run it twice, with and without --leg-scale")
    elif args.max_fit_residual is not None:
        raise InputError("--max-fit-residual: the output-error method fits no poses to the "
                         "points; --reject-outliers names and drops bad rows")  # fmt: skip
    if args.method == "per-leg" and (args.leg_scale or args.compare_models):
        flag = "--leg-scale" if args.leg_scale else "--compare-models"
        raise InputError(
            f"{flag}: the per-leg method cannot identify the reading scale (a fixed leg's "
            "reading is one value in its group, so its scale and offset are one number); use "
            "--method joint"
        )


def _fit_dict(campaign) -> dict:
    """Per-row pose-fit residuals of a target-point file, for the JSON outputs."""
    return {
        "rows": [int(r) for r in campaign.rows],
        "rms_residual_m": [_finite(v) for v in campaign.fit_rms_m],
        "rejected_rows": list(campaign.rejected_rows),
    }


def cmd_calibrate(args) -> int:
    clock = _Clock()
    inputs = _data_inputs(args) + [p for p in (args.nominal, args.distance_setup) if p]
    out = _output_file(args.output, inputs)
    report_dir = _report_dir(args, "calibration", inputs)
    _check_calibrate_arguments(args)
    nominal = load_geometry(args.nominal, args.units) if args.nominal else None
    if args.method == "output-error":
        return _calibrate_output_error(args, out, nominal, report_dir, clock)
    if measurement_kind(args.measurements) == "distances":
        raise InputError(f"{args.measurements}: distance measurements (column d) need "
                         "--method output-error and --distance-setup")  # fmt: skip
    transform, estimate = _calibration_frame(args, "poses")
    campaign = _read_data(args, require_groups=args.method == "per-leg")
    measurements = campaign.measurements
    clock.lap("read the measurements")
    settings = dict(
        method=args.method, max_iterations=args.max_iterations,
        pose_noise=None if args.pose_noise is None else tuple(args.pose_noise),
        loss=args.loss, f_scale_m=args.f_scale, outlier_threshold=args.outlier_threshold,
        reject_outliers=args.reject_outliers, world_to_base=transform, world_frame=estimate,
    )  # fmt: skip
    comparison = None
    try:
        if args.compare_models:
            comparison = compare_models(nominal, measurements, folds=args.folds or 5, **settings)
            cal = comparison["leg_scale" if args.leg_scale else "geometric"]
        else:
            cal = calibrate(nominal, measurements, leg_scale=args.leg_scale, folds=args.folds,
                            **settings)  # fmt: skip
    except ValueError as e:  # e.g. no nominal and too few configurations for the lift
        raise InputError(f"{args.measurements}: {e}") from None
    clock.lap("calibrate" + (" (both models, cross-validated)" if comparison else ""))
    measurements = to_base(measurements, cal.world_to_base)  # for the report: in {B}
    problems = cal.problems()
    if problems:
        raise InputError(f"{args.measurements}: " + "; ".join(problems))
    g = cal.geometry
    if not all(np.isfinite(np.asarray(v)).all() for v in jax.tree.leaves(g)):
        raise InputError(f"{args.measurements}: identification produced non-finite values")
    diagnostics = _diagnostics_dict(cal, campaign.rows)  # computes the predicted pose error
    clock.lap("predicted pose error, diagnostics")
    if campaign.fit_rms_m is not None:
        diagnostics["pose_fit"] = _fit_dict(campaign)
    if comparison is not None:
        diagnostics["model_comparison"] = {
            "cross_validated_rms_m": {"geometric": comparison["cv_rms_m"]["geometric"],
                                      "leg scale": comparison["cv_rms_m"]["leg_scale"]},
            "folds": comparison["geometric"].cross_validation["folds"],
            "supported": comparison["supported"],
            "verdict": comparison["verdict"],
        }  # fmt: skip
    diagnostics["frame"] = cal.frame
    save_geometry(cal.geometry, out, diagnostics=diagnostics, leg_scale=cal.leg_scale,
                  extra=_frame_extra(cal))  # fmt: skip
    clock.lap("write the geometry")
    print(_summary(cal, campaign.rows))
    if comparison is not None:
        print(_comparison_text(comparison, args.leg_scale))
    print(f"wrote {out}")
    if report_dir is not None:
        timings = {}
        for stage, seconds in clock.stages.items():  # calibrate's own stages under it
            timings[stage] = seconds
            if stage.startswith("calibrate"):
                timings.update({f"calibrate, of which: {k}": v for k, v in cal.timings_s.items()})
        extra = [frame_line(cal.frame)] + ([] if comparison is None else [comparison["verdict"]])
        if campaign.fit_rms_m is not None:
            level = "warning" if campaign.rejected_rows else "note"
            extra.append({"level": level, "text": _fit_line(args, campaign)})
        _write_report(args, cal, report_dir, timings, measurements=measurements,
                      nominal=nominal, rows=campaign.rows, notes=extra)  # fmt: skip
    return 0


def _frame_extra(cal) -> dict:
    """The geometry JSON's "world_to_base" (metres) of a calibration from data in {W}."""
    if cal.world_to_base is None:
        return {}
    r, t = cal.world_to_base
    return {"world_to_base": {"matrix": np.vstack([np.c_[r, t], [0, 0, 0, 1]]).tolist(),
                              "units": "m"}}  # fmt: skip


def _fit_line(args, campaign) -> str:
    """One line on the pose fits of a target-point campaign."""
    line = (f"pose fits of {len(campaign.rows)} rows to the targets: RMS residual median "
            f"{np.median(campaign.fit_rms_m):.3g} m, max {campaign.fit_rms_m.max():.3g} m")
    if campaign.rejected_rows:
        line += (f"; {len(campaign.rejected_rows)} rows rejected above "
                 f"{args.max_fit_residual:g} m: rows "
                 + ", ".join(str(r) for r in campaign.rejected_rows[:20]))  # fmt: skip
    return line


# --- output-error ------------------------------------------------------------------------

KIND_TEXT = {"points": "target points", "poses": "full poses", "distances": "distances"}


def _read_partial_data(args, transform):
    """`(measurements, rows, keyword arguments of calibrate)` for the output-error method."""
    kind = measurement_kind(args.measurements)
    if kind == "distances":
        if not args.distance_setup:
            raise InputError(f"{args.measurements}: a distance file (column d) needs "
                             "--distance-setup (the pivot in {B} and the tool point in {P})")
        if args.targets:
            raise InputError(f"--targets: {args.measurements} holds distances, not points")
        setup = load_distance_setup(args.distance_setup, args.units, transform)
        campaign = read_partial(args.measurements, units=args.units)
        return campaign.measurements, campaign.rows, dict(distance_setup=setup)
    if args.distance_setup:
        raise InputError(f"--distance-setup: {args.measurements} holds {KIND_TEXT[kind]}, "
                         "not distances (column d)")  # fmt: skip
    if kind == "points":
        if not args.targets:
            raise InputError(f"{args.measurements}: target-point columns (t1_x, ...) need a "
                             "targets file (--targets)")  # fmt: skip
        targets = load_targets(args.targets, args.units, for_poses=False)
        campaign = read_partial(args.measurements, units=args.units, targets=len(targets),
                                world_to_base=transform)  # fmt: skip
        return campaign.measurements, campaign.rows, dict(targets=targets)
    if args.estimate_targets:
        raise InputError(f"--estimate-targets: {args.measurements} holds full poses; there "
                         "are no targets to estimate")  # fmt: skip
    campaign = read_campaign(args.measurements, require_groups=False, units=args.units,
                             targets=None, world_to_base=transform)  # fmt: skip
    return campaign.measurements, campaign.rows, {}


def _calibrate_output_error(args, out, nominal, report_dir, clock) -> int:
    if nominal is None:
        raise InputError("--method output-error needs --nominal: the nominal's forward "
                         "kinematics starts every prediction")  # fmt: skip
    kind = measurement_kind(args.measurements)
    transform, estimate = _calibration_frame(args, kind)
    measurements, rows, kw = _read_partial_data(
        args, _given_transform(args) if kind == "distances" else None)
    clock.lap("read the measurements")
    try:
        cal = calibrate(
            nominal, measurements, method="output-error", leg_scale=args.leg_scale,
            pose_noise=None if args.pose_noise is None else tuple(args.pose_noise),
            loss=args.loss, f_scale_m=args.f_scale, outlier_threshold=args.outlier_threshold,
            reject_outliers=args.reject_outliers, max_iterations=args.max_iterations,
            estimate_targets=args.estimate_targets, world_to_base=transform,
            world_frame=estimate, **kw,
        )  # fmt: skip
    except ValueError as e:
        raise InputError(f"{args.measurements}: {e}") from None
    measurements = to_base(measurements, cal.world_to_base)  # for the report: in {B}
    clock.lap("calibrate")
    if cal.problems():
        raise InputError(f"{args.measurements}: " + "; ".join(cal.problems()))
    extra = {}
    if cal.targets is not None:
        extra["targets"] = np.asarray(cal.targets).tolist()
    if cal.pivot is not None:
        extra["pivot"], extra["tool"] = cal.pivot.tolist(), cal.tool.tolist()
    extra.update(_frame_extra(cal))
    save_geometry(cal.geometry, out, diagnostics=_output_error_dict(cal, rows),
                  leg_scale=cal.leg_scale, extra=extra)  # fmt: skip
    clock.lap("write the geometry")
    print(_output_error_summary(cal, rows))
    print(f"wrote {out}")
    if report_dir is not None:
        _write_report(args, cal, report_dir, clock.stages, measurements=measurements,
                      nominal=nominal, rows=rows,
                      notes=[frame_line(cal.frame, cal.kind == "distances")])  # fmt: skip
    return 0


def _output_error_warnings(cal, rows) -> list[str]:
    lines = [w for w in cal.warnings() if "suspected outlier rows" not in w]
    if cal.outliers:
        names = ", ".join(str(rows[i]) for i in cal.outliers[:20])
        lines.append(
            f"rows {names}{' ...' if len(cal.outliers) > 20 else ''}: suspected outliers (an "
            f"error beyond {cal.outlier_threshold:g} robust standard deviations); they are in "
            "the fit (--reject-outliers refits without them, --loss huber bounds them)"
        )
    if cal.unusable:
        names = ", ".join(str(rows[i]) for i in cal.unusable[:20])
        lines.append(f"rows {names}{' ...' if len(cal.unusable) > 20 else ''}: not used (the "
                     "nominal's forward kinematics has no solution at their readings)")  # fmt: skip
    return lines


def _output_error_dict(cal, rows) -> dict:
    std = cal.std
    used = len(rows) - len(cal.rejected) - len(cal.unusable)
    return {
        "method": "output-error",
        "measurement": cal.kind,
        "units": "m",
        "stewart_jax_version": __version__,
        "model": "leg scale" if cal.leg_scale else "geometric",
        "loss": cal.loss,
        "f_scale_m": None if cal.f_scale_m is None else cal.f_scale_m.tolist(),
        "rows_used": int(used),
        "unusable_rows": [int(rows[i]) for i in cal.unusable],
        "outlier_threshold": cal.outlier_threshold,
        "outlier_rows": [int(rows[i]) for i in cal.outliers],
        "rejected_rows": [int(rows[i]) for i in cal.rejected],
        "iterations": cal.iterations,
        "converged": cal.converged,
        "cost": cal.cost,
        "rms_error": cal.rms_residual,
        "robust_error_std": cal.robust_std_m.tolist(),
        "sigma": cal.sigma,
        "identifiability": {
            "parameters": len(cal.parameter_names),
            "rank": cal.rank,
            "gauge": list(cal.gauge),
            "gauge_dimension": cal.gauge_dimension,
            "dependent_parameters": list(cal.dependent_parameters),
            "undetermined": [dict(u) for u in cal.undetermined],
            "poorly_determined": [dict(u) for u in cal.poorly_determined],
        },
        "parameter_names": list(cal.parameter_names),
        "std": std.tolist(),
        "covariance": cal.covariance.tolist(),
        "predicted_error_at_measured_readings": dict(cal.predicted),
        "problems": cal.problems(),
        "warnings": _output_error_warnings(cal, rows),
        "frame": cal.frame,
    }


def _output_error_summary(cal, rows) -> str:
    used = len(rows) - len(cal.rejected) - len(cal.unusable)
    per_row = {"points": f", {len(cal.targets)} a row" if cal.targets is not None else "",
               "poses": "", "distances": ""}[cal.kind]  # fmt: skip
    model = "leg-scale model (8 parameters a leg)" if cal.leg_scale else "geometric model"
    loss = "" if cal.loss == "linear" else f", {cal.loss} loss"
    p = len(cal.parameter_names)
    lines = [
        f"method output-error ({KIND_TEXT[cal.kind]}{per_row}), {model}{loss}, {used} of "
        f"{len(rows)} rows used",
        f"converged in {cal.iterations} iterations; RMS error {cal.rms_residual:.3e}"
        + (" (m, rad)" if cal.kind == "poses" else " m"),
        f"identifiability: rank {cal.rank} of {p} unknowns; {cal.gauge_dimension} directions "
        "are the frame gauge (fixed: the solution closest to the nominal)",
    ]
    lines += [f"  gauge {g}" for g in cal.gauge]
    if cal.undetermined:
        lines.append(f"{len(cal.undetermined)} more directions the data cannot determine "
                     "(kept at the nominal):")  # fmt: skip
        lines += ["  " + " ".join(f"{c:+.2f} {n}" for n, c in zip(u["parameters"],
                                                                 u["coefficients"]))
                  for u in cal.undetermined]  # fmt: skip
    else:
        lines.append("every parameter combination beyond the gauge is determined")
    if cal.dependent_parameters:
        dep = ", ".join(cal.dependent_parameters[:12])
        more = " ..." if len(cal.dependent_parameters) > 12 else ""
        lines.append(f"dependent parameters (QR with column pivoting): {dep}{more}")
    std = cal.std
    names = list(cal.parameter_names)
    if cal.targets is not None:
        for k, t in enumerate(np.asarray(cal.targets)):
            i = names.index(f"target {k + 1} x") if f"target {k + 1} x" in names else None
            sd = "" if i is None else f" (std {std[i:i + 3].max():.1e})"
            lines.append(f"target {k + 1} in {{P}}: {np.round(t, 6).tolist()} m{sd}")
    if cal.pivot is not None:
        lines.append(f"pivot in {{B}}: {np.round(cal.pivot, 6).tolist()} m, tool in {{P}}: "
                     f"{np.round(cal.tool, 6).tolist()} m")  # fmt: skip
    lines.append(frame_line(cal.frame, cal.kind == "distances"))
    pr = cal.predicted
    lines.append(f"predicted {pr['unit'].split(',')[0]} error at the {pr['rows']} measured "
                 f"readings used: mean {pr['mean']:.2e} m (95 %: {pr['p95']:.2e} m)")  # fmt: skip
    if not cal.outliers:
        lines.append(f"no suspected outlier rows (threshold {cal.outlier_threshold:g} robust "
                     "standard deviations)")  # fmt: skip
    lines += [f"WARNING: {w}" for w in _output_error_warnings(cal, rows)]
    return "\n".join(lines)


def _comparison_text(comparison, leg_scale: bool) -> str:
    cv = comparison["cv_rms_m"]
    folds = comparison["geometric"].cross_validation["folds"]
    lines = [
        f"model comparison ({folds}-fold cross-validated RMS leg residual):",
        f"  geometric  (7 parameters a leg)  {cv['geometric']:.3e} m",
        f"  leg scale  (8 parameters a leg)  {cv['leg_scale']:.3e} m",
        f"  {comparison['verdict']}",
    ]
    written = "leg scale" if leg_scale else "geometric"
    if written != comparison["supported"]:
        hint = "add --leg-scale" if comparison["supported"] == "leg scale" else "drop --leg-scale"
        lines.append(f"  (the {written} model was written; {hint} to write the other)")
    return "\n".join(lines)


def cmd_verify(args) -> int:
    clock = _Clock()
    inputs = [args.geometry] + _data_inputs(args) + [
        p for p in (args.distance_setup, args.nominal) if p]  # fmt: skip
    out = _output_file(args.output, inputs) if args.output else None
    report_dir = _report_dir(args, "verification", inputs)
    geometry = load_geometry(args.geometry, args.units)
    nominal = load_geometry(args.nominal, args.units) if args.nominal else None
    instrument = load_instrument(args.geometry, args.units)
    kind = measurement_kind(args.measurements)
    transform, frame_text = _verification_frame(args, instrument, kind)
    print(frame_text)
    if kind == "distances" or (kind == "points" and "targets" in instrument):
        m, rows, kw = _partial_verification_data(args, instrument, kind, transform)
        fixed = None
    else:
        if args.distance_setup:
            raise InputError(f"--distance-setup: {args.measurements} holds {KIND_TEXT[kind]}, "
                             "not distances (column d)")  # fmt: skip
        campaign = _read_data(args, require_groups=False, transform=transform)
        m, rows, kw = campaign.measurements, campaign.rows, {}
        fixed = np.asarray(m.fixed_leg)
    clock.lap("read the measurements")
    ver = verify(geometry, m, nominal=nominal, **kw)
    clock.lap("verify" + (" (calibrated and nominal)" if nominal is not None else ""))
    _check_reached(args, ver.valid)
    report = _verification_dict(ver, rows, fixed)
    report["frame"] = frame_text
    if fixed is not None and campaign.fit_rms_m is not None:
        report["pose_fit"] = _fit_dict(campaign)
    print(f"verified {args.geometry} on {ver.valid.sum()} of {len(rows)} configurations of "
          f"{args.measurements}")  # fmt: skip
    _print_verification(ver, rows, "  ")
    if nominal is not None:
        print(f"nominal {args.nominal} on {ver.nominal.valid.sum()} of {len(rows)} "
              "configurations:")  # fmt: skip
        _print_verification(ver.nominal, rows, "  ")
    if not ver.valid.all():
        print(f"  {int((~ver.valid).sum())} rows the geometry cannot reach: rows "
              + ", ".join(str(r) for r in rows[~ver.valid][:20]))  # fmt: skip
    if out is not None:
        atomic_write_text(out, json.dumps(report, indent=2, allow_nan=False) + "\n")
        print(f"wrote {out}")
    clock.lap("write the results")
    if report_dir is not None:
        _write_report(args, ver, report_dir, clock.stages, rows=rows, notes=[frame_text])
    return 0


def _partial_verification_data(args, instrument, kind, transform):
    """Held-back target points or distances and the instrument to score them with: the
    calibration's own (targets, pivot and tool point) where its JSON has it, else the files'
    (`--targets`, `--distance-setup`); points in {W} are scored there through `transform`."""
    if kind == "distances":
        if "pivot" in instrument:
            setup = DistanceSetup(instrument["pivot"], instrument["tool"])
        elif args.distance_setup:
            setup = load_distance_setup(args.distance_setup, args.units, _given_transform(args))
        else:
            raise InputError(f"{args.measurements}: a distance file needs --distance-setup "
                             f"(or a geometry JSON with a pivot and tool: {args.geometry} has "
                             "none)")  # fmt: skip
        campaign = read_partial(args.measurements, units=args.units)
        return campaign.measurements, campaign.rows, {"distance_setup": setup}
    targets = instrument["targets"]
    # the points stay in their frame; predictions are mapped into it
    campaign = read_partial(args.measurements, units=args.units, targets=len(targets))
    return campaign.measurements, campaign.rows, {"targets": targets, "world_to_base": transform}


def _verification_dict(ver: Verification, rows: np.ndarray, fixed) -> dict:
    """The `verify --output` JSON."""
    stats = ver.stats()
    if ver.kind == "poses":
        report = {
            "units": "m, rad", "rows": int(len(rows)),
            "unreachable_rows": [int(r) for r in rows[~ver.valid]],
            "position_m": stats["error_m"], "rotation_rad": stats["rotation_rad"],
            "per_row": [{"row": int(r), "fixed_leg": int(f), "position_m": _finite(p),
                         "rotation_rad": _finite(q)}
                        for r, f, p, q in zip(rows, fixed, ver.error_m, ver.rotation_rad)],
        }  # fmt: skip
    else:
        report = {
            "units": "m", "measurement": ver.kind, "rows": int(len(rows)),
            "unreachable_rows": [int(r) for r in rows[~ver.valid]], "error_m": stats["error_m"],
            "per_row": [{"row": int(r), "error_m": _finite(v)} for r, v in zip(rows, ver.error_m)],
        }  # fmt: skip
    if ver.nominal is not None:  # the same keys as the calibrated geometry's
        n = ver.nominal.stats()
        report["nominal"] = {"unreachable_rows": [int(r) for r in rows[~ver.nominal.valid]]}
        if ver.kind == "poses":
            report["nominal"].update(position_m=n["error_m"], rotation_rad=n["rotation_rad"])
        else:
            report["nominal"]["error_m"] = n["error_m"]
    return report


def _print_verification(ver: Verification, rows: np.ndarray, indent: str) -> None:
    stats = ver.stats()
    p = stats["error_m"]
    if p["mean"] is None:
        print(f"{indent}no row reached")
        return
    label = "position error:   " if ver.kind == "poses" else f"{ver.quantity}:"
    print(f"{indent}{label} mean {p['mean']:.3g} m, RMS {p['rms']:.3g} m, "
          f"95 % {p['p95']:.3g} m, max {p['max']:.3g} m")  # fmt: skip
    if ver.rotation_rad is not None:
        q = stats["rotation_rad"]
        print(f"{indent}orientation error: mean {q['mean']:.3g} rad, RMS {q['rms']:.3g} rad, "
              f"95 % {q['p95']:.3g} rad, max {q['max']:.3g} rad")  # fmt: skip
    worst = np.argsort(np.where(ver.valid, ver.error_m, -np.inf))[::-1][:5]
    print(f"{indent}worst rows ({'position' if ver.kind == 'poses' else 'error'}): "
          + ", ".join(f"row {rows[i]} {ver.error_m[i]:.3g} m" for i in worst if ver.valid[i]))


def _check_reached(args, ok: np.ndarray) -> None:
    if not ok.any():
        raise InputError(
            f"{args.measurements}: the geometry {args.geometry} reaches none of the measured "
            "configurations (wrong frame or units?)"
        )


def cmd_simulate(args) -> int:
    files = ["nominal.json", "truth.json", "measurements.csv"]
    inputs = [p for p in (args.nominal, args.plan, args.targets, args.world_to_base,
                          args.truth, args.distance_setup) if p]  # fmt: skip
    out = _output_dir(args.output_dir, files, inputs)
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
    if distances is not None:
        save_distance_measurements(measurements.fixed_leg, measurements.commands, distances,
                                   out / "measurements.csv", args.units)  # fmt: skip
    elif points is None:
        save_measurements(measurements, out / "measurements.csv")
    else:
        save_point_measurements(measurements.fixed_leg, measurements.commands, points,
                                out / "measurements.csv", args.units)  # fmt: skip
    print(f"simulated {note} in {out}/: {', '.join(files)}")
    if args.nominal and not args.plan:
        print(ranges)
    return 0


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


def _campaign_ranges(args, nominal) -> str:
    """Fill `args.fixed_length` and `args.span` where not given: the paper's on its own
    geometry (no `--nominal`), else the paper's campaign scaled to the nominal's home-pose
    readings (`platform_study.campaign_defaults`). Returns where they came from."""
    from .platform_study import campaign_defaults

    given = [f for f, v in (("--fixed-length", args.fixed_length), ("--span", args.span)) if v]
    if getattr(args, "home_height", None) is not None and not (
        np.isfinite(args.home_height) and args.home_height > 0
    ):
        raise InputError(f"--home-height: expected a height > 0 m, got {args.home_height}")
    if args.nominal is None and getattr(args, "home_height", None) is None:
        defaults = {"fixed_length_m": PAPER_FIXED_LENGTH_M, "span_m": list(PAPER_SPAN_M)}
        source = "the paper's (section 4.2)"
    else:
        try:
            defaults = campaign_defaults(nominal, getattr(args, "home_height", None))
        except ValueError as e:
            raise InputError(f"{args.nominal or 'nominal'}: {e}; give --home-height, or "
                             "--fixed-length and --span") from None  # fmt: skip
        source = (
            f"the paper's campaign scaled to the nominal's home pose (R = I, height "
            f"{defaults['home_height_m']:.4g} m, {defaults['home_height_source']}; mean "
            f"reading {np.mean(defaults['home_readings_m']):.4g} m)"
        )
    if args.fixed_length is None:
        args.fixed_length = defaults["fixed_length_m"]
    if args.span is None:
        args.span = list(defaults["span_m"])
    if given:
        source = f"{' and '.join(given)} given; otherwise {source}"
    if not (np.isfinite(args.fixed_length) and args.fixed_length > 0):
        raise InputError(f"--fixed-length: expected a length > 0 m, got {args.fixed_length}")
    if not (all(np.isfinite(args.span)) and 0 < args.span[0] < args.span[1]):
        raise InputError(f"--span: expected 0 < LOW < HIGH, got {args.span}")
    return (f"fixed leg {args.fixed_length:.4g} m, moving legs {args.span[0]:.4g} - "
            f"{args.span[1]:.4g} m: {source}")  # fmt: skip


STUDY_FILES = ["study.json", "summary.json", "summary.md", "error_vs_configurations.png",
               "error_vs_noise.png"]  # fmt: skip


def _study_setup(args) -> dict:
    """Everything a study is, checked: `{"out", "nominal", "study", "points", "labels",
    "plan", "identity", "meta"}`; an `InputError` names what is wrong."""
    from .platform_study import CalibrationStudy
    from .studies import StudyPoint

    inputs = [p for p in (args.nominal, args.plan) if p]
    out = _output_dir(args.output_dir, STUDY_FILES, inputs)
    nominal = load_geometry(args.nominal) if args.nominal else zhuang_roth_1993()
    chosen = (("--plan", args.plan), ("--free", args.free),
              ("--configurations", args.configurations))  # fmt: skip
    kinds = [f for f, v in chosen if v is not None]
    if len(kinds) > 1:
        raise InputError(f"{' and '.join(kinds)}: give one campaign, not several")
    if args.workspace is not None and args.free is None:
        raise InputError("--workspace needs --free N")
    for name in ("trials", "chunk", "processes", "verification_poses"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: must be at least 1, got "
                             f"{getattr(args, name)}")  # fmt: skip
    for name in ("perturbation", "offset_perturbation"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v >= 0):
            raise InputError(f"--{name.replace('_', '-')}: expected a half-width >= 0 m, got {v}")
    scale_h = args.scale_perturbation
    if scale_h is None:
        scale_h = 1e-3 if args.leg_scale else 0.0
    if not (np.isfinite(scale_h) and 0 <= scale_h < 0.5):
        raise InputError(f"--scale-perturbation: expected a half-width in [0, 0.5), got {scale_h}")
    scales = args.noise_scale
    if not all(np.isfinite(v) and v >= 0 for v in scales) or len(set(scales)) < len(scales):
        raise InputError(f"--noise-scale: expected distinct numbers >= 0, got {scales}")
    if args.pose_noise is not None and not (
        all(np.isfinite(v) and v >= 0 for v in args.pose_noise) and max(args.pose_noise) > 0
    ):
        raise InputError(f"--pose-noise: expected two standard deviations >= 0, not both 0, "
                         f"got {args.pose_noise}")  # fmt: skip
    source = _campaign_ranges(args, nominal)
    plan = None
    if args.plan:
        plan = load_plan(args.plan)
        campaign, configurations = "plan", [len(plan[0])]
        description = f"the plan {args.plan} ({len(plan[0])} rows), measured where each true "
        description += "platform reaches them"
    elif args.free is not None:
        if args.free < 1:
            raise InputError(f"--free: must be at least 1, got {args.free}")
        campaign, configurations = "free", [args.free]
        ws = tuple(args.workspace) if args.workspace else DEFAULT_WORKSPACE
        if not all(np.isfinite(v) and v >= 0 for v in ws):
            raise InputError(f"--workspace: expected four numbers >= 0, got {list(ws)}")
        description = (
            f"{args.free} free poses in +-{ws[0]:g}, {ws[1]:g}, {ws[2]:g} m, tilt {ws[3]:g} "
            "deg around the home pose, commanded by inverse kinematics"
        )
    else:
        campaign = "fixed-leg"
        configurations = sorted(set(args.configurations or [18]))
        description = (f"the fixed-leg procedure, {', '.join(map(str, configurations))} "
                       "configurations a leg")  # fmt: skip
    study = CalibrationStudy(
        campaign=campaign, method=args.method, leg_scale=args.leg_scale,
        pose_noise=None if args.pose_noise is None else tuple(args.pose_noise),
        perturbation_m=args.perturbation, offset_perturbation_m=args.offset_perturbation,
        scale_perturbation=scale_h, fixed_length_m=float(args.fixed_length),
        span_m=(float(args.span[0]), float(args.span[1])),
        workspace=tuple(args.workspace) if args.workspace else DEFAULT_WORKSPACE,
        free_poses=args.free or 0, capacity=max(configurations) if campaign == "fixed-leg" else 1,
        verification_poses=args.verification_poses,
    )  # fmt: skip
    try:
        study.check(None if plan is None else plan[0])
        low = study.min_configurations()
        if campaign == "fixed-leg" and configurations[0] < low:
            raise ValueError(f"--configurations {configurations[0]}: the {args.method} method "
                             f"needs at least {low} a leg")  # fmt: skip
    except ValueError as e:
        raise InputError(str(e)) from None
    base = noise_half_widths(args.noise)
    points, labels = [], []
    for m in configurations:
        for k in scales:
            noise = (base[0] * k, base[1] * k)
            name = f"noise {args.noise} x{k:g}"
            if campaign == "fixed-leg":
                name = f"m={m} {name}"
            points.append(StudyPoint(name, int(m), noise))
            labels.append({"name": name, "configurations": int(m), "noise_scale": float(k)})
    identity = {
        "format": 1,
        "stewart_jax": __version__,
        "nominal": geometry_to_dict(nominal, leg_scale=True),
        "plan": None if plan is None else {"fixed_leg": plan[0].tolist(),
                                          "commands": plan[1].tolist()},  # fmt: skip
        "study": dataclasses.asdict(study),
        "points": [[pt.configurations, *pt.noise] for pt in points],
        "seed": args.seed,
    }
    meta = {
        "nominal": {"name": args.nominal or "the paper's geometry (Zhuang & Roth 1993)"},
        "method": args.method,
        "leg_scale": args.leg_scale,
        "pose_noise_weighting": None if args.pose_noise is None else list(args.pose_noise),
        "campaign": {
            "kind": campaign, "description": description, "source": source,
            "fixed_length_m": study.fixed_length_m, "span_m": list(study.span_m),
            "workspace": list(study.workspace) if campaign == "free" else None,
            "plan": args.plan,
        },  # fmt: skip
        "noise": {"type": args.noise, "half_widths": list(base), "scales": list(scales)},
        "truth": {"perturbation_m": args.perturbation,
                  "offset_perturbation_m": args.offset_perturbation,
                  "scale_perturbation": scale_h},  # fmt: skip
        "trials": args.trials,
        "seed": args.seed,
        "verification_poses": args.verification_poses,
    }
    return {"out": out, "nominal": nominal, "study": study, "points": points, "labels": labels,
            "plan": plan, "identity": json.loads(json.dumps(identity)), "meta": meta}  # fmt: skip


def _json_clean(x):
    """`x` with non-finite floats as None (JSON without NaN)."""
    if isinstance(x, dict):
        return {k: _json_clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _steady_rate(info, chunk) -> float | None:
    """Trials a second after the first round (which compiles): a longer study's rate."""
    later = info["round_s"][1:]
    if not later:
        return None
    return sum(b for b, _ in later) * chunk / sum(t for _, t in later)


def cmd_study(args) -> int:
    from .distributed import ENV_COORDINATOR, BlockStore, initialize, launch_local

    child = os.environ.get(ENV_COORDINATOR) is not None
    joined = initialize(cluster=args.cluster)  # before any JAX computation
    if args.processes > 1 and args.cluster:
        raise InputError("--processes and --cluster: the cluster launcher starts the processes")
    setup = _study_setup(args)
    out = setup["out"]
    store = BlockStore(out, setup["identity"], args.chunk)
    problem = store.mismatch()
    if problem:
        raise InputError(f"{out}: holds a different study ({problem}); rerun with its "
                         "arguments to resume, or use another --output-dir")  # fmt: skip
    if args.processes > 1 and not child:
        return launch_local(args.argv, args.processes)
    return _run_study(args, setup, store, joined)


def _run_study(args, setup, store, joined) -> int:
    from tqdm import tqdm

    from . import plots
    from .platform_study import (
        RESULT_FIELDS,
        run_calibration_study,
        study_summary,
        summary_markdown,
    )

    rank = jax.process_index()
    n_blocks = -(-args.trials // args.chunk)
    done = bar = None
    if rank == 0:
        store.open()
        done = store.done(n_blocks, RESULT_FIELDS)
        bar = tqdm(total=args.trials, initial=min(int(done.sum()) * args.chunk, args.trials),
                   unit="trial", desc="study", disable=None)  # fmt: skip

    def progress(blocks):
        bar.update(min(blocks * args.chunk, args.trials - bar.n))

    started = time.time()
    t0 = time.perf_counter()
    info = run_calibration_study(
        jax.random.PRNGKey(args.seed), setup["nominal"], setup["points"], args.trials,
        setup["study"], plan=setup["plan"], block=args.chunk, store=store, done=done,
        progress=progress if rank == 0 else None,
    )  # fmt: skip
    elapsed = time.perf_counter() - t0
    if rank != 0:
        return 0
    bar.close()
    computed = min(info["blocks_computed"] * args.chunk, args.trials)
    summary = dict(setup["meta"])
    summary["points"] = study_summary(info["results"], setup["points"], setup["labels"])
    out = setup["out"]
    with tempfile.TemporaryDirectory(dir=out) as tmp:  # figures: written, then renamed
        figures = plots.study_figures(summary, tmp)
        for name in figures:
            os.replace(Path(tmp) / name, out / name)
    summary["figures"] = figures
    devices = jax.devices()
    summary["run"] = {
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "elapsed_s": elapsed,
        "processes": jax.process_count(),
        "devices": len(devices),
        "local_devices": jax.local_device_count(),
        "platform": devices[0].platform,
        "device_kind": devices[0].device_kind,
        "distributed": joined,
        "chunk_trials": args.chunk,
        "chunks": n_blocks,
        "chunks_on_disk_at_start": info["blocks_on_disk"],
        "chunks_computed": info["blocks_computed"],
        "trials_computed": computed,
        "trials_per_s": computed / elapsed if computed and elapsed > 0 else None,
        # after the first round (which compiles): the rate a longer study runs at
        "first_round_s": info["round_s"][0][1] if info["round_s"] else None,
        "steady_trials_per_s": _steady_rate(info, args.chunk),
        "jax": jax.__version__,
        "stewart_jax": __version__,
        "command": "stewart-jax " + " ".join(args.argv),
    }
    summary = _json_clean(summary)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    atomic_write_text(out / "summary.md", summary_markdown(summary))
    if info["blocks_on_disk"]:
        print(f"resumed: {info['blocks_on_disk']} of {n_blocks} chunks were on disk")
    for p in summary["points"]:
        pos = p["pos_err_mean_m"]
        text = "no valid trial" if pos["mean"] is None else (
            f"position error {pos['mean']:.3g} m (5-95 %: {pos['p5']:.3g} - "
            f"{pos['p95']:.3g})")  # fmt: skip
        print(f"{p['name']}: {text}, {p['valid']} of {p['trials']} trials valid")
    rate = summary["run"]["trials_per_s"]
    print(f"{summary['campaign']['source']}")
    print(f"wrote summary.json, summary.md{''.join(', ' + f for f in figures)} in {out}/ "
          f"({elapsed:.1f} s, {jax.process_count()} process(es), {len(devices)} device(s)"
          + (f", {rate:.1f} trials/s" if rate else "") + ")")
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


EXAMPLE_FILES = {
    "nominal.json": "the paper's nominal geometry (section 4.2)",
    "measurements.csv": "a fixed-leg campaign of a perturbed platform: 18 configurations a leg, "
    "Table II noise V",
    "holdout.csv": "40 free poses of the same platform, held back for verify",
    "truth.json": "the platform that was measured (simulated), to compare with",
}


def cmd_example(args) -> int:
    out = check_output_directory(args.output_dir)
    for name in EXAMPLE_FILES:
        if (out / name).exists():
            raise InputError(f"{out / name}: exists (the example never overwrites a file)")
    out.mkdir(exist_ok=True)
    source = importlib.resources.files("stewart_jax") / "data" / "example"
    for name in EXAMPLE_FILES:
        atomic_write_bytes(out / name, (source / name).read_bytes())
    width = max(map(len, EXAMPLE_FILES))
    for name, what in EXAMPLE_FILES.items():
        print(f"  {out / name!s:<{width + len(str(out)) + 1}}  {what}")
    print("next:\n"
          f"  stewart-jax calibrate --nominal {out}/nominal.json --measurements "
          f"{out}/measurements.csv --output {out}/calibrated.json\n"
          f"  stewart-jax verify --geometry {out}/calibrated.json --measurements "
          f"{out}/holdout.csv --nominal {out}/nominal.json")  # fmt: skip
    return 0


def _data_arguments(p) -> None:
    p.add_argument("--targets", help="targets JSON: the measurements are target points")
    p.add_argument("--units", default="m", choices=list(UNITS),
                   help="lengths in the input files (outputs are in metres)")  # fmt: skip
    p.add_argument("--world-to-base", help="transform JSON {W} -> {B}: the poses or points are "
                   "in {W} (a distance setup's \"frame\": \"world\" too)")
    p.add_argument("--measurement-frame", choices=list(FRAMES),
                   help="the poses' or points' frame: base ({B}, the default without "
                   "--world-to-base) or world ({W}: --world-to-base maps it; calibrate "
                   "estimates the transform without one, verify uses the geometry's)")  # fmt: skip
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
    p.add_argument("--method", default="joint", choices=list(METHODS),
                   help="joint: every row constrains every leg (default); per-leg: the "
                   "paper's eq. (7)-(10); output-error: target points, distances or poses "
                   "through FK")  # fmt: skip
    p.add_argument(
        "--pose-noise",
        type=float,
        nargs=2,
        metavar=("ROT_RAD", "POS_M"),
        help="device pose noise, standard deviations per axis: weight the joint residuals",
    )
    p.add_argument("--max-iterations", type=int, default=100,
                   help="LM iteration limit a leg")
    p.add_argument("--leg-scale", action="store_true",
                   help="identify each leg's reading scale s_i too: actual length "
                   "(1 + s_i) l_i0 + dl_i, 8 parameters a leg (joint method)")  # fmt: skip
    p.add_argument("--compare-models", action="store_true",
                   help="fit the geometric and the leg-scale model, print their "
                   "cross-validated residuals and which one the data support")  # fmt: skip
    p.add_argument("--loss", default="linear", choices=list(LOSSES),
                   help="robust loss (refit from the least-squares solution)")  # fmt: skip
    p.add_argument("--f-scale", type=float, metavar="M",
                   help="robust loss soft margin, m of leg residual (default: from the "
                   "residuals' robust scale)")  # fmt: skip
    p.add_argument("--outlier-threshold", type=float, default=5.0, metavar="K",
                   help="name rows with a leg residual beyond K robust standard deviations")
    p.add_argument("--reject-outliers", action="store_true",
                   help="refit without the suspected outliers (at most "
                   f"{100 * MAX_REJECT_FRACTION:.0f} %% of the rows)")  # fmt: skip
    p.add_argument("--folds", type=int, default=5,
                   help="k-fold cross-validated RMS leg residual (0: skip; joint and per-leg)")
    p.add_argument("--distance-setup", metavar="JSON",
                   help="distance instrument setup (pivot in {B}, tool point in {P}) for a "
                   "distance file fixed_leg,l1..l6,d (--method output-error)")  # fmt: skip
    p.add_argument("--estimate-targets", action="store_true",
                   help="output-error: estimate the targets (or the pivot and tool point) "
                   "too; the file's values are first guesses")  # fmt: skip
    p.add_argument("--report", metavar="DIR",
                   help="write an HTML report (DIR/index.html, its PNG figures and "
                   "report.json) of the calibration")  # fmt: skip
    _data_arguments(p)
    p.set_defaults(run=cmd_calibrate)

    p = sub.add_parser("verify", help="score a calibration on held-back measured configurations")
    p.add_argument("--geometry", required=True, help="calibrated geometry JSON")
    p.add_argument("--measurements", required=True,
                   help="measurements CSV (poses, points or distances)")
    p.add_argument("--output", help="JSON report to write (per row and summarised)")
    p.add_argument("--distance-setup", metavar="JSON",
                   help="distance instrument setup, for a distance file (default: the "
                   "geometry JSON's pivot and tool)")  # fmt: skip
    p.add_argument("--nominal", metavar="JSON",
                   help="nominal geometry JSON, scored beside the calibrated one")
    p.add_argument("--report", metavar="DIR",
                   help="write an HTML report (DIR/index.html, its PNG figures and "
                   "report.json) of the verification")  # fmt: skip
    _data_arguments(p)
    p.set_defaults(run=cmd_verify)

    p = sub.add_parser("simulate", help="simulate a fixed-leg measurement campaign")
    p.add_argument("--output-dir", required=True, help="directory for the three files")
    p.add_argument("--nominal", help="nominal geometry JSON (default: the paper's)")
    p.add_argument("--noise", default="none", choices=list(NOISE_TYPES), help="Table II type")
    p.add_argument("--configurations", type=int, default=18, help="configurations per leg")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the true platform and the campaign")
    p.add_argument("--perturbation", type=float, default=0.03, help="joint error half-width, m")
    p.add_argument("--offset-perturbation", type=float, default=0.01, help="offset half-width, m")
    p.add_argument("--scale-perturbation", type=float, default=0.0, metavar="H",
                   help="true reading scale errors drawn in +-H (dimensionless, e.g. 0.005)")
    p.add_argument("--free", type=int, metavar="N",
                   help="a free-pose campaign: N poses in the workspace, commanded by IK "
                   "(fixed_leg 0), instead of the fixed-leg procedure")  # fmt: skip
    p.add_argument("--workspace", type=float, nargs=4, metavar=("DX", "DY", "DZ", "TILT_DEG"),
                   help="free poses: +-DX, DY, DZ m around the home pose, tilt up to TILT_DEG "
                   f"(default {' '.join(f'{v:g}' for v in DEFAULT_WORKSPACE)})")  # fmt: skip
    p.add_argument("--fixed-length", type=float, metavar="L",
                   help="fixed leg's command, m (default: the paper's 1 m on its geometry, "
                   "else from the nominal's home pose)")  # fmt: skip
    p.add_argument("--span", type=float, nargs=2, metavar=("LOW", "HIGH"),
                   help="moving legs' commands, m (default: the paper's, or from the nominal)")
    p.add_argument("--home-height", type=float, metavar="H",
                   help="home pose height of the nominal, m, for those defaults")
    p.add_argument(
        "--plan", help="plan CSV (stewart-jax design): measure these configurations instead"
    )
    p.add_argument("--truth", help="true geometry JSON to measure (default: a perturbed nominal)")
    p.add_argument("--targets", help="targets JSON: write target points as a tracker would")
    p.add_argument("--distance-setup", metavar="JSON",
                   help="distance instrument setup JSON: write one distance a row")
    p.add_argument("--tracker-noise", type=float,
                   help="instrument noise, m (std): per point coordinate, or per distance")
    p.add_argument("--world-to-base", help="transform JSON {W} -> {B}: where the tracker is "
                   "(points, poses and a distance pivot are written in {W})")
    p.add_argument("--units", default="m", choices=list(UNITS), help="lengths in the files")
    p.set_defaults(run=cmd_simulate)

    p = sub.add_parser("design", help="design the calibration configurations (a plan CSV)")
    p.add_argument("--nominal", help="nominal geometry JSON (default: the paper's)")
    p.add_argument(
        "--configurations", type=int, required=True,
        help="configurations per leg group (per-leg), or 6 M free ones (joint)",
    )  # fmt: skip
    p.add_argument("--method", default="per-leg", choices=list(DESIGN_METHODS),
                   help="the identification the plan feeds: per-leg (six fixed-leg groups) "
                   "or joint (free rows)")  # fmt: skip
    p.add_argument("--objective", default="a-opt", choices=list(OBJECTIVES),
                   help="what the design minimises (a-opt: predicted RMS parameter "
                   "error)")  # fmt: skip
    p.add_argument("--stroke", type=float, nargs=2, metavar=("MIN", "MAX"),
                   default=DesignConstraints().stroke, help="leg stroke, m")  # fmt: skip
    p.add_argument("--joint-angle", type=float, default=80.0, help="ball-joint cone limit, deg")
    p.add_argument("--max-tilt", type=float, default=45.0, help="plate tilt limit, deg")
    p.add_argument("--max-condition", type=float, default=DesignConstraints().max_fk_condition,
                   help="FK Jacobian condition number limit")  # fmt: skip
    p.add_argument("--margin", type=float, default=DesignConstraints().robust_m,
                   help="margin, m: every planned configuration stays valid on platforms "
                   "whose joints and offsets are anywhere within +-M of the nominal")  # fmt: skip
    p.add_argument("--restarts", type=int, default=8,
                   help="random feasible starts, optimised at once")
    p.add_argument("--steps", type=int, default=300,
                   help="Adam steps a restart")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the starts")
    p.add_argument("--output", required=True, help="plan CSV to write")
    p.set_defaults(run=cmd_design)

    p = sub.add_parser("study", help="Monte Carlo study of calibrating your platform "
                       "(resumable; multi-process)")  # fmt: skip
    p.add_argument("--nominal", help="nominal geometry JSON (default: the paper's)")
    p.add_argument("--plan", help="plan CSV: study this campaign (rows the truth cannot reach "
                   "are left out, trial by trial)")  # fmt: skip
    p.add_argument("--configurations", type=int, nargs="+", metavar="M",
                   help="fixed-leg campaign, configurations a leg, a point each (default 18)")
    p.add_argument("--free", type=int, metavar="N", help="free-pose campaign of N poses")
    p.add_argument("--workspace", type=float, nargs=4, metavar=("DX", "DY", "DZ", "TILT_DEG"),
                   help=f"free poses around the home pose (default {DEFAULT_WORKSPACE})")
    p.add_argument("--noise", required=True, choices=list(NOISE_TYPES), help="Table II type")
    p.add_argument("--noise-scale", type=float, nargs="+", default=[1.0], metavar="K",
                   help="noise multipliers, a point each (default 1)")
    p.add_argument("--pose-noise", type=float, nargs=2, metavar=("ROT_RAD", "POS_M"),
                   help="weight the joint fit by this device noise (std), as calibrate does")
    p.add_argument("--method", default="joint", choices=["joint", "per-leg"],
                   help="the identification each trial runs, as calibrate --method")
    p.add_argument("--leg-scale", action="store_true",
                   help="identify the reading scales (8 parameters a leg, joint method)")
    p.add_argument("--fixed-length", type=float, metavar="L",
                   help="fixed leg's command, m (default: from the nominal, see --home-height)")
    p.add_argument("--span", type=float, nargs=2, metavar=("LOW", "HIGH"),
                   help="moving legs' commands, m (default: from the nominal)")
    p.add_argument("--home-height", type=float, metavar="H",
                   help="home pose height of the nominal, m, for the defaults of --fixed-length "
                   "and --span")  # fmt: skip
    p.add_argument("--perturbation", type=float, default=0.03, help="joint error half-width, m")
    p.add_argument("--offset-perturbation", type=float, default=0.01,
                   help="offset half-width, m")
    p.add_argument("--scale-perturbation", type=float, metavar="H",
                   help="reading scale error half-width (default 0.001 with --leg-scale, else 0)")
    p.add_argument("--verification-poses", type=int, default=30, help="fresh poses a trial")
    p.add_argument("--trials", type=int, required=True, help="trials a point")
    p.add_argument("--output-dir", required=True,
                   help="directory for the results; rerun with the same arguments to resume")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the study (trial i uses fold_in(key, i))")
    p.add_argument("--chunk", type=int, default=64,
                   help="trials a chunk file (one device's share of a round; default 64)")
    p.add_argument("--processes", type=int, default=1,
                   help="local processes, joined on 127.0.0.1 (JAX distributed)")
    p.add_argument("--cluster", action="store_true",
                   help="join the processes a cluster launcher (srun) started")
    p.set_defaults(run=cmd_study)

    p = sub.add_parser("reproduce", help="the paper's simulation study on its geometry")
    p.add_argument("--output-dir", default="reproduce_output",
                   help="directory to write into (created if its parent exists)")
    p.add_argument("--trials", type=int, help="trials per point (default 1000; --quick 32)")
    p.add_argument("--quick", action="store_true", help="a small, fast run (for tests)")
    p.add_argument("--seed", type=int, default=1993,
                   help="random seed of the study")
    p.set_defaults(run=cmd_reproduce)

    p = sub.add_parser("example", help="write the shipped example data set (a first calibration)")
    p.add_argument("--output-dir", default="stewart_jax_example",
                   help="directory to write into (created if its parent exists)")  # fmt: skip
    p.set_defaults(run=cmd_example)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    use_compilation_cache()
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
