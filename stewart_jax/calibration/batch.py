"""`calibrate_batch`: many data sets of one shape calibrated in one vmapped program (Monte
Carlo studies, bootstraps)."""

import functools

import jax
import numpy as np

from ..campaign.measurement import MIN_CONFIGURATIONS, Measurements
from ..model.geometry import Geometry, as_float64, from_joint_parameters, joint_parameters
from .kernel import _check_counts, _fit_kernel, _kernel_inputs, _stages
from .results import CalibrationBatch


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
