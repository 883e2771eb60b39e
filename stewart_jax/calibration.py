"""`calibrate`: the identification methods, their starting points and their uncertainty.

- `method="per-leg"`: the paper's method (eqs. 7-10): each leg's fixed-leg group gives
  `b_i, p_i`, then `Δl_i` by eq. (9).
- `method="joint"` (default): every configuration constrains every leg (`joint.py`),
  7 parameters a leg, started from the per-leg estimates.

Starts: the nominal (when given) and, where the data allow, the closed-form lift (`lift.py`,
no nominal needed). LM runs from every available start at once and keeps, per leg, the
converged solution of least cost, so a far-off or missing nominal does no harm.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .geometry import (
    Geometry,
    as_float64,
    from_joint_parameters,
    joint_parameters,
    leg_parameters,
)
from .identification import (
    MIN_CONFIGURATIONS,
    MIN_JOINT_CONFIGURATIONS,
    LegDiagnostics,
    group_by_leg,
    identify_legs,
    leg_residuals,
    squared_leg_lengths,
)
from .joint import identify_joint
from .lift import MIN_JOINT_LIFT, MIN_PER_LEG_LIFT, joint_lift, per_leg_lift
from .measurement import Measurements
from .uncertainty import chi_square_bounds, covariance, observability, predicted_pose_error

METHODS = ("joint", "per-leg")
LIFT_CONDITION_LIMIT = 1e8  # a lift worse conditioned than this is not used as a start


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Result of `calibrate`.

    Attributes:
        geometry: the identified geometry.
        diagnostics: per-leg `LegDiagnostics` of the final solve (cost: eq. (7) for
            per-leg, sum of squared (weighted) length residuals for joint).
        method: "per-leg" or "joint".
        covariance: `(6, 7, 7)` covariance of each leg's `[b, p, Δl]` (m^2).
        start: per leg, the start the kept solution came from ("nominal", "lift",
            "per-leg").
        lift_condition: `(6,)` condition number of the closed-form lift (NaN if not used).
        chi_square: `(6,)` normalised chi-square of the weighted residuals when a device
            noise was given, else None; `chi_square_bounds` its 99 % consistent range.
        predicted: predicted verification error at the measured leg commands (mean and
            95 % bound, position m, orientation rad).
        per_leg_diagnostics: the per-leg problem's diagnostics when it was solved (also as
            the joint method's start), for its observability.
    """

    geometry: Geometry
    diagnostics: LegDiagnostics
    method: str
    covariance: np.ndarray
    start: tuple[str, ...]
    lift_condition: np.ndarray
    chi_square: np.ndarray | None = None
    chi_square_bounds: tuple[float, float] | None = None
    predicted: dict | None = None
    per_leg_diagnostics: LegDiagnostics | None = None

    @property
    def std(self) -> np.ndarray:
        """`(6, 7)` standard deviations of each leg's `[b, p, Δl]`, metres."""
        return np.sqrt(np.diagonal(self.covariance, axis1=-2, axis2=-1))

    def observability(self, problem: str | None = None) -> dict[str, np.ndarray]:
        """O1-O4 per leg (see `uncertainty.observability`) of the identification Jacobian
        of `problem` ("joint" or "per-leg"; default: this calibration's method)."""
        d = self.diagnostics
        if problem == "per-leg" and self.method != "per-leg":
            if self.per_leg_diagnostics is None:
                raise ValueError("the per-leg problem was not solved for this calibration")
            d = self.per_leg_diagnostics
        elif problem not in (None, self.method):
            raise ValueError(f"no {problem!r} problem in a {self.method} calibration")
        return {k: np.asarray(v) for k, v in observability(d.singular_values).items()}

    def problems(self) -> list[str]:
        """One line per leg whose identification is not trustworthy (empty when all good)."""
        d = jax.tree.map(np.asarray, self.diagnostics)
        n = d.singular_values.shape[-1]
        lines = []
        for i in range(6):
            if d.rank[i] < n:
                lines.append(
                    f"leg {i + 1}: identification Jacobian is rank-deficient (rank "
                    f"{d.rank[i]} of {n}, condition number {d.condition_number[i]:.3g}); the "
                    "configurations must change the plate orientation, not only its position "
                    "(eq. 13)"
                )
            elif not d.converged[i]:
                lines.append(
                    f"leg {i + 1}: identification did not converge in {d.iterations[i]} "
                    f"iterations (cost {d.cost[i]:.3g})"
                )
        return lines


def _best(costs, converged):
    """Index (per leg) of the start to keep: among converged starts (all, if none
    converged), the first whose cost is within 1e-9 (relative) of the least, so that starts
    reaching the same minimum are ranked by their order, not by rounding."""
    costs = np.where(np.isfinite(costs), costs, np.inf)
    eligible = np.where(converged.any(axis=0), converged, True)
    c = np.where(eligible, costs, np.inf)
    least = c.min(axis=0)
    near = c <= least * (1 + 1e-9) + 1e-300
    return np.argmax(near, axis=0)


def _take(tree, index):
    return jax.tree.map(lambda a: np.asarray(a)[index, np.arange(6)], tree)


@jax.jit
def _per_leg_covariance(x, rot, trans, mask):
    """`(6, 7, 7)` covariance of each leg's `[b, p, Δl]` for the per-leg method: `[b, p]` from
    the centred residual (m - 1 independent rows); `Δl` (eq. 9: mean leg length minus the
    reading) by linear propagation plus the spread of the leg lengths over the group."""

    def one(x, rot, trans, mask):
        count = jnp.sum(mask)
        data = (rot, trans, mask)
        c6 = covariance(
            jax.jacfwd(leg_residuals)(x, data), leg_residuals(x, data), count - 1, False
        )
        w = mask / count

        def mean_length(xx):
            return w @ jnp.sqrt(squared_leg_lengths(xx, rot, trans))

        g = jax.grad(mean_length)(x)
        lengths = jnp.sqrt(squared_leg_lengths(x, rot, trans))
        var_l = jnp.sum(w * (lengths - w @ lengths) ** 2) * count / jnp.maximum(count - 1, 1)
        cov = jnp.zeros((7, 7)).at[:6, :6].set(c6)
        cov = cov.at[:6, 6].set(c6 @ g).at[6, :6].set(c6 @ g)
        return cov.at[6, 6].set(g @ c6 @ g + var_l / count)

    return jax.vmap(one)(x, rot, trans, mask)


def _add_lift(starts, names, lift, needed):
    """Append the closed-form start `lift = (x, condition)` to `starts` when it exists and
    is well-posed; returns its condition numbers (NaN when not computed). Raises when no
    start is left: no nominal and too few configurations (`needed`) for the lift."""
    cond = np.full(6, np.nan)
    if lift is not None:
        x, cond = np.asarray(lift[0]), np.asarray(lift[1])
        if np.all(np.isfinite(x)) and cond.max() < LIFT_CONDITION_LIMIT:
            starts.append(x)
            names.append("lift")
    if not starts:
        raise ValueError(
            "no nominal geometry and too few configurations for a closed-form start: it "
            f"needs {needed} without a nominal"
        )
    return cond


# One compiled computation per step (an eager `vmap` would dispatch, and at a cold start
# compile, every primitive on its own).
_per_leg_lifts = jax.jit(jax.vmap(per_leg_lift))


@functools.partial(jax.jit, static_argnames=("max_iterations",))
def _per_leg_from_starts(starts, rot, trans, mask, fixed, max_iterations):
    solve = lambda x0: identify_legs(x0, rot, trans, mask, fixed, max_iterations)  # noqa: E731
    return jax.vmap(solve)(starts)


@jax.jit
def _joint_lifts(rot, trans, cmds, mask):
    return jax.vmap(lambda c: joint_lift(rot, trans, c, mask), in_axes=1)(cmds)


@functools.partial(jax.jit, static_argnames=("max_iterations",))
def _joint_from_starts(starts, rot, trans, cmds, mask, noise, max_iterations):
    solve = lambda x0: identify_joint(x0, rot, trans, cmds, mask, noise, max_iterations)  # noqa: E731
    return jax.vmap(solve)(starts)


@functools.partial(jax.jit, static_argnames=("known_noise",))
def _joint_covariances(jac, res, known_noise):
    n = jac.shape[1]
    return jax.vmap(lambda j, r: covariance(j, r, n, known_noise))(jac, res)


def _per_leg(nominal, measurements, max_iterations, with_covariance=True):
    rot, trans, mask, fixed = group_by_leg(measurements)
    counts = mask.sum(axis=1)
    starts, names = [], []
    if nominal is not None:
        starts.append(np.asarray(leg_parameters(nominal)))
        names.append("nominal")
    lift = _per_leg_lifts(rot, trans, mask) if counts.min() >= MIN_PER_LEG_LIFT else None
    lift_cond = _add_lift(
        starts, names, lift, f"{MIN_PER_LEG_LIFT} configurations in every leg group"
    )
    x, offsets, diag = _per_leg_from_starts(
        np.stack(starts), rot, trans, mask, fixed, max_iterations
    )
    pick = _best(np.asarray(diag.cost), np.asarray(diag.converged))
    x, offsets, diag = _take((x, offsets, diag), pick)
    cov = None  # not needed when the estimate only starts the joint method
    if with_covariance:
        cov = np.asarray(_per_leg_covariance(jnp.asarray(x), rot, trans, mask))
    geometry = Geometry(base=x[:, :3], plate=x[:, 3:], offsets=offsets)
    return geometry, diag, cov, tuple(names[k] for k in pick), lift_cond


def _joint(nominal, measurements, per_leg, pose_noise, max_iterations):
    rot = np.asarray(measurements.rotation, np.float64)
    trans = np.asarray(measurements.translation, np.float64)
    cmds = np.asarray(measurements.commands, np.float64)
    n = rot.shape[0]
    mask = np.ones(n)
    starts, names = [], []
    if per_leg is not None:
        starts.append(np.asarray(joint_parameters(per_leg)))
        names.append("per-leg")
    elif nominal is not None:
        starts.append(np.concatenate([leg_parameters(nominal), np.zeros((6, 1))], 1))
        names.append("nominal")
    lift = None
    if n >= MIN_JOINT_LIFT:
        lift = _joint_lifts(rot, trans, cmds, mask)
    lift_cond = _add_lift(starts, names, lift, f"{MIN_JOINT_LIFT} configurations")
    noise = None if pose_noise is None else np.asarray(pose_noise, np.float64)
    x, diag, jac, res = _joint_from_starts(
        np.stack(starts), rot, trans, cmds, mask, noise, max_iterations
    )
    pick = _best(np.asarray(diag.cost), np.asarray(diag.converged))
    x, diag, jac, res = _take((x, diag, jac, res), pick)
    cov = np.asarray(_joint_covariances(jac, res, noise is not None))
    geometry = from_joint_parameters(x)
    chi2 = None if noise is None else np.asarray(diag.cost) / (n - 7)
    return geometry, diag, cov, tuple(names[k] for k in pick), lift_cond, chi2


def calibrate(
    nominal: Geometry | None,
    measurements: Measurements,
    *,
    method: str = "joint",
    pose_noise: tuple[float, float] | None = None,
    max_iterations: int = 100,
    predict: bool = True,
) -> Calibration:
    """Identify the platform's parameters from measured configurations (problem 3).

    Args:
        nominal: starting geometry, or None to start from the closed-form lift only (needs
            16 configurations in every leg group for per-leg, 17 rows for joint).
        measurements: the measured configurations; `fixed_leg` 0 rows (free configurations)
            are used by the joint method only.
        method: "joint" (default) or "per-leg" (the paper's).
        pose_noise: the device's pose noise `(σ_rot rad, σ_pos m)`, standard deviations per
            axis (a uniform U[-a, a] has σ = a / sqrt(3)); the joint method then weights each
            residual by its propagated variance and reports a normalised chi-square.
        max_iterations: LM iteration limit per leg.
        predict: compute the predicted verification error at the measured commands.
    Returns:
        `Calibration`; see `Calibration.problems()` for rank-deficient or non-converged legs.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    nominal = None if nominal is None else as_float64(nominal)
    fixed = np.asarray(measurements.fixed_leg)
    counts = np.array([np.sum(fixed == i + 1) for i in range(6)])
    groups_ok = counts.min() >= MIN_CONFIGURATIONS
    if method == "per-leg" and not groups_ok:
        leg = int(np.argmin(counts))
        raise ValueError(
            f"leg {leg + 1}: {counts[leg]} configurations with this leg fixed; at least "
            f"{MIN_CONFIGURATIONS} are needed (Lemma 1)"
        )
    if method == "joint" and fixed.shape[0] < MIN_JOINT_CONFIGURATIONS:
        raise ValueError(
            f"{fixed.shape[0]} configurations; the joint method needs at least "
            f"{MIN_JOINT_CONFIGURATIONS}"
        )
    chi2 = bounds = None
    per_leg = None
    if groups_ok and (nominal is not None or counts.min() >= MIN_PER_LEG_LIFT):
        per_leg = _per_leg(nominal, measurements, max_iterations, method == "per-leg")
    if method == "per-leg":
        geometry, diag, cov, start, lift_cond = per_leg
    else:
        geometry, diag, cov, start, lift_cond, chi2 = _joint(
            nominal, measurements, None if per_leg is None else per_leg[0], pose_noise,
            max_iterations,
        )  # fmt: skip
        if chi2 is not None:
            bounds = chi_square_bounds(fixed.shape[0] - 7)
    predicted = None
    if predict:
        predicted = predicted_pose_error(  # at the measured poses: any frame, no FK solve
            geometry, cov, measurements.commands,
            poses=(measurements.rotation, measurements.translation),
        )  # fmt: skip
    return Calibration(
        geometry=geometry,
        diagnostics=diag,
        method=method,
        covariance=cov,
        start=start,
        lift_condition=lift_cond,
        chi_square=chi2,
        chi_square_bounds=bounds,
        predicted=predicted,
        per_leg_diagnostics=None if per_leg is None else per_leg[1],
    )
