"""Is a calibration fit for the machine? One answer against the user's tolerance (beyond the
paper): `calibrate`, `verify` and `export --tolerance ROT_RAD POS_M`.

A calibration is fit for purpose when the 95th percentile of its pose error is within the
tolerance in position and in orientation: the predicted error over the workspace its
measurements span (`calibrate`, `export`: from the covariance), or the measured error on
held-back poses (`verify`). Parameter warnings then follow the tolerance, not absolute
limits: a parameter is worth naming when its standard deviation exceeds half the position
tolerance (a reading scale, half the position tolerance over the mean leg length), so a
tracker with millimetre noise and a millimetre tolerance gets no wall of warnings about
millimetre standard deviations, and the warnings come grouped, after the answer.
"""

import numpy as np

from ..model.geometry import PARAMETER_NAMES, actual_lengths
from .results import Calibration

PARAMETER_SHARE = 0.5  # a parameter's std may use up this share of the position tolerance


def check_tolerance(tolerance) -> tuple[float, float]:
    """`(rotation rad, position m)`, both positive and finite, or a ValueError naming it."""
    rot, pos = (float(v) for v in tolerance)
    if not (np.isfinite(rot) and np.isfinite(pos) and rot > 0 and pos > 0):
        raise ValueError(f"--tolerance: need a positive rotation (rad) and position (m), got "
                         f"{rot:g} {pos:g}")  # fmt: skip
    return rot, pos


def fit_for_purpose(position_p95_m, rotation_p95_rad, tolerance, what: str) -> dict:
    """The verdict of a pose error (its 95th percentiles; rotation None where the data have
    none) against `tolerance` `(rotation rad, position m)`; `what` names the error ("predicted
    pose error over the measured workspace", ...)."""
    rot_tol, pos_tol = check_tolerance(tolerance)
    if position_p95_m is None:
        return {"fit": None, "level": "warning", "tolerance_m": pos_tol,
                "tolerance_rad": rot_tol,
                "text": f"fit for purpose: unknown (no {what})"}  # fmt: skip
    fit = position_p95_m <= pos_tol
    error, limit = f"{position_p95_m:.3g} m", f"{pos_tol:.3g} m"
    if rotation_p95_rad is not None:
        fit = fit and rotation_p95_rad <= rot_tol
        error, limit = f"{error}, {rotation_p95_rad:.3g} rad", f"{limit}, {rot_tol:.3g} rad"
    verdict = "FIT for purpose" if fit else "NOT fit for purpose"
    return {"fit": bool(fit), "level": "ok" if fit else "problem",
            "position_p95_m": float(position_p95_m),
            "rotation_p95_rad": None if rotation_p95_rad is None else float(rotation_p95_rad),
            "tolerance_m": pos_tol, "tolerance_rad": rot_tol,
            "text": f"{verdict}: {what} (95 %) {error} against the tolerance {limit}"}  # fmt: skip


def tolerance_std_limits(tolerance, mean_leg_length_m: float) -> dict:
    """The standard-deviation limits of the parameters under `tolerance`: lengths (`"m"`)
    and reading scales (`"s"`)."""
    _, pos_tol = check_tolerance(tolerance)
    limit = PARAMETER_SHARE * pos_tol
    return {"m": limit, "s": limit / mean_leg_length_m}


def loose_parameters(names, std, limits) -> list[tuple[int, str, float]]:
    """`(leg, name, std)` of every parameter whose std exceeds its limit; `names` the
    parameter names of a leg (`b1x`.. or `x`, `y`, `z` style as the calibration names them,
    "s" a scale), `std (6, n)`."""
    out = []
    std = np.asarray(std, np.float64)
    for leg in range(std.shape[0]):
        for k, name in enumerate(names):
            limit = limits["s" if name == "s" else "m"]
            if std[leg, k] > limit:
                out.append((leg + 1, name, float(std[leg, k])))
    return out


def grouped_line(loose, limits) -> str:
    """One line naming every loose parameter, leg by leg."""
    by_leg = {}
    for leg, name, s in loose:
        by_leg.setdefault(leg, []).append(f"{name} {s:.2g}")
    legs = "; ".join(f"leg {leg}: {', '.join(v)}" for leg, v in sorted(by_leg.items()))
    return (f"{len(loose)} parameters less well determined than the tolerance asks (std above "
            f"{limits['m']:.3g} m, scales {limits['s']:.3g}): {legs}")  # fmt: skip


def assess(cal, tolerance, commands) -> dict:
    """A calibration against `tolerance`: the verdict on its predicted pose error (over the
    measured `commands (n, 6)`, readings in metres) and, for a `Calibration`, the parameters
    less well determined than the tolerance asks, as one line (`"parameters_line"`, None if
    none). An `OutputErrorCalibration`'s predicted error is of the measured quantity's
    position (target points, distances) or of the whole pose (full poses)."""
    if isinstance(cal, Calibration):
        p = cal.predicted or {}
        verdict = fit_for_purpose(p.get("pos_err_p95_m"), p.get("rot_err_p95_rad"), tolerance,
                                  "predicted pose error over the measured workspace")
        names, std = cal.parameter_names, cal.std
    else:  # output-error: the geometry's block of the unknowns, a leg a row
        p = cal.predicted
        what = ("predicted pose error" if "rot_p95_rad" in p
                else "predicted position error")  # fmt: skip
        verdict = fit_for_purpose(p.get("p95"), p.get("rot_p95_rad"), tolerance,
                                  f"{what} over the measured workspace")  # fmt: skip
        n = 8 if cal.leg_scale else 7
        names, std = PARAMETER_NAMES[:n], cal.std[: 6 * n].reshape(6, n)
    mean_leg_length_m = float(np.mean(actual_lengths(cal.geometry, np.asarray(commands))))
    limits = tolerance_std_limits(tolerance, mean_leg_length_m)
    loose = loose_parameters(names, std, limits)
    return verdict | {
        "std_limits": limits,
        "loose_parameters": [{"leg": leg, "parameter": n, "std": s} for leg, n, s in loose],
        "parameters_line": grouped_line(loose, limits) if loose else None,
    }


def measured_fit(ver, tolerance) -> dict:
    """A `Verification` against `tolerance`: its measured error's 95th percentiles."""
    stats = ver.stats()
    rot = stats.get("rotation_rad")
    return fit_for_purpose(stats["error_m"]["p95"], None if rot is None else rot["p95"],
                           tolerance, f"measured {ver.quantity} on the held-back rows")  # fmt: skip
