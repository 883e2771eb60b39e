"""`stewart-jax calibrate`: the joint and per-leg methods, their summary and JSON."""


import jax
import numpy as np

from .._version import __version__
from ..calibration.consistency import instrument_block
from ..calibration.kernel import LIFT_CONDITION_LIMIT
from ..calibration.results import Calibration
from ..calibration.tolerance import assess
from ..campaign.checks import check_campaign
from ..campaign.frames import frame_line, measurements_in_base, session_lines
from ..campaign.io.csv_files import measurement_kind
from ..campaign.io.json_files import load_geometry, save_geometry
from ..campaign.io.parsing import InputError
from .checks import check_lines, checks_dict, problem_text, session_labels, strict_status
from .common import (
    _calibrate_or_compare,
    _calibration_frame,
    _check_tolerance,
    _Clock,
    _comparison_dict,
    _comparison_text,
    _data_inputs,
    _finite,
    _fit_dict,
    _frame_extra,
    _output_file,
    _read_data,
    _report_dir,
    _sessions_dict,
    _write_report,
)
from .output_error import _calibrate_output_error, _scaled_text, _session_setting


def _row_list(indices, rows) -> list[int]:
    """Spreadsheet row numbers of measurement row indices."""
    return [int(rows[i]) for i in indices]


def _diagnostics_dict(cal: Calibration, rows: np.ndarray, fit: dict | None = None) -> dict:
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
    out["warnings"] = _warnings(cal, rows, fit)
    out["checks"] = checks_dict(cal, rows)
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
    if fit is not None:
        out["fit_for_purpose"] = {k: v for k, v in fit.items() if k != "parameters_line"}
    if cal.method == "joint" and cal.per_leg_diagnostics is not None:
        per_leg = cal.observability("per-leg")
        out["per_leg_problem_observability"] = [
            {k: float(v[i]) for k, v in per_leg.items()} for i in range(6)
        ]
    return out


def _warnings(cal: Calibration, rows: np.ndarray, fit: dict | None = None) -> list[str]:
    """`Calibration.warnings()` with the outlier rows named by spreadsheet row number; with a
    tolerance's verdict `fit`, the poorly determined parameters judged by the tolerance, in
    one line."""
    lines = [w for w in cal.warnings() if "suspected outlier rows" not in w
             and (fit is None or "poorly determined" not in w)]  # fmt: skip
    if fit is not None and fit["parameters_line"]:
        lines.insert(0, fit["parameters_line"])
    lines += check_lines(cal, rows, "leg residual")[1]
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


def _summary(cal: Calibration, rows: np.ndarray, fit: dict | None = None) -> str:
    d = jax.tree.map(np.asarray, cal.diagnostics)
    off = np.asarray(cal.geometry.offsets)
    scale = np.asarray(cal.geometry.scale)
    std = cal.std
    model = "leg-scale model (8 parameters a leg)" if cal.leg_scale else "geometric model"
    loss = "" if cal.loss == "linear" else f", {cal.loss} loss"
    lines = [
        f"method {cal.method}, {model}{loss}, {len(rows) - len(cal.rejected)} of {len(rows)} "
        "rows used",
        *([fit["text"]] if fit else []),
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
    lines += session_lines(cal.sessions or {})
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
            f"each leg's residuals {'are' if ok else 'are NOT'} consistent with the given pose "
            f"noise (99 % range of chi2/dof: {lo:.3f}-{hi:.3f})"
        )
    lines += check_lines(cal, rows, "leg residual")[0]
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
            + _scaled_text(p)
        )
    if not cal.outliers:
        lines.append(
            f"no suspected outlier rows (threshold {cal.outlier_threshold:g} robust standard "
            "deviations)"
        )
    lines += [f"WARNING: {w}" for w in _warnings(cal, rows, fit)]
    return "\n".join(lines)


def _check_calibrate_arguments(args) -> None:
    """The calibrate options' values, before any file is read."""
    if args.pose_noise is not None and not all(np.isfinite(v) and v >= 0 for v in args.pose_noise):
        raise InputError(f"--pose-noise: expected two numbers >= 0, got {args.pose_noise}")
    for flag, v in (("--point-noise", args.point_noise), ("--distance-noise", args.distance_noise)):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise InputError(f"{flag}: expected a standard deviation > 0 m, got {v}")
    kind = measurement_kind(args.measurements)
    poses = ("poses", "points") if args.method != "output-error" else ("poses",)
    for flag, v, need in (("--point-noise", args.point_noise, ("points",)),
                          ("--distance-noise", args.distance_noise, ("distances",)),
                          ("--pose-noise", args.pose_noise, poses)):  # fmt: skip
        if v is not None and kind not in need:
            raise InputError(f"{flag}: {args.measurements} holds {kind}, not "
                             f"{' or '.join(need)}")  # fmt: skip
    if args.point_noise is not None and args.method != "output-error":
        raise InputError(f"--point-noise: the {args.method} method fits a pose to each row's "
                         "points; give --pose-noise, or --method output-error")  # fmt: skip
    if args.sessions == "auto" and args.method == "per-leg":
        raise InputError("--sessions auto: the per-leg method cannot fit sessions (each leg's "
                         "group fixes that leg alone); use --method joint or output-error")
    if args.f_scale is not None and not (np.isfinite(args.f_scale) and args.f_scale > 0):
        raise InputError(f"--f-scale: must be a positive number of metres, got {args.f_scale}")
    if args.f_scale is not None and args.loss == "linear":
        raise InputError("--f-scale: needs a robust --loss (huber, soft-l1 or cauchy)")
    if not (np.isfinite(args.outlier_threshold) and args.outlier_threshold > 0):
        raise InputError(
            f"--outlier-threshold: must be a positive number, got {args.outlier_threshold}"
        )
    _check_tolerance(args)
    if args.folds and args.folds < 2:
        raise InputError(f"--folds: must be 0 (none) or at least 2, got {args.folds}")
    if args.method != "output-error":
        for flag, given in (("--distance-setup", args.distance_setup),
                            ("--estimate-targets", args.estimate_targets)):  # fmt: skip
            if given:
                raise InputError(f"{flag}: needs --method output-error")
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


def cmd_calibrate(args) -> int:
    clock = _Clock()
    inputs = _data_inputs(args) + [p for p in (args.nominal, args.distance_setup) if p]
    out = _output_file(args.output, inputs, args.overwrite)
    report_dir = _report_dir(args, "calibration", inputs)
    if args.method is None:  # the best estimator the data and the nominal allow
        full_poses = measurement_kind(args.measurements) == "poses"
        args.method = "output-error" if full_poses and args.nominal else "joint"
    _check_calibrate_arguments(args)
    nominal = load_geometry(args.nominal, args.units) if args.nominal else None
    if args.method == "output-error":
        return _calibrate_output_error(args, out, nominal, report_dir, clock)
    if measurement_kind(args.measurements) == "distances":
        raise InputError(f"{args.measurements}: distance measurements (column d) need "
                         "--method output-error and --distance-setup")  # fmt: skip
    transform, estimate = _calibration_frame(args, "poses")
    campaign = _read_data(args, method=args.method)
    measurements = check_campaign(campaign.measurements, nominal, path=args.measurements,
                                  rows=campaign.rows, units=args.units,
                                  nominal_path=args.nominal,
                                  in_base=transform is None and not estimate)  # fmt: skip
    clock.lap("read the measurements")
    settings = dict(
        method=args.method, max_iterations=args.max_iterations,
        pose_noise=None if args.pose_noise is None else tuple(args.pose_noise),
        loss=args.loss, f_scale_m=args.f_scale, outlier_threshold=args.outlier_threshold,
        reject_outliers=args.reject_outliers, world_to_base=transform, world_frame=estimate,
        sessions=_session_setting(args, campaign.sessions),
    )  # fmt: skip
    cal, comparison = _calibrate_or_compare(args, nominal, measurements, settings,
                                             campaign.rows)  # fmt: skip
    clock.lap("calibrate" + (" (both models, cross-validated)" if comparison else ""))
    measurements = measurements_in_base(measurements, cal.world_to_base, cal.sessions,
                                        session_labels(cal, settings["sessions"]))  # in {B}
    if cal.problems():
        raise InputError(f"{args.measurements}: {problem_text(cal, campaign.rows)}")
    g = cal.geometry
    if not all(np.isfinite(np.asarray(v)).all() for v in jax.tree.leaves(g)):
        raise InputError(f"{args.measurements}: identification produced non-finite values")
    fit = None if args.tolerance is None else assess(cal, args.tolerance, measurements.commands)
    diagnostics = _diagnostics_dict(cal, campaign.rows, fit)
    clock.lap("predicted pose error, diagnostics")
    if campaign.fit_rms_m is not None:
        diagnostics["pose_fit"] = _fit_dict(campaign)
    if comparison is not None:
        diagnostics["model_comparison"] = _comparison_dict(comparison)
    diagnostics["frame"] = cal.frame
    if cal.sessions:
        diagnostics["sessions"] = _sessions_dict(cal)
    predicted = diagnostics.get("predicted_pose_error_at_measured_commands") or {}
    used = np.setdiff1d(np.arange(len(measurements.commands)), np.asarray(cal.rejected, int))
    unscaled = 1.0 / predicted.get("scaled_by", 1.0)  # verify's machine error: the noise's
    diagnostics["instrument"] = instrument_block(
        cal.geometry, measurements, used, 6 * cal.covariance.shape[-1], settings["pose_noise"],
        _times(predicted.get("pos_err_rms_m"), unscaled),
        _times(predicted.get("rot_err_rms_rad"), unscaled), fits_poses=False)  # fmt: skip
    save_geometry(cal.geometry, out, diagnostics=diagnostics, leg_scale=cal.leg_scale,
                  extra=_frame_extra(cal))  # fmt: skip
    clock.lap("write the geometry")
    print(_summary(cal, campaign.rows, fit))
    if comparison is not None:
        print(_comparison_text(comparison, args.leg_scale))
    print(f"wrote {out}")
    if report_dir is not None:
        timings = {}
        for stage, seconds in clock.stages.items():  # calibrate's own stages under it
            timings[stage] = seconds
            if stage.startswith("calibrate"):
                timings.update({f"calibrate, of which: {k}": v for k, v in cal.timings_s.items()})
        extra = [frame_line(cal.frame)] + session_lines(cal.sessions or {}) + (
            [] if comparison is None else [comparison["verdict"]])  # fmt: skip
        if campaign.fit_rms_m is not None:
            level = "warning" if campaign.rejected_rows else "note"
            extra.append({"level": level, "text": _fit_line(args, campaign)})
        _write_report(args, cal, report_dir, timings, measurements=measurements,
                      nominal=nominal, rows=campaign.rows, notes=extra,
                      tolerance=args.tolerance)  # fmt: skip
    return strict_status(args, cal)


def _times(value, factor):
    return None if value is None else value * factor


def _fit_line(args, campaign) -> str:
    """One line on the pose fits of a target-point campaign."""
    line = (f"pose fits of {len(campaign.rows)} rows to the targets: RMS residual median "
            f"{np.median(campaign.fit_rms_m):.3g} m, max {campaign.fit_rms_m.max():.3g} m")
    if campaign.rejected_rows:
        line += (f"; {len(campaign.rejected_rows)} rows rejected above "
                 f"{args.max_fit_residual:g} m: rows "
                 + ", ".join(str(r) for r in campaign.rejected_rows[:20]))  # fmt: skip
    return line
