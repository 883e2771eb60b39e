"""Where the joint-space sampler's rounds go, and how far a cheaper rejection could go
(issue 56, item 1).

    python benchmarks/sampler_rounds.py --before PYTHON [--before-name NAME] [--hull]

**Rounds.** The study's sampler call for a batch of 64 trials (m = 18 capacity 36, 30
verification poses, the same 64 true platforms in each tree), in a fresh process per tree,
the trees taking turns, 3 rounds: the sampler's rounds (read from its while loop), the
draws it took, the draws it kept, its time (best of 3 after compiling) and whether the two
trees keep the same draws. A round solves FK on all its slots (4096) whether they carry a
draw or not, so the rounds are the cost: at least the draws the items need over the slots.

**`--hull`**: an upper bound on what a certificate that a leg set has no solution could
remove, if it were convex in the free readings: 2e5 draws a fixed leg on one perturbed
paper platform, and the share of the rejected draws outside the convex hull of the kept
ones (2000 random directions: a draw is outside when one of them separates it). A real
certificate has to be sound for every item's geometry, so it removes less.

Writes `sampler_rounds_results.{json,md}` beside this file.
"""

import argparse
import json
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from benchmarks.study_rate import _run  # noqa: E402

PROBE = textwrap.dedent("""
    import json, sys, time
    import jax, numpy as np
    import stewart_jax as sj
    from stewart_jax.campaign import simulation
    from stewart_jax.studies.paper_trials import StudySettings, _sample

    rounds = []
    real = jax.lax.while_loop

    class Lax:  # the sampler's while loop, its round counter read back (instrumentation)
        def __getattr__(self, name):
            return getattr(jax.lax, name)

        @staticmethod
        def while_loop(cond, body, init):
            out = real(cond, body, init)
            jax.debug.callback(lambda r: rounds.append(int(r)), out[-1])
            return out

    class Jax:
        lax = Lax()

        def __getattr__(self, name):
            return getattr(jax, name)

    simulation.jax = Jax()
    g = sj.zhuang_roth_1993()
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    settings = StudySettings(capacity=36)
    truths = jax.jit(jax.vmap(lambda k: sj.perturb_geometry(
        jax.random.fold_in(k, 7), g, settings.perturbation_m,
        settings.offset_perturbation_m)))(keys)

    @jax.jit
    def sample(keys, truths):
        split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
        return _sample(split[:, 0], split[:, 2], truths, settings)

    d, v = jax.block_until_ready(sample(keys, truths))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(sample(keys, truths))
        times.append(time.perf_counter() - t0)
    np.savez(sys.argv[1], c=np.asarray(d.commands), v=np.asarray(v.commands))
    print(json.dumps({"version": sj.__version__, "rounds": rounds[0],
                      "slots": simulation.SLOTS, "sampler_s": min(times),
                      "drawn": int(d.drawn.sum() + v.drawn.sum()),
                      "kept": int(d.found.sum() + v.found.sum())}))
""")


def hull():
    import jax
    import jax.numpy as jnp

    import stewart_jax as sj
    from stewart_jax.campaign.measurement import PAPER_FIXED_LENGTH_M, PAPER_SPAN_M

    g = sj.perturb_geometry(jax.random.PRNGKey(3), sj.zhuang_roth_1993(), 0.03, 0.01)
    solve = jax.jit(jax.vmap(lambda x: sj.forward_kinematics(g, x).valid))
    rng = np.random.default_rng(0)
    rows = []
    for k in range(6):
        lo, hi = PAPER_SPAN_M
        c = np.array(jax.random.uniform(jax.random.PRNGKey(k), (200_000, 6), minval=lo,
                                        maxval=hi))  # fmt: skip
        c[:, k] = PAPER_FIXED_LENGTH_M
        valid = np.asarray(solve(jnp.asarray(c)))
        dirs = rng.normal(size=(2000, 5))
        proj = np.delete(c, k, axis=1) @ (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).T
        out = ((proj > proj[valid].max(0)) | (proj < proj[valid].min(0))).any(1)
        rows.append({"leg": k + 1, "kept": float(valid.mean()),
                     "rejected_outside": float(out[~valid].mean()),
                     "kept_share_inside": float(valid.sum() / (~out).sum())})  # fmt: skip
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="python of the commit before")
    parser.add_argument("--before-name", default="before")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--hull", action="store_true")
    args = parser.parse_args()
    trees = {"this tree": (sys.executable, str(HERE.parent)), args.before_name: (args.before, None)}
    scratch = Path(tempfile.mkdtemp())
    runs = {name: [] for name in trees}
    for r in range(args.rounds):
        for name, (python, path) in trees.items():
            res = _run(python, path, PROBE, str(scratch / f"{r}-{name.replace(' ', '_')}.npz"),
                       cold=False)  # fmt: skip
            runs[name].append(res)
            print(f"round {r + 1} {name}: {res['rounds']} rounds, {res['drawn']} draws, "
                  f"{res['sampler_s']:.3f} s", flush=True)
    a = np.load(scratch / "0-this_tree.npz")
    b = np.load(scratch / f"0-{args.before_name.replace(' ', '_')}.npz")
    same = all(np.array_equal(a[k], b[k], equal_nan=True) for k in a.files)
    summary = {"runs": runs, "same_kept_draws": same, "hull": hull() if args.hull else None}
    (HERE / "sampler_rounds_results.json").write_text(json.dumps(summary, indent=2) + "\n")
    md = ["# The sampler's rounds (`benchmarks/sampler_rounds.py`)", "",
          "The study's sampler call for 64 trials (capacity 36, 30 verification poses), "
          f"{args.rounds} fresh processes a tree taking turns, best of 3 after compiling.", "",
          "| tree | rounds | slots handed out | draws counted (`drawn`) | kept | sampler, s |",
          "|---|---|---|---|---|---|"]  # fmt: skip
    for name, rs in runs.items():
        x = rs[0]
        md.append(f"| {name} | {x['rounds']} | {x['rounds'] * x['slots']} | {x['drawn']} | "
                  f"{x['kept']} | {min(r['sampler_s'] for r in rs):.3f} |")
    md += ["", f"The same kept draws in both trees: {'yes' if same else 'no'} (`drawn` counts "
           "what each tree's sampler reports: before 0.12.10, the draws handed out; from "
           "0.12.10, the draws up to each item's last kept one).", ""]  # fmt: skip
    if summary["hull"]:
        md += ["Rejected draws outside the convex hull of the kept ones (2e5 draws a leg, one "
               "perturbed paper platform): the most a convex certificate could remove.", "",
               "| fixed leg | kept | rejected outside the hull | kept among the rest |",
               "|---|---|---|---|",
               *[f"| {h['leg']} | {h['kept']:.3f} | {h['rejected_outside']:.3f} | "
                 f"{h['kept_share_inside']:.3f} |" for h in summary["hull"]], ""]  # fmt: skip
    (HERE / "sampler_rounds_results.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
