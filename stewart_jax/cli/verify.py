"""`stewart-jax verify`: a calibration checked on held-back measurements."""

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..calibration.consistency import held_back_check, noise_given, with_noise
from ..calibration.row_order import first_row, note_lines, step_lines
from ..calibration.tolerance import measured_fit
from ..calibration.verification import Verification, frame_change, verify
from ..calibration.verification_order import held_back_row_order
from ..campaign.frames import measurements_in_base, session_transform
from ..campaign.io.csv_files import measurement_kind, read_partial
from ..campaign.io.json_files import load_distance_setup, load_geometry, load_instrument
from ..campaign.io.parsing import InputError
from ..campaign.io.writing import atomic_write_text
from ..campaign.measurement import DistanceSetup
from .common import (
    KIND_TEXT,
    _check_tolerance,
    _Clock,
    _data_inputs,
    _finite,
    _fit_dict,
    _given_transform,
    _output_file,
    _read_data,
    _report_dir,
    _verification_frame,
    _write_report,
)


def cmd_verify(args) -> int:
    clock = _Clock()
    _check_tolerance(args)
    inputs = [args.geometry] + _data_inputs(args) + [
        p for p in (args.distance_setup, args.nominal) if p]  # fmt: skip
    out = _output_file(args.output, inputs, args.overwrite) if args.output else None
    report_dir = _report_dir(args, "verification", inputs)
    geometry = load_geometry(args.geometry, args.units)
    nominal = load_geometry(args.nominal, args.units) if args.nominal else None
    instrument = load_instrument(args.geometry, args.units)
    kind = measurement_kind(args.measurements)
    noise = _given_noise(args, kind)  # checked before any work
    stored_sessions = instrument.get("sessions") or {}
    transform, frame_text = _session_frame(args, stored_sessions, kind) or _verification_frame(
        args, instrument, kind)  # fmt: skip
    if args.estimate_frame and kind != "poses":
        raise InputError(f"--estimate-frame: {args.measurements} holds {KIND_TEXT[kind]}; the "
                         "frame change is fitted to full poses")  # fmt: skip
    print(frame_text)
    if kind == "distances" or (kind == "points" and "targets" in instrument):
        m, rows, kw = _partial_verification_data(args, instrument, kind, transform)
        fixed = None
    else:
        if args.distance_setup:
            raise InputError(f"--distance-setup: {args.measurements} holds {KIND_TEXT[kind]}, "
                             "not distances (column d)")  # fmt: skip
        campaign = _read_data(args, method=None, transform=transform)
        m, rows, kw = campaign.measurements, campaign.rows, {}
        if campaign.sessions is not None and args.session is None:
            m, line = _rows_by_session(args, m, rows, campaign.sessions, stored_sessions)
            frame_text += "; " + line
            print(line)
        fixed = np.asarray(m.fixed_leg)
    clock.lap("read the measurements")
    ver = verify(geometry, m, nominal=nominal, **kw)
    clock.lap("verify" + (" (calibrated and nominal)" if nominal is not None else ""))
    _check_reached(args, ver.valid)
    before, change = ver, None
    if args.estimate_frame:
        if ver.valid.sum() < 2:
            raise InputError(f"--estimate-frame: the geometry reaches {int(ver.valid.sum())} "
                             f"row of {args.measurements}; a frame change needs at least 2")
        change = frame_change(geometry, m)
        ver = dataclasses.replace(ver, error_m=change["position_m"],
                                  rotation_rad=change["rotation_error_rad"])  # fmt: skip
    order = held_back_row_order(
        geometry, m, valid=before.valid, noise=_stated_noise(args, kind),
        targets=kw.get("targets"), setup=kw.get("distance_setup"),
        world_to_base=kw.get("world_to_base"))  # fmt: skip
    report = _verification_dict(ver, rows, fixed)
    report["frame"] = frame_text
    report["row_order"] = {**order, "steps": [{**e, "first_row": first_row(e, rows)}
                                              for e in order["steps"]],
                           "notes": [{**e, "first_row": first_row(e, rows)}
                                     for e in order["notes"]]}  # fmt: skip
    if args.estimate_frame:
        report["frame_change"] = _frame_change_dict(change)
        b = before.stats()
        report["before_frame_change"] = {"position_m": b["error_m"],
                                         "rotation_rad": b["rotation_rad"]}  # fmt: skip
    check = _held_back_check(args.geometry, ver, noise)
    if (check is not None and not check["consistent"] and kind == "poses"
            and not args.estimate_frame and ver.valid.sum() >= 2):  # fmt: skip
        # fitted only here: would a frame change of the rows explain the unmodelled error?
        check = _frame_hint(check, ver, frame_change(geometry, m))
    if check is not None:
        report["expected_error"] = check["expected"]
        report["consistency"] = {k: v for k, v in check.items() if k != "expected"}
    if fixed is not None and campaign.fit_rms_m is not None:
        report["pose_fit"] = _fit_dict(campaign)
    print(f"verified {args.geometry} on {ver.valid.sum()} of {len(rows)} configurations of "
          f"{args.measurements}")  # fmt: skip
    if args.tolerance is not None:
        fit = measured_fit(ver, args.tolerance)
        report["fit_for_purpose"] = fit
        print(f"  {fit['text']}")
    if args.estimate_frame:
        print("  " + _frame_change_line(change))
        print("  before the frame change:")
        _print_verification(before, rows, "    ")
        print("  after the frame change (each row under the change fitted on the other "
              f"folds, {change['folds']} folds):")  # fmt: skip
        _print_verification(ver, rows, "    ")
    else:
        _print_verification(ver, rows, "  ")
    if check is not None:
        _print_check(check)
    for line in step_lines(order, "verify", rows):
        print(f"  WARNING: {line}")
    for line in note_lines(order, rows):
        print(f"  {line}")
    if order.get("tested") and not order["steps"] and not (order.get("drift") or {}).get("named"):
        print(f"  row order: no step or drift within these rows (p = {order['p_value']:.2g})")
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
        notes = [frame_text] + ([check["text"]] if check is not None else [])
        if args.estimate_frame:
            b = before.stats()
            notes += [_frame_change_line(change),
                      f"before the frame change: position error RMS {b['error_m']['rms']:.3g} "
                      f"m, orientation error RMS {b['rotation_rad']['rms']:.3g} rad; the "
                      "figures and errors are after it (cross-fitted)"]  # fmt: skip
        _write_report(args, ver, report_dir, clock.stages, rows=rows, notes=notes,
                      tolerance=args.tolerance)  # fmt: skip
    return 0


def _session_frame(args, sessions: dict, kind: str):
    """`(transform, line)` of `--session LABEL` (its stored transform to {B}), checked; None
    without the flag."""
    if args.session is None:
        return None
    if args.world_to_base or args.measurement_frame:
        flag = "--world-to-base" if args.world_to_base else "--measurement-frame"
        raise InputError(f"--session and {flag}: the session's stored transform says where "
                         "the rows are; give one of them")  # fmt: skip
    if kind == "distances":
        raise InputError("--session: distances have no frame, so they have no session")
    if not sessions:
        raise InputError(f"--session {args.session}: {args.geometry} has no sessions (its "
                         "calibration data had no session column)")  # fmt: skip
    if args.session not in sessions:
        raise InputError(f"--session {args.session}: not a session of {args.geometry} (its "
                         f"sessions: {', '.join(sessions)})")  # fmt: skip
    return session_transform(sessions, args.session), (
        f"frame: {args.measurements} is in the frame of session {args.session!r}, mapped into "
        f"{{B}} by its transform stored in {args.geometry}")  # fmt: skip


def _rows_by_session(args, m, rows, labels, sessions: dict):
    """Rows with a session column, each mapped into {B} by its session's stored transform
    (every label must be one of the calibration's)."""
    if not sessions:
        raise InputError(f"{args.measurements}: column session: {args.geometry} has no "
                         "sessions to map the rows with (give --session only for a session of "
                         "the calibration; drop the column otherwise)")  # fmt: skip
    for r, label in zip(rows, labels):
        if label not in sessions:
            raise InputError(f"{args.measurements}: row {r}, column session: {label!r} is not "
                             f"a session of {args.geometry} ({', '.join(sessions)}); give "
                             "--estimate-frame for rows of another session")  # fmt: skip
    if args.world_to_base or args.measurement_frame:
        raise InputError(f"{args.measurements}: column session and --world-to-base or "
                         "--measurement-frame: the sessions' stored transforms say where the "
                         "rows are; give one of them")  # fmt: skip
    mapped = measurements_in_base(m, None, sessions, labels)
    used = ", ".join(dict.fromkeys(str(v) for v in labels))
    return mapped, f"each row mapped into {{B}} by its session's stored transform ({used})"


def _frame_change_dict(change: dict) -> dict:
    return {"rotation_rad": change["rotation_rad"],
            "rotation_vector_rad": change["rotation_vector_rad"],
            "translation_m": change["translation_m"],
            "translation_norm_m": float(np.linalg.norm(change["translation_m"])),
            "folds": change["folds"], "rows": change["rows"], "cross_fitted": change["folds"] > 1,
            "meaning": "the rigid change that maps the rows' frame onto the geometry's {B}; "
                       "each row is scored under the change fitted on the other folds"}


def _frame_change_line(change: dict) -> str:
    return (f"frame change fitted on the rows: {change['rotation_rad'] * 1e3:.3g} mrad, "
            f"{np.linalg.norm(change['translation_m']) * 1e3:.3g} mm (translation "
            f"{np.round(change['translation_m'], 6).tolist()} m)")  # fmt: skip


HINT_FRACTION = 0.5  # a frame change that takes at least half the unmodelled error away


def _frame_hint(check: dict, ver: Verification, change: dict) -> dict:
    """The consistency line of an unmodelled error (`check`, not consistent) that a frame
    change of the rows would mostly explain, with what it is and the flags that handle it."""
    q = check["quantities"]
    ok = ver.valid
    after = {"position": change["position_m"][ok], "rotation": change["rotation_error_rad"][ok]}
    gone = []
    for name, e in q.items():
        want = e["expected_rms"]
        rms = float(np.sqrt(np.nanmean(after[name] ** 2)))
        left = np.sqrt(max(rms**2 - want**2, 0.0))
        gone.append(e["unmodelled_rms"] <= 0 or left <= HINT_FRACTION * e["unmodelled_rms"])
    if not all(gone):
        return check
    text = (check["text"] + "; a frame change of the rows explains most of it ("
            + _frame_change_line(change).split(": ", 1)[1]
            + "): the instrument may have moved since the calibration; --estimate-frame "
            "scores the rows after it, --session LABEL maps a session of the calibration")
    return {**check, "text": text, "frame_change_explains": True}


def _held_back_check(geometry_path, ver: Verification, noise: dict | None) -> dict | None:
    """The expected error and the consistency line for held-back rows, from what the
    calibration stored (its JSON's `diagnostics.instrument`); None for a geometry without it
    (written before 0.9.0, or by hand) or one calibrated on another kind of measurement.
    `noise` (`--instrument-noise`) replaces the noise the calibration estimated."""
    if not ver.valid.any():
        return None
    doc = json.loads(Path(geometry_path).read_text())
    instrument = (doc.get("diagnostics") or {}).get("instrument")
    if not instrument or instrument["noise"]["kind"] != ver.kind:
        return None
    if noise is not None and noise["kind"] == ver.kind:
        instrument = with_noise(instrument, noise)
    ok = ver.valid
    errors = {"poses": lambda: {"position": ver.error_m[ok], "rotation": ver.rotation_rad[ok]},
              "points": lambda: {"target position": ver.target_errors_m[ok].ravel()},
              "distances": lambda: {"distance": ver.error_m[ok]}}[ver.kind]()  # fmt: skip
    return held_back_check(instrument, errors)


def _stated_noise(args, kind: str):
    """`--instrument-noise` as `(σ_rot, σ_pos)` (points, distances: `(None, σ)`), or None."""
    given = args.instrument_noise
    if given is None:
        return None
    return (float(given[0]), float(given[1])) if kind == "poses" else (None, float(given[0]))


def _given_noise(args, kind: str) -> dict | None:
    """`--instrument-noise` as a noise block of the measurement kind (None when not given)."""
    given = args.instrument_noise
    if given is None:
        return None
    want = 2 if kind == "poses" else 1
    if len(given) != want or not all(np.isfinite(v) and v > 0 for v in given):
        what = "ROT_RAD POS_M" if kind == "poses" else "POS_M"
        raise InputError(f"--instrument-noise: {args.measurements} holds {KIND_TEXT[kind]}: "
                         f"expected {what} (each > 0), got {' '.join(map(str, given))}")
    if kind == "poses":
        return noise_given(tuple(given), "given (--instrument-noise)")
    key = "position_std_m" if kind == "points" else "distance_std_m"
    return {"kind": kind, "source": "given (--instrument-noise)", "rows": None,
            key: [float(given[0])] * (3 if kind == "points" else 1)}


def _print_check(check: dict) -> None:
    e = check["expected"]
    parts = "; ".join(
        f"{name} {q['expected_rms']:.3g} {q['unit']} = noise {q['instrument_rms']:.3g} and "
        f"machine {q['machine_rms']:.3g}" for name, q in e["quantities"].items())  # fmt: skip
    print(f"  expected on held-back rows (RMS, the instrument's noise from "
          f"{e['noise_source']} and the predicted machine error in quadrature): {parts}")
    print(f"  {check['text']}")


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
