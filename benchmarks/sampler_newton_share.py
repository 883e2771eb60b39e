"""What the study's sampler is made of: its Newton rounds, and how little else (issue 56, item 1).

    python benchmarks/sampler_newton_share.py [--passes 2] [--repeats 7]

The trial point of issue 56's trials/s row (64 trials, capacity 36, 30 verification poses,
the same 64 true platforms as `study_rate.py`): its sampler program (`_sample_trials`) at
the round sizes 1024 to 16384 slots (`paper_trials.SLOTS`, 4096 in the study), and beside
each one round of forward kinematics alone: that many fixed-leg draws of the paper's span,
lane s on true platform s mod 64 with leg s mod 6 at 1 m, solved as the sampler solves a
round (one vmapped `forward_kinematics`, a geometry a lane). `sampler / round` is then the
sampler's time in FK rounds: the rounds it must run are at least the draws it takes over
the slots. The kept draws must be equal at every size (they are each item's first valid
draws in its own stream, whatever the allocation).

Then the same FK round with the legs' axis first: the Newton step on `(6, n)` arrays and
`(n,)` scalars, batched by hand instead of by `vmap` (`_legs_major`: the package's own
`_newton_update` and `_scalar_residual_jacobian`, whose reductions run over the leading
axis), against the package's `(n, 6)`; its time and whether it gives the same bits.

The sizes take turns within a pass; every row is the best of `--repeats` after compiling,
the best over the passes given with the spread. Writes
`sampler_newton_share_results.{json,md}` beside this file.
"""

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import stewart_jax as sj  # noqa: E402
from benchmarks.timing import run_meta  # noqa: E402
from stewart_jax.model import kinematics as kin  # noqa: E402
from stewart_jax.model.geometry import actual_lengths  # noqa: E402
from stewart_jax.studies import paper_trials  # noqa: E402
from stewart_jax.studies.paper_trials import StudySettings, _sample_trials  # noqa: E402

SIZES = (1024, 2048, 4096, 8192, 16384)


def _best(repeats, fn, *args):
    out = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return out, min(times)


def _round_draws(size):
    lo, hi = StudySettings().span_m
    c = jax.random.uniform(jax.random.PRNGKey(1), (size, 6), minval=lo, maxval=hi)
    s = jnp.arange(size)
    return c.at[s, s % 6].set(StudySettings().fixed_length_m), s % 64


def _package_round(mode):
    @jax.jit
    def run(c, truths, index):
        geo = jax.tree.map(lambda a: a[index], truths)
        fk = jax.vmap(lambda g, x: kin.forward_kinematics(g, x, mode=mode))(geo, c)
        return fk.converged, fk.iterations, fk.residual

    return run


def _legs_major(max_iterations=20, tolerance_m=1e-13):
    @jax.jit
    def run(c, truths, index):
        geo = jax.tree.map(lambda a: a[index], truths)
        n = c.shape[0]
        actual = jax.vmap(actual_lengths)(geo, c).T
        base = [geo.base[:, :, k].T for k in range(3)]
        plate = [geo.plate[:, :, k].T for k in range(3)]
        t0 = jax.vmap(kin.home_pose)(geo, c)[1]

        def evaluate(q, t):
            r, jac = kin._scalar_residual_jacobian(base, plate, actual, q, t)
            res = jnp.where(jnp.all(jnp.isfinite(r), 0), jnp.max(jnp.abs(r), 0), jnp.inf)
            return r, jac, res, res <= tolerance_m

        q0 = (jnp.ones(n), jnp.zeros(n), jnp.zeros(n), jnp.zeros(n))
        r0, jac0, res0, done0 = evaluate(q0, tuple(t0.T))
        init = (q0, tuple(t0.T), r0, jac0, res0, jnp.zeros(n, int), jnp.zeros(n, bool), done0)

        def live(state):
            *_, it, bad, done = state
            return (it < max_iterations) & ~done & ~bad

        def body(state):
            q, t, r, jac, res, it, bad, done = state
            q1, t1, bad1 = kin._newton_update(q, t, r, jac, bad, jnp.zeros(n, bool))
            r1, jac1, res1, done1 = evaluate(q1, t1)
            kept = jax.tree.map(lambda a, b: jnp.where(bad1, b, a), (q1, t1, r1, jac1, res1),
                                (q, t, r, jac, res))  # fmt: skip
            new = (*kept, it + 1, bad1, done1)
            return jax.tree.map(lambda a, b: jnp.where(live(state), a, b), new, state)

        *_, res, it, bad, _ = jax.lax.while_loop(lambda s: jnp.any(live(s)), body, init)
        return (res <= tolerance_m) & ~bad, it, res

    return run


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--passes", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    nominal = sj.zhuang_roth_1993()
    settings = StudySettings(capacity=36)
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    truths = jax.jit(jax.vmap(lambda k: sj.perturb_geometry(
        jax.random.fold_in(k, 7), nominal, settings.perturbation_m,
        settings.offset_perturbation_m)))(keys)  # fmt: skip
    package, legs_major = _package_round(settings.mode), _legs_major()
    study_slots = paper_trials.SLOTS
    times = {s: {"sampler": [], "round": []} for s in SIZES}
    layout = {"package": [], "legs_major": []}
    kept, drawn = {}, {}
    for p in range(args.passes):
        for size in SIZES:
            paper_trials.SLOTS = size  # read when the sampler is traced: one program a size
            jax.clear_caches()  # else the nested `_sample_trials` keeps its first trace
            try:
                sample = jax.jit(lambda k, t: _sample_trials(k, t, settings)[1:])
                if f"tensor<{size}x" not in sample.lower(keys, truths).as_text():
                    raise SystemExit(f"the sampler was not traced at {size} slots")
                (d, v), ts = _best(args.repeats, sample, keys, truths)
            finally:
                paper_trials.SLOTS = study_slots
                jax.clear_caches()
            c, index = _round_draws(size)
            _, tr = _best(args.repeats, package, c, truths, index)
            times[size]["sampler"].append(ts)
            times[size]["round"].append(tr)
            kept[size] = (np.asarray(d.commands), np.asarray(v.commands))
            drawn[size] = int(d.drawn.sum() + v.drawn.sum())
            counts = {"campaign_drawn": int(d.drawn.sum()), "campaign_kept": int(d.found.sum()),
                      "verification_drawn": int(v.drawn.sum()),
                      "verification_kept": int(v.found.sum())}  # fmt: skip
            print(f"pass {p + 1}, {size} slots: sampler {ts * 1e3:.1f} ms, FK round "
                  f"{tr * 1e3:.2f} ms", flush=True)
        c, index = _round_draws(study_slots)
        ref, tp = _best(args.repeats, package, c, truths, index)
        alt, tl = _best(args.repeats, legs_major, c, truths, index)
        layout["package"].append(tp)
        layout["legs_major"].append(tl)
        print(f"pass {p + 1}, FK round of {study_slots}: (n, 6) {tp * 1e3:.2f} ms, (6, n) "
              f"{tl * 1e3:.2f} ms", flush=True)
    same_kept = all(np.array_equal(kept[s][i], kept[study_slots][i], equal_nan=True)
                    for s in SIZES for i in (0, 1))  # fmt: skip
    ref, alt = [np.asarray(a) for a in ref], [np.asarray(a) for a in alt]
    bits = {
        "converged_equal": bool(np.array_equal(ref[0], alt[0])),
        "iterations_differ": int(np.sum(ref[1] != alt[1])),
        "residual_bitwise_share": float(np.mean(ref[2] == alt[2])),
        "converged_share": float(ref[0].mean()),
    }
    rows = []
    for size in SIZES:
        s, r = min(times[size]["sampler"]), min(times[size]["round"])
        rows.append({"slots": size, "sampler_s": s, "round_s": r, "sampler_in_rounds": s / r,
                     "rounds_at_least": -(-drawn[size] // size), "drawn": drawn[size],
                     "sampler_spread": max(times[size]["sampler"]) / s,
                     "round_spread": max(times[size]["round"]) / r})  # fmt: skip
    result = {"version": sj.__version__, **run_meta(False), "passes": args.passes,
              "repeats": args.repeats, "rows": rows, "same_kept_draws": same_kept,
              "draws": counts, "times": {str(k): v for k, v in times.items()},
              "layout": {k: min(v) for k, v in layout.items()},
              "layout_times": layout, "layout_bits": bits}  # fmt: skip
    (HERE / "sampler_newton_share_results.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# The sampler's Newton rounds ({sj.__version__}, {result['date']})", "",
             f"`python benchmarks/sampler_newton_share.py --passes {args.passes} --repeats "
             f"{args.repeats}` ({result['cores']} cores): the trials/s point's sampler "
             "(64 trials, capacity 36, 30 verification poses) at each round size, and one FK "
             "round of that many fixed-leg draws alone. Best over the passes (the largest "
             "over the smallest in brackets).", "",
             "| slots a round | the sampler | one FK round | the sampler in FK rounds | "
             "rounds it must run (draws / slots) |", "|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['slots']} | {r['sampler_s'] * 1e3:.0f} ms "
                     f"({r['sampler_spread']:.2f}x) | {r['round_s'] * 1e3:.1f} ms "
                     f"({r['round_spread']:.2f}x) | {r['sampler_in_rounds']:.1f} | "
                     f">= {r['rounds_at_least']} ({r['drawn']} draws) |")
    lines += ["", f"The same kept draws at every size: {'yes' if same_kept else 'NO'}. The "
              f"items draw {counts['campaign_drawn']} campaign configurations and keep "
              f"{counts['campaign_kept']}, and {counts['verification_drawn']} verification "
              f"poses and keep {counts['verification_kept']}.", "",
              f"One FK round of {study_slots} draws with the legs' axis first: "
              f"{result['layout']['legs_major'] * 1e3:.1f} ms against "
              f"{result['layout']['package'] * 1e3:.1f} ms for the package's `(n, 6)` "
              f"({result['layout']['package'] / result['layout']['legs_major']:.2f}x); the "
              f"same convergence flags: {'yes' if bits['converged_equal'] else 'no'}, "
              f"{bits['iterations_differ']} solves of {study_slots} with another iteration "
              f"count, {100 * bits['residual_bitwise_share']:.1f} % of the residuals bit "
              "for bit.", ""]  # fmt: skip
    (HERE / "sampler_newton_share_results.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
