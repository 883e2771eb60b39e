"""Steps over the rows, after the fit: where a fixed-leg group starts, their confirmation by
refits with the step as a session (binary segmentation), `calibrate(sessions="auto")`, and
the step a failed fit's start shows. `calibrate` is passed in (`front` imports this)."""

import dataclasses

import numpy as np

from ..campaign.frames import frame_vector
from ..campaign.measurement import DistanceMeasurements
from ..model.geometry import joint_parameters
from .row_order import ALPHA, MAX_STEPS
from .verdict import MisfitError, failed, leg_checks


def leg_boundaries(cal, measurements):
    """`cal` with each row-order step that falls where a fixed-leg group starts, in a file
    sorted by leg, marked (`"leg_group_start"`: the leg): there a leg's own error can look
    like a step."""
    steps = ((cal.checks or {}).get("row_order") or {}).get("steps") or []
    fixed = np.asarray(measurements.fixed_leg)
    changes = np.flatnonzero(np.diff(fixed)) + 1
    sorted_by_leg = len(changes) == len(np.unique(fixed)) - 1 and len(changes) > 0
    for e in steps:
        i = e["row_index"]
        if sorted_by_leg and i in changes:
            e["leg_group_start"] = int(fixed[i])
    return cal


def auto_session_labels(n_rows: int, checks: dict | None) -> list[str] | None:
    """Session labels `(n_rows,)` from the suspected station moves of a fit's row-order test
    ("s1" up to the first, then "s2", ...), or None when it found none."""
    steps = [e for e in ((checks or {}).get("row_order") or {}).get("steps", [])
             if e["model"] in ("station", "pivot")]  # fmt: skip
    if not steps:
        return None
    labels = np.empty(n_rows, dtype=object)
    starts = sorted(e["row_index"] for e in steps)
    for k, (a, b) in enumerate(zip([0] + starts, starts + [n_rows])):
        labels[a:b] = f"s{k + 1}"
    return labels.tolist()


def confirmed_steps(calibrate, nominal, measurements, cal, settings):
    """`(steps, refit)`: the suspected station moves of `cal`'s row-order test confirmed by
    refits, each with the moves found so far as sessions (the refit's own test, within each
    session, then names the next: binary segmentation, up to `row_order.MAX_STEPS`). Each
    step's move is the refit's session frame; `refit` the last refit, or None."""
    n = len(np.asarray(measurements.commands))
    steps, refit, current = [], None, cal
    for _ in range(MAX_STEPS):
        ro = (current.checks or {}).get("row_order", {})
        found = [dict(e) for e in ro.get("steps", []) if e["model"] == "station"]
        other = [e for e in ro.get("steps", []) if e["model"] != "station"]
        station = (ro.get("models") or {}).get("station")
        if not found and other and station:  # the linearisation far from a fit can favour
            found = [dict(other[0], **station, model="station", tried=other[0]["model"])]
        if not found:
            break
        labels = auto_session_labels(n, {"row_order": {"steps": steps + found}})
        try:
            again = calibrate(nominal, measurements, sessions=labels, **settings)
        except ValueError:
            break
        if again.problems() or (found[0].get("tried") and not _explains(current, again,
                                                                      other[0])):  # fmt: skip
            break
        for e in found:
            e.pop("tried", None)
        steps += found
        current = refit = again
    if refit is not None:  # each step's move as the refit's frames give it
        steps = sorted(steps, key=lambda e: e["row_index"])
        share = 1.0 - _cost(refit) / max(_cost(cal), 1e-300)
        for k, e in enumerate(steps):  # the session from this row on, against the one before
            e.update(_refit_move(refit.sessions, f"s{k + 1}", f"s{k + 2}"), confirmed=True)
            if len(steps) == 1:
                e["chi_square_share"] = share
    return steps, refit


def _refit_move(sessions: dict, before: str, after: str) -> dict:
    """The frame change from session `after` into session `before` of a refit's sessions
    (each a frame to {B}): rotation (rad) and translation (m), with their parameters."""
    if before not in sessions or after not in sessions:
        return {}
    m0 = np.asarray(sessions[before]["matrix"], np.float64)
    m1 = np.asarray(sessions[after]["matrix"], np.float64)
    d = np.linalg.solve(m0, m1)
    w = frame_vector((d[:3, :3], d[:3, 3]))
    return {"parameters": w.tolist(), "rotation_rad": float(np.linalg.norm(w[:3])),
            "translation_m": float(np.linalg.norm(d[:3, 3])),
            "refit": {"rotation_rad": float(np.linalg.norm(w[:3])),
                      "translation_m": d[:3, 3].tolist(), "from": after, "into": before}}


def _cost(cal) -> float:
    return float(cal.cost) if hasattr(cal, "cost") else float(np.sum(cal.diagnostics.cost))


def _explains(before, after, step) -> bool:
    """A station refit explains a step another model was named for: it removes at least the
    share of the cost that step's linearisation gave it (a remounted tool that a station
    approximates keeps its name)."""
    return _cost(after) <= _cost(before) * (1.0 - step["chi_square_share"])


def with_steps(cal, steps):
    """`cal` with its row-order steps replaced by the confirmed ones."""
    if not steps:
        return cal
    checks = dict(cal.checks)
    checks["row_order"] = {**checks["row_order"], "steps": steps, "suspected": True}
    checks["failed"] = failed(checks)
    return dataclasses.replace(cal, checks=checks)


def calibrate_auto_sessions(calibrate, nominal, measurements, **settings):
    """`calibrate(sessions="auto")`: the fit, then, where its row-order test found station
    moves (confirmed by refits), the fit with a session from each (marked detected)."""
    if settings["method"] == "per-leg":
        raise ValueError("sessions='auto': the per-leg method cannot fit sessions (each "
                         "leg's group fixes that leg alone); use the joint or the "
                         "output-error method")  # fmt: skip
    if isinstance(measurements, DistanceMeasurements):
        raise ValueError("sessions='auto': distances have no frame (a moved pivot is named "
                         "by the row-order test, not fitted)")  # fmt: skip
    try:
        cal = calibrate(nominal, measurements, confirm_steps=False, **settings)
    except MisfitError as e:  # the fit failed where its start shows a moved station
        labels = auto_session_labels(len(np.asarray(measurements.commands)),
                                     {"row_order": {"steps": [dict(e.step, model="station")]}})
        refit = calibrate(nominal, measurements, sessions=labels, **settings)
        steps = [dict(e.step, model="station", confirmed=True)]
        return _detected(refit, steps)
    steps, refit = confirmed_steps(calibrate, nominal, measurements, cal, settings)
    if refit is None:  # none confirmed: the plain fit, saying so
        cal = with_steps(cal, steps)
        return dataclasses.replace(cal, checks={**cal.checks, "detected_sessions": {
            "steps": [], "first_rows": []}})  # fmt: skip
    return _detected(refit, steps)


def _detected(refit, steps):
    """The refit of `sessions="auto"`, its sessions marked detected."""
    sessions = {k: {**v, "detected": True} for k, v in (refit.sessions or {}).items()}
    checks = {**refit.checks, "detected_sessions": {
        "steps": steps, "first_rows": [e["row_index"] for e in steps]}}  # fmt: skip
    return dataclasses.replace(refit, sessions=sessions, checks=checks)


def start_step(start, measurements, pose_noise, leg_scale) -> dict | None:
    """The row-order test's suspected step (a station move, or the best step) of the joint
    start `start`'s residuals, or None."""
    used = np.ones(len(np.asarray(measurements.commands)), bool)
    x = np.asarray(joint_parameters(start, leg_scale))
    checks = leg_checks("joint", start, measurements, used, pose_noise, leg_scale,
                        x.size, 0, np.zeros((6,) + (x.shape[1],) * 2))  # fmt: skip
    ro = checks["row_order"]
    if ro.get("steps"):
        return ro["steps"][0]
    station = (ro.get("models") or {}).get("station")
    return station if station and ro.get("p_value", 1.0) < ALPHA else None


