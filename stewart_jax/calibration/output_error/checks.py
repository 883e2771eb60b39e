"""The output-error fit's checks of itself: its k-fold cross-validation, its predicted
error at the measured readings (the covariance propagated and sampled), and its `checks`
(`calibration.verdict`) with the step models at the rows' poses."""

import functools
import math

import numpy as np

from ..cross_validation import deal_folds
from ..row_order import distance_models, point_models, pose_models
from ..verdict import output_error_checks, prediction_check
from .model import _scale_mask


def fit_checks(kind, errors_jac, errors, data, used, rows, rank, noise, targets, pivot, tool,
                folds, cv_done, noise_sd, predicted) -> dict:  # fmt: skip
    """`verdict.output_error_checks` of the fit: the step models at the rows' poses;
    `noise_sd` the measured quantity's noise (m, the position's for poses), stated or
    estimated, for the prediction check. `cv_done` waits for the cross-validation
    (`cross_validate_fit`; None: none), after the row-order test: the folds run meanwhile."""
    n = len(errors)
    if kind == "poses":
        rot = np.asarray(data.measured[:, 3:]).reshape(n, 3, 3)
        centre = np.asarray(data.measured[:, :3])
        models = pose_models(rot, centre, -1.0)
    elif kind == "points":
        centre = np.asarray(data.start_translation)
        models = point_models(np.asarray(data.start_rotation),
                              np.asarray(data.measured).reshape(n, -1, 3), targets)
    else:
        centre = np.asarray(data.start_translation)
        models = distance_models(np.asarray(data.start_rotation), centre, pivot, tool)

    def prediction():
        cv = None if cv_done is None else cv_done()
        if cv is None or "skipped" in cv:
            return None
        return prediction_check(cv, noise_sd, predicted.get("rms"), cv.get("fold_rms_m"),
                                dims=1 if kind == "distances" else 3)  # fmt: skip

    return output_error_checks(kind, errors, errors_jac, data.weights, used, rows, rank, noise,
                               models, np.asarray(data.session), centre, folds,
                               prediction=prediction)  # fmt: skip


# How close to its own optimum a cross-validation fold's fit is solved: within this
# fraction of a standard deviation of its parameters (`fold_ftol`).
FOLD_PRECISION = 1e-3
# A fold's LM starts at the full fit's optimum, within about a standard deviation of its
# own: its first step is Gauss-Newton's (the damping guards a start far off, and grows
# again on a step that does not lower the cost). From the fit's 1e-6 a fold of the
# example took 6 iterations, from this 2.
FOLD_DAMPING = 1e-12


def fold_ftol(rows: int, components: int, parameters: int) -> float:
    """The LM's predicted-reduction tolerance for a fold fitted on `rows` rows: it stops
    when the step it proposes would lower the cost by at most `ftol` times the cost. Near
    the optimum the cost is `0.5 dof σ²` and a point `d` standard deviations (Mahalanobis)
    from the optimum lies `0.5 d² σ²` above it, so stopping there leaves the fold's
    parameters within `d = sqrt(ftol dof)` standard deviations of its optimum:
    `ftol = FOLD_PRECISION² / dof`. (The fit itself solves to the rounding of the cost,
    `model.FTOL`; a fold only predicts its held-out rows.)"""
    dof = max(rows * components - parameters, 1)
    return FOLD_PRECISION**2 / dof


def cross_validate_fit(fit_later, used, x, loss, f, folds, model, weights, needed):
    """k-fold cross-validation of the output-error fit: the `used` rows dealt to `folds`
    folds in turn (the j-th used row to fold j mod k); each fold's rows are predicted by
    the model fitted, from the full fit's `x` with the same loss, on the other folds' rows.
    The same shapes every fold (a row mask): one compiled solve, the full fit's, solved to
    `FOLD_PRECISION` of a standard deviation (`fold_ftol`), without its gauge projection
    (the gauge's directions change no held-out prediction): no gauge round, or with the
    reading scales one, the solve that frees them. `fit_later(train, x, loss, f, rounds,
    ftol, damping)` dispatches a fit and returns a function that waits for `(outputs, x,
    errors)`: every fold is dispatched here, and runs while the caller goes on.

    Returns a function that waits for the folds (once) and gives `{"folds", "rms_m",
    "rotation_rms_rad" (poses), "weighted_rms", "converged_folds", "held_out_errors"}` (RMS
    over every component of every held-out row: target coordinates, distances, or the plate
    position; `weighted_rms` in the fit's weighting, the measure `compare_models`
    compares), or `{"folds", "skipped": why}`."""
    if folds < 2 or folds != int(folds):
        raise ValueError(f"folds: must be 0 or an integer >= 2, got {folds}")
    m = model.components
    fold_of = deal_folds(used, folds)
    low = min(int(((fold_of >= 0) & (fold_of != k)).sum()) for k in range(folds))
    if low * m < needed:
        skipped = {"folds": folds, "skipped": f"a fold leaves {low} training rows (at least "
                   f"{math.ceil(needed / m)} needed)"}  # fmt: skip
        return lambda: skipped
    # no gauge projection; with the reading scales one round, where they are free (the
    # first solve holds them at the start: here the full fit's, which saw the held-out rows)
    rounds = int(_scale_mask(model).any())
    running = []
    for k in range(folds):
        train = (fold_of >= 0) & (fold_of != k)
        ftol = fold_ftol(int(train.sum()), m, model.parameters)
        running.append(fit_later(train, x, loss, f, rounds, ftol, FOLD_DAMPING))
    return functools.cache(lambda: _held_out(running, fold_of, folds, model, weights))


def _held_out(running, fold_of, folds, model, weights) -> dict:
    """`cross_validate_fit`'s result from its dispatched folds."""
    m = model.components
    held = np.full((len(fold_of), m), np.nan)
    converged, failed_folds = 0, []
    for k, done in enumerate(running):
        out, _, errors = done()
        held[fold_of == k] = errors[fold_of == k]
        ok = bool(np.asarray(out[2]))
        converged += ok
        # a fold whose fit leaves held-out rows without an FK solution failed too
        if not ok or not np.isfinite(errors[fold_of == k]).all():
            failed_folds.append(k + 1)
    finite = np.isfinite(held).all(1)
    h = held[(fold_of >= 0) & finite]
    part = slice(0, 3) if model.kind == "poses" else slice(0, m)
    if not len(h):
        return {"folds": folds, "skipped": "no fold's fit reached its held-out rows",
                "failed_folds": failed_folds}  # fmt: skip

    def rms(a):
        return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")

    cv = {"folds": folds, "converged_folds": converged, "failed_folds": failed_folds,
          "unreached_rows": int(np.sum((fold_of >= 0) & ~finite)),
          "fold_rms_m": [rms(held[(fold_of == k) & finite][:, part]) for k in range(folds)],
          "weighted_rms": rms(h * weights), "held_out_errors": held}  # fmt: skip
    cv["fold_rms_m"] = [v for v in cv["fold_rms_m"] if np.isfinite(v)]
    if model.kind == "poses":
        cv["rms_m"], cv["rotation_rms_rad"] = rms(h[:, :3]), rms(h[:, 3:])
    else:
        cv["rms_m"] = rms(h)
    return cv


def in_rows(cv: dict, rows: np.ndarray, n_rows: int) -> dict:
    """The cross-validation's held-out errors in the measurements' rows (NaN where unusable)."""
    if "held_out_errors" not in cv:
        return cv
    held = cv["held_out_errors"]
    full = np.full((n_rows, held.shape[1]), np.nan)
    full[rows] = held
    return {**cv, "held_out_errors": full}


def prediction_covariances(jac, cov) -> np.ndarray:
    """`(N, m, m)` covariance of each row's predicted measured quantity, from the error
    Jacobian `(N, m, P)`."""
    return jac @ cov @ np.swapaxes(jac, -1, -2)  # (matmuls: einsum's loop took 30 ms)


def sampled_norms(cov: np.ndarray, z: np.ndarray) -> np.ndarray:
    """`(samples, ...)` norms of errors drawn from the covariances `cov (..., k, k)` with the
    standard normal draws `z (samples, k)` (a symmetric root, negative eigenvalues as 0)."""
    w, v = np.linalg.eigh(cov)
    root = v * np.sqrt(np.maximum(w, 0.0))[..., None, :]
    return np.linalg.norm(np.moveaxis(root @ z.T, -1, 0), axis=-1)  # (s, ..., a), by matmul


def predicted_error(jac, model, cov, samples=2000) -> dict:
    """Mean, RMS and 95th percentile of the predicted error of the measured quantity (a target
    point's position, a distance, a pose's position) at the rows of the error Jacobian `jac
    (n, m, P)`, by sampling the propagated covariance (fixed seed)."""
    full = c = prediction_covariances(jac, cov)
    if model.kind == "poses":
        c = c[:, :3, :3]
    k = 3 if model.kind != "distances" else 1
    blocks = c.reshape(len(c), -1, k, c.shape[-1] // k, k)
    blocks = np.stack([blocks[:, j, :, j, :] for j in range(blocks.shape[1])], 1)  # (n, K, k, k)
    z = np.random.default_rng(0).standard_normal((samples, k))
    norms = sampled_norms(blocks, z)
    unit = {"points": "target position, m", "poses": "plate position, m",
            "distances": "distance, m"}[model.kind]  # fmt: skip
    out = {"rows": int(len(c)), "mean": float(norms.mean()),
           "rms": float(np.sqrt(np.mean(norms**2))), "p95": float(np.percentile(norms, 95)),
           "unit": unit}  # fmt: skip
    if model.kind == "poses":  # the orientation error's too, the same way
        angles = sampled_norms(full[:, 3:, 3:], z)
        out |= {"rot_mean_rad": float(angles.mean()),
                "rot_rms_rad": float(np.sqrt(np.mean(angles**2))),
                "rot_p95_rad": float(np.percentile(angles, 95))}  # fmt: skip
    return out


