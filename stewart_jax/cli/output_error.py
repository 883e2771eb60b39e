"""`stewart-jax calibrate --method output-error`: point, distance or pose data, its summary
and JSON."""


import numpy as np

from .._version import __version__
from ..calibration.consistency import instrument_block, residual_noise
from ..calibration.tolerance import assess
from ..campaign.checks import check_campaign
from ..campaign.frames import frame_line, measurements_in_base, session_lines
from ..campaign.io.csv_files import measurement_kind, read_campaign, read_partial
from ..campaign.io.json_files import (
    load_distance_setup,
    load_noise,
    load_targets,
    save_geometry,
)
from ..campaign.io.parsing import InputError
from .checks import (
    check_lines,
    checks_dict,
    determined_line,
    problem_text,
    session_labels,
    strict_status,
)
from .common import (
    KIND_TEXT,
    _calibrate_or_compare,
    _calibration_frame,
    _comparison_dict,
    _comparison_text,
    _frame_extra,
    _given_transform,
    _sessions_dict,
    _write_report,
)


def _read_partial_data(args, transform):
    """`(measurements, rows, keyword arguments of calibrate)` for the output-error method."""
    kind = measurement_kind(args.measurements)
    if kind == "distances":
        if not args.distance_setup:
            raise InputError(f"{args.measurements}: a distance file (column d) needs "
                             "--distance-setup (the pivot in {B} and the tool point in {P})")
        if args.targets:
            raise InputError(f"--targets: {args.measurements} holds distances, not points")
        if getattr(args, "sessions", None) == "auto":
            raise InputError(f"--sessions auto: {args.measurements} holds distances, which "
                             "have no frame (a moved pivot is named by the row-order test)")
        setup = load_distance_setup(args.distance_setup, args.units, transform)
        campaign = read_partial(args.measurements, units=args.units)
        noise = args.distance_noise or load_noise(args.distance_setup, "distances", args.units)
        return campaign.measurements, campaign.rows, dict(distance_setup=setup,
                                                          instrument_noise=noise)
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
        noise = args.point_noise or load_noise(args.targets, "points", args.units)
        return campaign.measurements, campaign.rows, dict(
            targets=targets, sessions=_session_setting(args, campaign.sessions),
            instrument_noise=noise)  # fmt: skip
    if args.estimate_targets:
        raise InputError(f"--estimate-targets: {args.measurements} holds full poses; there "
                         "are no targets to estimate")  # fmt: skip
    campaign = read_campaign(args.measurements, units=args.units,
                             targets=None, world_to_base=transform)  # fmt: skip
    return campaign.measurements, campaign.rows, dict(
        sessions=_session_setting(args, campaign.sessions))


def _session_setting(args, column):
    """`calibrate`'s `sessions`: the file's session column, or "auto" (`--sessions auto`,
    refused beside a column)."""
    if getattr(args, "sessions", None) != "auto":
        return column
    if column is not None:
        raise InputError(f"--sessions auto: {args.measurements} has a session column; give "
                         "one of them (the column's sessions are tested within each)")
    return "auto"


def _calibrate_output_error(args, out, nominal, report_dir, clock) -> int:
    if nominal is None:
        raise InputError("--method output-error needs --nominal: the nominal's forward "
                         "kinematics starts every prediction")  # fmt: skip
    kind = measurement_kind(args.measurements)
    transform, estimate = _calibration_frame(args, kind)
    measurements, rows, kw = _read_partial_data(
        args, _given_transform(args) if kind == "distances" else None)
    check_campaign(measurements, nominal, path=args.measurements, rows=rows, units=args.units,
                   nominal_path=args.nominal, in_base=transform is None and not estimate)
    clock.lap("read the measurements")
    settings = dict(
        method="output-error",
        pose_noise=None if args.pose_noise is None else tuple(args.pose_noise),
        loss=args.loss, f_scale_m=args.f_scale, outlier_threshold=args.outlier_threshold,
        reject_outliers=args.reject_outliers, max_iterations=args.max_iterations,
        estimate_targets=args.estimate_targets, world_to_base=transform,
        world_frame=estimate, **kw,
    )  # fmt: skip
    cal, comparison = _calibrate_or_compare(args, nominal, measurements, settings,
                                             rows)  # fmt: skip
    measurements = measurements_in_base(measurements, cal.world_to_base, cal.sessions,
                                        session_labels(cal, kw.get("sessions")))  # in {B}
    clock.lap("calibrate" + (" (both models, cross-validated)" if comparison else ""))
    if cal.problems():
        raise InputError(f"{args.measurements}: {problem_text(cal, rows)}")
    extra = {}
    if cal.targets is not None:
        extra["targets"] = np.asarray(cal.targets).tolist()
    if cal.pivot is not None:
        extra["pivot"], extra["tool"] = cal.pivot.tolist(), cal.tool.tolist()
    extra.update(_frame_extra(cal))
    diagnostics = _output_error_dict(cal, rows)
    if comparison is not None:
        diagnostics["model_comparison"] = _comparison_dict(comparison)
    if cal.sessions:
        diagnostics["sessions"] = _sessions_dict(cal)
    # what verify needs to tell the instrument's noise from the machine's error
    used = np.setdiff1d(np.arange(len(rows)), np.asarray(cal.rejected + cal.unusable, int))
    # verify's machine error is what the stated noise propagates to (unscaled: a misfit's
    # Birge ratio would explain away the unmodelled error verify is there to find)
    unscaled = 1.0 / (cal.predicted or {}).get("scaled_by", 1.0)
    machine = (cal.predicted or {}).get("rms")
    machine = None if machine is None else machine * unscaled
    if cal.kind == "poses":
        diagnostics["instrument"] = instrument_block(
            cal.geometry, measurements, used, len(cal.parameter_names),
            None if args.pose_noise is None else tuple(args.pose_noise), machine,
            cal.predicted.get("rot_rms_rad", 0.0) * unscaled, fits_poses=True)  # fmt: skip
    else:
        dof = len(used) * cal.residuals_m.shape[-1] - cal.rank
        key = "position_m" if cal.kind == "points" else "distance_m"
        components = len(used) * cal.residuals_m.shape[-1]
        diagnostics["instrument"] = {
            "noise": residual_noise(cal.kind, cal.residuals_m, used, dof),
            "predicted_machine_rms": {key: machine},
            "held_back_factor": components / max(dof, 1),
            # the covariance is the fit residuals' sigma squared times (JᵀJ)⁻¹
            "machine_scales_with_noise": True}  # fmt: skip
    fit = None
    if args.tolerance is not None:  # the predicted error is of positions only
        fit = assess(cal, args.tolerance, measurements.commands)
        diagnostics["fit_for_purpose"] = {k: v for k, v in fit.items() if k != "parameters_line"}
    save_geometry(cal.geometry, out, diagnostics=diagnostics, leg_scale=cal.leg_scale,
                  extra=extra)  # fmt: skip
    clock.lap("write the geometry")
    if fit is not None:
        print(fit["text"])
    print(_output_error_summary(cal, rows))
    if comparison is not None:
        print(_comparison_text(comparison, args.leg_scale))
    print(f"wrote {out}")
    if report_dir is not None:
        notes = [frame_line(cal.frame, cal.kind == "distances")] + session_lines(
            cal.sessions or {})  # fmt: skip
        if comparison is not None:
            notes.append(comparison["verdict"])
        _write_report(args, cal, report_dir, clock.stages, measurements=measurements,
                      nominal=nominal, rows=rows, notes=notes,
                      tolerance=args.tolerance)  # fmt: skip
    return strict_status(args, cal)


def _output_error_warnings(cal, rows) -> list[str]:
    lines = [w for w in cal.warnings() if "suspected outlier rows" not in w]
    lines += check_lines(cal, rows, _CV_WHAT[cal.kind])[1]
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
        "cross_validation": _cross_validation_dict(cal.cross_validation),
        "problems": cal.problems(),
        "warnings": _output_error_warnings(cal, rows),
        "frame": cal.frame,
        "checks": checks_dict(cal, rows),
    }


_CV_WHAT = {"points": "target position", "poses": "plate position", "distances": "distance"}


def _scaled_text(p: dict) -> str:
    """The predicted error's scaling by the Birge ratio, and whether it can be relied on."""
    text = ""
    if p.get("scaled_by", 1.0) > 1.0:
        text += f", scaled by the Birge ratio {p['scaled_by']:.4g}"
    if not p.get("reliable", True):
        text += " -- UNRELIABLE: the model does not explain the data"
    return text


def _cross_validation_dict(cv) -> dict | None:
    """The JSON's cross-validation block (its held-out errors are the rows' own)."""
    return None if cv is None else {k: v for k, v in cv.items() if k != "held_out_errors"}


def _cross_validation_line(cal) -> str | None:
    cv = cal.cross_validation
    if cv is None:
        return None
    if "skipped" in cv:
        return f"cross-validation skipped: {cv['skipped']}"
    what = {"points": "target position", "poses": "plate position",
            "distances": "distance"}[cal.kind]  # fmt: skip
    line = f"cross-validated RMS {what} error ({cv['folds']} folds): {cv['rms_m']:.3e} m"
    if cal.kind == "poses":
        line += f", orientation {cv['rotation_rms_rad']:.3e} rad"
    if cv.get("unreached_rows"):
        line += f" ({cv['unreached_rows']} held-out rows without a solution left out)"
    return line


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
        lines.append(determined_line(cal))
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
    lines += session_lines(cal.sessions or {})
    if cal.rejected:
        names = ", ".join(str(rows[i]) for i in cal.rejected[:20])
        lines.append(f"rejected {len(cal.rejected)} outlier rows (beyond "
                     f"{cal.outlier_threshold:g} robust standard deviations) and refitted "
                     f"without them: rows {names}" + (" ..." if len(cal.rejected) > 20 else ""))
    cv_line = _cross_validation_line(cal)
    if cv_line:
        lines.append(cv_line)
    lines += check_lines(cal, rows, _CV_WHAT[cal.kind])[0]
    pr = cal.predicted
    lines.append(f"predicted {pr['unit'].split(',')[0]} error at the {pr['rows']} measured "
                 f"readings used: mean {pr['mean']:.2e} m (95 %: {pr['p95']:.2e} m)"
                 + (f", orientation mean {pr['rot_mean_rad']:.2e} rad (95 %: "
                    f"{pr['rot_p95_rad']:.2e} rad)" if "rot_mean_rad" in pr else "")
                 + _scaled_text(pr))  # fmt: skip
    if not cal.outliers:
        lines.append(f"no suspected outlier rows (threshold {cal.outlier_threshold:g} robust "
                     "standard deviations)")  # fmt: skip
    lines += [f"WARNING: {w}" for w in _output_error_warnings(cal, rows)]
    return "\n".join(lines)
