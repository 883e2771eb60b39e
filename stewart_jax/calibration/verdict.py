"""Every fit tests itself: its χ² against the stated noise (`goodness`), the order of its rows
(`row_order`), and its predicted error against its cross-validated error.

The linearisations the tests work on, per method (whitened: by the stated noise, else by the
residuals' own RMS per component group):

- output-error: the solve's own errors and their Jacobian in every unknown (sessions'
  frames included);
- joint and per-leg (full poses): the six leg residuals of a row map to the pose error that
  explains them, `e_j = H_j⁻¹ h_j` (`H_j` the legs' lengths' Jacobian in the pose, `[δt,
  δω]`), and the geometry's Jacobian likewise. A row's six leg residuals share its pose's
  noise, so their χ² is that of `e_j` under the pose noise (each leg's χ² alone would ignore
  the correlation). The per-leg method's χ² is its own: each group row's fixed-leg residual
  against its first-order standard deviation, `N - 42` degrees of freedom.

`fit_checks` returns the JSON block the results keep (`checks`); `scaled` applies its Birge
ratio to a result's covariance."""

import math

import numpy as np

from ..campaign.measurement import take_rows
from .goodness import goodness_of_fit
from .kernel import leg_residuals_m
from .row_order import Linearised, pose_models, range_basis, skew, test_row_order
from .uncertainty import leg_pose_jacobian, leg_residual_std, leg_vectors

CV_SCATTER = 3.0  # the cross-validated error may exceed its expectation by this many SE


class MisfitError(ValueError):
    """A fit that failed (e.g. FK without solution at the estimate) where the row-order test
    of its start names a step: `step` the test's entry (its `row_index` 0-based)."""

    def __init__(self, message: str, step: dict):
        self.step, self.message = step, message
        super().__init__(self.text())

    def text(self, rows=None) -> str:
        """The message, the step's first row a spreadsheet row with `rows` (the
        measurements' row numbers), else 0-based."""
        where = (f"row {int(rows[self.step['row_index']])}" if rows is not None else
                 f"row index {self.step['row_index']} (0-based)")  # fmt: skip
        return (f"{self.message}; its start's residuals change from {where} on: the "
                "instrument likely moved there (add a session column from that row, or "
                "--sessions auto)")


# --- linearisations --------------------------------------------------------------------


def _group_scale(e: np.ndarray, groups: list[slice]) -> np.ndarray:
    """`(m,)` the RMS of `e (n, m)` over each component group, for whitening."""
    w = np.ones(e.shape[1])
    for g in groups:
        rms = float(np.sqrt(np.mean(e[:, g] ** 2))) if e.size else 0.0
        w[g] = 1.0 / rms if rms > 0 else 1.0
    return w


def leg_linearisation(geometry, rotation, translation, commands, leg_scale: bool,
                      session: np.ndarray | None = None):  # fmt: skip
    """`(e (n, 6), J (n, 6, P))`: the pose-space residual `[δt, δω]` of each row (measured
    minus the pose the geometry's legs agree with, to first order) and its Jacobian in the
    legs' parameters (6 x 7, or 8 with the scale) and, with `session (n,)`, each later
    session's frame."""
    offsets, scale = np.asarray(geometry.offsets), np.asarray(geometry.scale)
    a, u, length = leg_vectors(geometry, rotation, translation)  # (n, 6, 3)
    h = length - (1.0 + scale) * commands - offsets  # (n, 6)
    hmat = leg_pose_jacobian(a, u)  # (n, 6 legs, [δt, δω])
    n = len(h)
    cols = 8 if leg_scale else 7
    dh = np.zeros((n, 6, 6, cols))
    legs = np.arange(6)
    dh[:, legs, legs, 0:3] = u
    dh[:, legs, legs, 3:6] = -np.einsum("nki,nij->nkj", u, rotation)
    dh[:, legs, legs, 6] = -1.0
    if leg_scale:
        dh[:, legs, legs, 7] = -commands
    dh = dh.reshape(n, 6, 6 * cols)
    if session is not None and session.max() > 0:
        station = pose_models(rotation, translation, 1.0)["station"]  # in pose space
        extra = np.zeros((n, 6, 6 * int(session.max())))
        for k in range(1, int(session.max()) + 1):
            extra[session == k, :, 6 * (k - 1):6 * k] = station[session == k]
        dh_pose = np.concatenate([np.linalg.solve(hmat, dh), extra], -1)
    else:
        dh_pose = np.linalg.solve(hmat, dh)
    e = np.linalg.solve(hmat, h[..., None])[..., 0]
    return e, dh_pose, dh


def _pose_whitening(e, noise):
    if noise is not None:
        return np.array([1 / noise[1]] * 3 + [1 / noise[0]] * 3)
    return _group_scale(e, [slice(0, 3), slice(3, 6)])


def leg_checks(method, geometry, measurements, used, pose_noise, leg_scale, rank, folds,
               covariance, session=None, cv=None) -> dict:  # fmt: skip
    """`fit_checks` of a joint or per-leg fit of full poses in {B} (`used (N,)` the rows in
    the fit, `rank` the identified rank summed over the legs, `covariance (6, n, n)` the
    legs' parameters')."""
    rows = np.flatnonzero(used)
    rot = np.asarray(measurements.rotation, np.float64)[rows]
    trans = np.asarray(measurements.translation, np.float64)[rows]
    cmds = np.asarray(measurements.commands, np.float64)[rows]
    seg = None if session is None else np.asarray(session)[rows]
    e, jac, dh = leg_linearisation(geometry, rot, trans, cmds, leg_scale, seg)
    w = _pose_whitening(e, pose_noise)
    if method == "per-leg":  # its own residual: each group row's fixed leg
        fixed = np.asarray(measurements.fixed_leg)[rows] - 1
        v = np.asarray(geometry.base)[fixed] - np.einsum(
            "nij,nj->ni", rot, np.asarray(geometry.plate)[fixed]) - trans  # fmt: skip
        h = np.linalg.norm(v, axis=-1) - np.asarray(geometry.offsets)[fixed] - cmds[
            np.arange(len(rows)), fixed]  # fmt: skip
        # the per-leg fit matches each group's mean length, not the reading: centre per leg
        for k in range(6):
            h[fixed == k] -= np.mean(h[fixed == k]) if np.any(fixed == k) else 0.0
        chi2, dof = None, len(rows) - rank
        if pose_noise is not None:
            sd = leg_residual_std(geometry, rot, trans, pose_noise)[np.arange(len(rows)), fixed]
            chi2 = float(np.sum((h / sd) ** 2))
    else:
        flat = (e * w).ravel()
        jw = (jac * w[None, :, None]).reshape(len(flat), -1)
        basis = range_basis(jw)
        proj = flat - basis @ (basis.T @ flat)
        chi2, dof = float(proj @ proj), len(flat) - basis.shape[1]
    goodness = goodness_of_fit(chi2 or 0.0, dof, "pose", pose_noise is not None)
    prediction = None
    if cv is not None and "skipped" not in cv:  # in leg residuals, metres
        n, cols = len(rows), dh.shape[-1] // 6
        grad = dh.reshape(n, 6, 6, cols)[:, np.arange(6), np.arange(6)]  # (n, 6 legs, cols)
        # the cross-validation scores every leg of every held-out row, for both methods
        var = np.einsum("nka,kab,nkb->nk", grad, covariance, grad)
        pred = float(np.sqrt(np.mean(np.maximum(var, 0.0))))
        if pose_noise is not None:
            sd = leg_residual_std(geometry, rot, trans, pose_noise)
            noise_sd = float(np.sqrt(np.mean(sd**2)))
        else:  # the fit's own residual scale, per residual number
            own = h if method == "per-leg" else leg_residuals_m(
                geometry, take_rows(measurements, rows))  # fmt: skip
            noise_sd = float(np.sqrt(np.sum(own**2) / max(own.size - rank, 1)))
        if method == "per-leg":  # leg k's parameters from its own group's rows only
            informs, weights = fixed[:, None] == np.arange(6), np.ones((n, 6))
        else:
            informs = np.ones((n, 6), bool)
            weights = (np.ones((n, 6)) if pose_noise is None else
                       leg_residual_std(geometry, rot, trans, pose_noise) ** -2.0)  # fmt: skip
        prediction = prediction_check(cv, noise_sd, pred, cv.get("fold_rms_m"), dims=1,
                                      inflation=fold_inflation(grad, informs, weights,
                                                               cv["folds"]))  # fmt: skip
    lin = Linearised(
        residuals=e * w, jacobian=jac * w[None, :, None],
        models={k: g * w[None, :, None] for k, g in pose_models(rot, trans, 1.0).items()},
        rows=rows, segment=np.zeros(len(rows), int) if seg is None else seg, centre=trans,
        noise=None if pose_noise is None else (float(pose_noise[0]), float(pose_noise[1])),
        folds=folds or 5,
    )  # fmt: skip
    order = test_row_order(lin)
    if method == "per-leg" and not order.get("steps"):
        within = test_row_order(_group_linearisation(geometry, rot, trans, fixed, h, rows,
                                                     pose_noise, folds))  # fmt: skip
        if within.get("steps"):  # a move inside a leg's group, its own residuals' step
            order = {**within, "within_groups": True}
    return assemble(goodness, order, prediction)


def _group_linearisation(geometry, rot, trans, fixed, h, rows, pose_noise, folds):
    """The per-leg method's own residuals, each group row's fixed leg `h (n,)` (centred),
    their Jacobian in that leg's `[b, p, Δl]` (the 42 columns block-diagonal by group) and
    the station model's, scanned within each group: a move inside a group is a step there
    (across groups, each leg's own parameters absorb a frame of its own)."""
    n = len(rows)
    plate = np.asarray(geometry.plate)[fixed]
    a = np.einsum("nij,nj->ni", rot, plate)
    v = np.asarray(geometry.base)[fixed] - a - trans
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    jac = np.zeros((n, 1, 42))
    for k, val in enumerate((u, -np.einsum("ni,nij->nj", u, rot))):
        for j in range(n):
            jac[j, 0, 7 * fixed[j] + k * 3: 7 * fixed[j] + k * 3 + 3] = val[j]
    jac[np.arange(n), 0, 7 * fixed + 6] = -1.0
    # the row's pose mapped by (ω, τ): v -> v + (R p + t) × ... : dh/dω = uᵀ[R p + t]ₓ
    station = np.concatenate([np.einsum("ni,nij->nj", u, skew(a + trans)), -u], -1)[:, None]
    if pose_noise is not None:
        w = 1.0 / leg_residual_std(geometry, rot, trans, pose_noise)[np.arange(n), fixed]
    else:
        w = np.ones(n) / max(float(np.sqrt(np.mean(h**2))), 1e-300)
    level = np.ones((n, 1, 1))  # the leg's length changed (a group too short for 6)
    return Linearised(residuals=(h * w)[:, None], jacobian=jac * w[:, None, None],
                      models={"station": station * w[:, None, None],
                              "group level": level * w[:, None, None]}, rows=rows,
                      segment=fixed, centre=trans, noise=None if pose_noise is None else
                      (float(pose_noise[0]), float(pose_noise[1])), folds=folds or 5)  # fmt: skip


def output_error_checks(kind, errors, error_jac, weights, used, rows, rank, noise, models,
                        segment, centre, folds, prediction=None) -> dict:  # fmt: skip
    """`fit_checks` of an output-error fit: `errors (n, m)` and `error_jac (n, m, P)` of the
    rows in the fit (`rows`, 0-based into the measurements), the fit's `weights (m,)`,
    `noise` `(σ_rot, σ_pos)` where stated (points and distances: `(None, σ)`), and the step
    models' `(n, m, q)` Jacobians (unweighted). `prediction` gives the prediction check
    (`prediction_check`, or None), called after the row-order test (the cross-validation's
    folds it waits for run meanwhile)."""
    e, jac = errors[used], error_jac[used]
    m = e.shape[1]
    if noise is not None and kind == "poses":
        w = np.asarray(weights, np.float64)
    elif noise is not None:
        w = np.full(m, 1.0 / noise[1])
    elif kind == "poses":
        w = _group_scale(e, [slice(0, 3), slice(3, 6)])
    else:
        w = _group_scale(e, [slice(0, m)])
    chi2 = float(np.sum((e * w) ** 2))
    dof = e.size - rank
    what = {"poses": "pose", "points": "point", "distances": "distance"}[kind]
    goodness = goodness_of_fit(chi2, dof, what, noise is not None)
    lin = Linearised(
        residuals=e * w, jacobian=jac * w[None, :, None],
        models={k: g[used] * w[None, :, None] for k, g in models.items()},
        rows=rows[used], segment=segment[used], centre=None if centre is None else centre[used],
        noise=noise, folds=folds or 5,
    )  # fmt: skip
    row_order = test_row_order(lin)
    return assemble(goodness, row_order, None if prediction is None else prediction())


# --- the prediction against the cross-validation ----------------------------------------


def fold_inflation(grad: np.ndarray, informs: np.ndarray, weights: np.ndarray,
                   folds: int) -> float:  # fmt: skip
    """How much larger the folds' fits' prediction variance is at their held-out rows than
    the full fit's at every row, to first order: each leg's information `Σ w g gᵀ` from the
    rows that inform it (`informs (n, 6)`; `grad (n, 6, c)` each row's leg residual's
    gradient in that leg's parameters, `weights (n, 6)`), less a fold's rows (dealt in turn,
    as the cross-validation deals them). It is `k/(k-1)` for a large design; for small ones
    (the per-leg method: a group of 18 rows, 14 in a fold, for 7 unknowns) it is larger, as
    Jensen's inequality for the inverse makes it."""
    n = len(grad)
    fold = np.arange(n) % folds
    held = full = 0.0
    for leg in range(grad.shape[1]):
        g = grad[:, leg]
        wg = g * (weights[:, leg] * informs[:, leg])[:, None]
        info = wg.T @ g
        full += float(np.einsum("na,ab,nb->", g, np.linalg.pinv(info, hermitian=True), g))
        for k in range(folds):
            out = fold == k
            c = np.linalg.pinv(info - wg[out].T @ g[out], hermitian=True)
            held += float(np.einsum("na,ab,nb->", g[out], c, g[out]))
    return held / full if full > 0 and np.isfinite(held) else folds / (folds - 1)


def prediction_check(cv: dict | None, noise_sd: float | None, predicted_rms: float | None,
                     fold_rms: list[float] | None, dims: int = 3,
                     inflation: float | None = None) -> dict | None:  # fmt: skip
    """The cross-validated RMS error (per component) against what the noise and the
    predicted error (`predicted_rms`: RMS of the error's norm over `dims` components)
    explain, `√(σ² + c pred² / dims)` with `c` the folds' `inflation` of the prediction
    variance (`fold_inflation`; default `k/(k-1)`: a fold's fit has (k-1)/k of the rows);
    larger than the folds' scatter allows (`CV_SCATTER` standard errors) is a failed
    check."""
    if not cv or "skipped" in cv or noise_sd is None or predicted_rms is None:
        return None
    k = cv["folds"]
    c = k / (k - 1) if inflation is None else float(inflation)
    expected = math.sqrt(noise_sd**2 + c * predicted_rms**2 / dims)
    spread = np.asarray(fold_rms if fold_rms else [cv["rms_m"]], float)
    se = float(np.std(spread, ddof=1) / math.sqrt(len(spread))) if len(spread) > 1 else 0.0
    observed = float(cv["rms_m"])
    return {"cross_validated_rms_m": observed, "expected_rms_m": expected,
            "fold_inflation": c, "fold_standard_error_m": se,
            "passed": _explained(observed, expected, se),
            "failed_folds": list(cv.get("failed_folds", []))}  # fmt: skip


def _explained(observed: float, expected: float, se: float) -> bool:
    return not (observed > 1.25 * expected and observed - expected > CV_SCATTER * se)


def assemble(goodness: dict, row_order: dict, prediction: dict | None) -> dict:
    """The `checks` block: `{"goodness", "row_order", "prediction", "failed"}`."""
    if prediction and goodness.get("scaled_by", 1.0) > 1.0:  # the noise and the prediction
        factor = goodness["scaled_by"]  # as scaled by the Birge ratio
        prediction = {**prediction, "expected_rms_m": prediction["expected_rms_m"] * factor,
                      "scaled_by": factor}  # fmt: skip
        prediction["passed"] = _explained(prediction["cross_validated_rms_m"],
                                          prediction["expected_rms_m"],
                                          prediction["fold_standard_error_m"])  # fmt: skip
    out = {"goodness": goodness, "row_order": row_order, "prediction": prediction}
    out["failed"] = failed(out)
    out["reliable"] = not out["failed"]
    return out


def failed(checks: dict | None) -> list[str]:
    """The names of the checks that failed."""
    if not checks:
        return []
    out = []
    g = checks.get("goodness") or {}
    if g.get("tested") and not g.get("passed"):
        out.append("chi2")
    ro = checks.get("row_order") or {}
    if ro.get("suspected"):
        out.append("row order")
    if (ro.get("drift") or {}).get("named"):
        out.append("drift")
    p = checks.get("prediction") or {}
    if p and not p.get("passed", True):
        out.append("prediction")
    if p and p.get("failed_folds"):
        out.append("folds")
    return out


def scale_factor(checks: dict | None) -> float:
    """max(1, S): the Birge ratio the covariance and the predicted errors are scaled by."""
    return float(((checks or {}).get("goodness") or {}).get("scaled_by", 1.0))


def reliable(checks: dict | None) -> bool:
    """Whether a fit's predicted error can be relied on: no check of it failed (chi2, the
    row order, a drift, the prediction against the cross-validation, a fold)."""
    return not failed(checks)


def stopped_text(checks: dict | None, rms: float | None = None) -> str:
    """What a fit's residuals showed when it stopped without converging, and what to check:
    the text after a "did not converge" line."""
    parts = []
    g = (checks or {}).get("goodness") or {}
    if g.get("tested"):
        parts.append(f"the residuals were {g['birge_ratio']:.3g}x the stated {g['what']} noise")
    elif rms is not None:
        parts.append(f"the RMS residual was {rms:.3g}")
    steps = ((checks or {}).get("row_order") or {}).get("steps") or []
    if steps:
        parts.append(f"they show a step over the rows ({steps[0]['model']})")
    what = "; ".join(parts) if parts else "the residuals did not settle"
    return (f"when it stopped {what}: a model that does not fit the data, rarely too few "
            "iterations; check a moved instrument (a session column, --sessions auto), the "
            "units (--units), outliers and the noise figure before raising --max-iterations")
