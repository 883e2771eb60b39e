"""Gradient-based design of the measurement configurations (beyond the paper).

The paper leaves "the selection of optimal configurations" open. Here the design variables
are the commanded leg lengths of every calibration configuration; poses follow by forward
kinematics under the nominal geometry, with the gradient through the FK solve given by the
implicit function theorem (`implicit_forward_kinematics`: the Newton loop is never
differentiated). The objective is an observability index or the predicted post-calibration
error of the identification the plan will feed, and optax's Adam runs several vmapped random
restarts at once.

Plans:
- per-leg method: six fixed-leg groups of M configurations; group i holds leg i at one
  length (a design variable) and moves the other five.
- joint method: `6 M` free configurations (`fixed_leg` 0), six lengths each.

Constraints (see `feasible`): leg stroke (a box, by projection), ball-joint cone angles at
base and plate and the plate tilt (via the working mode of the FK), and FK solvability
(condition number of the FK Jacobian). Each is tightened by a margin, so that a real
platform, which differs from its nominal by millimetres, still reaches every planned
configuration. A log barrier keeps the iterates off the tightened boundary; within a chunk
of steps an update is cut back, block by block, to what stays feasible on the nominal to
first order in the margin (`_candidates_ok`: FK continued from the row's pose, its slacks
less the margin loss the row had where it is), and the move taken is checked with its own
robust slacks (`_verified`: a block with a row outside them tries the move at half the
step, and a per-leg group its rows' own moves, before it stays put); at each chunk's end
every row is checked as `feasible` checks it (FK from home on the robust platforms too),
and a block with a failing row goes back to its last checked state. Every plan a chunk
hands on, and so the result, is feasible."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from tqdm import tqdm

from ..model.geometry import Geometry, as_float64
from ..model.implicit import implicit_forward_kinematics
from ..model.kinematics import forward_kinematics
from ..numerics.cache import ONE_SHOT, SEVERAL_RUNS
from ..numerics.store import stored_jit
from .constraints import (
    DesignConstraints,
    _checked_rows,
    _robust_and_plain_slacks,
    _slacks,
    _valid_poses,
)
from .objectives import (
    OBJECTIVES,
    NoiseModel,
    Plan,
    _objectives,
    _scaled,
    noise_v,
    objective_values,
    padded_layout,
    plan_layout,
    verification_sensitivity,
)
from .sampling import _random_plans_of_keys, _two_keys, verification_commands


def _tie(commands, fixed_leg, mask):
    """Project onto the fixed-leg structure: within group i, column i is the group mean
    (over the plan's rows; padding rows, `mask` 0, are left as they are)."""
    onehot = (fixed_leg[:, None] == jnp.arange(1, 7)) * mask[:, None]  # (n, 6)
    counts = jnp.maximum(jnp.sum(onehot, axis=0), 1.0)
    means = jnp.sum(onehot * commands, axis=0) / counts  # (6,) group i's column i
    return jnp.where(onehot > 0, means, commands)


# --- the optimiser ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DesignResult:
    """Outcome of `design`.

    Attributes:
        plan: the best restart's plan (every row feasible, checked exactly).
        objective: its objective value (unscaled, see `objective_values`).
        start_objective: the objective of that restart's random start.
        values: every objective of the designed plan; `start_values` of its start.
        trace: `(steps + 1, restarts)` each restart's objective before each step and at
            the end (log scale for the error objectives), the convergence trace.
        restart: index of the restart kept.
        feasible_share: `(restarts,)` mean share of rows that moved in a step (a move that
            would leave the feasible set on the nominal is cut back, or refused).
        reverted: `(restarts,)` blocks (per-leg groups, joint rows) that an exact check at
            a chunk's end (every `chunk` steps, and the last step) sent back to where the
            check before left them.

    Conventions:
        - Frame: The plan's leg commands are transducer readings (no frame); the objectives are
          errors of the plate pose in {B}.
        - Units: Plan in metres; objectives as `objective_values` reports them (m, rad, or unitless
          for condition numbers).
        - Shape: `trace (steps + 1, restarts)`, `feasible_share (restarts,)`, scalars otherwise.
        - Paper: Not in the paper (section 3.2 calls the selection of configurations an open
          problem).
    """

    plan: Plan
    objective: float
    start_objective: float
    values: dict
    start_values: dict
    trace: np.ndarray
    restart: int
    feasible_share: np.ndarray
    reverted: np.ndarray


BARRIER_WEIGHT = 1e-3


def _penalised(commands, nominal, mask, method, objective, noise, sensitivity, constraints):
    """Scaled objective plus the log barrier on the tightened constraints' slacks (over
    the plan's rows; padding rows, `mask` 0, count for nothing); returns `(penalised,
    (scaled objective, the rows' nominal poses))`."""
    rotation, translation = jax.vmap(lambda c: implicit_forward_kinematics(nominal, c))(commands)
    values = _objectives(nominal, rotation, translation, method, noise, sensitivity, mask)
    slack = jax.vmap(lambda r, t: _slacks(nominal, r, t, constraints))(rotation, translation)
    logs = jnp.sum(jnp.log(jnp.maximum(slack, 1e-300)), axis=-1)
    barrier = -jnp.sum(mask * logs) / jnp.sum(mask)
    # the objective is traced (an index into OBJECTIVES): one program for all of them
    pick = [functools.partial(lambda name, v: _scaled(name, v[name]), n) for n in OBJECTIVES]
    scaled = jax.lax.switch(objective, pick, values)
    poses = jax.lax.stop_gradient((rotation, translation))
    return scaled + BARRIER_WEIGHT * barrier, (scaled, poses)


BACKTRACK = (1.0, 0.5, 0.25, 0.125)
CHUNK_STEPS = 25  # Adam steps a compiled chunk runs at most; each chunk's end is checked exactly


def _candidates_ok(nominal, commands, rotation, translation, deltas, mask, loss, constraints):
    """`(ok (k, a, n), poses)`: whether row n moved by `α deltas[k]` (α in `BACKTRACK`) is
    feasible on the nominal, to first order in the margin: in the tightened box, with a
    valid FK solution (continued from the row's pose `rotation, translation`, a few Newton
    steps, where `feasible` starts from home) whose slacks, plus the row's margin loss
    `loss (n, 14)` (its robust slacks less its slacks where it is, at most zero), are
    positive; and every candidate's FK `poses = (valid, rotation, translation)` `(k, a, n,
    ...)` (invalid poses replaced by finite ones), which `_verified` checks the move taken
    on. The robust slacks themselves, through their 42 derivatives, are computed for at
    most three of a row's candidates, the move taken and its fallbacks (`_verified`), and
    the robust platforms' FK is left to `design`'s exact check at the chunk's end. Padding
    rows (`mask` 0) never block."""
    alphas = jnp.asarray(BACKTRACK)
    cands = commands + alphas[None, :, None, None] * jnp.stack(deltas)[:, None]  # (k, a, n, 6)
    shape = cands.shape[:3]
    start = (jnp.broadcast_to(rotation, shape + (3, 3)).reshape(-1, 3, 3),
             jnp.broadcast_to(translation, shape + (3,)).reshape(-1, 3))  # fmt: skip
    flat = cands.reshape(-1, 6)
    fk = forward_kinematics(nominal, flat, start, mode=constraints.mode(False))
    lo, hi = constraints.box
    in_box = jnp.all((flat >= lo - 1e-12) & (flat <= hi + 1e-12), axis=-1)
    safe_r, safe_t = _valid_poses(fk)
    slack = jax.vmap(lambda r, t: _slacks(nominal, r, t, constraints))(safe_r, safe_t)
    margin = jnp.broadcast_to(loss, shape + (loss.shape[-1],)).reshape(slack.shape)
    ok = fk.valid & in_box & jnp.all(slack + margin > 0, axis=-1)
    poses = (fk.valid.reshape(shape), safe_r.reshape(shape + (3, 3)),
             safe_t.reshape(shape + (3,)))  # fmt: skip
    return ok.reshape(shape) | (mask == 0), poses


def _verified(nominal, commands, tiers, mask, loss, constraints):
    """`(commands, loss)` after the first of the moves `tiers = [(new (n, 6), poses,
    block (n,))]` that passes for each row's block, checked on the nominal with each moved
    row's robust slacks at its FK pose `poses = (valid, rotation, translation)` (the
    candidate's own, from `_candidates_ok`: the same solve). A block (rows grouped by the
    tier's `block`, indices below n) passes when every row it moves does; a row whose
    blocks fail in every tier stays where it was. The rows that moved get their new margin
    losses (robust slacks less slacks), the others keep `loss (n, 14)`."""
    n = commands.shape[0]
    news = jnp.stack([t[0] for t in tiers])  # (tiers, n, 6)
    blocks = jnp.stack([t[2] for t in tiers])  # (tiers, n)
    valid, safe_r, safe_t = (jnp.concatenate([t[1][i] for t in tiers]) for i in range(3))
    robust, plain = jax.vmap(lambda r, t: _robust_and_plain_slacks(nominal, r, t, constraints))(
        safe_r, safe_t
    )
    robust = robust.reshape(len(tiers), n, -1)
    plain = plain.reshape(len(tiers), n, -1)
    valid = valid.reshape(len(tiers), n)
    changed = jnp.any(news != commands, axis=-1) & (mask > 0)  # (tiers, n)
    row_ok = (valid & jnp.all(robust > 0, axis=-1)) | ~changed

    def block_ok(ok, block):
        return jax.ops.segment_min(ok.astype(jnp.int32), block, num_segments=n)[block] > 0

    block_ok = jax.vmap(block_ok)(row_ok, blocks)  # (tiers, n)
    # the first tier whose block passes (one past the last: none)
    first = jnp.argmax(jnp.concatenate([block_ok, jnp.ones((1, n), bool)]), axis=0)
    rows = jnp.arange(n)
    pick = jnp.minimum(first, len(tiers) - 1)
    keep = (first < len(tiers)) & changed[pick, rows]
    return (jnp.where(keep[:, None], news[pick, rows], commands),
            jnp.where(keep[:, None], (robust - plain)[pick, rows], loss))  # fmt: skip


def _backtrack(commands, deltas, blocks, ok):
    """For each move `k` (`deltas[k] (n, 6)`, rows grouped by `blocks[k] (n,)`, block
    indices below n): move each block by the largest `α deltas[k]`, α in `BACKTRACK`, for
    which `ok[k, α] (n,)` holds on all its rows, or not at all. Returns `[(new commands,
    (n,) whether the block moved, (n,) the index of each row's α)]` per move."""
    n = commands.shape[0]
    alphas = jnp.asarray(BACKTRACK)
    out = []
    for k, block in enumerate(blocks):
        segment = functools.partial(jax.ops.segment_min, segment_ids=block, num_segments=n)
        block_ok = jax.vmap(segment)(ok[k].astype(jnp.int32)) > 0  # (a, n blocks)
        first = jnp.argmax(block_ok, axis=0)  # largest feasible α per block
        moved = jnp.any(block_ok, axis=0)
        row_alpha = jnp.where(moved[block], alphas[first[block]], 0.0)
        out.append((commands + row_alpha[:, None] * deltas[k], moved, first[block]))
    return out


def _taken_poses(poses, move, alpha):
    """The FK poses `(valid, rotation, translation)` `(n, ...)` of the candidates each row
    took (move `move (n,)`, α index `alpha (n,)` of `_candidates_ok`'s `(k, a, n)`); a row
    that did not move gets the pose of the candidate its indices name, which is unused
    (`_verified` checks moved rows only)."""
    rows = jnp.arange(move.shape[0])
    return tuple(p[move, alpha, rows] for p in poses)


def _optimizer(learning_rate, steps):
    """Adam with a cosine-decayed step (optax's `cosine_decay_schedule`, alpha 0.01, written
    out so that the first step and the step count may be traced: one compiled program for
    every `learning_rate` and `steps`)."""

    def schedule(count):
        count = jnp.minimum(count, steps)
        cosine_decay = 0.5 * (1 + jnp.cos(jnp.pi * count / steps))
        return learning_rate * ((1 - 0.01) * cosine_decay**1.0 + 0.01)

    import optax  # here, not at import: 0.08 s that only `design` needs

    return optax.adam(schedule)


@jax.jit
def _initial_state(commands):
    """The optimiser's state of each restart's `commands` as one small program, shared by
    every design of the shape (the schedule's step size and length do not enter it)."""
    return jax.vmap(_optimizer(1.0, 1).init)(commands)


def _chunk_step(nominal, noise, sensitivity, layout, mask, objective, method, constraints,
                learning_rate, total_steps):  # fmt: skip
    """One projected Adam step of one restart, `step((commands, opt_state, moved, loss),
    active) -> (carry, scaled objective)`: the move cut back to what stays feasible on the
    nominal to first order in the margin, from the rows' margin losses `loss (N, 14)`
    (`_candidates_ok`, those of the last exact check at first, then each verified move's,
    `_verified`); an inactive step leaves the carry as it was. The plan is padded to its
    bucket's size (`layout`, `mask`: see `padded_layout`): padding rows never move and
    count for nothing, so plans of nearby sizes share the program."""
    optimizer = _optimizer(learning_rate, total_steps)
    lo, hi = constraints.box
    value_and_grad = jax.value_and_grad(_penalised, has_aux=True)
    onehot = layout[:, None] == jnp.arange(1, 7)
    rows = jnp.arange(layout.shape[0])

    def step(carry, active):
        commands, opt_state, moved, loss = carry
        (_, (scaled, (rotation, translation))), grad = value_and_grad(
            commands, nominal, mask, method, objective, noise, sensitivity, constraints
        )
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        updates, opt_state = optimizer.update(grad, opt_state, commands)
        proposal = jnp.clip(_tie(commands + updates, layout, mask), lo, hi)
        delta = (proposal - commands) * mask[:, None]
        # per-leg: a group's shared length moves only as far as every row of the group
        # stays feasible; a group that cannot move its shared length moves its rows' five
        # free legs, each row on its own
        deltas = [delta, jnp.where(onehot, 0.0, delta)] if method == "per-leg" else [delta]
        ok, poses = _candidates_ok(nominal, commands, rotation, translation, deltas, mask,
                                   loss, constraints)  # fmt: skip
        if method == "per-leg":
            (by_group, taken, a_group), (by_row, _, a_row) = _backtrack(
                commands, deltas, [layout - 1, rows], ok)  # fmt: skip
            by_group_row = taken[layout - 1]
            new = jnp.where(by_group_row[:, None], by_group, by_row)
            block = jnp.where(by_group_row, layout - 1, rows)  # a moved group, or a row
            move = jnp.where(by_group_row, 0, 1)
            alpha = jnp.where(by_group_row, a_group, a_row)
        else:
            ((new, _, a_row),) = _backtrack(commands, deltas, [rows], ok)
            block = rows
            move, alpha = jnp.zeros_like(rows), a_row
        # the move taken, checked with its own robust slacks at the candidate's FK pose
        # (where the candidates had first-order ones); where its block fails, the same move
        # at half the step, and then (per-leg) a failed group's rows by their own moves:
        # three sets a row, each at a pose already solved, where checking all eight
        # candidates exactly cost eight (the plans of the two agree within 1 %)
        moved_rows = jnp.any(new != commands, axis=-1)
        row_delta = jnp.stack(deltas)[move, rows]
        half = jnp.minimum(alpha + 1, len(BACKTRACK) - 1)
        step = jnp.where(moved_rows, jnp.asarray(BACKTRACK)[half], 0.0)
        tiers = [(new, _taken_poses(poses, move, alpha), block),
                 (commands + step[:, None] * row_delta, _taken_poses(poses, move, half), block)]
        if method == "per-leg":
            tiers.append((by_row, _taken_poses(poses, jnp.ones_like(rows), a_row), rows))
        new, loss = _verified(nominal, commands, tiers, mask, loss, constraints)
        changed = jnp.any(new != commands, axis=-1)
        new_moved = moved + jnp.sum(mask * changed) / jnp.sum(mask)
        out = (new, opt_state, new_moved, loss)
        return jax.tree.map(lambda a, b: jnp.where(active, a, b), out, carry), scaled

    return step


@stored_jit(static_argnames=("method", "chunk"), compiler_options=SEVERAL_RUNS)
def _run_restarts(commands, opt_state, loss, nominal, noise, sensitivity, layout, mask,
                  objective, learning_rate, total_steps, steps, method, constraints,
                  chunk):  # fmt: skip
    """`steps` (traced, at most `chunk`) steps of every restart (`_chunk_step`), as one
    top-level program; `design` checks the result on every platform. The scan has the
    static length `chunk` and leaves the state unchanged after `steps`, so a last, shorter
    chunk does not compile a second program. One scan whose step is vmapped over the
    restarts, not a vmap of each restart's scan: batching a scan re-batches its body (and
    the FK loops in it, each with its own fixpoint), which traced the program in 4.4 s.
    Returns `(commands, opt_state, trace (restarts, chunk), moved (restarts,))`."""
    step = jax.vmap(_chunk_step(nominal, noise, sensitivity, layout, mask, objective, method,
                                constraints, learning_rate, total_steps), in_axes=(0, None))
    carry = (commands, opt_state, jnp.zeros(commands.shape[:1]), loss)
    (commands, opt_state, moved, _), trace = jax.lax.scan(step, carry,
                                                          jnp.arange(chunk) < steps)
    return commands, opt_state, jnp.swapaxes(trace, 0, 1), moved


def design(
    key: Array,
    nominal: Geometry,
    configurations: int,
    *,
    method: str = "per-leg",
    objective: str = "a-opt",
    constraints: DesignConstraints = DesignConstraints(),
    noise: NoiseModel | None = None,
    restarts: int = 8,
    steps: int = 300,
    learning_rate: float = 0.01,
    progress: bool = False,
) -> DesignResult:
    """Design a calibration plan by gradient descent (Adam, cosine-decayed step) from
    `restarts` random feasible starts, vmapped; the best feasible result is kept.

    Args:
        key: PRNG key (the result is deterministic for a given key).
        nominal: the nominal geometry the plan is designed on.
        configurations: M, configurations per leg group (per-leg) or `6 M` free ones (joint).
        method: `"per-leg"` (the paper's) or `"joint"`, the identification the plan feeds.
        objective: one of `OBJECTIVES` (see `objective_values`).
        constraints: stroke, cone, tilt and FK-condition limits with margins.
        noise: device pose noise (standard deviations) for the error objectives and the
            joint weighting; default Table II type V.
        restarts: random feasible starts, optimised at once (vmapped); the best is kept.
        steps: Adam steps a restart.
        learning_rate: Adam's first step, metres of leg length (cosine-decayed).
        progress: show a progress bar.

    Conventions:
        - Frame: The nominal's: `b_i` in {B}, `p_i` in {P}; commands are readings.
        - Units: Metres (plan, steps), radians (limits).
        - Shape: A `Plan` of `commands (n, 6)`, n = 6 M rows.
        - Paper: Lemma 1's minimum of 7 configurations a leg; configuration selection is beyond the
          paper (section 3.2 calls it open).
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: {objective!r} is not one of {', '.join(OBJECTIVES)}")
    minimum = 7 if method == "per-leg" else 2
    if configurations < minimum:
        raise ValueError(
            f"configurations: {configurations} is too few for the {method} method "
            f"(at least {minimum})"
        )
    if restarts < 1 or steps < 1:
        raise ValueError("restarts and steps must be at least 1")
    nominal = as_float64(nominal)
    noise = noise or noise_v()
    layout = plan_layout(method, configurations)
    # compiled at the bucket's size: designs of nearby sizes share their programs
    padded, mask, fill = padded_layout(method, configurations)
    rows = np.flatnonzero(mask)
    k_verify, k_starts = _two_keys(key)
    sensitivity = verification_sensitivity(
        nominal, verification_commands(k_verify, nominal, constraints)
    )
    # each restart's start is `random_plan` of its key, the restarts sampled side by side
    starts = np.concatenate(_random_plans_of_keys(
        jax.random.split(k_starts, restarts), nominal, configurations, method, constraints
    ))  # fmt: skip
    # arrays placed from numpy, the optimiser's state by one small program: eager, each
    # `jnp` conversion and each of optax's initial zeros compiles a program of its own
    commands = jax.device_put(starts[:, fill])
    opt_state = _initial_state(commands)
    # steps a program runs (and between exact checks): 1, 2, 4, 8, 16, CHUNK_STEPS
    chunk = min(1 << (steps - 1).bit_length(), CHUNK_STEPS)
    statics = dict(method=method, constraints=constraints, chunk=chunk)
    traced = (nominal, noise, sensitivity, *jax.device_put((
        np.asarray(padded), np.asarray(mask), np.asarray(OBJECTIVES.index(objective)))))
    schedule = jax.device_put((np.float64(learning_rate), np.float64(steps)))

    def run(commands, opt_state, loss, n):
        return _run_restarts(commands, opt_state, loss, *traced, *schedule, n, **statics)

    block = padded - 1 if method == "per-leg" else np.arange(len(padded))

    def check(padded_commands):
        """The exact check of every restart's plan rows (`feasible`, in its two passes):
        `(restarts, N)` the padded slots whose block must go back (it has a row that
        failed), and `(restarts, N, 14)` the rows' margin losses (zero on padding)."""
        real = np.asarray(padded_commands)[:, rows].reshape(-1, 6)
        ok, row_loss = _checked_rows(nominal, real, constraints)
        failed = np.zeros(padded_commands.shape[:2], bool)
        failed[:, rows] = ~ok.reshape(restarts, -1)
        loss = np.zeros(padded_commands.shape[:2] + (14,))
        loss[:, rows] = row_loss.reshape(restarts, len(rows), 14)
        return np.stack([np.isin(block, block[f]) for f in failed]), loss

    def values_of(padded_commands):
        return _values_dict(nominal, padded_commands, padded, mask, method, noise, sensitivity)

    # each chunk's steps stay feasible on the nominal; its end is checked on every platform
    # (FK on the nominal and robust platforms, the robust slacks), and a block (a per-leg
    # group, a joint row) with a row that failed goes back to where the last check left it
    # (the random starts passed the same check; it also gives their rows' margin losses,
    # which the steps in between carry to their candidates, to first order)
    checked = np.asarray(commands)
    loss = check(checked)[1]
    trace, moved, reverted, done = [], np.zeros(restarts), np.zeros(restarts, int), 0
    with tqdm(total=steps, desc="design", unit="step", disable=not progress) as bar:
        while done < steps:
            n = min(chunk, steps - done)
            commands, opt_state, values, m = run(commands, opt_state, jax.device_put(loss),
                                                 jax.device_put(np.asarray(n)))  # fmt: skip
            back, new_loss = check(commands)
            checked = np.where(back[..., None], checked, np.asarray(commands))
            loss = np.where(back[..., None], loss, new_loss)
            commands = jax.device_put(checked)
            reverted += [len(np.unique(block[b])) for b in back]
            trace.append(np.asarray(values).T[:n])
            moved += np.asarray(m)
            done += n
            bar.update(n)
    # the final objective of each restart through the one compiled `_values_jit` (also used
    # for the reported values), not a second, vmapped program
    commands = np.asarray(commands)
    final = np.array([float(_scaled(objective, values_of(c)[objective])) for c in commands])
    trace = np.concatenate(trace + [final[None]], axis=0)
    # every restart's plan passed (or went back to) the last exact check
    plans = checked[:, rows]
    score = np.where(np.isfinite(final), final, np.inf)
    if not np.isfinite(score).any():
        raise RuntimeError("no restart ended with a finite objective")
    best = int(np.argmin(score))
    plan = Plan(commands=plans[best], fixed_leg=layout)
    values = values_of(commands[best])
    start_values = values_of(starts[best][fill])
    return DesignResult(
        plan=plan,
        objective=values[objective],
        start_objective=start_values[objective],
        values=values,
        start_values=start_values,
        trace=trace,
        restart=best,
        feasible_share=moved / steps,
        reverted=reverted,
    )


@stored_jit(static_argnames=("method",), compiler_options=ONE_SHOT)
def _values_jit(commands, nominal, fixed_leg, mask, method, noise, sensitivity):
    return objective_values(nominal, commands, fixed_leg, method, noise, sensitivity, mask)


def _values_dict(nominal, commands, fixed_leg, mask, method, noise, sensitivity):
    v = _values_jit(np.asarray(commands), nominal, np.asarray(fixed_leg), np.asarray(mask),
                    method, noise, sensitivity)  # fmt: skip
    return {k: float(x) for k, x in v.items()}
