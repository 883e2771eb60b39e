"""What forward kinematics costs to compile, and what it costs to run (issue 55: the cold
`reproduce --quick`, whose sampler and scores are mostly FK's compiled Newton loop).

In a fresh process per tree, with no persistent cache, the trees taking turns (this tree,
the commit before it and, optionally, the pinned 223c64c): FK under a perturbed paper
platform, vmapped over N = 4096 solves with a geometry each (the sampler's and the scores'
shape), lowered and compiled at LLVM level 1 with jaxlib's emitters (`cache.SAMPLER_RUNS`),
its fusions counted, then run on random leg sets (leg 1 held at 1 m, the rest uniform in
1.2 ± 0.125 m) and on reachable ones (the valid draws of the random set), best of 7. In
this tree and the one before, the study's sampler (`_sample_trials`) and scores
(`_score_trials`) at `reproduce --quick`'s shapes (32 trials, the paper's 19 points) are
compiled and run (best of 5). Each figure is the best over the rounds; FK's solutions must
agree between trees to 1e-10 m; the study's mean position errors are printed with their
relative difference (FK's rounding moves the identified parameters in their last digits).

    python benchmarks/fk_compile.py --before PYTHON [--baseline PYTHON] [--rounds 3]

Writes `fk_compile_results.{json,md}` beside this file.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent

PROBE = textwrap.dedent("""
    import json, sys, time
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import stewart_jax as sj
    from stewart_jax.model.kinematics import forward_kinematics
    out = {}

    def best(call, repeats=5):
        jax.block_until_ready(call())
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            times.append(time.perf_counter() - t0)
        return min(times)

    jax.jit(lambda x: x + 1).lower(1.0).compile()  # XLA's own start-up, not FK's
    truth = sj.perturb_geometry(jax.random.PRNGKey(0), sj.zhuang_roth_1993(), 0.03, 0.01)
    n = 4096
    geo = jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a), (n,) + jnp.shape(a)), truth)
    rnd = np.array(jax.random.uniform(jax.random.PRNGKey(3), (n, 6), minval=1.075,
                                       maxval=1.325))
    rnd[:, 0] = 1.0
    fn = lambda g, c: jax.vmap(lambda g, x: forward_kinematics(g, x))(g, c)
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(geo, rnd)
    out["fk_lower_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fk = lowered.compile(compiler_options={"xla_backend_optimization_level": 1})
    out["fk_compile_s"] = time.perf_counter() - t0
    out["fk_fusions"] = fk.as_text().count(" fusion(")
    first = fk(geo, rnd)
    valid = np.asarray(first.valid)
    reach = np.resize(rnd[valid], (n, 6))
    for name, c in (("random", rnd), ("reachable", reach)):
        out[f"fk_{name}_run_s"] = best(lambda: fk(geo, c), 7)
    out["valid"] = int(valid.sum())
    out["translation_sum"] = float(np.nansum(np.asarray(first.translation)))
    if sys.argv[1] == "study":
        from stewart_jax.numerics.cache import FEW_RUNS, SAMPLER_RUNS
        from stewart_jax.studies import paper, paper_trials as pt
        nominal, points = paper.zhuang_roth_1993(), paper.study_points()
        settings = pt.StudySettings()
        keys = jax.random.split(jax.random.PRNGKey(0), 32)
        truths = pt._truths_program(keys, nominal, settings)
        sample = lambda k, t: pt._sample_trials.__wrapped__(k, t, settings)
        t0 = time.perf_counter()
        low = jax.jit(sample).lower(keys, truths)
        out["sampler_lower_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        sampler = low.compile(compiler_options=SAMPLER_RUNS)
        out["sampler_compile_s"] = time.perf_counter() - t0
        out["sampler_run_s"] = best(lambda: sampler(keys, truths))
        ms = np.array([p.configurations for p in points])
        noises = np.array([p.noise for p in points], np.float64)
        unit, draws, ver = pt._sample_trials(keys, truths, settings)
        x, offsets, diag = pt._identify_trials(unit, draws, nominal, ms, noises, settings, True)
        score = lambda x, o, g, f, v: pt._score_trials.__wrapped__(
            x, o, g, f, v, nominal, truths, ms, settings, True)
        t0 = time.perf_counter()
        low = jax.jit(score).lower(x, offsets, diag, draws.found, ver)
        out["scores_lower_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        scores = low.compile(compiler_options=FEW_RUNS)
        out["scores_compile_s"] = time.perf_counter() - t0
        out["scores_run_s"] = best(lambda: scores(x, offsets, diag, draws.found, ver))
        out["pos_err_mean_sum"] = float(np.nansum(np.asarray(
            scores(x, offsets, diag, draws.found, ver).pos_err_mean_m)))
    print(json.dumps(out))
""")

ROWS = [("fk_lower_s", "FK, trace and lower"), ("fk_compile_s", "FK, compile"),
        ("fk_fusions", "FK, fusions in the program"),
        ("fk_random_run_s", "FK, run on random leg sets"),
        ("fk_reachable_run_s", "FK, run on reachable leg sets"),
        ("sampler_lower_s", "sampler, trace and lower"),
        ("sampler_compile_s", "sampler, compile"),
        ("sampler_run_s", "sampler, run (32 trials)"),
        ("scores_lower_s", "scores, trace and lower"),
        ("scores_compile_s", "scores, compile"),
        ("scores_run_s", "scores, run (32 trials)")]  # fmt: skip


def _run(python, study):
    with tempfile.TemporaryDirectory() as tmp:  # no persistent cache, no store
        env = {**os.environ, "STEWART_JAX_NO_CACHE": "1", "XDG_CACHE_HOME": tmp,
               "STEWART_JAX_CACHE_DIR": str(Path(tmp) / "cache")}  # fmt: skip
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        run = subprocess.run([python, "-c", PROBE, "study" if study else "fk"], cwd=tmp, env=env,
                             capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", required=True, help="python of the commit before")
    parser.add_argument("--before-name", default="before")
    parser.add_argument("--baseline", help="python of 223c64c (FK rows only)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--render", action="store_true",
                        help="only write the table again from fk_compile_results.json")
    args = parser.parse_args()
    if args.render:
        runs = json.loads((HERE / "fk_compile_results.json").read_text())["runs"]
    else:
        trees = {"this tree": (sys.executable, True), args.before_name: (args.before, True)}
        if args.baseline:
            trees["223c64c"] = (args.baseline, False)
        runs = {t: [] for t in trees}
        for _ in range(args.rounds):
            for tree, (python, study) in trees.items():
                runs[tree].append(_run(python, study))
                print(tree, runs[tree][-1], flush=True)
    rounds = len(runs["this tree"])
    best = {t: {k: min(r[k] for r in rs) for k in rs[0]} for t, rs in runs.items()}
    ref = best["this tree"]
    agree = {t: abs(b["translation_sum"] - ref["translation_sum"]) < 1e-10 * 3 * 4096
             and b["valid"] == ref["valid"] for t, b in best.items()}  # fmt: skip
    (HERE / "fk_compile_results.json").write_text(json.dumps(
        {"runs": runs, "best": best, "agree": agree}, indent=1))  # fmt: skip
    names = list(runs)
    lines = [f"`python benchmarks/fk_compile.py` ({rounds} rounds, the trees taking turns, "
             "a fresh process each, no persistent cache; the best of the rounds):", "",
             "| | " + " | ".join(names) + " | this tree / " + names[1] + " |",
             "|---|" + "---|" * (len(names) + 1)]  # fmt: skip
    for key, label in ROWS:
        cells = []
        for t in names:
            v = best[t].get(key)
            cells.append("" if v is None else f"{v:d}" if key == "fk_fusions" else
                         f"{v * 1e3:.1f} ms" if "run" in key else f"{v:.2f} s")  # fmt: skip
        ratio = (f"{ref[key] / best[names[1]][key]:.2f}x" if key in best[names[1]] else "")
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {ratio} |")
    lines += ["", "Valid solutions of the random set: " + ", ".join(
        f"{t} {best[t]['valid']}" for t in names) + "; the same solutions to 1e-10 m in every "
        "tree: " + ", ".join(f"{t} {'yes' if agree[t] else 'NO'}" for t in names) + ".",
        "", "The study's mean position errors, summed over trials and points: " + ", ".join(
            f"{t} {best[t]['pos_err_mean_sum']:.12g}" for t in names if "pos_err_mean_sum"
            in best[t]) + " (relative difference {:.1e}).".format(
            abs(ref["pos_err_mean_sum"] / best[names[1]]["pos_err_mean_sum"] - 1))]  # fmt: skip
    (HERE / "fk_compile_results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
