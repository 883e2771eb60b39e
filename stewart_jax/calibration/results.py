"""The results of `calibrate` and `calibrate_batch`: `Calibration` and `CalibrationBatch`."""

import dataclasses
import functools

import jax
import numpy as np

from ..campaign.frames import frame_report
from ..model.geometry import PARAMETER_NAMES, Geometry
from .per_leg import LegDiagnostics
from .uncertainty import observability, predicted_pose_error
from .verdict import reliable, stopped_text


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Result of `calibrate`.

    Attributes:
        geometry: the identified geometry (`scale` identified with `leg_scale`, else 0).
        diagnostics: per-leg `LegDiagnostics` of the final solve (cost: eq. (7) for
            per-leg, sum of squared (weighted) length residuals for joint).
        method: "per-leg" or "joint".
        covariance: `(6, n, n)` covariance of each leg's `[b, p, Δl]` (n = 7, m^2) or
            `[b, p, Δl, s]` (n = 8) from the rows used, with the final robust weights.
        full_covariance: the joint method's `(6 n, 6 n)` covariance of the six legs'
            stacked parameters (`uncertainty.shared_noise_covariance`): the legs are fitted
            apart, but a row's six leg residuals share its pose's noise, so their estimates
            correlate; `predicted` propagates it (the legs' blocks alone overstate the plate's
            error about 1.7x: the cross-leg terms cancel in the pose). Its diagonal
            blocks equal `covariance` with a stated noise; without one they use the noise
            estimated from the residuals' moments, where `covariance` scales each leg by its
            residual variance. None for the per-leg method (its legs' rows are disjoint).
        start: per leg, the start the kept solution came from ("nominal", "lift",
            "per-leg").
        lift_condition: `(6,)` condition number of the closed-form lift (NaN if not used).
        chi_square: `(6,)` normalised chi-square of the weighted residuals when a device
            noise was given, else None; `chi_square_bounds` its 99 % consistent range.
        predicted: (property, computed on first access) predicted verification error at
            the measured leg commands of the rows used (mean and 95 % bound, position m,
            orientation rad).
        per_leg_diagnostics: the per-leg problem's diagnostics when it was solved (also as
            the joint method's start), for its observability.
        leg_scale: whether the reading scales were identified.
        loss, f_scale_m: the loss and its soft margin per leg `(6,)`, metres (None for
            least squares).
        residuals_m: `(N, 6)` leg residuals in metres of every row under the identified
            geometry, as the method sees them (per-leg: a group row's leg length minus the
            group's; NaN where the method does not use a row's leg).
        robust_std_m: `(6,)` robust standard deviation (1.4826 MAD) of each leg's residuals
            over the rows used, floored at 1 nm.
        outlier_threshold: rows with a residual beyond this many robust standard
            deviations are `outliers`.
        outliers: row indices (0-based, into the measurements) of the suspected outliers
            among the rows of the final fit.
        rejected: row indices left out of the final fit (`reject_outliers`).
        cross_validation: `{"folds", "rms_m", "per_leg_rms_m"}`, the k-fold cross-validated
            RMS leg residual (every leg of every held-out row), or None.
        undetermined: per flagged leg, `{"leg", "parameters", "severity", "ratio",
            "max_std", "reading_spread_m"}`: parameters the data cannot determine
            ("undetermined", from the equilibrated Jacobian) or determine poorly ("poorly
            determined": a near rank deficiency, or a standard deviation above 1 mm, 1e-3
            for a scale; `max_std` is the largest std over that limit).
        pose_noise: the device pose noise `(σ_rot rad, σ_pos m)` given to `calibrate`, or
            None.
        world_to_base: `(R, t)` the {W} -> {B} transform the measurements were mapped by
            (given or estimated, `frame` says which), or None for data in {B}.
        frame: the frames of the calibration (`campaign.frames.frame_report`).
        timings_s: wall-clock seconds of the stages `calibrate` ran ("fit", "outlier
            refits", "cross-validation").
        sessions: with a session column, per label (file order) its rows, its frame change
            into the first session's frame, its standard deviations and the frame's
            transform to {B} (`campaign.frames.session_report`), else None. The other
            fields are those of the rows mapped by the fitted frames.
        checks: the fit's tests of itself (`calibration.verdict`): `{"goodness"` (chi2 of
            the pose-space residuals against the stated pose noise), `"row_order"` (a step
            or a drift over the rows), `"prediction"` (the predicted leg residual against the
            cross-validated one), `"failed"}`. With a Birge ratio S > 1 the covariance (so
            `std` and `predicted`) is scaled by S² (`predicted["scaled_by"]`, `"reliable"`).

    Conventions:
        - Frame: Base joints `b_i` and poses in {B} (the measurements', or the frame
          `world_to_base` maps them into), plate joints `p_i` in {P}.
        - Units: Metres for joints, offsets and residuals, m^2 for covariances; reading scales
          dimensionless; radians for orientation errors.
        - Shape: Per-leg fields `(6, ...)`; `covariance (6, n, n)` with n = 7 (`[b, p, Δl]`) or 8
          (`[b, p, Δl, s]`); `residuals_m (N, 6)` over the N measurement rows.
        - Paper: Problem 3; the per-leg cost is eq. (7), offsets eq. (9); the joint method,
          covariance, outliers and cross-validation are beyond the paper.
    """

    geometry: Geometry
    diagnostics: LegDiagnostics
    method: str
    covariance: np.ndarray
    start: tuple[str, ...]
    lift_condition: np.ndarray
    full_covariance: np.ndarray | None = None
    chi_square: np.ndarray | None = None
    chi_square_bounds: tuple[float, float] | None = None
    per_leg_diagnostics: LegDiagnostics | None = None
    leg_scale: bool = False
    loss: str = "linear"
    f_scale_m: np.ndarray | None = None
    residuals_m: np.ndarray | None = None
    robust_std_m: np.ndarray | None = None
    outlier_threshold: float = 5.0
    outliers: tuple[int, ...] = ()
    rejected: tuple[int, ...] = ()
    cross_validation: dict | None = None
    undetermined: tuple[dict, ...] = ()
    pose_noise: tuple[float, float] | None = None
    timings_s: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)
    world_to_base: tuple[np.ndarray, np.ndarray] | None = None
    frame: dict = dataclasses.field(default_factory=lambda: frame_report(None, None))
    sessions: dict | None = None
    checks: dict | None = None
    _prediction: tuple | None = dataclasses.field(default=None, repr=False, compare=False)

    @functools.cached_property
    def predicted(self) -> dict | None:
        """Predicted verification error at the measured leg commands of the rows used (mean
        and 95 % bound, position m, orientation rad; `predicted_pose_error` at the measured
        poses), computed on first access; None when `calibrate(..., predict=False)`."""
        if self._prediction is None:
            return None
        commands, rotation, translation = self._prediction
        cov = self.covariance if self.full_covariance is None else self.full_covariance
        out = predicted_pose_error(self.geometry, cov, commands,
                                   poses=(rotation, translation))  # fmt: skip
        g = (self.checks or {}).get("goodness") or {}
        return {**out, "scaled_by": float(g.get("scaled_by", 1.0)),
                "reliable": reliable(self.checks)}  # fmt: skip

    @property
    def std(self) -> np.ndarray:
        """`(6, n)` standard deviations of each leg's `[b, p, Δl]` (metres) and, with the
        scale model, `s` (dimensionless)."""
        return np.sqrt(np.diagonal(self.covariance, axis1=-2, axis2=-1))

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Names of the columns of `std` and `covariance`."""
        return PARAMETER_NAMES[: self.covariance.shape[-1]]

    def observability(self, problem: str | None = None) -> dict[str, np.ndarray]:
        """O1-O4 per leg (see `calibration.uncertainty.observability`) of the identification
        Jacobian of `problem` ("joint" or "per-leg"; default: this calibration's method)."""
        d = self.diagnostics
        if problem == "per-leg" and self.method != "per-leg":
            if self.per_leg_diagnostics is None:
                raise ValueError("the per-leg problem was not solved for this calibration")
            d = self.per_leg_diagnostics
        elif problem not in (None, self.method):
            raise ValueError(f"no {problem!r} problem in a {self.method} calibration")
        return {k: np.asarray(v) for k, v in observability(d.singular_values).items()}

    def problems(self) -> list[str]:
        """One line per leg whose identification is not trustworthy (empty when all good):
        rank-deficient (naming the parameters the data cannot determine) or not
        converged."""
        d = jax.tree.map(np.asarray, self.diagnostics)
        n = d.singular_values.shape[-1]
        named = {u["leg"]: u for u in self.undetermined if u["severity"] == "undetermined"}
        lines = []
        for i in range(6):
            if d.rank[i] < n or i + 1 in named:
                u = named.get(i + 1)
                what = (
                    f"the data cannot determine {', '.join(u['parameters'])}" if u else
                    "the identification Jacobian is rank-deficient"
                )  # fmt: skip
                hint = (
                    f"its readings vary by only {u['reading_spread_m']:.3g} m (std), too "
                    "little to tell the reading scale from the offset"
                    if u and "s" in u["parameters"] else
                    "the configurations must change the plate orientation, not only its "
                    "position (eq. 13)"
                )  # fmt: skip
                lines.append(
                    f"leg {i + 1}: {what} (rank-deficient: rank {min(d.rank[i], n - 1)} of "
                    f"{n}, condition number {d.condition_number[i]:.3g}); {hint}"
                )
            elif not d.converged[i]:
                lines.append(
                    f"leg {i + 1}: identification did not converge in {d.iterations[i]} "
                    f"iterations (cost {d.cost[i]:.3g})"
                )
        if not all(d.converged):
            lines.append(stopped_text(self.checks))
        return lines

    def warnings(self) -> list[str]:
        """Lines on what the calibration could not do well though it succeeded: poorly
        determined parameters, suspected outliers left in the fit."""
        lines = []
        for u in self.undetermined:
            if u["severity"] == "poorly determined":
                extra = (
                    f"; its readings vary by {u['reading_spread_m']:.3g} m (std)"
                    if "s" in u["parameters"] else ""
                )  # fmt: skip
                lines.append(
                    f"leg {u['leg']}: {', '.join(u['parameters'])} poorly determined (std up "
                    f"to {u['max_std']:.3g}x its limit of 1 mm or 1e-3 for a scale; "
                    f"equilibrated singular value ratio {u['ratio']:.2g}){extra}"
                )
        if self.outliers:
            lines.append(
                f"{len(self.outliers)} suspected outlier rows are in the fit: the "
                "covariance and the predicted pose error assume they are not outliers"
            )
        return lines


@dataclasses.dataclass(frozen=True)
class CalibrationBatch:
    """Result of `calibrate_batch`: B calibrations, each field with a leading `(B,)`.

    Attributes:
        geometry: the identified geometries (every field `(B, ...)`).
        diagnostics: `LegDiagnostics` of the final solve, fields `(B, 6)` (or `(B, 6, n)`).
        method: "joint" or "per-leg".
        covariance: `(B, 6, n, n)` each leg's parameter covariance (as `Calibration`'s).
        start: `(B, 6)` the start each kept solution came from ("nominal", "lift",
            "per-leg").
        chi_square: `(B, 6)` normalised chi-square when a device noise was given, else None.

    Conventions:
        - Frame: As `Calibration`: {B} (the measurements' frame) for `b_i`, {P} for `p_i`.
        - Units: Metres; m^2 for covariances; scales dimensionless.
        - Shape: Every field of `Calibration`'s shape with a leading `(B,)`.
        - Paper: Problem 3, eq. (7)-(9) for the per-leg stage; batching beyond the paper.
    """

    geometry: Geometry
    diagnostics: LegDiagnostics
    method: str
    covariance: np.ndarray
    start: np.ndarray
    chi_square: np.ndarray | None = None

    def __len__(self) -> int:
        return self.covariance.shape[0]

    @property
    def std(self) -> np.ndarray:
        """`(B, 6, n)` standard deviations of each leg's parameters."""
        return np.sqrt(np.diagonal(self.covariance, axis1=-2, axis2=-1))

    @property
    def failed(self) -> np.ndarray:
        """`(B, 6)` legs whose identification did not converge or is rank-deficient."""
        d = self.diagnostics
        n = np.asarray(d.singular_values).shape[-1]
        return ~np.asarray(d.converged) | (np.asarray(d.rank) < n)

    def problems(self) -> list[str]:
        """One line per data set with failed legs (empty when all good)."""
        d = self.diagnostics
        n = np.asarray(d.singular_values).shape[-1]
        lines = []
        for b in np.flatnonzero(self.failed.any(axis=1)):
            legs = []
            for i in np.flatnonzero(self.failed[b]):
                rank = int(np.asarray(d.rank)[b, i])
                legs.append(f"leg {i + 1} " + (f"rank-deficient (rank {rank} of {n})"
                            if rank < n else "did not converge"))  # fmt: skip
            lines.append(f"data set {b}: " + "; ".join(legs))
        return lines
