"""The fit's tests of itself in `calibrate`'s summary and JSON: chi2 against the stated noise,
the row order, the prediction against the cross-validation, `--strict`'s exit status."""

import copy

from ..calibration.goodness import goodness_lines
from ..calibration.row_order import first_row, note_lines, step_lines
from ..calibration.steps import auto_session_labels
from ..calibration.verdict import failed

STRICT_EXIT = 3


def _rows_of(e: dict, rows) -> dict:
    out = dict(e)
    out["first_row"] = first_row(e, rows)
    return out


def checks_dict(cal, rows) -> dict | None:
    """The JSON's "checks": the result's, each step's and note's first row as a spreadsheet
    row number (`first_row`) beside its 0-based `row_index`."""
    checks = getattr(cal, "checks", None)
    if not checks:
        return None
    out = copy.deepcopy(checks)
    ro = out.get("row_order") or {}
    for key in ("steps", "notes"):
        ro[key] = [_rows_of(e, rows) for e in ro.get(key, [])]
    det = out.get("detected_sessions")
    if det:
        det["steps"] = [_rows_of(e, rows) for e in det.get("steps", [])]
        det["first_rows"] = [first_row({"row_index": i}, rows) for i in det["first_rows"]]
        if "row_order" in det:
            det.pop("row_order")
    return out


def check_lines(cal, rows, what: str) -> tuple[list[str], list[str]]:
    """`(summary lines, warning lines)` of a result's checks (`what`: the cross-validated
    quantity, for the prediction line)."""
    checks = getattr(cal, "checks", None)
    if not checks:
        return [], []
    info, warn = goodness_lines(checks["goodness"])
    ro = checks.get("row_order") or {}
    sessions = bool(getattr(cal, "sessions", None))
    if ro.get("tested"):
        if not ro.get("steps") and not (ro.get("drift") or {}).get("named"):
            info.append(
                f"row order: no step or drift (p = {ro['p_value']:.2g} over {ro['rows']} rows"
                + (", scanned within each session" if sessions else "") + ")")  # fmt: skip
    elif ro.get("skipped"):
        info.append(f"row order: not tested ({ro['skipped']})")
    warn += step_lines(ro, cal.method, rows, sessions)
    info += note_lines(ro, rows)
    det = checks.get("detected_sessions")
    if det is not None and not det["first_rows"]:
        info.append("--sessions auto: no station move confirmed by a refit, so no session "
                    "added (the fit is the plain one)")  # fmt: skip
    elif det:
        names = ", ".join(str(first_row({"row_index": i}, rows)) for i in det["first_rows"])
        info.append(f"--sessions auto: calibrated with sessions detected from rows {names} on "
                    "(marked detected in the JSON)")  # fmt: skip
    p = checks.get("prediction")
    if p and not p["passed"]:
        warn.append(
            f"the cross-validated {what} error {p['cross_validated_rms_m']:.3g} m is larger "
            f"than the noise and the predicted error explain ({p['expected_rms_m']:.3g} m, "
            f"folds' standard error {p['fold_standard_error_m']:.2g} m): the predicted error "
            "understates the real one")  # fmt: skip
    cv = getattr(cal, "cross_validation", None) or {}
    failed_folds = (p or {}).get("failed_folds") or cv.get("failed_folds") or []
    if failed_folds:
        k = cv.get("folds", 5)
        names = ", ".join(str(f) for f in failed_folds)
        warn.append(f"cross-validation folds {names} did not converge or left held-out rows "
                    f"without a solution (fold f holds the f-th row used and every {k}th "
                    "after it): their held-out errors are of fits that failed")  # fmt: skip
    return info, warn


def problem_text(cal, rows) -> str:
    """The one line of a result's problems, with what the row-order test saw where it names
    a step (spreadsheet rows)."""
    text = "; ".join(cal.problems())
    ro = (getattr(cal, "checks", None) or {}).get("row_order") or {}
    steps = step_lines(ro, cal.method, rows)
    if steps:
        text += f"; the row-order test: {steps[0]}"
    return text


def session_labels(cal, setting):
    """Each row's session label: the column's, or with `--sessions auto` the detected ones
    (None where none was detected)."""
    if not isinstance(setting, str):
        return setting
    if not cal.sessions:
        return None
    n = sum(e["rows"] for e in cal.sessions.values())
    firsts = cal.checks["detected_sessions"]["first_rows"]
    return auto_session_labels(n, {"row_order": {"steps": [
        {"row_index": i, "model": "station"} for i in firsts]}})  # fmt: skip


def determined_line(cal) -> str:
    """The identifiability verdict, which never stands alone beside a failed check."""
    bad = failed(getattr(cal, "checks", None))
    line = "every parameter combination beyond the gauge is determined"
    if bad:
        line += (f" by these rows, but the fit fails its {', '.join(bad)} check"
                 + ("s" if len(bad) > 1 else "") + " (the WARNING lines): determined is not "
                 "accurate")  # fmt: skip
    return line


def strict_status(args, cal) -> int:
    """`--strict`: 3 when a check of the fit failed, else 0."""
    if getattr(args, "strict", False) and failed(getattr(cal, "checks", None)):
        bad = ", ".join(failed(cal.checks))
        many = "s" if len(failed(cal.checks)) > 1 else ""
        print(f"stewart-jax: --strict: the fit failed its {bad} check{many} (exit "
              f"{STRICT_EXIT}; the outputs are written)")  # fmt: skip
        return STRICT_EXIT
    return 0
