"""The fit's tests of itself in the report (`calibration.verdict`): each row's residual size
against its row number, the χ² verdict, the row-order scan's steps and drift, the prediction
check; JSON-able data for the `fit_checks` figure and the page's "Fit checks" section, and
the warning lines of a failed check for the report's verdict.

A row's residual size is what makes a misfit visible at a glance:

- with a stated noise, the RMS over the row's residual components of each component divided
  by its standard deviation under that noise (dimensionless; about 1 for a fit that explains
  its data, the χ² test's own quantity per row): joint and per-leg, each leg residual over
  its first-order std under the pose noise (`joint.residual_std`); output-error, each error
  component over the stated noise (poses: σ_pos for the position, σ_rot for the rotation);
- without one, in metres: the RMS leg residual of the row (per-leg: its fixed leg's), the
  plate position error `|Δt|` (poses), the RMS target point error (points), the distance
  error (distances).
"""

import math

import numpy as np

from ..calibration.goodness import goodness_lines
from ..calibration.joint import residual_std
from ..calibration.results import Calibration
from ..calibration.row_order import MODEL_TEXT, first_row, note_lines, step_lines
from ..calibration.verdict import failed
from ..model.geometry import joint_parameters

# what the cross-validation of an output-error fit scores, per measurement kind
STATED_LABEL = "RMS residual / stated noise"
CV_WHAT = {"points": "target position", "poses": "plate position", "distances": "distance"}


def _f(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _row_rms(a: np.ndarray) -> np.ndarray:
    """`(N,)` RMS over each row's finite entries of `a (N, m)`; NaN for a row with none."""
    ok = np.isfinite(a)
    count = ok.sum(axis=1)
    total = np.where(ok, a, 0.0) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.sqrt(total.sum(axis=1) / np.maximum(count, 1)), np.nan)


def row_size(cal, measurements) -> tuple[np.ndarray, dict]:
    """`(size (N,), about)`: each row's residual size (see the module) and what it is:
    `{"quantity", "label" (the axis's), "unit" ("1" or "m"), "noise": "stated" | "none",
    "reference"}` (the size a fit within the noise has, 1, or None)."""
    r = np.asarray(cal.residuals_m, np.float64)
    if isinstance(cal, Calibration):
        if cal.pose_noise is not None:
            x = np.asarray(joint_parameters(cal.geometry, cal.leg_scale))
            noise = np.asarray(cal.pose_noise, np.float64)
            rot = np.asarray(measurements.rotation, np.float64)
            trans = np.asarray(measurements.translation, np.float64)
            sd = np.stack([np.asarray(residual_std(x[i], rot, trans, noise)) for i in range(6)],
                          axis=1)  # fmt: skip
            what = ("|leg residual| / its std under the stated pose noise" if cal.method ==
                    "per-leg" else "RMS of the leg residuals / their std under the stated "
                    "pose noise")  # fmt: skip
            return _row_rms(r / sd), {"quantity": what, "label": STATED_LABEL, "unit": "1",
                                      "noise": "stated", "reference": 1.0}  # fmt: skip
        what, label = (("|leg residual| (the row's fixed leg)", "|leg residual|")
                       if cal.method == "per-leg" else
                       ("RMS of the row's six leg residuals", "RMS leg residual"))  # fmt: skip
        return _row_rms(r), {"quantity": what, "label": label, "unit": "m", "noise": "none",
                             "reference": None}  # fmt: skip
    noise = getattr(cal, "instrument_noise", None)
    if noise is not None:
        if cal.kind == "poses":
            sd = np.array([noise[1]] * 3 + [noise[0]] * 3, np.float64)
            what = ("RMS of the pose error's components / the stated noise (σ_pos for the "
                    "position, σ_rot for the rotation)")  # fmt: skip
        else:
            sd = np.full(r.shape[1], float(noise[1]))
            what = f"RMS of the {cal.kind[:-1]} error's components / the stated noise"
        return _row_rms(r / sd), {"quantity": what, "label": STATED_LABEL, "unit": "1",
                                  "noise": "stated", "reference": 1.0}  # fmt: skip
    if cal.kind == "poses":
        size, what, label = (np.linalg.norm(r[:, :3], axis=1), "plate position error |Δt|",
                             "position error |Δt|")  # fmt: skip
    elif cal.kind == "points":
        size, what, label = (_row_rms(r) * math.sqrt(3), "RMS over the targets of the point "
                             "error's norm", "RMS point error")  # fmt: skip
    else:
        size, what, label = np.abs(r[:, 0]), "|distance error|", "|distance error|"
    return size, {"quantity": what, "label": label, "unit": "m", "noise": "none",
                  "reference": None}  # fmt: skip


def _step(e: dict, rows) -> dict:
    """A step's entry: its first row, `line_x` the x of its line (midway between that row's
    number and the one before it), its model and move (degrees, millimetres)."""
    i, row = int(e["row_index"]), first_row(e, rows)
    before = int(rows[i - 1]) if i > 0 else row - 1
    out = {
        "row": row, "row_index": i, "line_x": 0.5 * (row + before), "model": e["model"],
        "model_text": MODEL_TEXT.get(e["model"].split(" ")[0], e["model"]),
        "rotation_deg": (_f(math.degrees(e["rotation_rad"])) if "rotation_rad" in e
                         else None),
        "translation_mm": _f(1e3 * e["translation_m"]) if "translation_m" in e else None,
        "chi_square_percent": _f(100 * e["chi_square_share"]),
        "cv_reduction_percent": _f(100 * e["cv_reduction"]) if "cv_reduction" in e else None,
        "p_value": _f(e.get("p_value")),
    }  # fmt: skip
    return out


GOODNESS_KEYS = ("noise", "tested", "what", "chi_square", "dof", "reduced_chi_square",
                 "birge_ratio", "p_value", "passed", "too_small", "scaled_by", "reliable")


def _goodness(g: dict) -> dict:
    return {k: (_f(g[k]) if isinstance(g[k], float) else g[k]) for k in GOODNESS_KEYS
            if k in g}  # fmt: skip


def checks_content(cal, measurements, rows, row_label) -> dict:
    """The report's `fit_checks` block: `{"rows", "row_label", "size", "about", "outlier_rows",
    "rejected_rows", "unusable_rows", "goodness", "row_order", "steps", "notes", "drift",
    "prediction", "failed", "status"}`; a result without checks has every check None and
    its status "untested"."""
    size, about = row_size(cal, measurements)
    checks = getattr(cal, "checks", None) or {}
    g = checks.get("goodness")
    ro = checks.get("row_order") or {}
    d = ro.get("drift")
    p = checks.get("prediction")
    bad = failed(checks)
    draws = ro.get("draws")
    row_order = None
    if ro:
        row_order = {"tested": bool(ro.get("tested")), "rows": ro.get("rows"),
                     "draws": draws, "p_value": _f(ro.get("p_value")),
                     "p_floor": None if not draws else 1.0 / (1 + draws),
                     "skipped": ro.get("skipped")}  # fmt: skip
    status = {
        "chi2": ("untested" if not (g or {}).get("tested") else
                 "failed" if "chi2" in bad else "passed"),
        "row_order": ("untested" if not ro.get("tested") else
                      "failed" if "row order" in bad or "drift" in bad else "passed"),
        "prediction": None if not p else "failed" if "prediction" in bad else "passed",
    }  # fmt: skip
    return {
        "rows": np.asarray(rows).tolist(),
        "row_label": row_label,
        "size": [_f(v) for v in size],
        "about": about,
        "outlier_rows": [int(rows[i]) for i in cal.outliers],
        "rejected_rows": [int(rows[i]) for i in cal.rejected],
        "unusable_rows": [int(rows[i]) for i in getattr(cal, "unusable", ())],
        "goodness": None if g is None else _goodness(g),
        "row_order": row_order,
        "steps": [_step(e, rows) for e in ro.get("steps", [])],
        "notes": [_step(e, rows) for e in ro.get("notes", [])],
        "drift": None if not d else {"named": bool(d.get("named")), "p_value": _f(d["p_value"]),
                                     "chi_square_percent": _f(100 * d["chi_square_share"])},
        "prediction": None if not p else {
            "cross_validated_rms_m": _f(p["cross_validated_rms_m"]),
            "expected_rms_m": _f(p["expected_rms_m"]),
            "fold_standard_error_m": _f(p["fold_standard_error_m"]), "passed": bool(p["passed"])},
        "failed": bad,
        "status": status,
    }  # fmt: skip


def check_verdicts(cal, rows) -> list[dict]:
    """The verdict lines of the checks (as `calibrate`'s summary prints them): a failed χ²,
    a suspected session, a named drift, a prediction the cross-validation refutes
    (warnings); a small significant step (notes)."""
    checks = getattr(cal, "checks", None)
    if not checks:
        return []
    out = []
    if checks.get("goodness"):
        out += [{"level": "warning", "check": "chi2", "text": t}
                for t in goodness_lines(checks["goodness"])[1]]  # fmt: skip
    ro = checks.get("row_order") or {}
    out += [{"level": "warning", "check": "row order", "text": t}
            for t in step_lines(ro, cal.method, rows, bool(getattr(cal, "sessions", None)))]
    out += [{"level": "note", "check": "row order", "text": t} for t in note_lines(ro, rows)]
    p = checks.get("prediction")
    if p and not p["passed"]:
        what = "leg residual" if isinstance(cal, Calibration) else CV_WHAT[cal.kind]
        out.append({"level": "warning", "check": "prediction", "text":
                    f"the cross-validated {what} error {p['cross_validated_rms_m']:.3g} m is "
                    f"larger than the noise and the predicted error explain "
                    f"({p['expected_rms_m']:.3g} m, folds' standard error "
                    f"{p['fold_standard_error_m']:.2g} m): the predicted error understates the "
                    "real one"})  # fmt: skip
    return out
