"""The stage profile: where a Monte Carlo trial's and a design step's time goes.

    python -m benchmarks --stages [--quick]      # writes benchmarks/stage_results.json

Rows (each stage compiled on its own, timed warm, best of a few runs, blocked on):
- FK per solve from home on random leg sets in the paper's span: solves per second, the
  iteration histogram and its split by outcome (valid, converged outside the working mode,
  no solution at the iteration limit).
- A Monte Carlo trial (m = 18, noise V, the benchmark's batch): sampling (the campaign and
  the verification commands, one sampler call), identification and verification, per
  trial; the sampler's draws split the same way, with the Newton iterations each kind
  cost, and those iterations at the FK row's cost of one: the floor a sampler could reach.
- A design step (m = 18 per-leg, the default 8 restarts): the objective and its gradient
  against the feasibility check of the step's candidates (first order in the margin), the
  robust slacks of the move taken, and the exact check at a chunk's end spread over the
  chunk's steps.
"""


import jax
import jax.numpy as jnp
import numpy as np

import stewart_jax as sj
from benchmarks.timing import best_time
from stewart_jax.campaign.simulation import PAPER_SPAN_M
from stewart_jax.model.kinematics import forward_kinematics
from stewart_jax.planning import optimiser
from stewart_jax.planning.constraints import DesignConstraints, _checked_rows
from stewart_jax.planning.objectives import noise_v, padded_layout, verification_sensitivity
from stewart_jax.planning.sampling import _random_plans_of_keys, verification_commands
from stewart_jax.studies import paper_trials
from stewart_jax.studies.paper_trials import StudyPoint, StudySettings


def _outcomes(fk, max_iterations=20):
    """Counts and Newton iterations of a batch of FK solves by outcome."""
    it = np.asarray(fk.iterations)
    valid, converged = np.asarray(fk.valid), np.asarray(fk.converged)
    kinds = {"valid": valid, "converged outside the working mode": converged & ~valid,
             "no solution (iteration limit)": ~converged}  # fmt: skip
    return {
        "histogram": np.bincount(it, minlength=max_iterations + 1).tolist(),
        "by_outcome": {k: {"solves": int(m.sum()), "iterations": int(it[m].sum()),
                           "mean_iterations": float(it[m].mean()) if m.any() else None}
                       for k, m in kinds.items()},  # fmt: skip
    }


def fk_row(geometry, n):
    lengths = jax.random.uniform(jax.random.PRNGKey(0), (n, 6), minval=PAPER_SPAN_M[0],
                                 maxval=PAPER_SPAN_M[1])  # fmt: skip
    solve = jax.jit(lambda x: forward_kinematics(geometry, x))
    compile_s, best = best_time(lambda: solve(lengths))
    fk = solve(lengths)
    iterations = int(np.asarray(fk.iterations).sum())
    return {"row": f"stage: FK from home, N = {n:.0e} random leg sets in the paper's span",
            "solves_per_s": n / best, "us_per_iteration": 1e6 * best / iterations,
            "us_per_solve": 1e6 * best / n, "compile_s": compile_s, **_outcomes(fk)}


def trial_row(geometry, trials, seconds_per_iteration):
    settings = StudySettings(capacity=18)  # the benchmark's trial row: 18 configurations a leg
    point = [StudyPoint.of(18, "V")]
    keys = jax.random.split(jax.random.PRNGKey(5), trials)
    truths = paper_trials._truths(keys, geometry, settings)
    split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
    k_campaign, k_noise, k_verify = split[:, 0], split[:, 1], split[:, 2]
    ms = jnp.array([18])
    noises = jnp.array([p.noise for p in point], jnp.float64)

    sample = jax.jit(lambda kc, kv, tr: paper_trials._sample(kc, kv, tr, settings))
    _, sample_s = best_time(lambda: sample(k_campaign, k_verify, truths))
    draws, ver = sample(k_campaign, k_verify, truths)

    unit = jax.vmap(lambda k: jax.random.uniform(k, (2, 6, settings.capacity, 3),
                                                 minval=-1.0, maxval=1.0))(k_noise)  # fmt: skip

    @jax.jit
    def identify(draws):  # the trials' identification, without its compiler options
        x, offsets, _ = paper_trials._identify_trials.fun(unit, draws, geometry, ms, noises,
                                                          settings, False)  # fmt: skip
        return sj.Geometry(x[..., :3], x[..., 3:], offsets, jnp.zeros_like(offsets))

    _, identify_s = best_time(lambda: identify(draws))
    identified = identify(draws)
    verify = jax.jit(lambda v, g: paper_trials.verification_errors(v, g, geometry, settings.mode))
    _, verify_s = best_time(lambda: verify(ver, identified))
    def whole(k):  # the trials' own three programs, with their compiler options (0.12.5)
        return paper_trials.run_trials(k, geometry, point, settings=settings)

    _, whole_s = best_time(lambda: whole(keys))

    # the sampler's draws again, one by one, to see what each cost: item g's draws are
    # U(span)^6 from fold_in(keys[g], j), j < drawn[g], its fixed leg held (as the sampler)
    item_keys, item_legs, item_lengths = jax.vmap(
        lambda k: paper_trials.campaign_items(k, jnp.full(6, settings.fixed_length_m))
    )(k_campaign)
    all_keys = np.concatenate([np.asarray(item_keys).reshape(6 * trials, -1), np.asarray(k_verify)])
    legs = np.concatenate([np.asarray(item_legs).ravel(), np.full(trials, -1)])
    fixed = np.concatenate([np.asarray(item_lengths).ravel(), np.zeros(trials)])
    geometry_of = np.concatenate([np.repeat(np.arange(trials), 6), np.arange(trials)])
    drawn = np.concatenate([np.asarray(draws.drawn), np.asarray(ver.drawn)])
    found = np.concatenate([np.asarray(draws.found), np.asarray(ver.found)])

    span = np.asarray(PAPER_SPAN_M)

    def replay(key, leg, length):
        c = jax.vmap(lambda j: jax.random.uniform(jax.random.fold_in(key, j), (6,),
                                                  minval=span[0], maxval=span[1]))(
            jnp.arange(int(drawn.max())))  # fmt: skip
        return jnp.where(jnp.arange(6) == leg, length, c)

    replayed = np.asarray(jax.jit(jax.vmap(replay))(jnp.asarray(all_keys), legs, fixed))
    mine = np.arange(replayed.shape[1]) < drawn[:, None]  # (items, J): the draws made
    commands = replayed[mine]  # item by item, in draw order
    rows_geometry = jax.tree.map(lambda a: a[np.repeat(geometry_of, drawn)], truths)
    # what each draw cost: its own Newton iterations (one loop a draw, not timed)
    fk = jax.jit(jax.vmap(lambda g, c: forward_kinematics(g, c, mode=settings.mode)))(
        rows_geometry, commands)  # fmt: skip
    fk = jax.tree.map(np.asarray, fk)
    # the replay is the sampler's: each item's valid draws at least what it kept
    valid = np.split(fk.valid, np.cumsum(drawn)[:-1])
    assert all(v.sum() >= k for v, k in zip(valid, found, strict=True))
    accepted = int(found.sum())
    per_ms = 1e3 / trials
    return {
        "row": f"stage: Monte Carlo trial (m = 18, noise V, capacity 18; batch of {trials})",
        "ms_per_trial": {"sampling (campaign + verification commands)": sample_s * per_ms,
                         "identification (six legs)": identify_s * per_ms,
                         "verification FK": verify_s * per_ms,
                         "whole trial (one program)": whole_s * per_ms},  # fmt: skip
        "draws_per_trial": float(drawn.sum() / trials),
        "accepted_per_trial": accepted / trials,
        "acceptance": accepted / float(drawn.sum()),
        "sampler_us_per_accepted": 1e6 * sample_s / accepted,
        "fk_floor_us_per_accepted (the draws' own iterations at the FK row's cost of one)":
            1e6 * seconds_per_iteration * fk.iterations.sum() / accepted,
        "iterations_share_on_draws_with_no_solution":
            float(fk.iterations[~fk.converged].sum() / fk.iterations.sum()),
        "draws": _outcomes(fk),
    }


def design_row(geometry, configurations, restarts):
    c = DesignConstraints()
    layout, mask, fill = padded_layout("per-leg", configurations)
    rows = np.flatnonzero(mask)
    k_verify, k_starts = jax.random.split(jax.random.PRNGKey(0))
    noise = noise_v()
    sensitivity = verification_sensitivity(
        geometry, jnp.asarray(verification_commands(k_verify, geometry, c)))
    starts = np.concatenate(_random_plans_of_keys(
        jax.random.split(k_starts, restarts), geometry, configurations, "per-leg", c
    ))[:, fill]  # fmt: skip
    commands = jnp.asarray(starts)
    lay, msk = jnp.asarray(layout), jnp.asarray(mask)
    objective = jnp.asarray(0)
    vg = jax.value_and_grad(optimiser._penalised, has_aux=True)
    grad = jax.jit(jax.vmap(lambda x: vg(x, geometry, msk, "per-leg", objective, noise,
                                         sensitivity, c)))  # fmt: skip
    _, grad_s = best_time(lambda: grad(commands))
    (_, (_, (rot, trans))), g = grad(commands)
    delta = -0.005 * jnp.sign(g) * msk[None, :, None]
    onehot = lay[:, None] == jnp.arange(1, 7)
    real = starts[:, rows].reshape(-1, 6)
    _, exact_s = best_time(lambda: _checked_rows(geometry, real, c))
    loss = np.zeros(starts.shape[:2] + (14,))
    loss[:, rows] = _checked_rows(geometry, real, c)[1].reshape(restarts, len(rows), 14)
    check = jax.jit(jax.vmap(lambda x, r, t, d, m: optimiser._candidates_ok(
        geometry, x, r, t, [d, jnp.where(onehot, 0.0, d)], msk, m, c)))
    _, check_s = best_time(lambda: check(commands, rot, trans, delta, jnp.asarray(loss)))
    block = lay - 1  # every row moved with its group
    # one tier: the move taken, at the poses it starts from (the timing's, not the plan's)
    verify = jax.jit(jax.vmap(lambda x, r, t, d, m: optimiser._verified(
        geometry, x, [(x + d, (jnp.ones(x.shape[0], bool), r, t), block)], msk, m, c)))
    _, verify_s = best_time(lambda: verify(commands, rot, trans, delta, jnp.asarray(loss)))
    chunk = optimiser.CHUNK_STEPS
    return {
        "row": f"stage: design step (per-leg, m = {configurations}, {restarts} restarts)",
        "s_per_step": {"objective and gradient": grad_s,
                       "candidates' feasibility (nominal, 8 candidates a row, margin to first "
                       "order)": check_s,
                       "the move taken, its robust slacks (one set a row)": verify_s,
                       f"exact check at a chunk's end, per step (/{chunk})": exact_s / chunk},
        "exact_check_s": exact_s,
    }


def stage_rows(quick):
    geometry = sj.zhuang_roth_1993()
    fk = fk_row(geometry, 10_000 if quick else 100_000)
    return [
        fk,
        trial_row(geometry, 8 if quick else 64, 1e-6 * fk["us_per_iteration"]),
        design_row(geometry, 8 if quick else 18, 2 if quick else 8),
    ]
