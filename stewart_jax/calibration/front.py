"""`calibrate`: the identification methods, their starting points and their uncertainty.

- `method="per-leg"`: the paper's method (eqs. 7-10): each leg's fixed-leg group gives
  `b_i, p_i`, then `Δl_i` by eq. (9).
- `method="joint"` (default): every configuration constrains every leg (`calibration.joint`),
  7 parameters a leg (8 with `leg_scale`: the reading scale `s_i`), started from the
  per-leg estimates.

Starts: the nominal (when given) and, where the data allow, the closed-form lift
(`calibration.lift`, no nominal needed). LM runs from every available start at once and
keeps, per leg, the converged solution of least cost, so a far-off or missing nominal does no
harm.

Real data (beyond the paper): a robust loss (`loss`, IRLS inside the LM core) refits from
the least-squares solution with a soft margin from the residuals' robust scale; after every
fit, rows whose leg residual exceeds `outlier_threshold` robust standard deviations are
named, and `reject_outliers` refits without them (at most 10 % of the rows). The
covariance, the predicted pose error and the diagnostics use the rows actually used, with
the final robust weights. `folds` adds a k-fold cross-validated leg residual, the measure
`compare_models` uses to tell whether the data support the reading-scale model."""

import dataclasses
import functools
import time

import jax
import numpy as np

from ..campaign.frames import (
    check_sessions,
    estimate_world_to_base,
    frame_report,
    frame_vector,
    initial_session_frames,
    map_sessions,
    session_index,
    session_report,
    through_world,
    to_base,
    vector_frame,
)
from ..campaign.measurement import (
    DistanceMeasurements,
    DistanceSetup,
    Measurements,
    PointMeasurements,
)
from ..model.geometry import Geometry, as_float64, from_joint_parameters, joint_parameters
from ..numerics.batching import pad_rows, padded_size
from ..numerics.linalg import tall_svd_np
from ..numerics.lm import LOSSES
from .cross_validation import cross_validate
from .joint import identify_joint_sessions
from .kernel import _check_counts, _fit, _method_residuals
from .outliers import MAX_REJECT_FRACTION, find_outliers, robust_std, row_scores
from .output_error.front import OutputErrorCalibration, calibrate_output_error
from .results import Calibration
from .steps import (
    calibrate_auto_sessions,
    confirmed_steps,
    leg_boundaries,
    start_step,
    with_steps,
)
from .uncertainty import chi_square_bounds, shared_noise_covariance
from .verdict import MisfitError, leg_checks, scale_factor

METHODS = ("joint", "per-leg", "output-error")


def calibrate(
    nominal: Geometry | None,
    measurements: Measurements,
    *,
    method: str = "joint",
    pose_noise: tuple[float, float] | None = None,
    max_iterations: int = 100,
    predict: bool = True,
    leg_scale: bool = False,
    loss: str = "linear",
    f_scale_m: float | None = None,
    outlier_threshold: float = 5.0,
    reject_outliers: bool = False,
    folds: int = 0,
    targets: np.ndarray | None = None,
    distance_setup: DistanceSetup | None = None,
    estimate_targets: bool = False,
    world_to_base: tuple[np.ndarray, np.ndarray] | None = None,
    world_frame: bool = False,
    sessions: np.ndarray | list[str] | str | None = None,
    instrument_noise: float | None = None,
    confirm_steps: bool = True,
) -> Calibration | OutputErrorCalibration:
    """Identify the platform's parameters from measured configurations (problem 3).

    Args:
        nominal: starting geometry, or None to start from the closed-form lift only (needs
            16 configurations in every leg group for per-leg, 17 rows for joint).
        measurements: the measured configurations; `fixed_leg` 0 rows (free configurations)
            are used by the joint method only.
        method: "joint" (default), "per-leg" (the paper's) or "output-error" (measured
            minus FK-predicted instrument readings, `calibration.output_error`: the method
            for target points of any number, distances and, as an alternative, full poses; it
            returns an `OutputErrorCalibration`).
        pose_noise: the device's pose noise `(σ_rot rad, σ_pos m)`, standard deviations per
            axis (a uniform U[-a, a] has σ = a / sqrt(3)); the joint method then weights each
            residual by its propagated variance and reports a normalised chi-square.
        max_iterations: LM iteration limit per leg.
        predict: compute the predicted verification error at the measured commands.
        leg_scale: identify each leg's reading scale `s_i` too (joint method; actual length
            `(1 + s_i) l_i0 + Δl_i`, 8 parameters a leg). The per-leg method cannot: a fixed
            leg's reading is one value in its group, so `s_i l_i0` and `Δl_i` are one number.
        loss: "linear" (least squares, default), "huber", "soft-l1" or "cauchy": refit from
            the least-squares solution with that robust loss.
        f_scale_m: the robust loss's soft margin, metres of leg residual; default
            `F_SCALE_FACTORS[loss]` times the robust std (1.4826 MAD) of the least-squares
            residuals, per leg.
        outlier_threshold: rows with a leg residual beyond this many robust standard
            deviations are reported as suspected outliers (`Calibration.outliers`).
        reject_outliers: refit without the suspected outliers (refused, with a
            `ValueError`, when they are more than 10 % of the rows).
        folds: k >= 2 adds a k-fold cross-validated error of held-out rows (rows dealt to
            folds in turn, row j to fold j mod k): the RMS leg residual (joint, per-leg) or
            the RMS error of the measured quantity (output-error); 0 skips it.
        targets: output-error with `PointMeasurements`: the targets `(K, 3)` in {P}, m.
        distance_setup: output-error with `DistanceMeasurements`: the pivot and tool point.
        estimate_targets: output-error: the targets (or the pivot and tool point) are
            unknowns too, their given values first guesses.
        world_to_base: `(R, t)`, the points or poses are in a frame {W} (a tracker's, a
            motion-capture room's) that this transform maps into {B} (x_B = R x_W + t):
            they are mapped before the fit, and the result keeps the transform.
        world_frame: the points or poses are in a frame {W} whose transform to {B} is
            estimated (`frames`: {B} is then where the identified base joints' rigid fit
            to the nominal's is the identity); needs the nominal. Without either, the
            points or poses are in {B}. Distances have no frame (their pivot is in {B}).
        sessions: `(N,)` each row's session label (any text), for poses or points measured
            in several instrument sessions whose frame moved between them. The first
            session's frame (in row order) is the frame of the calibration (the one
            `world_to_base` maps, or estimates); each later session's transform into it is
            estimated with the geometry (`frames`, "sessions"): the joint method by one LM
            over the legs and the frames, the output-error method with the frames as
            unknowns of its fit. Needs the nominal; not the per-leg method. The result's
            `sessions` gives each session's rows, frame change and transform to {B}.
            "auto": calibrate, and where the row-order test (`checks["row_order"]`) finds
            suspected station moves, calibrate again with a session from each (labels
            "s1", "s2", ...; `sessions[label]["detected"]` True).
        instrument_noise: output-error with points or distances: the instrument's noise,
            metres (std per coordinate or distance), known in the covariance and tested by
            the fit's chi2 (`checks`).
        confirm_steps: a station move that the row-order test suspects is confirmed by a
            refit with it as a session (its move then the refit's frame; the refit's own
            test names a further one, up to `row_order.MAX_STEPS`); False keeps the first
            scan's linear estimate.
    Returns:
        `Calibration`; see `Calibration.problems()` for rank-deficient or non-converged legs
        and `Calibration.warnings()` for poorly determined parameters and outliers.

    Conventions:
        - Frame: `b_i` and poses in {B}: the measurements' frame, or the frame that a given
          (`world_to_base`) or estimated (`world_frame`) transform maps them into; `p_i` in {P}.
        - Units: Metres, radians; reading scales dimensionless.
        - Shape: `Measurements` of N rows: `commands (N, 6)`, `rotation (N, 3, 3)`, `translation (N,
          3)`.
        - Paper: Problem 3: eq. (7)-(13) per leg (method "per-leg"), offsets eq. (9); the joint and
          output-error methods are beyond the paper.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    if isinstance(sessions, str):
        if sessions != "auto":
            raise ValueError(f"sessions: a label a row, or 'auto', got {sessions!r}")
        return calibrate_auto_sessions(
            calibrate, nominal, measurements, method=method, pose_noise=pose_noise,
            max_iterations=max_iterations, predict=predict, leg_scale=leg_scale, loss=loss,
            f_scale_m=f_scale_m, outlier_threshold=outlier_threshold,
            reject_outliers=reject_outliers, folds=folds, targets=targets,
            distance_setup=distance_setup, estimate_targets=estimate_targets,
            world_to_base=world_to_base, world_frame=world_frame,
            instrument_noise=instrument_noise)  # fmt: skip
    if instrument_noise is not None and method != "output-error":
        raise ValueError("instrument_noise: for points and distances (output-error); full "
                         "poses state theirs by pose_noise")  # fmt: skip
    settings = dict(
        method=method, pose_noise=pose_noise, max_iterations=max_iterations, predict=predict,
        leg_scale=leg_scale, loss=loss, f_scale_m=f_scale_m,
        outlier_threshold=outlier_threshold, reject_outliers=reject_outliers, folds=folds,
        targets=targets, distance_setup=distance_setup, estimate_targets=estimate_targets,
        instrument_noise=instrument_noise,
    )  # fmt: skip
    fit_in_base = functools.partial(_calibrate, nominal)
    first_rows = None
    if sessions is not None and len(set(map(str, sessions))) > 1:
        session = _session_setup(nominal, measurements, sessions, method)
        first_rows = session[0] == 0
        fit_in_base = functools.partial(_calibrate_sessions, nominal, session)
    source = None
    if world_frame or world_to_base is not None:
        if isinstance(measurements, DistanceMeasurements):
            raise ValueError("distances have no frame: give the distance setup's pivot in "
                             "{B} (world_to_base and world_frame are for points and poses)")
        if world_frame and world_to_base is not None:
            raise ValueError("world_to_base and world_frame: give the transform or estimate "
                             "it, not both")  # fmt: skip
        source = "given"
    if world_frame:
        if nominal is None:
            raise ValueError("world_frame: estimating the {W} -> {B} transform needs the "
                             "nominal ({B} is where the base joints fit the nominal's)")
        nominal = as_float64(nominal)
        first = dict(settings, folds=0, predict=False)
        world_to_base = estimate_world_to_base(
            nominal, measurements, lambda m: fit_in_base(m, **first).geometry,
            targets=targets, first_rows=first_rows)  # fmt: skip
        source = "estimated"
    cal = leg_boundaries(fit_in_base(to_base(measurements, world_to_base), **settings),
                          measurements)  # fmt: skip
    if (confirm_steps and sessions is None and method != "per-leg"
            and not isinstance(measurements, DistanceMeasurements)):  # fmt: skip
        kw = dict(settings, world_to_base=world_to_base if source == "given" else None,
                  world_frame=world_frame)  # fmt: skip
        if cal.checks and cal.checks["row_order"].get("steps"):
            cal = with_steps(cal, confirmed_steps(calibrate, nominal, measurements, cal, kw)[0])
    if source is None:
        return cal
    transform = tuple(np.asarray(a, np.float64) for a in world_to_base)
    if cal.sessions is not None:  # each session's frame to {B}, through {W}
        cal = dataclasses.replace(cal, sessions=through_world(cal.sessions, transform))
    return dataclasses.replace(cal, world_to_base=transform,
                               frame=frame_report(source, transform))  # fmt: skip


def _session_setup(nominal, measurements, labels, method) -> tuple:
    """`(index, labels)` of a session column, checked (`ValueError` naming the problem)."""
    labels = np.asarray(labels)
    n = len(np.asarray(measurements.commands))
    if labels.shape != (n,):
        raise ValueError(f"sessions: expected one label a row ({n}), got shape {labels.shape}")
    index, order = session_index(labels)
    kind = ("distances" if isinstance(measurements, DistanceMeasurements) else
            "points" if isinstance(measurements, PointMeasurements) else "poses")  # fmt: skip
    problems = check_sessions(index, order, kind)
    if method == "per-leg":
        problems.append("the per-leg method cannot estimate a session's frame (each leg's "
                        "group fixes that leg alone, in its own session's frame); use the "
                        "default or the joint method")  # fmt: skip
    if kind == "points" and method != "output-error":
        problems.append(f"the {method} method needs full poses")
    if nominal is None:
        problems.append("estimating the sessions' frames needs the nominal (its forward "
                        "kinematics starts each session's frame)")  # fmt: skip
    if problems:
        raise ValueError("sessions: " + "; ".join(problems))
    return index, order


def _calibrate_sessions(nominal, session, measurements, **settings):
    """`_calibrate` of measurements in {B} whose later sessions each have a frame of their
    own: first frames from the nominal (`initial_session_frames`); for full poses, the
    joint method's coupled LM over the legs and the frames (`identify_joint_sessions`);
    then the method itself, the joint method on the rows mapped by those frames, the
    output-error method with the frames as unknowns of its fit."""
    index, labels = session
    targets = settings["targets"]
    frames = initial_session_frames(nominal, measurements, index, targets)
    std = None
    start = None
    if isinstance(measurements, Measurements):
        x0 = np.asarray(joint_parameters(nominal, settings["leg_scale"]), np.float64)
        mapped = map_sessions(measurements, index, frames)
        first = _equation_error_start(nominal, mapped, settings["leg_scale"],
                                      settings["max_iterations"])  # fmt: skip
        if first is not None:
            x0 = np.asarray(joint_parameters(first, settings["leg_scale"]), np.float64)
        v0 = np.stack([frame_vector(f) for f in frames[1:]])
        n, size = len(index), padded_size(len(index))  # the rows' bucket: copies, mask 0
        rows = pad_rows((np.asarray(measurements.rotation, np.float64),
                         np.asarray(measurements.translation, np.float64),
                         np.asarray(measurements.commands, np.float64),
                         np.asarray(index, np.int64)), size)  # fmt: skip
        legs, v, converged, jac, res = (np.asarray(a) for a in identify_joint_sessions(
            x0, v0, *rows, (np.arange(size) < n).astype(np.float64),
            max_iterations=settings["max_iterations"]))  # fmt: skip
        # the real rows' entries (each leg's N rows in turn)
        jac = jac.reshape(6, size, -1)[:, :n].reshape(6 * n, -1)
        res = res.reshape(6, size)[:, :n].ravel()
        if converged and np.isfinite(v).all():
            frames = [frames[0]] + [vector_frame(w) for w in v]
            start = from_joint_parameters(legs)
            std = _frame_std(jac, res, labels)
    if settings["method"] == "output-error":
        cal = calibrate_output_error(
            nominal, measurements, targets=targets, setup=settings["distance_setup"],
            estimate=settings["estimate_targets"], leg_scale=settings["leg_scale"],
            pose_noise=settings["pose_noise"], loss=settings["loss"],
            f_scale_m=settings["f_scale_m"], max_iterations=settings["max_iterations"],
            outlier_threshold=settings["outlier_threshold"],
            reject_outliers=settings["reject_outliers"], start=start,
            folds=settings["folds"], sessions=(index, labels, frames),
            instrument_noise=settings["instrument_noise"],
        )  # fmt: skip
        return cal
    cal = _calibrate(nominal, map_sessions(measurements, index, frames), **settings,
                     session_index=index)  # fmt: skip
    return dataclasses.replace(cal, sessions=session_report(labels, index, frames, std))


def _frame_std(jac, res, labels) -> np.ndarray:
    """`(S, 6)` standard deviations of the sessions' frames (the first's 0) from the coupled
    LM's Jacobian and residuals (pseudo-inverse on the observable directions); a session
    whose frame has an unobservable direction is refused, with its label."""
    sv, vt = tall_svd_np(jac)
    keep = sv > 1e-8 * sv[0]
    frames = slice(jac.shape[1] - 6 * (len(labels) - 1), jac.shape[1])
    for v in vt[~keep]:
        part = v[frames].reshape(-1, 6)
        worst = int(np.argmax(np.linalg.norm(part, axis=1)))
        if np.linalg.norm(part[worst]) > 0.3:
            raise ValueError(f"sessions: the rows of session {labels[worst + 1]!r} do not fix "
                             "its frame (too few rows, or rows that do not move the plate "
                             "enough)")  # fmt: skip
    dof = max(len(res) - int(keep.sum()), 1)
    cov = float(np.sum(res**2) / dof) * (vt[keep].T / sv[keep] ** 2) @ vt[keep]
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))[frames]
    return np.vstack([np.zeros(6), sd.reshape(-1, 6)])


def _equation_error_start(nominal, measurements, leg_scale, max_iterations):
    """The joint method's least-squares geometry from full poses, the output-error method's
    start (from a nominal centimetres off, the FK-based solve alone can stall), or None
    where the joint method cannot calibrate these rows."""
    try:
        cal = _calibrate(nominal, measurements, method="joint", pose_noise=None,
                         max_iterations=max_iterations, predict=False, leg_scale=leg_scale,
                         loss="linear", f_scale_m=None, outlier_threshold=5.0,
                         reject_outliers=False, folds=0, targets=None, distance_setup=None,
                         estimate_targets=False, run_checks=False, as_start=True)  # fmt: skip
    except ValueError:
        return None
    ok = not cal.problems() and all(np.isfinite(np.asarray(a)).all()
                                    for a in jax.tree.leaves(cal.geometry))  # fmt: skip
    return cal.geometry if ok else None


def _calibrate(nominal, measurements, *, method, pose_noise, max_iterations, predict,
               leg_scale, loss, f_scale_m, outlier_threshold, reject_outliers, folds, targets,
               distance_setup, estimate_targets, instrument_noise=None, session_index=None,
               run_checks=True, as_start=False):
    """`calibrate` of measurements in {B} (`session_index`: each row's session, the later
    sessions' rows already mapped by their fitted frames)."""
    if method == "output-error":
        start = None
        if isinstance(measurements, Measurements) and nominal is not None:
            start = _equation_error_start(nominal, measurements, leg_scale, max_iterations)
        try:
            return calibrate_output_error(
                nominal, measurements, targets=targets, setup=distance_setup,
                estimate=estimate_targets, leg_scale=leg_scale,
                pose_noise=pose_noise, loss=loss, f_scale_m=f_scale_m,
                max_iterations=max_iterations, outlier_threshold=outlier_threshold,
                reject_outliers=reject_outliers, start=start, folds=folds,
                instrument_noise=instrument_noise,
            )  # fmt: skip
        except ValueError as e:  # where the joint start shows a step, say so
            step = None if start is None or not run_checks else start_step(
                start, measurements, pose_noise, leg_scale)  # fmt: skip
            if step is None or "no solution" not in str(e):
                raise
            raise MisfitError(str(e), step) from None
    if not isinstance(measurements, Measurements):
        raise ValueError(
            f"{type(measurements).__name__}: the {method} method needs full poses; "
            "method='output-error' calibrates from target points of any number or distances"
        )
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")
    if f_scale_m is not None and not (np.isfinite(f_scale_m) and f_scale_m > 0):
        raise ValueError(f"f_scale_m: must be a positive number of metres, got {f_scale_m}")
    if not (np.isfinite(outlier_threshold) and outlier_threshold > 0):
        raise ValueError(f"outlier_threshold: must be positive, got {outlier_threshold}")
    if folds and (folds < 2 or folds != int(folds)):
        raise ValueError(f"folds: must be 0 or an integer >= 2, got {folds}")
    if leg_scale and method == "per-leg":
        raise ValueError(
            "the per-leg method cannot identify the reading scale: within each fixed-leg "
            "group the fixed leg's reading is one value, so its scale s_i and offset Δl_i "
            "enter as one number; use the joint method for the leg-scale model"
        )
    nominal = None if nominal is None else as_float64(nominal)
    n_rows = len(np.asarray(measurements.fixed_leg))
    used = np.ones(n_rows, bool)
    clock = time.perf_counter()
    timings = {}
    fit = _fit(nominal, measurements, method, pose_noise, max_iterations, leg_scale, loss,
               f_scale_m, used, as_start)  # fmt: skip
    residuals = _method_residuals(method, fit.geometry, measurements)
    outliers = find_outliers(residuals, used, outlier_threshold)
    timings["fit"] = time.perf_counter() - clock
    rejected = ()
    if reject_outliers and len(outliers):
        limit = int(MAX_REJECT_FRACTION * n_rows)
        if len(outliers) > limit:
            raise ValueError(
                f"{len(outliers)} of {n_rows} rows are suspected outliers (beyond "
                f"{outlier_threshold:g} robust standard deviations), more than 10 % "
                f"({limit}): refusing to reject them; check the data (units, frames, the "
                "model) or raise the outlier threshold"
            )
        # reject, refit, and judge every row again under the refit: a gross outlier smears
        # the first fit's residuals onto good rows, which the refit gives back (at most 3
        # rounds, until the rejected set is stable). The rows stay, masked: same shapes,
        # no recompilation.
        for _ in range(3):
            rejected = tuple(int(i) for i in outliers)
            used = np.ones(n_rows, bool)
            used[list(rejected)] = False
            _check_counts(measurements, method, leg_scale, used, " after rejecting outliers")
            fit = _fit(nominal, measurements, method, pose_noise, max_iterations, leg_scale,
                       loss, f_scale_m, used, as_start)  # fmt: skip
            residuals = _method_residuals(method, fit.geometry, measurements)
            # every row, the rejected ones too, judged on the scale of the rows used
            again = np.flatnonzero(row_scores(residuals, used) > outlier_threshold)
            if len(again) > limit or tuple(int(i) for i in again) == rejected or not len(again):
                break
            outliers = again
        outliers = find_outliers(residuals, used, outlier_threshold)
        timings["outlier refits"] = time.perf_counter() - clock - timings["fit"]
    std, _ = robust_std(residuals, used)
    cv = None
    if folds:
        clock = time.perf_counter()
        cv = cross_validate(fit.geometry, measurements, used, folds, method=method,
                            pose_noise=pose_noise, max_iterations=max_iterations,
                            leg_scale=leg_scale, loss=loss, f_scale_m=fit.f_scale_m)  # fmt: skip
        timings["cross-validation"] = time.perf_counter() - clock
    prediction = None
    if predict:  # at the measured poses (any frame, no FK solve), on first access
        prediction = tuple(np.asarray(a)[used] for a in (
            measurements.commands, measurements.rotation, measurements.translation))  # fmt: skip
    n_par = fit.covariance.shape[-1]
    bounds = None
    if fit.chi_square is not None:
        bounds = chi_square_bounds(int(used.sum()) - n_par)
    in_fit = used & (np.asarray(measurements.fixed_leg) > 0) if method == "per-leg" else used
    rank = np.asarray(fit.diagnostics.rank)
    checks = None
    if run_checks:
        clock = time.perf_counter()
        checks = leg_checks(method, fit.geometry, measurements, in_fit, pose_noise, leg_scale,
                            int(np.sum(rank + 1 if method == "per-leg" else rank)), folds,
                            np.asarray(fit.covariance), session=session_index, cv=cv)  # fmt: skip
        timings["checks"] = time.perf_counter() - clock
    factor = scale_factor(checks)
    full = None
    if method == "joint":  # the legs' correlation through each row's shared pose noise
        rows = np.flatnonzero(used)
        robust = None if fit.f_scale_m is None else (loss, fit.f_scale_m)
        full = factor**2 * shared_noise_covariance(
            fit.geometry, *(np.asarray(a, np.float64)[rows] for a in (
                measurements.rotation, measurements.translation, measurements.commands)),
            leg_scale, pose_noise, robust)  # fmt: skip
    return Calibration(
        geometry=fit.geometry,
        diagnostics=fit.diagnostics,
        method=method,
        covariance=factor**2 * np.asarray(fit.covariance),
        full_covariance=full,
        checks=checks,
        start=fit.start,
        lift_condition=fit.lift_condition,
        chi_square=fit.chi_square,
        chi_square_bounds=bounds,
        per_leg_diagnostics=fit.per_leg_diagnostics,
        leg_scale=leg_scale,
        loss=loss,
        f_scale_m=fit.f_scale_m,
        residuals_m=residuals,
        robust_std_m=std,
        outlier_threshold=float(outlier_threshold),
        outliers=tuple(int(i) for i in outliers),
        rejected=rejected,
        cross_validation=cv,
        undetermined=fit.undetermined,
        pose_noise=None if pose_noise is None else (float(pose_noise[0]), float(pose_noise[1])),
        timings_s=timings,
        _prediction=prediction,
    )
