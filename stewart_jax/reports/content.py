"""What a report says, as JSON-able data, built from a calibration or a verification.

Everything the page shows (numbers, verdict lines, tables and the data behind each figure)
is in this dictionary; the HTML and the figures are drawn from it, so the page and its JSON
cannot disagree. NaN and infinity are written as None.
"""

import math

import jax
import numpy as np

from .._version import __version__
from ..calibration.joint import residual_std
from ..calibration.kernel import LIFT_CONDITION_LIMIT, POORLY_DETERMINED_STD
from ..calibration.outliers import robust_std
from ..calibration.output_error.front import OutputErrorCalibration
from ..calibration.results import Calibration
from ..calibration.tolerance import assess, measured_fit
from ..calibration.uncertainty import pose_error_rms
from ..calibration.verification import Verification
from ..campaign.measurement import Measurements
from ..campaign.tracker import nearest_rotation
from ..model.geometry import PARAMETER_NAMES, Geometry, actual_lengths, joint_parameters
from ..model.kinematics import forward_kinematics, inverse_kinematics
from .checks import check_verdicts, checks_content

CORRELATION_LIMIT = 0.9  # parameter pairs above this |ρ| are listed
# a parameter whose std is above this fraction of its scale is flagged; the scale of a
# base (plate) joint coordinate is the base (plate) radius, of an offset the leg's mean
# length, of a reading scale 1: frame-independent, unlike the value (a coordinate near 0)
RELATIVE_STD_LIMIT = 1e-3
MAP_POINTS = 41  # the pose error map's grid, per axis
WORST_ROWS = 10
# the figures of each kind of report, in page order (drawn by `figures.DRAW`)
FIGURES = {
    "calibration": ("fit_checks", "residuals", "residual_histogram", "parameters",
                    "correlation", "pose_error_map"),
    "verification": ("verify_errors", "verify_histogram"),
}


def _f(x):
    """A float for JSON, None for NaN / infinity / None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _fl(a) -> list:
    """A nested list of floats (None for NaN) of an array."""
    a = np.asarray(a, np.float64)
    if a.ndim == 0:
        return _f(a)
    return [_fl(v) for v in a]


def leg_parameter_name(leg: int, name: str) -> str:
    """`b3_x`, `p6_z`, `dl2`, `s4`: a leg's parameter with its leg number."""
    head, _, axis = name.partition("_")
    return f"{head}{leg}_{axis}" if axis else f"{name}{leg}"


def _unit(name: str) -> str:
    return "1" if name == "s" else "m"


# --- calibration ----------------------------------------------------------------------------


def _scales(geometry, measurements):
    """`(6, 8)` each parameter's scale for its relative std: base / plate radius (RMS
    distance of the joints from their centroid), the leg's mean actual length, 1."""
    base, plate = (np.asarray(a, np.float64) for a in (geometry.base, geometry.plate))
    radius = [np.sqrt(np.mean(np.sum((a - a.mean(axis=0)) ** 2, axis=1))) for a in (base, plate)]
    lengths = np.asarray(actual_lengths(geometry, np.asarray(measurements.commands, np.float64)))
    out = np.ones((6, 8))
    out[:, :3], out[:, 3:6] = radius
    out[:, 6] = np.nanmean(lengths, axis=0)
    return out


SCALE_NAMES = {"b": "base radius", "p": "plate radius", "dl": "mean leg length", "s": "1"}


def _parameters(leg, names, nominal, value, std, scale, std_limits, relative_limit):
    out = []
    for k, name in enumerate(names):
        sd = float(std[k])
        rel = sd / scale[k]
        limit = std_limits[_unit(name)]
        reasons = []
        if sd > limit:
            reasons.append(f"std {sd:.3g} {_unit(name)} > {limit:g}")
        if rel > relative_limit:
            reasons.append(f"relative std {rel:.3g} > {relative_limit:g}")
        out.append({
            "name": leg_parameter_name(leg, name),
            "unit": _unit(name),
            "nominal": None if nominal is None else _f(nominal[k]),
            "identified": _f(value[k]),
            "correction": None if nominal is None else _f(value[k] - nominal[k]),
            "std": _f(sd),
            "ci95": [_f(value[k] - 1.959964 * sd), _f(value[k] + 1.959964 * sd)],
            "relative_std": _f(rel),
            "flagged": bool(reasons),
            "flag": "; ".join(reasons),
        })  # fmt: skip
    return out


def _correlation(cov):
    cov = np.asarray(cov, np.float64)
    sd = np.sqrt(np.clip(np.diagonal(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = cov / np.outer(sd, sd)
    rho[~np.isfinite(rho)] = 0.0
    np.fill_diagonal(rho, np.where(sd > 0, 1.0, 0.0))
    return rho


def _pairs(rho, names, legs=None):
    """The pairs above `CORRELATION_LIMIT` of one correlation matrix, strongest first."""
    i, j = np.triu_indices(len(names), 1)
    hot = np.abs(rho[i, j]) > CORRELATION_LIMIT
    pairs = [{"a": names[a], "b": names[b], "rho": float(rho[a, b]),
              **({} if legs is None else {"leg": legs})}
             for a, b in zip(i[hot], j[hot])]  # fmt: skip
    return sorted(pairs, key=lambda p: -abs(p["rho"]))


def _rows_of(rows, n):
    if rows is None:
        return np.arange(1, n + 1), "measurement number (1-based)"
    rows = np.asarray(rows, int)
    if rows.shape != (n,):
        raise ValueError(f"report: rows has {rows.shape[0]} entries for {n} measurements")
    return rows, "row of the CSV file"


def _slice_frame(geometry, translation):
    """`(origin, axes (3, 3) rows x, y, normal, label)` of the plane of the pose error map:
    the base frame when the base joints lie in (about) its xy-plane, else the plane of the
    base joints (a tracker frame)."""
    base = np.asarray(geometry.base, np.float64)
    centre = base.mean(axis=0)
    normal = np.linalg.svd(base - centre)[2][-1]
    if np.dot(np.nanmedian(translation, axis=0) - centre, normal) < 0:
        normal = -normal
    if abs(normal[2]) > 0.999:  # {B}: slice in its own coordinates (a hanging plate: -z)
        axes = np.eye(3) if normal[2] > 0 else np.diag([1.0, -1.0, -1.0])
        return np.zeros(3), axes, "base frame {B}"
    x = np.array([1.0, 0, 0]) - normal[0] * normal
    if np.linalg.norm(x) < 0.1:
        x = np.array([0, 1.0, 0]) - normal[1] * normal
    x /= np.linalg.norm(x)
    return centre, np.stack([x, np.cross(normal, x), normal]), (
        "plane of the base joints (origin at their centroid)")


def pose_error_map(geometry: Geometry, covariance, measurements, points: int = MAP_POINTS):
    """The predicted RMS pose error over a slice of the workspace: the plane through the
    median measured height parallel to the base, at the mean measured orientation; grid over
    the measured positions' extent plus 20 % each side. Also which grid poses need leg
    readings inside the measured ranges."""
    rot = np.asarray(measurements.rotation, np.float64)
    trans = np.asarray(measurements.translation, np.float64)
    ok = np.all(np.isfinite(trans), axis=1)
    rot, trans = rot[ok], trans[ok]
    cmds = np.asarray(measurements.commands, np.float64)[ok]
    origin, axes, frame = _slice_frame(geometry, trans)
    local = (trans - origin) @ axes.T
    height = float(np.median(local[:, 2]))
    lo, hi = local[:, :2].min(axis=0), local[:, :2].max(axis=0)
    pad = np.maximum(0.2 * (hi - lo), 0.02)
    xs = np.linspace(lo[0] - pad[0], hi[0] + pad[0], points)
    ys = np.linspace(lo[1] - pad[1], hi[1] + pad[1], points)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, height)], axis=1)
    where = origin + grid @ axes
    # {B}: the home orientation R = I (the slice axes); a tracker frame has no home
    # orientation to name, so the mean measured one
    r0 = axes.T if frame.startswith("base") else nearest_rotation(np.mean(rot, axis=0))
    rs = np.broadcast_to(r0, (len(where), 3, 3))
    pos, ang = pose_error_rms(geometry, covariance, rs, where)
    readings = np.asarray(inverse_kinematics(geometry, rs, where))
    inside = np.all((readings >= cmds.min(axis=0)) & (readings <= cmds.max(axis=0)), axis=1)
    tilt = math.degrees(math.acos(np.clip((np.trace(axes @ r0) - 1) / 2, -1, 1)))
    shape = gx.shape
    return {
        "frame": frame,
        "height_m": height,
        "orientation": ("the home orientation (R = I)" if frame.startswith("base") else
                        f"the mean measured orientation ({tilt:.2f} deg from the slice axes)"),
        "x_m": xs.tolist(),
        "y_m": ys.tolist(),
        "position_rms_m": _fl(pos.reshape(shape)),
        "rotation_rms_rad": _fl(ang.reshape(shape)),
        "inside_measured_ranges": inside.reshape(shape).tolist(),
        "measured_x_m": local[:, 0].tolist(),
        "measured_y_m": local[:, 1].tolist(),
        "position_rms_m_range": [_f(np.nanmin(pos)), _f(np.nanmax(pos))],
        "rotation_rms_rad_range": [_f(np.nanmin(ang)), _f(np.nanmax(ang))],
    }


def _poses(cal, measurements):
    """Measurements with poses: the measured ones, or for target points and distances the
    calibrated geometry's FK at the readings (in {B})."""
    if hasattr(measurements, "rotation"):
        return measurements
    fk = forward_kinematics(cal.geometry, np.asarray(measurements.commands, np.float64))
    ok = np.asarray(fk.valid)
    nan = np.where(ok[:, None], np.asarray(fk.translation), np.nan)
    return Measurements(fixed_leg=np.asarray(measurements.fixed_leg),
                        commands=np.asarray(measurements.commands), rotation=np.asarray(
                            fk.rotation), translation=nan)  # fmt: skip


def _leg_tables(cal, measurements, nominal, std_limits, relative_limit):
    """Per leg: identified parameters, and correlations; for either calibration type."""
    n = 8 if cal.leg_scale else 7
    names = PARAMETER_NAMES[:n]
    nom = None if nominal is None else np.asarray(joint_parameters(nominal, cal.leg_scale))
    if isinstance(cal, Calibration):
        value = np.asarray(joint_parameters(cal.geometry, cal.leg_scale))
        cov = np.asarray(cal.covariance)
        legs_cov = cov
        full = None
    else:
        value = np.asarray(cal.x[: 6 * n]).reshape(6, n)
        full = np.asarray(cal.covariance)
        legs_cov = np.stack([full[i * n:(i + 1) * n, i * n:(i + 1) * n] for i in range(6)])
    scales = _scales(cal.geometry, measurements)
    legs, pairs = [], []
    for i in range(6):
        std = np.sqrt(np.clip(np.diagonal(legs_cov[i]), 0, None))
        rho = _correlation(legs_cov[i])
        leg_names = [leg_parameter_name(i + 1, k) for k in names]
        legs.append({
            "leg": i + 1,
            "parameters": _parameters(i + 1, names, None if nom is None else nom[i], value[i],
                                      std, scales[i], std_limits, relative_limit),
            "correlation": _fl(rho),
        })  # fmt: skip
        if full is None:
            pairs += _pairs(rho, leg_names, legs=i + 1)
    if full is not None:  # the output-error method couples everything: every pair counts
        all_names = [
            leg_parameter_name(int(k.split()[1]), k.split()[2]) if k.startswith("leg ") else k
            for k in cal.parameter_names
        ]
        pairs = _pairs(_correlation(full), all_names)
    if full is None:  # the joint method's legs correlate through the rows' pose noise
        return legs, pairs, (legs_cov if getattr(cal, "full_covariance", None) is None
                             else np.asarray(cal.full_covariance))  # fmt: skip
    return legs, pairs, full[: 6 * n, : 6 * n]


def _residual_panels(cal, measurements, rows_used):
    """Per-row residual panels and the normalised residuals of the histogram."""
    r = np.asarray(cal.residuals_m, np.float64)
    robust = np.asarray(cal.robust_std_m, np.float64)
    k = cal.outlier_threshold
    if isinstance(cal, Calibration):
        panels = [{"label": f"leg {i + 1}", "unit": "m", "values": _fl(r[:, i]), "signed": True,
                   "limit": _f(k * robust[i])} for i in range(6)]  # fmt: skip
        if cal.pose_noise is not None:
            x = np.asarray(joint_parameters(cal.geometry, cal.leg_scale))
            noise = np.asarray(cal.pose_noise, np.float64)
            expected = np.stack([np.asarray(residual_std(
                x[i], np.asarray(measurements.rotation), np.asarray(measurements.translation),
                noise)) for i in range(6)], axis=1)  # fmt: skip
            basis = (f"the given pose noise (σ_rot {noise[0]:.3g} rad, σ_pos {noise[1]:.3g} m) "
                     "propagated to each leg residual")  # fmt: skip
        else:
            expected = np.broadcast_to(robust, r.shape)
            basis = "each leg's robust std (1.4826 MAD; no pose noise was given)"
    else:
        kind = cal.kind
        if kind == "points":
            per = r.reshape(len(r), -1, 3)
            panels = [{"label": f"target {t + 1} error", "unit": "m",
                       "values": _fl(np.linalg.norm(per[:, t], axis=1)), "signed": False,
                       "limit": None} for t in range(per.shape[1])]  # fmt: skip
        elif kind == "distances":
            panels = [{"label": "distance error", "unit": "m", "values": _fl(r[:, 0]),
                       "signed": True,
                       "limit": _f(k * robust[0])}]  # fmt: skip
        else:
            panels = [
                {"label": "position error", "unit": "m",
                 "values": _fl(np.linalg.norm(r[:, :3], axis=1)),
                 "signed": False, "limit": None},
                {"label": "orientation error", "unit": "rad",
                 "values": _fl(np.linalg.norm(r[:, 3:], axis=1)), "signed": False, "limit": None},
            ]  # fmt: skip
        expected = np.broadcast_to(robust, r.shape)
        basis = "each component's robust std (1.4826 MAD)"
    z = (r / expected)[rows_used]
    z = z[np.isfinite(z)]
    return panels, {"normalised": _fl(z), "basis": basis, "count": int(z.size)}


def _outlier_lines(cal, rows, rows_used):
    r = np.asarray(cal.residuals_m, np.float64)
    std, med = robust_std(r, rows_used)  # the scale the outliers were judged on
    score = np.abs(r - med) / std
    pose_kind = getattr(cal, "kind", None) == "poses"
    lines = []
    for i in sorted(set(cal.outliers) | set(cal.rejected)):
        j = int(np.nanargmax(np.where(np.isfinite(score[i]), score[i], -np.inf)))
        if isinstance(cal, Calibration):
            label, unit = f"leg {j + 1} residual", "m"
        else:
            label, unit = f"error component {j + 1}", "rad" if pose_kind and j >= 3 else "m"
        how = ("rejected and refitted without it" if i in cal.rejected else
               "in the fit (--reject-outliers refits without it)")  # fmt: skip
        lines.append({
            "level": "warning",
            "text": f"row {int(rows[i])} is an outlier: {label} {r[i, j]:.3g} {unit}, "
                    f"{score[i, j]:.3g} robust std (threshold {cal.outlier_threshold:g}); {how}",
            "row": int(rows[i]),
        })  # fmt: skip
    return lines


def _verdicts(cal, legs, rows, rows_used, fit=None):
    out = [{"level": "problem", "text": p} for p in cal.problems()]
    if fit is not None:  # the answer first; the parameter warnings, grouped, below it
        out.append({"level": fit["level"], "text": fit["text"], "fit_for_purpose": fit["fit"]})
        if fit["parameters_line"]:
            out.append({"level": "warning", "text": fit["parameters_line"]})
    cond = (np.asarray(cal.diagnostics.condition_number) if isinstance(cal, Calibration)
            else None)  # fmt: skip
    covered = set()
    undetermined = cal.undetermined if isinstance(cal, Calibration) else ()
    for u in undetermined:
        names = [leg_parameter_name(u["leg"], k) for k in u["parameters"]]
        covered |= set(names)
        c = f"; condition number {cond[u['leg'] - 1]:.2g}" if cond is not None else ""
        if fit is not None and u["severity"] != "undetermined":
            continue  # judged by the tolerance above
        if u["severity"] == "undetermined":
            out.append({"level": "problem", "leg": u["leg"],
                        "text": f"leg {u['leg']}: the data cannot determine: {', '.join(names)}"
                                f"{c}"})  # fmt: skip
        else:
            out.append({"level": "warning", "leg": u["leg"],
                        "text": f"leg {u['leg']} poorly determined: {', '.join(names)} (std up "
                                f"to {u['max_std']:.3g}x its limit{c})"})  # fmt: skip
    if isinstance(cal, OutputErrorCalibration):
        for u in cal.undetermined:
            out.append({"level": "problem", "text": "the data cannot determine: " + " ".join(
                f"{c:+.2f} {n}" for n, c in zip(u["parameters"], u["coefficients"]))})
        for u in cal.poorly_determined:
            out.append({"level": "warning", "text": "poorly determined (singular value ratio "
                        f"{u['ratio']:.2g}): " + ", ".join(u["parameters"])})  # fmt: skip
    for leg in legs if fit is None else ():
        flagged = [p for p in leg["parameters"] if p["flagged"] and p["name"] not in covered]
        if flagged:
            out.append({"level": "warning", "leg": leg["leg"], "text": f"leg {leg['leg']}: "
                        + ", ".join(f"{p['name']} {p['flag']}" for p in flagged)})  # fmt: skip
    out += _outlier_lines(cal, rows, rows_used)
    out += check_verdicts(cal, rows)  # a failed check of the fit: after the outlier rows
    cv = cal.cross_validation
    if cv is not None and "skipped" in cv:
        out.append({"level": "note", "text": f"cross-validation skipped: {cv['skipped']}"})
    if isinstance(cal, Calibration):
        if cal.chi_square is not None:
            lo, hi = cal.chi_square_bounds
            bad = [i for i in range(6) if not lo <= cal.chi_square[i] <= hi]
            if bad:
                out.append({"level": "warning", "text": "residuals are not consistent with the "
                            "given pose noise: normalised chi-square " + ", ".join(
                                f"leg {i + 1} {cal.chi_square[i]:.3g}" for i in bad)
                            + f" outside {lo:.3g}-{hi:.3g} (99 %)"})  # fmt: skip
        ill = np.flatnonzero(cal.lift_condition >= LIFT_CONDITION_LIMIT)
        if ill.size:
            out.append({"level": "warning", "text": "closed-form start ill-conditioned for legs "
                        + ", ".join(str(i + 1) for i in ill) + ": not used"})  # fmt: skip
    for u in getattr(cal, "unusable", ()):
        out.append({"level": "warning", "text": f"row {int(rows[u])} not used: the nominal's "
                    "forward kinematics has no solution at its readings"})  # fmt: skip
    if not any(v["level"] in ("problem", "warning") for v in out):
        what = ("every leg converged and is well determined" if isinstance(cal, Calibration)
                else "the fit converged and every parameter combination beyond the frame "
                "gauge is determined")  # fmt: skip
        ok = {"level": "ok", "text": f"{what}; no suspected outlier rows (threshold "
                      f"{cal.outlier_threshold:g} robust std)"}  # fmt: skip
        out.insert(0 if fit is None else 1, ok)  # a tolerance's answer stays first
    return out


def _fit_verdict(cal, measurements, tolerance):
    """The tolerance's verdict on a calibration (see `calibration.tolerance`), or None."""
    return None if tolerance is None else assess(cal, tolerance, measurements.commands)


def calibration_content(
    cal, measurements, *, nominal=None, rows=None, std_limits=None,
    relative_std_limit=RELATIVE_STD_LIMIT, map_points=MAP_POINTS, tolerance=None,
) -> dict:  # fmt: skip
    """The report data of a `Calibration` or `OutputErrorCalibration`; with `tolerance`, the
    verdict opens with the fit-for-purpose line and the parameter limits follow it."""
    n_rows = len(np.asarray(measurements.commands))
    rows, row_label = _rows_of(rows, n_rows)
    if np.asarray(cal.residuals_m).shape[0] != n_rows:
        raise ValueError(f"report: {n_rows} measurements for a calibration of "
                         f"{np.asarray(cal.residuals_m).shape[0]} rows")  # fmt: skip
    fit = _fit_verdict(cal, measurements, tolerance)
    if std_limits is None:
        std_limits = fit["std_limits"] if fit and "std_limits" in fit else POORLY_DETERMINED_STD
    std_limits = dict(std_limits)
    std_limits["1"] = std_limits.pop("s")
    used = np.ones(n_rows, bool)
    used[list(cal.rejected)] = False
    used[list(getattr(cal, "unusable", ()))] = False
    legs, pairs, geo_cov = _leg_tables(cal, measurements, nominal, std_limits,
                                       relative_std_limit)
    panels, hist = _residual_panels(cal, measurements, used)
    summary = {
        "method": cal.method,
        "model": "leg scale" if cal.leg_scale else "geometric",
        "loss": cal.loss,
        "rows": int(n_rows),
        "rows_used": int(used.sum()),
        "rows_rejected": len(cal.rejected),
        "rejected_rows": [int(rows[i]) for i in cal.rejected],
        "outlier_rows": [int(rows[i]) for i in cal.outliers],
        "outlier_threshold": float(cal.outlier_threshold),
    }
    if isinstance(cal, Calibration):
        d = jax.tree.map(np.asarray, cal.diagnostics)
        summary["legs_converged"] = int(d.converged.sum())
        summary["pose_noise"] = None if cal.pose_noise is None else list(cal.pose_noise)
        summary["chi_square"] = None if cal.chi_square is None else _fl(cal.chi_square)
        summary["chi_square_range"] = (None if cal.chi_square_bounds is None
                                       else [float(v) for v in cal.chi_square_bounds])
        cv = cal.cross_validation
        summary["cross_validated_rms_m"] = (None if cv is None or "rms_m" not in cv
                                            else float(cv["rms_m"]))  # fmt: skip
        summary["cross_validation_folds"] = None if cv is None else cv.get("folds")
        p = cal.predicted or {}
        for key in ("pos_err_mean_m", "pos_err_p95_m", "rot_err_mean_rad", "rot_err_p95_rad"):
            summary[f"predicted_{key}"] = _f(p.get(key))
        for i, leg in enumerate(legs):
            leg.update({
                "configurations": int(d.configurations[i]), "iterations": int(d.iterations[i]),
                "converged": bool(d.converged[i]), "rank": int(d.rank[i]),
                "condition_number": _f(d.condition_number[i]), "start": cal.start[i],
                "chi_square": None if cal.chi_square is None else _f(cal.chi_square[i]),
            })  # fmt: skip
    else:
        summary.update({
            "measurement": cal.kind, "converged": bool(cal.converged),
            "iterations": int(cal.iterations), "rms_error": _f(cal.rms_residual),
            "rank": int(cal.rank), "unknowns": len(cal.parameter_names),
            "gauge_dimension": int(cal.gauge_dimension),
            "unusable_rows": [int(rows[i]) for i in cal.unusable],
            "predicted_error_mean_m": _f(cal.predicted.get("mean")),
            "predicted_error_p95_m": _f(cal.predicted.get("p95")),
        })  # fmt: skip
        if "rot_mean_rad" in cal.predicted:  # full poses
            summary["predicted_rot_err_mean_rad"] = _f(cal.predicted["rot_mean_rad"])
            summary["predicted_rot_err_p95_rad"] = _f(cal.predicted["rot_p95_rad"])
        cv = cal.cross_validation
        summary["cross_validated_error_rms_m"] = (None if cv is None or "rms_m" not in cv
                                                  else float(cv["rms_m"]))  # fmt: skip
        if cal.kind == "poses":
            summary["cross_validated_rotation_rms_rad"] = (
                None if cv is None or "rotation_rms_rad" not in cv
                else float(cv["rotation_rms_rad"]))  # fmt: skip
        summary["cross_validation_folds"] = None if cv is None else cv.get("folds")
    instrument = []
    if isinstance(cal, OutputErrorCalibration):
        n = 8 if cal.leg_scale else 7
        std = cal.std
        for k in range(6 * n, len(cal.parameter_names)):
            instrument.append({"name": cal.parameter_names[k], "identified": _f(cal.x[k]),
                               "std": _f(std[k])})  # fmt: skip
    return {
        "kind": "calibration",
        "stewart_jax_version": __version__,
        "summary": summary,
        "verdicts": _verdicts(cal, legs, rows, used, fit),
        "fit_checks": checks_content(cal, measurements, rows, row_label),
        "legs": legs,
        "instrument_parameters": instrument,
        "correlation_limit": CORRELATION_LIMIT,
        "correlated_pairs": pairs,
        "thresholds": {"std_m": std_limits["m"], "std_scale": std_limits["1"],
                       "relative_std": relative_std_limit},  # fmt: skip
        "residuals": {
            "rows": rows.tolist(),
            "row_label": row_label,
            "panels": panels,
            "outlier_rows": summary["outlier_rows"],
            "rejected_rows": summary["rejected_rows"],
            "threshold": float(cal.outlier_threshold),
            "histogram": hist,
        },
        "pose_error_map": pose_error_map(cal.geometry, geo_cov, _poses(cal, measurements),
                                         map_points),
    }


# --- verification ---------------------------------------------------------------------------


def verification_content(ver: Verification, *, rows=None, tolerance=None) -> dict:
    """The report data of a `Verification`; with `tolerance`, the verdict opens with whether
    the measured error is within it."""
    n = len(ver.error_m)
    rows, row_label = _rows_of(rows, n)
    stats = ver.stats()
    summary = {
        "measurement": ver.kind,
        "quantity": ver.quantity,
        "rows": int(n),
        "reached": int(ver.valid.sum()),
        "unreachable": int((~ver.valid).sum()),
        "error_m": stats["error_m"],
        "rotation_rad": stats.get("rotation_rad"),
        "nominal": None,
    }
    verdicts = []
    if tolerance is not None:
        fit = measured_fit(ver, tolerance)
        summary["fit_for_purpose"] = fit
        verdicts.append({"level": fit["level"], "text": fit["text"], "fit_for_purpose": fit["fit"]})
    if ver.nominal is not None:
        nstats = ver.nominal.stats()
        summary["nominal"] = {"reached": int(ver.nominal.valid.sum()), **nstats}
        a, b = stats["error_m"]["mean"], nstats["error_m"]["mean"]
        if a and b:
            summary["improvement_mean_error"] = b / a
            verdicts.append({
                "level": "ok" if a < b else "problem",
                "text": (f"the calibration {'reduces' if a < b else 'INCREASES'} the mean "
                         f"{ver.quantity} from {b:.3g} m (nominal) to {a:.3g} m "
                         f"({b / a:.3g}x)"),
            })  # fmt: skip
    unreachable = [int(r) for r in rows[~ver.valid]]
    if unreachable:
        verdicts.append({"level": "warning", "text": f"{len(unreachable)} rows the geometry "
                         "cannot reach: rows " + ", ".join(map(str, unreachable[:20]))
                         + (" ..." if len(unreachable) > 20 else "")})  # fmt: skip
    order = np.argsort(np.where(ver.valid, ver.error_m, -np.inf))[::-1][:WORST_ROWS]
    worst = []
    for i in order:
        if not ver.valid[i]:
            continue
        w = {"row": int(rows[i]), "error_m": _f(ver.error_m[i])}
        if ver.rotation_rad is not None:
            w["rotation_rad"] = _f(ver.rotation_rad[i])
        if ver.nominal is not None:
            w["nominal_error_m"] = _f(ver.nominal.error_m[i])
        worst.append(w)
    if worst:
        verdicts.append({"level": "note",
                         "text": f"worst row {worst[0]['row']}: {ver.quantity} "
                                 f"{worst[0]['error_m']:.3g} m"})  # fmt: skip
    per_row = {"rows": rows.tolist(), "error_m": _fl(ver.error_m),
               "rotation_rad": None if ver.rotation_rad is None else _fl(ver.rotation_rad)}
    if ver.nominal is not None:
        per_row["nominal_error_m"] = _fl(ver.nominal.error_m)
        per_row["nominal_rotation_rad"] = (None if ver.nominal.rotation_rad is None
                                           else _fl(ver.nominal.rotation_rad))  # fmt: skip
    return {
        "kind": "verification",
        "stewart_jax_version": __version__,
        "summary": summary,
        "verdicts": verdicts,
        "row_label": row_label,
        "per_row": per_row,
        "worst_rows": worst,
        "unreachable_rows": unreachable,
    }
