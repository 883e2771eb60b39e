"""The calibration kernel: every start's LM solve of the per-leg and joint stages, vmapped,
and the choice per leg of the converged solution of least cost (`fit_rows`, `_fit`).

One jitted program per method and shape (`_fit_kernel`, nested by `fit_rows`,
`calibrate_batch` and the studies; `_fit_once` is its top-level, one-shot-compiled form);
the counts a data set must have (`_check_counts`), the rows laid out for the kernel
(`_kernel_inputs`, padded to `padded_size`), and the parameters the data cannot determine
(`_undetermined`, from the equilibrated SVD of the final Jacobian).
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..campaign.measurement import (
    MIN_CONFIGURATIONS,
    MIN_JOINT_CONFIGURATIONS,
    MIN_SCALE_CONFIGURATIONS,
    Measurements,
)
from ..model.geometry import PARAMETER_NAMES, Geometry, from_joint_parameters, joint_parameters
from ..numerics.batching import padded_size
from ..numerics.cache import ONE_SHOT
from ..numerics.linalg import after, plain_and_equilibrated_svd
from ..numerics.lm import robust_weights
from ..numerics.store import stored_jit
from .joint import identify_joint
from .lift import MIN_JOINT_LIFT, MIN_PER_LEG_LIFT, joint_lift, per_leg_lift
from .outliers import default_f_scale
from .per_leg import (
    LegDiagnostics,
    identify_legs,
    leg_jacobian,
    leg_residuals,
    squared_leg_lengths,
    with_singular_values,
)
from .uncertainty import covariance, covariance_from_svd

LIFT_CONDITION_LIMIT = 1e8  # a lift worse conditioned than this is not used as a start
# Parameters are named undetermined when the column-equilibrated Jacobian has a singular value
# below UNDETERMINED_RTOL of its largest, poorly determined below POORLY_DETERMINED_RTOL.
# (A normal joint campaign's equilibrated ratio is 1e-4-1e-2.) Also poorly determined: a
# standard deviation above POORLY_DETERMINED_STD (lengths m, the reading scale s).
UNDETERMINED_RTOL = 1e-8
POORLY_DETERMINED_RTOL = 1e-6
POORLY_DETERMINED_STD = {"m": 1e-3, "s": 1e-3}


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


def _with_lift(starts, lift, allowed=True):
    """Starts `(k, 6, n)` and their validity `(k,)` with the closed-form `lift = (x,
    condition)` appended (valid when finite, conditioned better than `LIFT_CONDITION_LIMIT`
    and `allowed`, a traced flag: the data's counts; an invalid lift runs from the first
    start instead, or zeros, and is never picked)."""
    x, cond = lift
    ok = jnp.all(jnp.isfinite(x)) & (jnp.max(cond) < LIFT_CONDITION_LIMIT) & allowed
    fallback = starts[0] if starts else jnp.zeros_like(x)
    cond = jnp.where(allowed, cond, jnp.nan)  # a lift the data rule out: not used
    return starts + [jnp.where(ok, x, fallback)], [True] * len(starts) + [ok], cond


def _robust_margin(loss, residuals, used, f_scale_m):
    """The robust loss's margin per leg: given, or `default_f_scale` of the least-squares
    residuals `(N, 6)` (NaN where a method does not use an entry)."""
    if f_scale_m is not None:
        return jnp.broadcast_to(f_scale_m, (6,))
    return default_f_scale(loss, residuals, used)


def _per_leg_stage(nominal_x, groups, lift, loss, f_scale_m, max_iterations, full,
                   lift_ok=True):  # fmt: skip
    """The per-leg problem from the nominal and/or the lift (least squares), then, with a
    robust `loss`, a refit from that solution; `full` adds the covariance and the
    equilibrated SVD of the Jacobian. Returns a dict of arrays.

    The starts' solves compute no singular values: the kept solution's Jacobian is
    decomposed once, after them (one QR and one SVD call), and every LAPACK call of the
    stage follows the one before it (`after`), so that XLA:CPU never runs two at once."""
    rot, trans, mask, fixed = groups
    starts = [] if nominal_x is None else [nominal_x[:, :6]]
    valid, cond = [True] * len(starts), jnp.full(6, jnp.nan)
    if lift:
        starts, valid, cond = _with_lift(starts, jax.vmap(per_leg_lift)(rot, trans, mask),
                                         lift_ok)  # fmt: skip
    valid = jnp.stack([jnp.asarray(v) for v in valid])

    def solve(x0, f, loss):
        return identify_legs(x0, rot, trans, mask, fixed, max_iterations, loss=loss,
                             f_scale_m=f, singular_values=False)  # fmt: skip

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
    jac = jax.vmap(lambda x, r, t, m: leg_jacobian(x, (r, t, m)))(x, rot, trans, mask)
    if full:  # the equilibrated SVD is not needed when the estimate only starts the joint
        (sv, _), out["svd"] = plain_and_equilibrated_svd(jac)
        out["covariance"] = _per_leg_covariance(after(x, sv), rot, trans, weights)
    else:
        sv = jnp.linalg.svd(jac, compute_uv=False)
    out.update(x=jnp.concatenate([x, offsets[:, None]], axis=-1),
               diagnostics=with_singular_values(diag, sv))  # fmt: skip
    return out


def _joint_stage(start, rows, noise, lift, leg_scale, loss, f_scale_m, max_iterations,
                 lift_ok=True, before=()):  # fmt: skip
    """The joint problem from `start` (the per-leg solution or the nominal) and/or the
    lift; with `leg_scale` extended by the reading scale from the geometric solution; with a
    robust `loss` refitted from the least-squares solution. Returns a dict of arrays.

    As in `_per_leg_stage`, only the kept solution is decomposed (one QR, one SVD call, the
    covariance from it), and the stage's LAPACK calls (the lift's, then that one) wait for
    `before`: the per-leg stage's outputs, its last LAPACK call among them."""
    rot, trans, cmds, mask = rows
    starts = [] if start is None else [start]
    valid, cond = [True] * len(starts), jnp.full(6, jnp.nan)
    if lift:
        starts, valid, cond = _with_lift(
            starts, jax.vmap(lambda c: joint_lift(after(rot, before), trans, c, mask),
                             in_axes=1)(cmds),
            lift_ok,
        )  # fmt: skip
    valid = jnp.stack([jnp.asarray(v) for v in valid])

    def solve(x0, f, loss):
        return identify_joint(x0, rot, trans, cmds, mask, noise, max_iterations, loss=loss,
                              f_scale_m=f, singular_values=False)  # fmt: skip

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
    plain, equilibrated = plain_and_equilibrated_svd(after(jac, (before, result, x)))
    result.update(
        x=x,
        diagnostics=with_singular_values(diag, plain[0]),
        covariance=jax.vmap(
            lambda s, vt, r: covariance_from_svd(s, vt, r, count, noise is not None)
        )(*plain, res),
        svd=equilibrated,
    )
    if noise is not None:
        result["chi_square"] = diag.cost / (count - x.shape[-1])
    return result


_KERNEL_STATIC = ("method", "leg_scale", "loss", "max_iterations", "per_leg", "lifts")


@functools.partial(jax.jit, static_argnames=_KERNEL_STATIC)
def _fit_kernel(nominal_x, groups, rows, noise, f_scale_m, enabled=None, *, method, leg_scale,
                loss, max_iterations, per_leg, lifts):  # fmt: skip
    """One compiled computation for a calibration's whole fit: the per-leg stage (when
    `per_leg`), then, for the joint method, the joint stage from its solution. `lifts`:
    (per-leg, joint) whether the closed-form starts are compiled in. `enabled`: optional
    traced `(3,)` booleans, what the data's counts allow of what is compiled in (the
    per-leg stage as the joint method's start, the per-leg lift, the joint lift): a stage
    or start they rule out runs but is never picked (the joint method then starts from the
    nominal), so campaigns of one bucket share one program whatever their groups' sizes."""
    ok = jnp.ones(3, bool) if enabled is None else enabled
    out = {}
    if per_leg:
        out["per_leg"] = _per_leg_stage(
            nominal_x, groups, lifts[0], loss if method == "per-leg" else "linear",
            f_scale_m, max_iterations, full=method == "per-leg", lift_ok=ok[1],
        )  # fmt: skip
        out["per_leg"]["no_start"] = out["per_leg"]["no_start"] & ok[0]
    if method == "joint":
        nominal_start = None if nominal_x is None else nominal_x.at[:, 6].set(0.0)
        if per_leg and nominal_x is not None:
            start = jnp.where(ok[0], out["per_leg"]["x"], nominal_start)
        elif per_leg:
            start = out["per_leg"]["x"]
        else:
            start = nominal_start
        out["joint"] = _joint_stage(start, rows, noise, lifts[1], leg_scale, loss, f_scale_m,
                                    max_iterations, lift_ok=ok[2],
                                    before=jax.tree.leaves(out))  # fmt: skip
    return out


# the same fit as one top-level program of its own (`calibrate`), compiled for a few runs
# (`cache.ONE_SHOT`); `_fit_kernel` is the form that nests in other programs (a nested jit
# takes no compiler options)
_fit_once = stored_jit(_fit_kernel.__wrapped__, static_argnames=_KERNEL_STATIC,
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


def _bucket_stages(method, have_nominal, per_leg, group_size, rows_size):
    """The stages compiled in for a bucket (`_fit_kernel`'s static `per_leg, lifts`): all
    that any campaign of its group size and row count may use, whatever its groups' own
    sizes (what the data allow is traced, `enabled`). Without a nominal the per-leg stage
    is the data's own choice (it then starts the joint method alone)."""
    lifts = (group_size >= MIN_PER_LEG_LIFT, rows_size >= MIN_JOINT_LIFT)
    if method == "per-leg" or not have_nominal:
        return per_leg, lifts
    return group_size >= MIN_CONFIGURATIONS, lifts


def _fit(nominal, measurements, method, pose_noise, max_iterations, leg_scale, loss,
         f_scale_m, used, as_start=False):  # fmt: skip
    """Identify from the `used` rows: one kernel call, one transfer back. `as_start`: the
    joint solution only starts another fit (the output-error method's): where the bucket
    compiles the joint lift in and there is a nominal, the joint stage starts from those
    two alone, without the per-leg stage (the per-leg solution is one more start of the
    joint problem; its program is most of the kernel's compile), and the groups are not
    passed: campaigns of one row bucket share the start whatever their groups' sizes."""
    counts = _check_counts(measurements, method, leg_scale, used)
    per_leg, lifts, names = _stages(method, nominal is not None, counts.min(), int(used.sum()))
    groups, rows, _ = _kernel_inputs(measurements, used)
    # the group bucket (0 for free poses: no group, no per-leg stage compiled in)
    group_bucket = groups[2].shape[-1] if counts.max() > 0 else 0
    static_per_leg, static_lifts = _bucket_stages(method, nominal is not None, per_leg,
                                                  group_bucket, rows[3].shape[-1])
    if as_start and method == "joint" and nominal is not None and static_lifts[1]:
        per_leg = static_per_leg = False
        lifts, static_lifts = (False, lifts[1]), (False, static_lifts[1])
        names = ["nominal", "lift"]
        groups = None  # not in the program: its key is the rows' bucket alone
    enabled = np.array([per_leg, lifts[0], lifts[1]])
    nominal_x = None if nominal is None else np.asarray(joint_parameters(nominal))
    noise = None if pose_noise is None else np.asarray(pose_noise, np.float64)
    f = None if f_scale_m is None else np.float64(f_scale_m)
    out = jax.device_get(_fit_once(
        nominal_x, groups, rows, noise, f, enabled, method=method, leg_scale=leg_scale,
        loss=loss, max_iterations=max_iterations, per_leg=static_per_leg, lifts=static_lifts,
    ))  # fmt: skip
    if not per_leg:  # compiled in for the bucket, not used by these data
        out.pop("per_leg", None)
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
