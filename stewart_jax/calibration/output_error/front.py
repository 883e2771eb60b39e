"""Output-error calibration through the differentiable forward kinematics (beyond the paper).

The leg-length residual of eqs. (7)-(13) needs the whole plate pose of every row. A tracker
with one reflector gives three numbers a row, a ball bar one. The output-error method
predicts what the instrument reads from the forward kinematics of the candidate geometry
at the row's readings, and minimises measured minus predicted:

- target points (`PointMeasurements`, K >= 1 targets in {P}): `R_j q_k + t_j`;
- full poses (`Measurements`): the plate origin `t_j` (m) and the rotation error, the
  vector part of `R_pred R_measᵀ` (rad, times `rotation_length_m` or divided by the pose
  noise);
- distances (`DistanceMeasurements`, a `DistanceSetup`): `||c - R_j u - t_j||`.

`(R_j, t_j) = implicit_forward_kinematics(geometry, l_j)` continued from the measured pose
(full poses) or from the nominal's FK pose at the same readings, so the Jacobian runs
through the FK solve by the implicit function theorem. Unknowns: the geometry (7 a leg, 8
with the reading scale), optionally the targets (or the pivot and tool point). Data in a
tracker frame {W} are mapped into {B} before the fit, by a given or an estimated transform
(`frames`, `calibrate(world_frame=...)`).

Gauge: some parameter combinations change no prediction (the plate frame about a single
target, the base frame's rotation about a distance pivot, ...). Every LM step is the
minimum-norm step (`numerics.lm.levenberg_marquardt(solver="min-norm")`), and after the solve the
unobservable components of `x - x_nominal` are projected out and the fit restored (twice):
the reported geometry is the one closest to the nominal (Euclidean in the units of x:
metres, radians, the dimensionless scale) among those that fit equally well. The rank and
the undetermined combinations come from the column-scaled Jacobian (QR with column
pivoting, as the base-parameter method of serial-robot calibration)."""

import dataclasses
import math

import jax
import numpy as np

from ...campaign.frames import frame_report, frame_vector, map_sessions
from ...campaign.measurement import (
    DistanceMeasurements,
    DistanceSetup,
    Measurements,
    PointMeasurements,
)
from ...model.geometry import Geometry, as_float64, joint_parameters, plate_rms_radius
from ...numerics.batching import pad_rows, padded_size
from ...numerics.linalg import tall_svd_np
from ...numerics.lm import LOSSES
from ...numerics.threads import one_blas_thread
from ..goodness import scale_prediction
from ..outliers import MAX_REJECT_FRACTION, default_f_scale, find_outliers, robust_std, row_scores
from ..verdict import (
    reliable,
    scale_factor,
    stopped_text,
)
from .checks import (
    cross_validate_fit,
    fit_checks,
    in_rows,
    predicted_error,
    prediction_covariances,
)
from .gauge import _gauge_count, identifiability
from .model import (
    DAMPING,
    FTOL,
    GAUGE_ROUNDS,
    RANK_RTOL,
    Model,
    _Data,
    _errors_and_jacobian,
    _fk,
    fitted_sessions,
    solve,
    unpack,
)

OUTLIER_ROUNDS = 3


# --- the boundary -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class OutputErrorCalibration:
    """Result of `calibrate(..., method="output-error")`.

    Attributes:
        geometry: the identified geometry (gauge: closest to the nominal, see the module).
        method: "output-error".
        kind: "points", "poses" or "distances".
        leg_scale: whether the reading scales were identified.
        parameter_names: `(P,)` names of the unknowns (`Model.names`).
        x: `(P,)` the unknowns; `covariance` `(P, P)` their covariance (pseudo-inverse on
            the observable directions, so the gauge directions have zero variance).
        targets: `(K, 3)` the targets in {P}, metres (estimated or as given), or None.
        pivot, tool: the distance setup (`(3,)` in {B}, `(3,)` in {P}), or None.
        world_to_base: `(R, t)` the {W} -> {B} transform the measurements were mapped by
            (given or estimated, `frame` says which), or None for data in {B}.
        frame: the frames of the calibration (`campaign.frames.frame_report`).
        rank: numerical rank of the column-scaled output-error Jacobian (QR with pivoting).
        gauge: the frame symmetries of the measurement kind (lines from `Model.gauge`).
        gauge_dimension: the unobservable directions they account for.
        undetermined: per unobservable direction beyond the gauge, `{"parameters": [...],
            "coefficients": [...]}` (its dominant components, unit vector in x's units).
        dependent_parameters: the QR-pivoted columns past the rank: parameters the data
            fix only through the others (the gauge keeps them at their nominal values).
        poorly_determined: the same for directions of singular value ratio below 1e-6.
        iterations, converged, cost: of the LM solve (cost: half the weighted sum of
            squares, or the robust cost).
        residuals_m: `(N, m)` measured-quantity errors of every row (predicted - measured;
            poses: metres then radians), NaN for rows that were not usable.
        rms_residual: RMS of the rows used.
        robust_std_m: `(m,)` robust std per component over the rows used.
        outliers, rejected, unusable: row indices (0-based): suspected outliers in the fit,
            rows left out by `reject_outliers`, rows with a non-finite value or (points,
            distances) that the nominal FK could not solve (left out, never in any fit).
        predicted: predicted error of the measured quantity at the measured readings of
            the rows used: `{"rows", "mean", "rms", "p95", "unit"}` (target position or
            distance in m; poses: position m, and the orientation's `rot_mean_rad`,
            `rot_rms_rad`, `rot_p95_rad`).
        loss, f_scale_m, outlier_threshold: as in `calibrate`.
        cross_validation: with `folds`, the k-fold cross-validated error of held-out rows
            (`{"folds", "rms_m", "rotation_rms_rad" (poses), "weighted_rms",
            "converged_folds", "held_out_errors" (N, m)}`, or `{"folds", "skipped"}`), else
            None.
        sigma: the residual standard deviation the covariance uses (1 with a known noise).
        sessions: with a session column, per label (file order) its rows, its frame change
            into the first session's frame and the frame's transform to {B}
            (`campaign.frames.session_report`), else None.
        checks: the fit's tests of itself (`calibration.verdict`): `{"goodness"` (chi2
            against the stated noise), `"row_order"` (a step or a drift over the rows),
            `"prediction"` (the predicted error against the cross-validated one),
            `"failed"}`. With a Birge ratio S > 1 the covariance and `predicted` are scaled
            by S (`predicted["scaled_by"]`, and `"reliable"` False where chi2 fails).
        instrument_noise: `(σ_rot, σ_pos)` stated (points, distances: `(None, σ)`), or None.
        model, data: the problem's layout and data (rows used), for `predict`.

    Conventions:
        - Frame: Joints as `Geometry` ({B}, {P}); targets in {P}; `world_to_base` maps the tracker
          frame {W} to {B}.
        - Units: Metres; radians for pose residuals' orientation part; reading scales dimensionless.
        - Shape: `x (P,)`, `covariance (P, P)`, `targets (K, 3)`, `residuals_m (N, m)`.
        - Paper: Problem 3 solved on eq. (2) through FK (problem 1); the output-error formulation is
          beyond the paper.
    """

    geometry: Geometry
    kind: str
    leg_scale: bool
    parameter_names: tuple[str, ...]
    x: np.ndarray
    covariance: np.ndarray
    targets: np.ndarray | None
    pivot: np.ndarray | None
    tool: np.ndarray | None
    world_to_base: tuple[np.ndarray, np.ndarray] | None
    rank: int
    gauge: tuple[str, ...]
    gauge_dimension: int
    undetermined: tuple[dict, ...]
    dependent_parameters: tuple[str, ...]
    poorly_determined: tuple[dict, ...]
    iterations: int
    converged: bool
    cost: float
    residuals_m: np.ndarray
    rms_residual: float
    robust_std_m: np.ndarray
    outliers: tuple[int, ...]
    rejected: tuple[int, ...]
    unusable: tuple[int, ...]
    predicted: dict
    loss: str
    f_scale_m: np.ndarray | None
    outlier_threshold: float
    sigma: float
    model: Model = dataclasses.field(default=None, repr=False)
    data: _Data = dataclasses.field(default=None, repr=False)
    method: str = "output-error"
    cross_validation: dict | None = None
    frame: dict = dataclasses.field(default_factory=lambda: frame_report(None, None))
    sessions: dict | None = None
    checks: dict | None = None
    instrument_noise: tuple | None = None

    @property
    def std(self) -> np.ndarray:
        """`(P,)` standard deviations of the unknowns (0 along the gauge)."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    @property
    def leg_covariance(self) -> np.ndarray:
        """`(6, n, n)` the covariance blocks of each leg's `[b, p, Δl(, s)]`."""
        n = 8 if self.leg_scale else 7
        return np.stack([self.covariance[i * n:(i + 1) * n, i * n:(i + 1) * n]
                         for i in range(6)])  # fmt: skip

    def problems(self) -> list[str]:
        """Lines on what makes the result unusable (empty when none): no convergence."""
        if not self.converged:
            return [f"the output-error solve did not converge in {self.iterations} iterations "
                    f"(cost {self.cost:.3g}); " + stopped_text(self.checks, self.rms_residual)]
        return []

    def warnings(self) -> list[str]:
        """Lines on what the data could not do: undetermined and poorly determined
        combinations beyond the gauge, suspected outliers in the fit, unusable rows."""
        lines = []
        for u in self.undetermined:
            lines.append("the data cannot determine the combination "
                         + _combination_text(u) + "; it is kept at its nominal value")  # fmt: skip
        for u in self.poorly_determined:
            lines.append(f"poorly determined (singular value ratio {u['ratio']:.2g}): "
                         + _combination_text(u))  # fmt: skip
        if self.outliers:
            lines.append(f"{len(self.outliers)} suspected outlier rows are in the fit: the "
                         "covariance and the predicted error assume they are not outliers")
        return lines


def _combination_text(u) -> str:
    parts = [f"{c:+.2f} {n}" for n, c in zip(u["parameters"], u["coefficients"])]
    return " ".join(parts)


def _kind_of(measurements) -> str:
    if isinstance(measurements, PointMeasurements):
        return "points"
    if isinstance(measurements, DistanceMeasurements):
        return "distances"
    if isinstance(measurements, Measurements):
        return "poses"
    raise TypeError(
        "measurements: expected Measurements, PointMeasurements or DistanceMeasurements, got "
        f"{type(measurements).__name__}"
    )


def _measured(kind, measurements) -> np.ndarray:
    if kind == "points":
        p = np.asarray(measurements.points, np.float64)
        return p.reshape(len(p), -1)
    if kind == "distances":
        return np.asarray(measurements.distances, np.float64)[:, None]
    rot = np.asarray(measurements.rotation, np.float64)
    return np.concatenate([np.asarray(measurements.translation, np.float64),
                           rot.reshape(len(rot), 9)], 1)  # fmt: skip


def _weights(kind, m, pose_noise, length):
    if kind != "poses":
        return np.ones(m)
    if pose_noise is not None:
        rot, pos = pose_noise
        return np.array([1 / pos] * 3 + [1 / rot] * 3)
    return np.array([1.0] * 3 + [length] * 3)


def _start(kind, targets, setup, nominal, estimate, leg_scale):
    x = [np.asarray(joint_parameters(nominal, leg_scale), np.float64).ravel()]
    if estimate and kind == "points":
        x.append(np.asarray(targets, np.float64).ravel())
    if estimate and kind == "distances":
        x += [np.asarray(setup.pivot, np.float64), np.asarray(setup.tool, np.float64)]
    return x


def _check_inputs(kind, measurements, targets, setup, estimate):
    if kind == "points":
        if targets is None:
            raise ValueError("target-point measurements need the targets (first guesses with "
                             "estimate=True)")  # fmt: skip
        targets = np.asarray(targets, np.float64)
        k = np.asarray(measurements.points).shape[1]
        if targets.shape != (k, 3):
            raise ValueError(f"targets: expected shape ({k}, 3) for {k} targets a row, got "
                             f"{targets.shape}")  # fmt: skip
    if kind == "distances" and setup is None:
        raise ValueError("distance measurements need their setup (the pivot in {B} and the "
                         "tool point in {P}): a DistanceSetup")  # fmt: skip
    if kind == "poses" and estimate:
        raise ValueError("estimate: full poses have no targets or distance setup to estimate")
    return targets


def calibrate_output_error(
    nominal: Geometry,
    measurements: Measurements | PointMeasurements | DistanceMeasurements,
    *,
    targets: np.ndarray | None = None,
    setup: DistanceSetup | None = None,
    estimate: bool = False,
    leg_scale: bool = False,
    pose_noise: tuple[float, float] | None = None,
    rotation_length_m: float | None = None,
    loss: str = "linear",
    f_scale_m: float | None = None,
    max_iterations: int = 100,
    outlier_threshold: float = 5.0,
    reject_outliers: bool = False,
    start: Geometry | None = None,
    folds: int = 0,
    sessions: tuple | None = None,
    instrument_noise: float | None = None,
) -> OutputErrorCalibration:
    """Output-error calibration (see the module): `calibrate(..., method="output-error")`.

    Args:
        nominal: the nominal geometry: the gauge's reference and the LM's start; its FK
            poses (in {B}, default working mode) start every row's prediction of points and
            distances (rows it cannot solve are `unusable`); a full pose's prediction
            continues from the measured pose.
        measurements: `PointMeasurements` (with `targets (K, 3)` in {P}, m),
            `DistanceMeasurements` (with `setup`) or `Measurements` (full poses).
        estimate: the targets (points) or the pivot and tool point (distances) are unknowns,
            their given values first guesses.
        leg_scale: identify the reading scales too (8 parameters a leg).
        pose_noise: poses only, `(σ_rot rad, σ_pos m)`: weight the residuals by it (the
            covariance then uses it as known); else a rotation error counts as the
            displacement of a point `rotation_length_m` from the plate origin (default: the
            RMS radius of the nominal's plate joints).
        loss, f_scale_m, outlier_threshold, reject_outliers: as in `calibrate` (the margin
            in the measured quantity's unit, per component; default from the robust std of
            the least-squares errors).
        start: the LM's first geometry instead of the nominal (`calibrate` gives the joint
            method's solution for full poses: an equation-error start).
        folds: k >= 2 adds a k-fold cross-validated error of held-out rows
            (`OutputErrorCalibration.cross_validation`, see `cross_validate_fit`); 0 skips it.
        sessions: poses and points from several instrument sessions: `(index (N,), labels,
            frames)`, each row's session (0 the first: the frame of the fit), the labels in
            that order, and each session's first transform into the first's frame
            (`campaign.frames.session_index`, `initial_session_frames`). The later sessions'
            transforms are unknowns with the geometry (`OutputErrorCalibration.sessions`).
        instrument_noise: points and distances, the instrument's noise (m, standard
            deviation per coordinate or distance): the covariance then uses it as known, and
            the fit's chi2 is tested against it (`checks`). Poses state theirs by
            `pose_noise`.
    """
    kind = _kind_of(measurements)
    if nominal is None:
        raise ValueError("the output-error method needs a nominal geometry: its forward "
                         "kinematics starts every prediction")  # fmt: skip
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")
    if instrument_noise is not None and (kind == "poses" or not instrument_noise > 0):
        raise ValueError("instrument_noise: a positive standard deviation in metres, for "
                         "points and distances (poses: pose_noise)")  # fmt: skip
    targets = _check_inputs(kind, measurements, targets, setup, estimate)
    nominal = jax.tree.map(lambda a: np.asarray(a, np.float64), as_float64(nominal))
    commands = np.asarray(measurements.commands, np.float64)
    n_rows = len(commands)
    index, labels, frames = sessions if sessions else (np.zeros(n_rows, int), ("",), None)
    if kind == "distances" and len(labels) > 1:
        raise ValueError("distances have no frame: sessions are for poses and target points")
    if kind == "poses" and frames is not None:  # into the first frame, to start FK there
        measurements = map_sessions(measurements, index, frames)
    measured = _measured(kind, measurements)
    ok = np.isfinite(measured).all(axis=1) & np.isfinite(commands).all(1)
    if kind == "poses":  # each row's FK continues from its measured pose
        start_r = np.asarray(measurements.rotation, np.float64)
        start_t = np.asarray(measurements.translation, np.float64)
    else:  # from the nominal's FK pose at the row's readings
        fk = _fk(nominal, commands)
        start_r, start_t = np.asarray(fk.rotation), np.asarray(fk.translation)
        ok &= np.asarray(fk.valid)
    rows = np.flatnonzero(ok)
    unusable = tuple(int(i) for i in np.flatnonzero(~ok))
    model = Model(kind, 8 if leg_scale else 7, len(targets) if kind == "points" else 0,
                  bool(estimate), len(labels) - 1, tuple(labels[1:]))  # fmt: skip
    m = model.components  # measured numbers a row (the data of a pose are 12)
    gauge_lines = tuple(model.gauge(targets))
    g_dim = _gauge_count(model, targets)
    needed = model.parameters - g_dim + 1
    if len(rows) * m < needed:
        what = {"points": "target coordinates", "poses": "pose components",
                "distances": "distances"}[kind]  # fmt: skip
        raise ValueError(
            f"{len(rows)} usable rows give {len(rows) * m} {what} for {model.parameters} "
            f"unknowns ({model.parameters - g_dim} beyond the {g_dim}-dimensional frame gauge); "
            f"the output-error method needs at least {math.ceil(needed / m)} rows"
        )
    length = rotation_length_m or plate_rms_radius(nominal)
    data = _Data(
        commands=commands[rows], start_rotation=start_r[rows], start_translation=start_t[rows],
        measured=measured[rows], mask=np.ones(len(rows)),
        weights=_weights(kind, m, pose_noise, length),
        targets=np.zeros((0, 3)) if targets is None else targets,
        pivot=np.zeros(3) if setup is None else np.asarray(setup.pivot, np.float64),
        tool=np.zeros(3) if setup is None else np.asarray(setup.tool, np.float64),
        session=np.asarray(index, np.int64)[rows],
    )  # fmt: skip
    # the later sessions' unknowns start at their first frames; poses were mapped by them
    moves = [np.zeros(6) if kind == "poses" else frame_vector(f) for f in (frames or [])[1:]]
    x_ref = np.concatenate(_start(kind, targets, setup, nominal, estimate, leg_scale) + moves)
    x_first = x_ref.copy()
    if start is not None:
        geometry_block = np.asarray(joint_parameters(as_float64(start), leg_scale)).ravel()
        x_first[: len(geometry_block)] = geometry_block

    def fit_later(used, x_start, loss_, f, gauge_rounds=GAUGE_ROUNDS, ftol=FTOL,
                  damping=DAMPING):  # fmt: skip
        """The fit dispatched: a function that waits for `(outputs, x, errors)`."""
        result = _dispatched_solve(x_start, x_ref, data, used, model, f, loss_,
                                   max_iterations, gauge_rounds, ftol, damping)  # fmt: skip

        def done():
            out = result()
            return out, out[0], out[6]

        return done

    def fit(*args):
        return fit_later(*args)()

    used = np.ones(len(rows), bool)
    out, x, errors = fit(used, x_first, "linear", 1.0)
    outliers = find_outliers(errors, used, outlier_threshold)
    rejected = np.zeros(0, int)
    if reject_outliers and len(outliers):
        limit = int(MAX_REJECT_FRACTION * len(rows))
        if len(outliers) > limit:
            raise ValueError(
                f"{len(outliers)} of {len(rows)} rows are suspected outliers (beyond "
                f"{outlier_threshold:g} robust standard deviations), more than 10 % ({limit}): "
                "refusing to reject them; check the data (units, frames, targets)"
            )
        for _ in range(OUTLIER_ROUNDS):
            rejected = outliers
            used = np.ones(len(rows), bool)
            used[rejected] = False
            if used.sum() * m < needed:
                raise ValueError(f"too few rows after rejecting {len(rejected)} outliers")
            out, x, errors = fit(used, x_first, "linear", 1.0)
            again = np.flatnonzero(row_scores(errors, used) > outlier_threshold)
            if len(again) > limit or np.array_equal(again, rejected) or not len(again):
                break
            outliers = again
        outliers = find_outliers(errors, used, outlier_threshold)
    f_comp = None
    if loss != "linear":
        f_comp = (default_f_scale(loss, errors, used) if f_scale_m is None
                  else np.full(m, float(f_scale_m)))  # fmt: skip
        f = np.broadcast_to(f_comp * data.weights, (len(rows), m)).ravel()
        out, x, errors = fit(used, x, loss, f)
        outliers = find_outliers(errors, used, outlier_threshold)
    with one_blas_thread():  # the folds run beside the fit's checks (numerics/threads.py)
        cv_done = cross_validate_fit(fit_later, used, x, loss, 1.0 if f_comp is None else f,
                                     folds, model, data.weights, needed) if folds else None
        _, iterations, converged, cost, jac, res, _, errors_jac = (np.asarray(a) for a in out)
        if not (np.isfinite(jac).all() and np.isfinite(res).all()):
            bad = ~np.isfinite(res.reshape(-1, m)).all(1) & used
            good = res.reshape(-1, m)[used & ~bad]
            showed = (f"{int(bad.sum())} of {int(used.sum())} rows had no solution; the others' "
                      f"RMS weighted residual was {np.sqrt(np.mean(good**2)):.3g}"
                      if good.size else "no row had a solution")  # fmt: skip
            raise ValueError(
                f"the output-error solve failed after {int(iterations)} iterations: the forward "
                f"kinematics has no solution at the estimate for some rows ({showed}); check the "
                "units (--units), the frames, a session column if the instrument moved between "
                "sessions, and the targets' first guesses"
            )
        sv, vt = tall_svd_np(jac)
        keep = sv > RANK_RTOL * sv[0]  # the observable directions, as the solver's steps see them
        dof = max(int(used.sum()) * m - int(keep.sum()), 1)
        known = kind == "poses" and pose_noise is not None
        if instrument_noise is not None:
            sigma = float(instrument_noise)  # points, distances: unit weights, known noise
        else:
            sigma = 1.0 if known else float(np.sqrt(np.sum(res**2) / dof))
        cov = sigma**2 * (vt[keep].T / sv[keep] ** 2) @ vt[keep]
        group_sd = None
        if kind == "poses" and not known:  # position and rotation: each its own residual scale
            cov, group_sd = _group_sandwich(jac, res, m, dof, sv[keep], vt[keep])
        ident = identifiability(jac, x, model, data)
        machine = errors_jac[used].copy()
        machine[..., model.session_slice()] = 0.0  # the geometry's error, not the sessions'
        predicted = predicted_error(machine, model, cov)
        geometry_est, t_fit, pivot_fit, tool_fit = jax.tree.map(np.asarray, unpack(x, model, data))
        noise = ((float(pose_noise[0]), float(pose_noise[1])) if known else
                 (None, float(instrument_noise)) if instrument_noise is not None else None)
        noise_sd = (group_sd[0] if group_sd is not None else
                    sigma / float(data.weights[0]) if noise is None else noise[1])  # fmt: skip
        checks = fit_checks(kind, errors_jac, errors, data, used, rows, int(keep.sum()), noise,
                            t_fit, pivot_fit, tool_fit, folds, cv_done, noise_sd,
                            predicted)  # fmt: skip
        cv = None if cv_done is None else cv_done()
    factor = scale_factor(checks)
    cov = factor**2 * cov
    predicted = scale_prediction(predicted, factor, reliable(checks))
    geometry, t_est, pivot, tool = jax.tree.map(np.asarray, unpack(x, model, data))
    full = np.full((n_rows, m), np.nan)
    full[rows] = errors
    used_all = np.zeros(n_rows, bool)
    used_all[rows[used]] = True
    std, _ = robust_std(full, used_all)
    return OutputErrorCalibration(
        geometry=geometry, kind=kind, leg_scale=leg_scale, parameter_names=model.names(), x=x,
        covariance=cov, targets=t_est if kind == "points" else None,
        pivot=pivot if kind == "distances" else None,
        tool=tool if kind == "distances" else None,
        world_to_base=None, frame=frame_report(None, None, distances=kind == "distances"),
        rank=ident["rank"], gauge=gauge_lines, gauge_dimension=g_dim,
        undetermined=ident["undetermined"], dependent_parameters=ident["dependent"],
        poorly_determined=ident["poorly_determined"], iterations=int(iterations),
        converged=bool(converged), cost=float(cost), residuals_m=full,
        rms_residual=float(np.sqrt(np.mean(errors[used] ** 2))), robust_std_m=std,
        outliers=tuple(int(rows[i]) for i in outliers),
        rejected=tuple(int(rows[i]) for i in rejected), unusable=unusable,
        predicted=predicted, loss=loss, f_scale_m=f_comp,
        outlier_threshold=float(outlier_threshold), sigma=sigma,
        model=model, data=dataclasses.replace(data, mask=used.astype(float)),
        cross_validation=None if cv is None else in_rows(cv, rows, n_rows),
        sessions=fitted_sessions(x, cov, model, index, labels, frames), checks=checks,
        instrument_noise=noise,
    )  # fmt: skip


def _group_sandwich(jac, res, m, dof, sv, vt) -> tuple[np.ndarray, tuple[float, float]]:
    """Poses without a stated noise: the covariance `A⁺ (Jᵀ D J) A⁺` (`A = JᵀJ`) with `D`
    each group's own residual variance, position and rotation (each from its share of the
    residual sum of squares, the dof split in proportion to the components), for their
    weighting by `rotation_length_m` is a guess; and the two groups' standard deviations
    in their own units (m; the rotation's in the weighted unit, m)."""
    r = res.reshape(-1, m)
    var = [float(np.sum(r[:, g] ** 2)) * m / (3 * dof) for g in (slice(0, 3), slice(3, 6))]
    d = np.tile(np.repeat(var, 3), len(r))  # each residual's group variance, row by row
    a_pinv = (vt.T / sv**2) @ vt
    middle = jac.T @ (d[:, None] * jac)
    return a_pinv @ middle @ a_pinv, (math.sqrt(var[0]), math.sqrt(var[1]))


def _padded_rows(data: _Data, mask: np.ndarray, size: int) -> _Data:
    """`data` with the row mask `mask`, its rows padded to `size` (copies of the last row,
    mask 0: `numerics.batching.padded_size`, so that campaigns of nearby sizes share one
    compiled solve)."""
    commands, rotation, translation, measured, session = pad_rows(
        (data.commands, data.start_rotation, data.start_translation, data.measured,
         data.session), size
    )  # fmt: skip
    padded_mask = np.zeros(size)
    padded_mask[: len(mask)] = mask
    return dataclasses.replace(data, commands=commands, start_rotation=rotation,
                               start_translation=translation, measured=measured,
                               mask=padded_mask, session=session)  # fmt: skip


def _dispatched_solve(x_start, x_ref, data, used, model, f, loss, max_iterations,
                      gauge_rounds=GAUGE_ROUNDS, ftol=FTOL, damping=DAMPING):  # fmt: skip
    """`solve` on the rows of `data` in the fit (`used`), run at the padded row count and
    dispatched: JAX runs it while the host goes on. Returns a function that waits for its
    outputs and gives them (numpy) for the real rows only. A per-residual margin `f (N m,)`
    is padded alike."""
    n, m = len(data.mask), model.components
    size = padded_size(n)
    f = np.asarray(f, np.float64)
    if f.ndim:
        f = pad_rows(f.reshape(n, m), size).ravel()
    padded = _padded_rows(data, used.astype(np.float64), size)
    running = solve(x_start, x_ref, padded, model, f, loss, max_iterations,
                    np.int32(gauge_rounds), np.float64(ftol), np.float64(damping))  # fmt: skip

    def result() -> tuple:
        x, iterations, converged, cost, jac, res, errors, error_jac = map(np.asarray, running)
        return (x, iterations, converged, cost, jac[: n * m], res[: n * m], errors[:n],
                error_jac[:n])  # fmt: skip

    return result


def predict(cal: OutputErrorCalibration, commands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the calibrated instrument model reads at new readings `commands (n, 6)`:
    `(values (n, m), covariance (n, m, m))`, values as in the measurements (points
    flattened `(n, 3K)`, distances `(n, 1)`; poses: plate origin, then zeros for the
    rotation error), in the measurements' frame: {W} when the calibration has a
    `world_to_base`, else {B}. FK of the identified geometry from the home pose in the
    default working mode; rows it cannot solve are NaN."""
    commands = np.asarray(commands, np.float64)
    fk = _fk(cal.geometry, commands)
    m = cal.data.measured.shape[1]
    data = dataclasses.replace(
        cal.data, commands=commands, start_rotation=np.asarray(fk.rotation),
        start_translation=np.asarray(fk.translation),
        measured=np.zeros((len(commands), m)), mask=np.ones(len(commands)),
        session=np.zeros(len(commands), np.int64),
    )  # fmt: skip
    n = len(commands)
    padded = _padded_rows(data, data.mask, padded_size(n)) if n else data
    values, jac = (np.array(a)[:n] for a in _errors_and_jacobian(cal.x, (padded, cal.model)))
    if cal.kind == "poses":
        values[:, 3:] = 0.0
    if cal.world_to_base is not None and cal.kind != "distances":  # {B} -> {W}, per point
        r, t = cal.world_to_base
        block = np.kron(np.eye(m // 3), r.T)  # x_W = Rᵀ (x_B - t), each 3-vector
        shift = np.tile(t, m // 3) if cal.kind == "points" else np.r_[t, 0.0, 0.0, 0.0]
        values = (values - shift) @ block.T
        jac = np.einsum("ab,nbp->nap", block, jac)
    return values, prediction_covariances(jac, cal.covariance)
