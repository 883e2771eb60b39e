"""A small Levenberg-Marquardt core with fixed shapes: the one solver every identification
in the package uses. Single instance; batch it with `jax.vmap` (over legs, over trials), or
run many problems whose solves differ in length through `levenberg_marquardt_pool`.

Why our own: the problems are tiny (6-7 unknowns, tens of residuals) and come in batches
of six legs times thousands of trials; a fixed-shape loop with a small dense solve vmaps
cleanly. jaxopt is unmaintained (and was measured 8-50x slower under vmap); optimistix
and scipy are benchmark baselines, not dependencies.
"""

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

from .linalg import spd_solve, tall_svd

LOSSES = ("linear", "huber", "soft-l1", "cauchy")


def robust_loss(loss: str, z: Array) -> tuple[Array, Array]:
    """`(ρ(z), ρ'(z))` of a robust loss at `z = (r / f)^2` (scipy's definitions, so the
    robust cost is `0.5 f^2 Σ ρ(z)`):

    - `linear`: `ρ = z` (ordinary least squares);
    - `huber`: `ρ = z` for `z <= 1`, else `2 sqrt(z) - 1`;
    - `soft-l1`: `ρ = 2 (sqrt(1 + z) - 1)`;
    - `cauchy`: `ρ = log(1 + z)`.

    `ρ'(z)` is the iteratively-reweighted-least-squares weight of a residual (1 for an inlier
    of every loss at z -> 0, falling for outliers: huber and soft-l1 as `1/|r|`, cauchy as
    `1/r^2`)."""
    if loss == "linear":
        return z, jnp.ones_like(z)
    if loss == "huber":
        root = jnp.sqrt(jnp.maximum(z, 1.0))
        return jnp.where(z <= 1.0, z, 2.0 * root - 1.0), jnp.where(z <= 1.0, 1.0, 1.0 / root)
    if loss == "soft-l1":
        root = jnp.sqrt(1.0 + z)
        return 2.0 * (root - 1.0), 1.0 / root
    if loss == "cauchy":
        return jnp.log1p(z), 1.0 / (1.0 + z)
    raise ValueError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")


def robust_weights(loss: str, residuals: Array, f_scale: Array) -> Array:
    """IRLS weights `ρ'((r / f)^2)` of `residuals` for `loss` with soft margin `f_scale`
    (same unit as the residuals, scalar or per residual)."""
    return robust_loss(loss, (residuals / f_scale) ** 2)[1]


def _min_norm_step(jac, r, weight, lam, rank_rtol):
    """The Levenberg step `-(JᵀWJ + λ s_1² I)⁺ JᵀWr` on the directions of `W^½ J` whose
    singular value is at least `rank_rtol s_1` (zero on the others): the minimum-norm
    damped step. NaN (a rejected step) for a non-finite Jacobian; LAPACK never sees one."""
    root = jnp.sqrt(weight)
    wj, wr = root[:, None] * jac, root * r
    finite = jnp.all(jnp.isfinite(wj)) & jnp.all(jnp.isfinite(wr))
    sv, vt, utr = tall_svd(jnp.where(finite, wj, 0.0), jnp.where(finite, wr, 0.0))
    keep = sv > rank_rtol * sv[0]
    coef = jnp.where(keep, sv * utr, 0.0)
    coef = coef / (sv**2 + lam * sv[0] ** 2 + jnp.finfo(sv.dtype).tiny)
    return jnp.where(finite, -(vt.T @ coef), jnp.nan)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LMResult:
    """Outcome of `levenberg_marquardt` (a pytree; batched fields gain leading dims).

    Attributes:
        value: `(n,)` the final parameters.
        iterations: number of LM iterations taken (accepted and rejected steps).
        converged: the step-size or gradient test was met before `max_iterations`.
        cost: `0.5 * ||r(value)||^2`, or for a robust loss `0.5 Σ f^2 ρ((r / f)^2)`.
        history: `(max_iterations + 1, n)` parameters after each iteration (row 0 is `x0`;
            rows past `iterations` repeat the final value), or `None` unless requested.
        aux: what a `linearisation` computed besides the residuals and Jacobian, at `value`
            (None without one).

    Conventions:
        - Frame: The parameters' own (per-leg: {B} and {P} joint coordinates).
        - Units: The parameters' own (metres for the identifications); `cost` in the residuals' unit
          squared.
        - Shape: `value (n,)`, `history (max_iterations + 1, n)`; batched results add leading dims.
        - Paper: Section 4.2's Gauss-Newton iteration on eq. (10)-(13), damped: Levenberg-Marquardt.
    """

    value: Array
    iterations: Array
    converged: Array
    cost: Array
    history: Array | None = None
    aux: object = None


def _lm_loop(fn, jacobian, linearisation, loss, max_iterations, xtol, ftol, gtol,
             initial_damping, record_history, solver, rank_rtol, n):  # fmt: skip
    """`levenberg_marquardt`'s loop for one instance of `n` unknowns, as
    `(init(x0, args, f_scale) -> state, cond(state), body(state, args, f_scale) -> state,
    finish(state) -> LMResult)`: the while loop of one solve, or of each slot of a pool
    (`levenberg_marquardt_pool`)."""
    if solver not in ("cholesky", "min-norm"):
        raise ValueError(f"unknown solver {solver!r}; expected 'cholesky' or 'min-norm'")

    def linearise(x, args, f_scale):
        aux = ()
        if linearisation is not None:
            r, jac, aux = linearisation(x, args)
        elif jacobian is None:  # residuals and Jacobian from one forward-mode pass
            jac, r = jax.jacfwd(lambda v: (fn(v, args),) * 2, has_aux=True)(x)
        else:
            r, jac = fn(x, args), jacobian(x, args)
        if loss == "linear":
            return r, jac, 0.5 * jnp.dot(r, r), jnp.ones_like(r), aux
        rho, weight = robust_loss(loss, (r / f_scale) ** 2)
        return r, jac, 0.5 * jnp.sum(f_scale**2 * rho), weight, aux

    # The residuals are evaluated in one place only, inside the loop: its first trip (`first`,
    # not an iteration) linearises at x0, so `fn` and its Jacobian are compiled once, not
    # twice (a program half the size; the arithmetic is the same).
    def init(x0, args, f_scale):
        r0, _, _, _, aux0 = jax.eval_shape(linearise, x0, args, f_scale)
        history0 = (jnp.broadcast_to(x0, (max_iterations + 1, n)) if record_history
                    else jnp.zeros((0, n)))  # fmt: skip
        # Every entry of the state is made from `x0` (an exact 0 selected over it, NaN or not),
        # so that under `vmap` the whole carry is batched from the start: the while loop's
        # batching rule then batches its body once, not once more for each entry that the body
        # makes batched (at each vmap level; most of a vmapped LM's tracing time).
        zero = jnp.where(True, jnp.zeros((), x0.dtype), x0[0])
        state0 = dict(
            first=zero == 0,
            x=x0,
            r=jnp.zeros(r0.shape, x0.dtype) + zero,
            jac=jnp.zeros(r0.shape + (n,), x0.dtype) + zero,
            cost=jnp.asarray(jnp.inf, x0.dtype) + zero,
            weight=jnp.ones(r0.shape, x0.dtype) + zero,
            aux=jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype) + zero.astype(a.dtype), aux0),
            lam=jnp.asarray(initial_damping, x0.dtype) + zero,
            nu=jnp.asarray(2.0, x0.dtype) + zero,
            it=jnp.where(zero == 0, 0, 0),  # weakly typed, as a Python 0
            done=zero != 0,
            converged=zero != 0,
            history=history0,
        )
        return state0

    def cond(s):
        return s["first"] | ((s["it"] < max_iterations) & ~s["done"])

    def body(s, args, f_scale):
        x, r, jac, cost, lam, nu = s["x"], s["r"], s["jac"], s["cost"], s["lam"], s["nu"]
        wjac = jac if loss == "linear" else jac * s["weight"][:, None]
        if solver == "cholesky":
            # JᵀWJ and JᵀWr as broadcast sums (not matmuls): elementwise under vmap.
            a = jnp.sum(wjac[:, :, None] * jac[:, None, :], axis=0)
            g = jnp.sum(wjac * r[:, None], axis=0)
            d = jnp.diag(a)
            d = d + 1e-12 * jnp.max(d) + jnp.finfo(x.dtype).tiny
            step = -spd_solve(a + lam * jnp.diag(d), g)
        else:
            a, g = wjac.T @ jac, wjac.T @ r
            step = _min_norm_step(jac, r, s["weight"], lam, rank_rtol)
        first = s["first"]
        x_new = jnp.where(first, x, x + step)
        r_new, jac_new, cost_new, weight_new, aux_new = linearise(x_new, args, f_scale)
        predicted = -(jnp.sum(step * g) + 0.5 * jnp.sum(step * jnp.sum(a * step, axis=1)))
        rho = (cost - cost_new) / jnp.where(predicted > 0, predicted, jnp.inf)
        small_step = jnp.linalg.norm(step) <= xtol * (jnp.linalg.norm(x) + xtol)
        # Near a non-zero-residual optimum the cost change of a step drops below the
        # rounding of the cost itself; the model's predicted reduction does not.
        small_gain = predicted <= ftol * cost
        grad_small = jnp.max(jnp.abs(g)) <= gtol
        conv = ((small_step | small_gain) & (lam <= 1.0)) | grad_small
        # In the terminal regime (predicted gain below 1e-8 of the cost, near-Gauss-Newton
        # step) the quadratic model is exact to far below the rounding of the cost itself
        # (about 1e-12 relative for the centred residuals): a step whose cost looks higher
        # by rounding alone is still accepted, so the solve goes on to the minimiser
        # instead of stalling 1e-9 m short of it.
        terminal = (predicted <= 1e-8 * cost) & (lam <= 1.0)
        accept = jnp.isfinite(cost_new) & (
            (cost_new <= cost) | (terminal & (cost_new <= cost * (1.0 + 1e-10)))
        )
        # A terminal step that the cost cannot resolve (rejected by rounding alone) means
        # the iterate is at the rounding floor of the cost: converged, not stalled.
        conv = conv | (terminal & ~accept & jnp.isfinite(cost_new))
        lam_new = jnp.where(
            accept,
            lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * jnp.clip(rho, 0.0, 1.0) - 1.0) ** 3),
            lam * nu,
        )
        nu_new = jnp.where(accept, 2.0, 2.0 * nu)
        pick = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        x_out = pick(x_new, x)
        it = s["it"] + 1
        stalled = ~jnp.isfinite(lam_new) | (lam_new > 1e30)
        history = s["history"]
        if record_history:
            rows = jnp.arange(max_iterations + 1)[:, None]
            history = jnp.where(rows >= it, x_out, history)
        new = dict(
            first=jnp.asarray(False),
            x=x_out,
            r=pick(r_new, r),
            jac=pick(jac_new, jac),
            cost=pick(cost_new, cost),
            weight=pick(weight_new, s["weight"]),
            aux=jax.tree.map(pick, aux_new, s["aux"]),
            lam=lam_new,
            nu=nu_new,
            it=it,
            done=conv | stalled,
            converged=conv,
            history=history,
        )
        start = s | dict(first=jnp.asarray(False), r=r_new, jac=jac_new, cost=cost_new,
                         weight=weight_new, aux=aux_new)  # fmt: skip
        return jax.tree.map(lambda a, b: jnp.where(first, a, b), start, new)

    def finish(s):
        return LMResult(
            value=s["x"],
            iterations=s["it"],
            converged=s["converged"],
            cost=s["cost"],
            history=s["history"] if record_history else None,
            aux=s["aux"] if linearisation is not None else None,
        )

    return init, cond, body, finish


@functools.partial(
    jax.jit,
    static_argnames=(
        "fn", "jacobian", "linearisation", "loss", "max_iterations", "xtol", "gtol",
        "record_history", "solver", "rank_rtol",
    ),
    inline=True,
)  # fmt: skip
def levenberg_marquardt(
    fn: Callable[[Array, object], Array],
    x0: Array,
    args: object = None,
    *,
    jacobian: Callable[[Array, object], Array] | None = None,
    linearisation: Callable[[Array, object], tuple[Array, Array, object]] | None = None,
    loss: str = "linear",
    f_scale: Array | float = 1.0,
    max_iterations: int = 50,
    xtol: float = 1e-12,
    ftol: float = 1e-18,
    gtol: float = 0.0,
    initial_damping: float = 1e-6,
    record_history: bool = False,
    solver: str = "cholesky",
    rank_rtol: float = 1e-8,
) -> LMResult:
    """Minimise `0.5 * ||fn(x, args)||^2` (or a robust `0.5 Σ f^2 ρ((r / f)^2)`) by
    Levenberg-Marquardt.

    The Jacobian is `jax.jacfwd(fn)` unless `jacobian` is given. Each step solves
    `(JᵀJ + λ D) δ = -Jᵀr` with Marquardt's scaling `D = diag(JᵀJ)` (plus a tiny floor so
    rank-deficient problems stay solvable); λ follows Nielsen's update (shrink on good steps,
    double-and-grow on bad). The normal equations are formed and solved (unrolled Cholesky)
    elementwise, so a vmapped batch of small problems runs as vectorised loops; a damped
    matrix that is not numerically positive definite gives a non-finite step, which is
    rejected like any bad step (λ grows).

    Robust losses (`loss`, see `robust_loss`) by iteratively reweighted least squares inside
    the same loop: each step weights the normal equations by `ρ'((r / f)^2)` at the current
    iterate, `(JᵀWJ + λ D) δ = -JᵀWr` (`JᵀWr` is the exact gradient of the robust cost), and
    accepts a step by the robust cost itself.

    Convergence (`converged`), tested on each proposed step while the damping is moderate
    (λ <= 1, so the step is close to Gauss-Newton and not just damped small): the step is
    small, `||δ|| <= xtol (||x|| + xtol)`, or the model's predicted cost reduction is at
    most `ftol * cost`; or the step is terminal (predicted reduction at most 1e-8 of the
    cost) yet rejected, i.e. the cost can no longer resolve it; or else `||Jᵀr||_inf <= gtol`.
    A step is accepted when the cost does not increase (up to 1e-10 relative rounding for
    a terminal step).

    Args:
        fn: residual function `fn(x, args) -> (m,)`; must be hashable (a module-level
            function) since it is a static argument.
        jacobian: optional `jacobian(x, args) -> (m, n)`, the Jacobian of `fn` (hashable, as
            `fn`); a fast path for when an analytic form beats `jax.jacfwd(fn)`.
        linearisation: optional `linearisation(x, args) -> (r (m,), jac (m, n), aux)`, the
            residuals and their Jacobian from one evaluation (hashable, as `fn`), plus any
            pytree `aux` computed on the way; the result's `aux` is the one at `value`.
            When given, `fn` only names the problem (it is not called).
        x0: `(n,)` start.
        args: pytree of data passed to `fn`.
        max_iterations: iteration limit; fixed shapes make the loop vmap-friendly.
        xtol: relative step tolerance, as above.
        ftol: relative predicted-reduction tolerance, as above; an array may be passed
            (traced: one program for any tolerance).
        gtol: gradient tolerance `||Jᵀr||_inf`, as above (0: not used).
        initial_damping: λ at the start, relative to `diag(JᵀJ)`.
        record_history: store the iterate after every iteration (for convergence plots).
        loss: `"linear"` (least squares, the default) or a robust loss of `LOSSES`.
        f_scale: the robust loss's soft margin between inlier and outlier residuals, in the
            residuals' unit; a scalar or one per residual `(m,)`.
        solver: `"cholesky"` (default): Marquardt's scaling and the unrolled Cholesky solve
            above, for the small per-leg problems (the code grows as n^3). `"min-norm"`: for
            larger problems with a gauge freedom (n up to ~100): Levenberg damping `(JᵀWJ +
            λ μ I) δ = -JᵀWr` (μ the largest eigenvalue of JᵀWJ), solved through the SVD of
            `W^½ J` with the directions of singular value below `rank_rtol` times the largest
            dropped: each step is the minimum-norm step in the units of `x`, so directions
            the residuals cannot see (a frame gauge) keep their start values.
        rank_rtol: the relative singular value below which `"min-norm"` drops a direction.

    Conventions:
        - Frame: The parameters' own.
        - Units: The residuals' and parameters' own.
        - Shape: `x0 (n,)`, `fn(x, args) -> (m,)`.
        - Paper: Section 4.2's Gauss-Newton iteration, damped (Levenberg-Marquardt).
    """
    init, cond, body, finish = _lm_loop(
        fn, jacobian, linearisation, loss, max_iterations, xtol, ftol, gtol, initial_damping,
        record_history, solver, rank_rtol, x0.shape[0],
    )  # fmt: skip
    s = jax.lax.while_loop(cond, lambda s: body(s, args, f_scale), init(x0, args, f_scale))
    return finish(s)


@functools.partial(
    jax.jit,
    static_argnames=(
        "fn", "pool", "jacobian", "linearisation", "loss", "max_iterations", "xtol", "gtol",
        "record_history", "solver", "rank_rtol",
    ),
    inline=True,
)  # fmt: skip
def levenberg_marquardt_pool(
    fn: Callable[[Array, object], Array],
    x0: Array,
    args: object = None,
    *,
    pool: int,
    jacobian: Callable[[Array, object], Array] | None = None,
    linearisation: Callable[[Array, object], tuple[Array, Array, object]] | None = None,
    loss: str = "linear",
    f_scale: Array | float = 1.0,
    max_iterations: int = 50,
    xtol: float = 1e-12,
    ftol: float = 1e-18,
    gtol: float = 0.0,
    initial_damping: float = 1e-6,
    record_history: bool = False,
    solver: str = "cholesky",
    rank_rtol: float = 1e-8,
) -> LMResult:
    """`levenberg_marquardt` of N independent problems, `x0 (N, n)` and `args` (and an array
    `f_scale`) with a leading `(N,)`, each solve ending at its own end: `pool` slots iterate
    at once, and a slot whose solve is done takes the next one. Each solve takes the same
    steps as it would alone (`levenberg_marquardt`'s loop, slot by slot), so the results are
    `jax.vmap(levenberg_marquardt)`'s to rounding (see `pool`); a batch costs its solves'
    own iterations instead of its slowest solve's for every solve (the Monte Carlo study's
    identification: 5.5 iterations a solve on average, the slowest 30). Worth it where the
    solves' iterations differ widely; where all take about as many, the vmapped loop is as
    fast.

    Args:
        fn, jacobian, linearisation, loss, max_iterations, xtol, ftol, gtol,
        initial_damping, record_history, solver, rank_rtol: as `levenberg_marquardt`'s,
            for every problem.
        x0: `(N, n)` the problems' starts.
        args: pytree of the problems' data, every leaf with a leading `(N,)`.
        pool: slots iterating at once; N <= pool problems run as the vmapped loop itself.
            XLA vectorises each program in its own way, so a solve's last bits may depend
            on the pool's size (the study's 1024 slots gave the vmapped loop's bits).
        f_scale: the robust loss's soft margin: a scalar, or `(N,)` or `(N, m)` per problem.
    Returns:
        `LMResult` with a leading `(N,)` on every field.

    Conventions:
        - Frame: The parameters' own.
        - Units: The residuals' and parameters' own.
        - Shape: `x0 (N, n)`, `args` leaves `(N, ...)` -> `LMResult` fields `(N, ...)`.
        - Paper: Section 4.2's Gauss-Newton iteration, damped, for many problems at once.
    """
    if pool < 1:
        raise ValueError(f"pool must be at least 1 slot, got {pool}")
    if x0.ndim != 2:
        raise ValueError(f"x0 must be (N, n): one start a problem, got shape {x0.shape}")
    total = x0.shape[0]
    scale = jnp.asarray(f_scale, x0.dtype)
    scale = jnp.broadcast_to(scale, (total,)) if scale.ndim == 0 else scale
    for name, leaf in [("f_scale", scale), *((f"args{jax.tree_util.keystr(k)}", a) for k, a
                                             in jax.tree_util.tree_flatten_with_path(args)[0])]:
        if jnp.ndim(leaf) < 1 or jnp.shape(leaf)[0] != total:
            raise ValueError(f"{name} must have a leading axis of the {total} problems, got "
                             f"shape {jnp.shape(leaf)}")  # fmt: skip
    options = dict(jacobian=jacobian, linearisation=linearisation, loss=loss,
                   max_iterations=max_iterations, xtol=xtol, ftol=ftol, gtol=gtol,
                   initial_damping=initial_damping, record_history=record_history,
                   solver=solver, rank_rtol=rank_rtol)  # fmt: skip
    if total <= pool:  # one batch: the vmapped loop itself (a pool of N slots gains nothing)
        return jax.vmap(lambda x, a, f: levenberg_marquardt(fn, x, a, f_scale=f, **options))(
            x0, args, scale)
    init, cond, body, finish = _lm_loop(fn, n=x0.shape[-1], **options)
    inputs = (x0, args, scale)
    init, cond, body, finish = map(jax.vmap, (init, cond, body, finish))

    def fetch(i):  # the inputs of problems i (clipped to the last)
        return jax.tree.map(lambda a: a[jnp.minimum(i, total - 1)], inputs)

    def select(where, new, old):  # slot-wise
        return jax.tree.map(lambda a, b: jnp.where(
            where.reshape(where.shape + (1,) * (a.ndim - 1)), a, b), new, old)  # fmt: skip

    def pool_body(c):
        idx, nxt, s, out = c
        # a solve whose loop would stop here ends: its result written, its slot refilled
        # (a fresh state's loop never stops before its first trip: `first`)
        end = (idx < total) & ~cond(s)
        at = jnp.where(end, idx, total)  # out of range: dropped
        out = jax.tree.map(lambda o, v: o.at[at].set(v, mode="drop"), out, finish(s))
        new = nxt + jnp.cumsum(end) - 1
        idx = jnp.where(end, jnp.minimum(new, total), idx)
        nxt = nxt + jnp.sum(end)
        x0_slot, args_slot, scale_slot = fetch(idx)  # (a gather: cheaper than carrying them)
        s = select(end, init(x0_slot, args_slot, scale_slot), s)
        # every slot steps (those past the last problem too, never written again)
        return idx, nxt, body(s, args_slot, scale_slot), out

    idx = jnp.arange(pool)
    s = init(*fetch(idx))
    out = jax.tree.map(lambda a: jnp.zeros((total,) + a.shape[1:], a.dtype), finish(s))
    c = jax.lax.while_loop(lambda c: jnp.any(c[0] < total), pool_body,
                           (idx, jnp.asarray(pool), s, out))
    return c[-1]
