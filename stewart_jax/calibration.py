"""`calibrate`: the identification methods, their starting points and their uncertainty.

- `method="per-leg"`: the paper's method (eqs. 7-10): each leg's fixed-leg group gives
  `b_i, p_i`, then `Δl_i` by eq. (9).
- `method="joint"` (default): every configuration constrains every leg (`joint.py`),
  7 parameters a leg (8 with `leg_scale`: the reading scale `s_i`), started from the
  per-leg estimates.

Starts: the nominal (when given) and, where the data allow, the closed-form lift (`lift.py`,
no nominal needed). LM runs from every available start at once and keeps, per leg, the
converged solution of least cost, so a far-off or missing nominal does no harm.

Real data (beyond the paper): a robust loss (`loss`, IRLS inside the LM core) refits from
the least-squares solution with a soft margin from the residuals' robust scale; after every
fit, rows whose leg residual exceeds `outlier_threshold` robust standard deviations are
named, and `reject_outliers` refits without them (at most 10 % of the rows). The
covariance, the predicted pose error and the diagnostics use the rows actually used, with
the final robust weights. `folds` adds a k-fold cross-validated leg residual, the measure
`compare_models` uses to tell whether the data support the reading-scale model.
"""

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from .cache import ONE_SHOT
from .frames import estimate_world_to_base, frame_report, to_base
from .geometry import (
    PARAMETER_NAMES,
    Geometry,
    as_float64,
    from_joint_parameters,
    joint_parameters,
    leg_parameters,
)
from .identification import (
    LegDiagnostics,
    group_by_leg,
    group_rows,
    identify_legs,
    leg_jacobian,
    leg_residuals,
    squared_leg_lengths,
)
from .joint import identify_joint
from .lift import MIN_JOINT_LIFT, MIN_PER_LEG_LIFT, joint_lift, per_leg_lift
from .lm import LOSSES, robust_weights
from .measurement import (
    MIN_CONFIGURATIONS,
    MIN_JOINT_CONFIGURATIONS,
    MIN_SCALE_CONFIGURATIONS,
    DistanceMeasurements,
    DistanceSetup,
    Measurements,
)
from .outliers import (
    MAX_REJECT_FRACTION,
    default_f_scale,
    find_outliers,
    robust_std,
    row_scores,
)
from .output_error import OutputErrorCalibration, calibrate_output_error
from .uncertainty import chi_square_bounds, covariance, observability, predicted_pose_error

METHODS = ("joint", "per-leg", "output-error")
LIFT_CONDITION_LIMIT = 1e8  # a lift worse conditioned than this is not used as a start
# Parameters are named undetermined when the column-equilibrated Jacobian has a singular value
# below UNDETERMINED_RTOL of its largest, poorly determined below POORLY_DETERMINED_RTOL.
# (A normal joint campaign's equilibrated ratio is 1e-4-1e-2.) Also poorly determined: a
# standard deviation above POORLY_DETERMINED_STD (lengths m, the reading scale s).
UNDETERMINED_RTOL = 1e-8
POORLY_DETERMINED_RTOL = 1e-6
POORLY_DETERMINED_STD = {"m": 1e-3, "s": 1e-3}
SCALE_SUPPORT_GAIN = 0.05  # the scale model must lower the CV residual by 5 % to be preferred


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
        frame: the frames of the calibration (`frames.frame_report`).
        timings_s: wall-clock seconds of the stages `calibrate` ran ("fit", "outlier
            refits", "cross-validation").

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
    _prediction: tuple | None = dataclasses.field(default=None, repr=False, compare=False)

    @functools.cached_property
    def predicted(self) -> dict | None:
        """Predicted verification error at the measured leg commands of the rows used (mean
        and 95 % bound, position m, orientation rad; `predicted_pose_error` at the measured
        poses), computed on first access; None when `calibrate(..., predict=False)`."""
        if self._prediction is None:
            return None
        commands, rotation, translation = self._prediction
        return predicted_pose_error(self.geometry, self.covariance, commands,
                                    poses=(rotation, translation))  # fmt: skip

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


def padded_size(n: int) -> int:
    """The row count a kernel is compiled for: `n` rounded up to one of four sizes per
    octave (8, 10, 12, 14, 16, 20, ..., 96, 112, 128, 160, ...; at most 25 % padding, mask
    0). Campaigns of nearby sizes share one compiled computation, in memory and in the
    persistent compilation cache."""
    if n <= 8:
        return 8
    step = 2 ** (int(np.log2(n)) - 2)
    return -(-n // step) * step


def _best(costs, converged, valid):
    """Index (per leg) of the start to keep among the `valid` starts: among converged
    starts (all valid ones, if none converged), the first whose cost is within 1e-9
    (relative) of the least, so that starts reaching the same minimum are ranked by their
    order, not by rounding."""
    costs = jnp.where(jnp.isfinite(costs) & valid[:, None], costs, jnp.inf)
    converged = converged & valid[:, None]
    eligible = jnp.where(converged.any(axis=0), converged, valid[:, None])
    c = jnp.where(eligible, costs, jnp.inf)
    near = c <= c.min(axis=0) * (1 + 1e-9) + 1e-300
    return jnp.argmax(near, axis=0)


def _take(tree, index):
    return jax.tree.map(lambda a: a[index, jnp.arange(6)], tree)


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


def _with_lift(starts, lift):
    """Starts `(k, 6, n)` and their validity `(k,)` with the closed-form `lift = (x,
    condition)` appended (valid when finite and conditioned better than
    `LIFT_CONDITION_LIMIT`; an invalid lift runs from the first start instead, or zeros)."""
    x, cond = lift
    ok = jnp.all(jnp.isfinite(x)) & (jnp.max(cond) < LIFT_CONDITION_LIMIT)
    fallback = starts[0] if starts else jnp.zeros_like(x)
    return starts + [jnp.where(ok, x, fallback)], [True] * len(starts) + [ok], cond


def _equilibrated_svd(jac):
    """Singular values and right vectors `(6, n)`, `(6, n, n)` of each leg's Jacobian with
    unit-norm columns (masked rows are zero rows)."""
    norms = jnp.linalg.norm(jac, axis=-2, keepdims=True)
    _, s, vt = jnp.linalg.svd(jac / jnp.where(norms > 0, norms, 1.0), full_matrices=False)
    return s, vt


def _robust_margin(loss, residuals, used, f_scale_m):
    """The robust loss's margin per leg: given, or `default_f_scale` of the least-squares
    residuals `(N, 6)` (NaN where a method does not use an entry)."""
    if f_scale_m is not None:
        return jnp.broadcast_to(f_scale_m, (6,))
    return default_f_scale(loss, residuals, used)


def _per_leg_stage(nominal_x, groups, lift, loss, f_scale_m, max_iterations, full):
    """The per-leg problem from the nominal and/or the lift (least squares), then, with a
    robust `loss`, a refit from that solution; `full` adds the covariance and the
    equilibrated SVD of the Jacobian. Returns a dict of arrays."""
    rot, trans, mask, fixed = groups
    starts = [] if nominal_x is None else [nominal_x[:, :6]]
    valid, cond = [True] * len(starts), jnp.full(6, jnp.nan)
    if lift:
        starts, valid, cond = _with_lift(starts, jax.vmap(per_leg_lift)(rot, trans, mask))
    valid = jnp.stack([jnp.asarray(v) for v in valid])

    def solve(x0, f, loss):
        return identify_legs(x0, rot, trans, mask, fixed, max_iterations, loss=loss,
                             f_scale_m=f)  # fmt: skip

    x, offsets, diag = jax.vmap(lambda x0: solve(x0, 1.0, "linear"))(jnp.stack(starts))
    pick = _best(diag.cost, diag.converged, valid)
    x, offsets, diag = _take((x, offsets, diag), pick)
    out = {"pick": pick, "no_start": ~jnp.any(valid), "lift_condition": cond}
    weights = mask
    if loss != "linear":
        lengths = jnp.sqrt(jax.vmap(squared_leg_lengths)(x, rot, trans))
        r = jnp.where(mask > 0, lengths - (fixed + offsets[:, None]), jnp.nan)
        f = _robust_margin(loss, r.T, jnp.ones(r.shape[1], bool), f_scale_m)
        x, offsets, diag = solve(x, f, loss)
        lengths = jnp.sqrt(jax.vmap(squared_leg_lengths)(x, rot, trans))
        weights = mask * robust_weights(loss, lengths - (fixed + offsets[:, None]), f[:, None])
        out["f_scale"] = f
    out.update(x=jnp.concatenate([x, offsets[:, None]], axis=-1), diagnostics=diag)
    if full:  # not needed when the estimate only starts the joint method
        out["covariance"] = _per_leg_covariance(x, rot, trans, weights)
        jac = jax.vmap(lambda x, r, t, m: leg_jacobian(x, (r, t, m)))(x, rot, trans, mask)
        out["svd"] = _equilibrated_svd(jac)
    return out


def _joint_stage(start, rows, noise, lift, leg_scale, loss, f_scale_m, max_iterations):
    """The joint problem from `start` (the per-leg solution or the nominal) and/or the
    lift; with `leg_scale` extended by the reading scale from the geometric solution; with a
    robust `loss` refitted from the least-squares solution. Returns a dict of arrays."""
    rot, trans, cmds, mask = rows
    starts = [] if start is None else [start]
    valid, cond = [True] * len(starts), jnp.full(6, jnp.nan)
    if lift:
        starts, valid, cond = _with_lift(
            starts, jax.vmap(lambda c: joint_lift(rot, trans, c, mask), in_axes=1)(cmds)
        )
    valid = jnp.stack([jnp.asarray(v) for v in valid])

    def solve(x0, f, loss):
        return identify_joint(x0, rot, trans, cmds, mask, noise, max_iterations, loss=loss,
                              f_scale_m=f)  # fmt: skip

    out = jax.vmap(lambda x0: solve(x0, 1.0, "linear"))(jnp.stack(starts))
    pick = _best(out[1].cost, out[1].converged, valid)
    x, diag, jac, res, metres = _take(out, pick)
    if leg_scale:  # from the geometric solution at zero scale error: a small extension of it
        # (from the other starts, the scale model has far, unphysical minima, e.g. s = -2)
        x, diag, jac, res, metres = solve(jnp.pad(x, ((0, 0), (0, 1))), 1.0, "linear")
    result = {"pick": pick, "no_start": ~jnp.any(valid), "lift_condition": cond}
    if loss != "linear":
        f = _robust_margin(loss, jnp.where(mask[:, None] > 0, metres.T, jnp.nan), mask > 0,
                           f_scale_m)  # fmt: skip
        x, diag, jac, res, _ = solve(x, f, loss)
        result["f_scale"] = f
    count = jnp.sum(mask > 0)
    result.update(
        x=x,
        diagnostics=diag,
        covariance=jax.vmap(lambda j, r: covariance(j, r, count, noise is not None))(jac, res),
        svd=_equilibrated_svd(jac),
    )
    if noise is not None:
        result["chi_square"] = diag.cost / (count - x.shape[-1])
    return result


_KERNEL_STATIC = ("method", "leg_scale", "loss", "max_iterations", "per_leg", "lifts")


@functools.partial(jax.jit, static_argnames=_KERNEL_STATIC)
def _fit_kernel(nominal_x, groups, rows, noise, f_scale_m, *, method, leg_scale, loss,
                max_iterations, per_leg, lifts):  # fmt: skip
    """One compiled computation for a calibration's whole fit: the per-leg stage (when
    `per_leg`), then, for the joint method, the joint stage from its solution. `lifts`:
    (per-leg, joint) whether the closed-form starts are used."""
    out = {}
    if per_leg:
        out["per_leg"] = _per_leg_stage(
            nominal_x, groups, lifts[0], loss if method == "per-leg" else "linear",
            f_scale_m, max_iterations, full=method == "per-leg",
        )  # fmt: skip
    if method == "joint":
        if per_leg:
            start = out["per_leg"]["x"]
        elif nominal_x is not None:
            start = nominal_x.at[:, 6].set(0.0)
        else:
            start = None
        out["joint"] = _joint_stage(start, rows, noise, lifts[1], leg_scale, loss, f_scale_m,
                                    max_iterations)  # fmt: skip
    return out


# the same fit as one top-level program of its own (`calibrate`), compiled for a few runs
# (`cache.ONE_SHOT`); `_fit_kernel` is the form that nests in other programs (a nested jit
# takes no compiler options)
_fit_once = jax.jit(_fit_kernel.__wrapped__, static_argnames=_KERNEL_STATIC,
                    compiler_options=ONE_SHOT)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class RowLayout:
    """How a campaign's rows group by fixed leg, known before any data (a static plan of
    the kernel's inputs): `index (6, M)` the rows of each leg's group in order, padded with
    any row; `count (6,)` the group sizes. Hashable: it is a static argument."""

    rows: int
    index: tuple[tuple[int, ...], ...]
    count: tuple[int, ...]

    @classmethod
    def of(cls, fixed_leg) -> "RowLayout":
        """The layout of rows whose fixed legs are `fixed_leg (N,)` (1-6, 0 for none)."""
        fixed = np.asarray(fixed_leg)
        member = fixed[None, :] == np.arange(1, 7)[:, None]
        count = member.sum(axis=-1)
        size = max(1, int(count.max()))
        index = np.argsort(~member, axis=-1, kind="stable")[:, :size]
        return cls(int(fixed.shape[0]), tuple(map(tuple, index.tolist())),
                   tuple(int(c) for c in count))  # fmt: skip

    def stages(self, method: str, have_nominal: bool = True):
        """`_stages` for this layout: `(per_leg, lifts, start names)`."""
        return _stages(method, have_nominal, min(self.count), self.rows)

    def group_mask(self, used):
        """`(6, M)` each group's entries of the row mask `used (N,)` (0 past its size)."""
        index = jnp.asarray(self.index)
        slot = jnp.arange(index.shape[1]) < jnp.asarray(self.count)[:, None]
        return jnp.where(slot, used[index], jnp.zeros((), used.dtype))


def fit_rows(nominal_x, rotation, translation, commands, used, layout: RowLayout, *, method,
             leg_scale=False, pose_noise=None, max_iterations=100, stages=None):  # fmt: skip
    """`calibrate`'s least-squares fit as a traceable function (for studies inside `jit` and
    `vmap`): rows `rotation (N, 3, 3)`, `translation (N, 3)`, `commands (N, 6)` with the
    row mask `used (N,)` (unused rows must hold finite values), grouped as `layout` says.
    The stages `(per_leg, lifts)` follow the layout's full group sizes, as `calibrate` would
    choose them for a campaign with every row, unless `stages` is given. Returns `{"x": (6,
    n), "diagnostics", "no_start"}` of the final stage."""
    per_leg, lifts = stages or layout.stages(method, nominal_x is not None)[:2]
    index = jnp.asarray(layout.index)
    mask = layout.group_mask(used)
    fixed = jnp.take_along_axis(commands[index], jnp.arange(6)[:, None, None], axis=-1)[..., 0]
    groups = (rotation[index], translation[index], mask, fixed)
    rows = (rotation, translation, commands, used)
    noise = None if pose_noise is None else jnp.asarray(pose_noise, jnp.float64)
    out = _fit_kernel(nominal_x, groups, rows, noise, None, method=method, leg_scale=leg_scale,
                      loss="linear", max_iterations=max_iterations, per_leg=per_leg,
                      lifts=lifts)  # fmt: skip
    fit = out["joint" if method == "joint" else "per_leg"]
    no_start = jnp.any(jnp.stack([stage["no_start"] for stage in out.values()]))
    return {"x": fit["x"], "diagnostics": fit["diagnostics"], "no_start": no_start}


def _undetermined(svd, names, readings, cov):
    """Per leg, the parameters the data cannot determine or determine poorly, from the
    equilibrated Jacobian's SVD `(singular values (6, n), right vectors (6, n, n))`:

    - "undetermined": the dominant components of the right singular vectors whose singular
      value is below `UNDETERMINED_RTOL` of the largest (a rank deficiency, whatever the
      noise);
    - "poorly determined": the same below `POORLY_DETERMINED_RTOL`, and every parameter
      whose standard deviation exceeds `POORLY_DETERMINED_STD` (1 mm for lengths, 1e-3 for a
      reading scale).
    """
    out = []
    sv_all, vt_all = (np.asarray(a) for a in svd)
    std = np.sqrt(np.diagonal(np.asarray(cov), axis1=-2, axis2=-1))
    limit = np.array([POORLY_DETERMINED_STD["s" if k == "s" else "m"] for k in names])
    for i in range(6):
        ratio = sv_all[i] / sv_all[i, 0]
        weak = ratio < POORLY_DETERMINED_RTOL
        involved = std[i, : len(names)] > limit
        if weak.any():
            v = np.abs(vt_all[i][weak])
            involved |= np.any(v >= 0.3 * v.max(axis=1, keepdims=True), axis=0)
        if not involved.any():
            continue
        r = np.asarray(readings[i])
        out.append({
            "leg": i + 1,
            "parameters": [names[k] for k in np.flatnonzero(involved)],
            "severity": "undetermined" if ratio[-1] < UNDETERMINED_RTOL else "poorly determined",
            "ratio": float(ratio[-1]),
            "max_std": float(np.max(std[i, : len(names)] / limit)),
            "reading_spread_m": float(np.std(r)) if len(r) else 0.0,
        })  # fmt: skip
    return tuple(out)


def leg_residuals_m(geometry: Geometry, measurements: Measurements) -> np.ndarray:
    """`(N, 6)` leg residuals `||b_i - R_j p_i - t_j|| - ((1 + s_i) l_ij0 + Δl_i)` of every
    row and leg under `geometry`, metres (numpy)."""
    g = jax.tree.map(lambda a: np.asarray(a, np.float64), geometry)
    rot = np.asarray(measurements.rotation, np.float64)
    trans = np.asarray(measurements.translation, np.float64)
    cmds = np.asarray(measurements.commands, np.float64)
    v = g.base - np.einsum("nij,kj->nki", rot, g.plate) - trans[:, None, :]
    return np.linalg.norm(v, axis=-1) - ((1.0 + g.scale) * cmds + g.offsets)


def _method_residuals(method, geometry, measurements):
    """`leg_residuals_m` as the method sees them: per-leg uses only each group row's fixed
    leg (NaN elsewhere)."""
    r = leg_residuals_m(geometry, measurements)
    if method == "per-leg":
        fixed = np.asarray(measurements.fixed_leg)
        r = np.where(fixed[:, None] == np.arange(1, 7), r, np.nan)
    return r


@dataclasses.dataclass(frozen=True)
class _Fit:
    geometry: Geometry
    diagnostics: LegDiagnostics
    covariance: np.ndarray
    start: tuple[str, ...]
    lift_condition: np.ndarray
    f_scale_m: np.ndarray | None
    undetermined: tuple[dict, ...]
    chi_square: np.ndarray | None = None
    per_leg_diagnostics: LegDiagnostics | None = None


def _check_counts(measurements, method, leg_scale, used, note=""):
    fixed = np.asarray(measurements.fixed_leg)[used]
    counts = np.array([np.sum(fixed == i + 1) for i in range(6)])
    if method == "per-leg" and counts.min() < MIN_CONFIGURATIONS:
        leg = int(np.argmin(counts))
        raise ValueError(
            f"leg {leg + 1}: {counts[leg]} configurations with this leg fixed{note}; at least "
            f"{MIN_CONFIGURATIONS} are needed (Lemma 1)"
        )
    need = MIN_SCALE_CONFIGURATIONS if leg_scale else MIN_JOINT_CONFIGURATIONS
    if method == "joint" and fixed.shape[0] < need:
        raise ValueError(
            f"{fixed.shape[0]} configurations{note}; the joint method needs at least {need}"
            + (" with the reading scale (8 parameters a leg)" if leg_scale else "")
        )
    return counts


def _kernel_inputs(measurements, used):
    """The kernel's arrays for the `used` rows `(..., N)` of measurements with any leading
    (batch) dimensions, padded (mask 0) to `padded_size`: the fixed-leg groups `(rotation
    (..., 6, M, 3, 3), translation, mask (..., 6, M), fixed readings)` and every row
    `(rotation, translation, commands, mask)`, and the group sizes `(..., 6)`."""
    rot = np.asarray(measurements.rotation, np.float64)
    trans = np.asarray(measurements.translation, np.float64)
    cmds = np.asarray(measurements.commands, np.float64)
    n = rot.shape[-3]
    member = np.where(used, np.asarray(measurements.fixed_leg), 0)[..., None, :] == (
        np.arange(1, 7)[:, None])  # (..., 6, N)  # fmt: skip
    counts = member.sum(axis=-1)
    size = min(padded_size(int(counts.max())), n)
    # each group's rows first, in their order; the slots past its count hold other rows,
    # masked out
    idx = np.argsort(~member, axis=-1, kind="stable")[..., :size]
    mask = (np.arange(size) < counts[..., None]).astype(np.float64)

    def gather(a):  # (..., N, *f) -> (..., 6, size, *f)
        flat = idx.reshape(idx.shape[:-2] + (-1,))
        out = np.take_along_axis(a, flat.reshape(flat.shape + (1,) * (a.ndim - flat.ndim)),
                                 axis=flat.ndim - 1)  # fmt: skip
        return out.reshape(idx.shape + a.shape[idx.ndim - 1:])

    fixed_cmds = np.take_along_axis(np.swapaxes(cmds, -1, -2), idx, axis=-1)
    groups = (gather(rot), gather(trans), mask, fixed_cmds)
    rows_n = padded_size(n)

    def pad(a, fill):
        width = [(0, 0)] * a.ndim
        width[used.ndim - 1] = (0, rows_n - n)
        out = np.pad(a, width)
        if fill is not None:
            out[..., n:, :, :] = fill
        return out

    rows = (pad(rot, np.eye(3)), pad(trans, None), pad(cmds, None) + (
        np.arange(rows_n) >= n)[:, None], pad(used.astype(np.float64), None))  # fmt: skip
    return groups, rows, counts


def _stages(method, have_nominal, group_rows_min, rows):
    """What the kernel runs for a method given the data's size: `(per_leg, lifts, names)`:
    whether the per-leg stage runs (the per-leg method, or the joint method's start), whether
    the (per-leg, joint) closed-form lifts are used, and the names of the final stage's
    starts in order. Raises when there is no start: no nominal and too few rows for a
    lift."""
    per_leg = bool(group_rows_min >= MIN_CONFIGURATIONS and (
        have_nominal or group_rows_min >= MIN_PER_LEG_LIFT))  # fmt: skip
    lifts = (bool(group_rows_min >= MIN_PER_LEG_LIFT), rows >= MIN_JOINT_LIFT)
    if method == "per-leg" and not have_nominal and not lifts[0]:
        needed = f"{MIN_PER_LEG_LIFT} configurations in every leg group"
    elif method == "joint" and not per_leg and not have_nominal and not lifts[1]:
        needed = f"{MIN_JOINT_LIFT} configurations"
    else:
        needed = None
    if needed:
        raise ValueError("no nominal geometry and too few configurations for a closed-form "
                         f"start: it needs {needed} without a nominal")  # fmt: skip
    first = "per-leg" if method == "joint" and per_leg else "nominal"
    names = ([first] if per_leg and method == "joint" or have_nominal else []) + ["lift"]
    return per_leg, lifts, names


def _fit(nominal, measurements, method, pose_noise, max_iterations, leg_scale, loss,
         f_scale_m, used):  # fmt: skip
    """Identify from the `used` rows: one kernel call, one transfer back."""
    counts = _check_counts(measurements, method, leg_scale, used)
    per_leg, lifts, names = _stages(method, nominal is not None, counts.min(), int(used.sum()))
    groups, rows, _ = _kernel_inputs(measurements, used)
    nominal_x = None if nominal is None else np.asarray(joint_parameters(nominal))
    noise = None if pose_noise is None else np.asarray(pose_noise, np.float64)
    f = None if f_scale_m is None else np.float64(f_scale_m)
    out = jax.device_get(_fit_once(
        nominal_x, groups, rows, noise, f, method=method, leg_scale=leg_scale, loss=loss,
        max_iterations=max_iterations, per_leg=per_leg, lifts=lifts,
    ))  # fmt: skip
    fit = out["joint" if method == "joint" else "per_leg"]
    if any(stage["no_start"] for stage in out.values()):
        raise ValueError("no nominal geometry and the closed-form start is not usable "
                         "(ill-conditioned): give a nominal")  # fmt: skip
    # per-leg: [b, p] from the centred residual (Δl follows by eq. 9)
    n_par = fit["svd"][0].shape[-1]
    readings = [[]] * 6 if method == "per-leg" else np.asarray(
        measurements.commands)[used].T  # fmt: skip
    cov = fit["covariance"]
    undetermined = _undetermined(fit["svd"], PARAMETER_NAMES[:n_par], readings,
                                 cov[:, :n_par, :n_par])  # fmt: skip
    return _Fit(
        geometry=from_joint_parameters(fit["x"]),
        diagnostics=fit["diagnostics"],
        covariance=cov,
        start=tuple(names[k] for k in fit["pick"]),
        lift_condition=fit["lift_condition"],
        f_scale_m=fit.get("f_scale"),
        undetermined=undetermined,
        chi_square=fit.get("chi_square"),
        per_leg_diagnostics=out["per_leg"]["diagnostics"] if per_leg else None,
    )


@functools.partial(jax.jit, static_argnames=("loss", "max_iterations"),
                   compiler_options=ONE_SHOT)  # fmt: skip
def _per_leg_solves(starts, masks, rot, trans, fixed, f_scale, loss, max_iterations):
    """The per-leg solve from each start `(k, 6, 6)` with each row mask `(k, 6, M)` (the
    folds of a cross-validation)."""

    def solve(x0, mask):
        return identify_legs(x0, rot, trans, mask, fixed, max_iterations, loss=loss,
                             f_scale_m=f_scale)  # fmt: skip

    return jax.vmap(solve)(starts, masks)


@functools.partial(jax.jit, static_argnames=("loss", "max_iterations"),
                   compiler_options=ONE_SHOT)  # fmt: skip
def _joint_solves(starts, masks, rot, trans, cmds, noise, f_scale, loss, max_iterations):
    """The joint solve from each start `(k, 6, n)` with each row mask `(k, N)` (the folds of
    a cross-validation)."""

    def solve(x0, mask):
        return identify_joint(x0, rot, trans, cmds, mask, noise, max_iterations, loss=loss,
                              f_scale_m=f_scale)  # fmt: skip

    return jax.vmap(solve)(starts, masks)


def _subset(measurements: Measurements, rows: np.ndarray) -> Measurements:
    return jax.tree.map(lambda a: np.asarray(a)[rows], measurements)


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
) -> Calibration | OutputErrorCalibration:
    """Identify the platform's parameters from measured configurations (problem 3).

    Args:
        nominal: starting geometry, or None to start from the closed-form lift only (needs
            16 configurations in every leg group for per-leg, 17 rows for joint).
        measurements: the measured configurations; `fixed_leg` 0 rows (free configurations)
            are used by the joint method only.
        method: "joint" (default), "per-leg" (the paper's) or "output-error" (measured
            minus FK-predicted instrument readings, `output_error.py`: the method for target
            points of any number, distances and, as an alternative, full poses; it returns
            an `OutputErrorCalibration`).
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
        folds: k >= 2 adds a k-fold cross-validated RMS leg residual (rows dealt to folds
            in turn, row j to fold j mod k); 0 skips it (joint and per-leg).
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
    settings = dict(
        method=method, pose_noise=pose_noise, max_iterations=max_iterations, predict=predict,
        leg_scale=leg_scale, loss=loss, f_scale_m=f_scale_m,
        outlier_threshold=outlier_threshold, reject_outliers=reject_outliers, folds=folds,
        targets=targets, distance_setup=distance_setup, estimate_targets=estimate_targets,
    )  # fmt: skip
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
            nominal, measurements, lambda m: _calibrate(nominal, m, **first).geometry,
            targets=targets)  # fmt: skip
        source = "estimated"
    cal = _calibrate(nominal, to_base(measurements, world_to_base), **settings)
    if source is None:
        return cal
    transform = tuple(np.asarray(a, np.float64) for a in world_to_base)
    return dataclasses.replace(cal, world_to_base=transform,
                               frame=frame_report(source, transform))  # fmt: skip


def _equation_error_start(nominal, measurements, leg_scale, max_iterations):
    """The joint method's least-squares geometry from full poses, the output-error method's
    start (from a nominal centimetres off, the FK-based solve alone can stall), or None
    where the joint method cannot calibrate these rows."""
    try:
        cal = _calibrate(nominal, measurements, method="joint", pose_noise=None,
                         max_iterations=max_iterations, predict=False, leg_scale=leg_scale,
                         loss="linear", f_scale_m=None, outlier_threshold=5.0,
                         reject_outliers=False, folds=0, targets=None, distance_setup=None,
                         estimate_targets=False)  # fmt: skip
    except ValueError:
        return None
    ok = not cal.problems() and all(np.isfinite(np.asarray(a)).all()
                                    for a in jax.tree.leaves(cal.geometry))  # fmt: skip
    return cal.geometry if ok else None


def _calibrate(nominal, measurements, *, method, pose_noise, max_iterations, predict,
               leg_scale, loss, f_scale_m, outlier_threshold, reject_outliers, folds, targets,
               distance_setup, estimate_targets):
    """`calibrate` of measurements in {B}."""
    if method == "output-error":
        if folds:
            raise ValueError("folds: cross-validation is for the joint and per-leg methods")
        start = None
        if isinstance(measurements, Measurements) and nominal is not None:
            start = _equation_error_start(nominal, measurements, leg_scale, max_iterations)
        return calibrate_output_error(
            nominal, measurements, targets=targets, setup=distance_setup,
            estimate=estimate_targets, leg_scale=leg_scale,
            pose_noise=pose_noise, loss=loss, f_scale_m=f_scale_m,
            max_iterations=max_iterations, outlier_threshold=outlier_threshold,
            reject_outliers=reject_outliers, start=start,
        )  # fmt: skip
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
               f_scale_m, used)  # fmt: skip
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
                       loss, f_scale_m, used)  # fmt: skip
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
    return Calibration(
        geometry=fit.geometry,
        diagnostics=fit.diagnostics,
        method=method,
        covariance=fit.covariance,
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


@functools.partial(
    jax.jit,
    static_argnames=("method", "leg_scale", "loss", "max_iterations", "per_leg", "lifts"),
)
def _fit_batch(nominal_x, groups, rows, noise, f_scale_m, **static):
    return jax.vmap(lambda g, r: _fit_kernel(nominal_x, g, r, noise, f_scale_m, **static))(
        groups, rows
    )


def calibrate_batch(
    nominal: Geometry | None,
    measurements: Measurements,
    *,
    method: str = "joint",
    pose_noise: tuple[float, float] | None = None,
    max_iterations: int = 100,
    leg_scale: bool = False,
) -> CalibrationBatch:
    """Calibrate B data sets at once: `calibrate`'s fit (the same starts, per-leg and joint
    stages and covariance) vmapped over a leading batch dimension of `measurements` (every
    field `(B, N, ...)`: B campaigns of N rows each, e.g. `jax.tree.map(lambda *a:
    np.stack(a), *campaigns)`), one compiled computation and one transfer for the batch.

    For Monte Carlo studies, design checks and fleets of machines. Least squares on every
    row: no robust loss, outlier naming, cross-validation or predicted pose error (use
    `calibrate` on a data set that needs them). A data set whose legs failed is named by
    `CalibrationBatch.problems()`; the starts follow each data set's own data. With a
    nominal, the closed-form starts (lifts) run only for the data sets whose solve from the
    nominal did not converge on every leg (a second call on those; `calibrate` always
    tries both and keeps the better, which is the same minimum whenever the nominal's
    converges to it).

    Conventions:
        - Frame: As `calibrate`: {B} (the measurements' frame) and {P}.
        - Units: Metres; reading scales dimensionless.
        - Shape: `measurements` fields `(B, N, ...)`; results `(B, ...)`.
        - Paper: Problem 3, eq. (7)-(9) for the per-leg stage.
    """
    if method not in ("joint", "per-leg"):
        raise ValueError(f"method {method!r}: calibrate_batch runs the joint and per-leg "
                         "methods")  # fmt: skip
    if not isinstance(measurements, Measurements) or np.ndim(measurements.fixed_leg) != 2:
        raise ValueError("measurements: a Measurements with a leading batch dimension "
                         "(fixed_leg (B, N)) is needed")  # fmt: skip
    if leg_scale and method == "per-leg":
        raise ValueError("the per-leg method cannot identify the reading scale")
    nominal = None if nominal is None else as_float64(nominal)
    fixed = np.asarray(measurements.fixed_leg)
    used = np.ones(fixed.shape, bool)
    groups, rows, counts = _kernel_inputs(measurements, used)
    low = counts.min()
    if method == "per-leg" and low < MIN_CONFIGURATIONS:
        b, leg = np.unravel_index(np.argmin(counts), counts.shape)
        raise ValueError(f"data set {b}, leg {leg + 1}: {low} configurations with this leg "
                         f"fixed; at least {MIN_CONFIGURATIONS} are needed (Lemma 1)")  # fmt: skip
    if method == "joint":
        _check_counts(jax.tree.map(lambda a: a[0], measurements), method, leg_scale, used[0])
    per_leg, lifts, names = _stages(method, nominal is not None, low, fixed.shape[1])
    nominal_x = None if nominal is None else np.asarray(joint_parameters(nominal))
    noise = None if pose_noise is None else np.asarray(pose_noise, np.float64)
    fit_batch = functools.partial(
        _fit_batch, nominal_x, noise=noise, f_scale_m=None, method=method,
        leg_scale=leg_scale, loss="linear", max_iterations=max_iterations, per_leg=per_leg,
    )  # fmt: skip
    if nominal_x is None or not any(lifts):
        out = jax.device_get(fit_batch(groups, rows, lifts=lifts))
    else:  # the lifts only for the data sets whose nominal start did not converge
        out = jax.device_get(fit_batch(groups, rows, lifts=(False, False)))
        settled = np.all([np.all(stage["diagnostics"].converged, axis=-1)
                          & np.all(np.isfinite(stage["diagnostics"].cost), axis=-1)
                          for stage in out.values()], axis=0)  # fmt: skip
        redo = np.flatnonzero(~settled)
        if redo.size:  # padded to a power of two: few distinct compiled sizes
            take = np.resize(redo, 1 << int(np.ceil(np.log2(redo.size))))
            again = jax.device_get(fit_batch(*jax.tree.map(lambda a: a[take], (groups, rows)),
                                             lifts=lifts))  # fmt: skip

            def merge(first, second):
                first = np.array(first)
                first[redo] = second[: redo.size]
                return first

            out = jax.tree.map(merge, out, again)
    fit = out["joint" if method == "joint" else "per_leg"]
    no_start = np.any([stage["no_start"] for stage in out.values()], axis=0)
    if no_start.any():
        raise ValueError(f"data sets {', '.join(map(str, np.flatnonzero(no_start)))}: no "
                         "nominal geometry and the closed-form start is not usable "
                         "(ill-conditioned): give a nominal")  # fmt: skip
    return CalibrationBatch(
        geometry=from_joint_parameters(fit["x"]),
        diagnostics=fit["diagnostics"],
        method=method,
        covariance=fit["covariance"],
        start=np.array(names)[fit["pick"]],
        chi_square=fit.get("chi_square"),
    )


def cross_validate(
    geometry: Geometry,
    measurements: Measurements,
    used: np.ndarray,
    folds: int,
    *,
    method: str = "joint",
    pose_noise=None,
    max_iterations: int = 100,
    leg_scale: bool = False,
    loss: str = "linear",
    f_scale_m=None,
) -> dict:
    """k-fold cross-validated RMS leg residual of a calibration: the `used` rows are dealt
    to `folds` folds in turn; each fold's rows are predicted by the model fitted (from
    `geometry`) on the other folds' rows, and every leg residual of every held-out row
    (`leg_residuals_m`, metres) enters the RMS. Returns `{"folds", "rms_m",
    "per_leg_rms_m", "converged_folds"}`, or `{"folds", "skipped": why}` when a fold's
    training rows are too few for the model."""
    n = len(np.asarray(measurements.fixed_leg))
    fold_of = np.full(n, -1)
    fold_of[np.flatnonzero(used)] = np.arange(int(used.sum())) % folds
    train = np.stack([(fold_of >= 0) & (fold_of != k) for k in range(folds)])  # (k, N)
    f = 1.0 if f_scale_m is None else np.asarray(f_scale_m, np.float64)
    fixed = np.asarray(measurements.fixed_leg)
    if method == "per-leg":
        rows = group_rows(fixed)  # (6, M)
        masks = np.where(rows[None] >= 0, train[:, np.maximum(rows, 0)], False)
        low = masks.sum(axis=-1).min()
        if low < MIN_CONFIGURATIONS:
            return {"folds": folds, "skipped": f"a fold leaves a leg group {low} rows "
                    f"(at least {MIN_CONFIGURATIONS} needed)"}  # fmt: skip
        rot, trans, _, fixed_cmd = group_by_leg(measurements)
        x0 = np.asarray(leg_parameters(geometry))
        x, offsets, diag = _per_leg_solves(np.broadcast_to(x0, (folds,) + x0.shape),
                                           masks.astype(np.float64), rot, trans, fixed_cmd, f,
                                           loss, max_iterations)  # fmt: skip
        x = np.concatenate([np.asarray(x), np.asarray(offsets)[..., None]], axis=-1)
    else:
        need = MIN_SCALE_CONFIGURATIONS if leg_scale else MIN_JOINT_CONFIGURATIONS
        low = int(train.sum(axis=1).min())
        if low < need:
            return {"folds": folds, "skipped": f"a fold leaves {low} training rows "
                    f"(at least {need} needed)"}  # fmt: skip
        x0 = np.asarray(joint_parameters(geometry, leg_scale))
        noise = None if pose_noise is None else np.asarray(pose_noise, np.float64)
        x, diag = _joint_solves(np.broadcast_to(x0, (folds,) + x0.shape),
                                train.astype(np.float64),
                                np.asarray(measurements.rotation, np.float64),
                                np.asarray(measurements.translation, np.float64),
                                np.asarray(measurements.commands, np.float64), noise, f, loss,
                                max_iterations)[:2]  # fmt: skip
        x = np.asarray(x)
    held = []
    for k in range(folds):
        rows_k = np.flatnonzero(fold_of == k)
        held.append(leg_residuals_m(from_joint_parameters(x[k]), _subset(measurements, rows_k)))
    held = np.concatenate(held)
    return {
        "folds": folds,
        "rms_m": float(np.sqrt(np.mean(held**2))),
        "per_leg_rms_m": np.sqrt(np.mean(held**2, axis=0)).tolist(),
        "converged_folds": int(np.all(np.asarray(diag.converged), axis=-1).sum()),
    }


def compare_models(
    nominal: Geometry | None, measurements: Measurements, *, folds: int = 5, **kwargs
) -> dict:
    """Calibrate with the geometric model (7 parameters a leg) and the reading-scale model
    (8), joint method, each with a `folds`-fold cross-validated RMS leg residual, and say
    which the data support: the scale model when it lowers the cross-validated residual by
    at least `SCALE_SUPPORT_GAIN` (5 %), else the geometric model (fewer parameters).

    Returns `{"geometric": Calibration, "leg_scale": Calibration, "supported":
    "geometric" | "leg scale", "cv_rms_m": {...}, "verdict": one line}`; `kwargs` go to
    `calibrate` (method must be joint).

    Conventions:
        - Frame: As `calibrate`: {B} and {P}.
        - Units: Metres (`cv_rms_m`).
        - Shape: Scalars per model, `Calibration`s as `calibrate`'s.
        - Paper: Eq. (2) with and without the reading scale `s_i` (`l_i0 + Δl_i` vs `(1 + s_i) l_i0
          + Δl_i`).
    """
    kwargs = {k: v for k, v in kwargs.items() if k not in ("leg_scale", "folds")}
    if kwargs.get("method", "joint") != "joint":
        raise ValueError("comparing models needs the joint method (the per-leg method "
                         "cannot identify the reading scale)")  # fmt: skip
    cals = {
        name: calibrate(nominal, measurements, leg_scale=scale, folds=folds, **kwargs)
        for name, scale in (("geometric", False), ("leg_scale", True))
    }
    cv = {k: c.cross_validation.get("rms_m") for k, c in cals.items()}
    if cv["geometric"] is None or cv["leg_scale"] is None:
        why = cals["leg_scale"].cross_validation.get("skipped") or cals[
            "geometric"].cross_validation.get("skipped")  # fmt: skip
        raise ValueError(f"cannot compare the models by cross-validation: {why}")
    gain = 1.0 - cv["leg_scale"] / cv["geometric"]
    supported = "leg scale" if gain >= SCALE_SUPPORT_GAIN else "geometric"
    if supported == "leg scale":
        verdict = (f"the data support the leg-scale model: its cross-validated residual is "
                   f"{cv['geometric'] / cv['leg_scale']:.3g}x lower")  # fmt: skip
    else:
        verdict = (f"the data support the geometric model: the leg scale changes the "
                   f"cross-validated residual by {-100 * gain:+.1f} % (less than "
                   f"{100 * SCALE_SUPPORT_GAIN:.0f} % better)")  # fmt: skip
    return {**cals, "supported": supported, "cv_rms_m": cv, "verdict": verdict}
