"""What forward kinematics costs to compile, and what it costs to run (issue 55: the cold
`reproduce --quick`, whose sampler and scores are mostly FK's compiled Newton loop).

In a fresh process per tree, with no persistent cache, the trees taking turns (this tree,
the commit before it and, optionally, the pinned 223c64c):
- FK under a perturbed paper platform vmapped over N = 4096 solves with a geometry each
  (the sampler's and the scores' shape), lowered and compiled at LLVM level 1 with
  jaxlib's emitters (`cache.SAMPLER_RUNS`), its fusions counted, then run on random leg
  sets (leg 1 held at 1 m, the rest uniform in 1.2 ± 0.125 m) and on reachable ones (the
  valid draws of the random set), best of 7;
- FK of 16384 random leg sets under one geometry (`_newton_pool`'s path: more than
  `FK_POOL` rows), at XLA's default options, compiled and run, best of 7;
- in this tree and the one before, the study's sampler (`_sample_trials`) and scores
  (`_score_trials`) at `reproduce --quick`'s shapes (32 trials, the paper's 19 points),
  compiled at their own options and run, best of 5.
Each time is the best over the rounds. The solutions are saved by every run and compared:
between the rounds of a tree they must be identical; between trees the valid masks, the
iteration counts and the sampler's kept commands must be equal, and the largest pose
difference is printed.

    python benchmarks/fk_compile.py --before PYTHON [--baseline PYTHON] [--rounds 3]
    python benchmarks/fk_compile.py --render   # the tables again from the JSON
    python benchmarks/fk_compile.py --before PYTHON --fk-only \
        --output fk_compile_fk_only_results   # the FK rows alone, into files of their own

Writes `fk_compile_results.{json,md}` (or `--output`'s name) beside this file.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

PROBE = textwrap.dedent("""
    import json, sys, time
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import stewart_jax as sj
    from stewart_jax.model.kinematics import forward_kinematics
    out = {"version": sj.__version__, "package": sj.__file__}
    saved = {}

    def best(call, repeats=5):
        jax.block_until_ready(call())
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            times.append(time.perf_counter() - t0)
        return min(times)

    def keep(name, fk):
        for field in ("rotation", "translation", "iterations", "valid"):
            saved[f"{name}_{field}"] = np.asarray(getattr(fk, field))

    jax.jit(lambda x: x + 1).lower(1.0).compile()  # XLA's own start-up, not FK's
    truth = sj.perturb_geometry(jax.random.PRNGKey(0), sj.zhuang_roth_1993(), 0.03, 0.01)
    n = 4096
    geo = jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a), (n,) + jnp.shape(a)), truth)
    rnd = np.array(jax.random.uniform(jax.random.PRNGKey(3), (4 * n, 6), minval=1.075,
                                      maxval=1.325))
    rnd[:, 0] = 1.0
    fn = lambda g, c: jax.vmap(lambda g, x: forward_kinematics(g, x))(g, c)
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(geo, rnd[:n])
    out["fk_lower_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fk = lowered.compile(compiler_options={"xla_backend_optimization_level": 1})
    out["fk_compile_s"] = time.perf_counter() - t0
    out["fk_fusions"] = fk.as_text().count(" fusion(")
    first = fk(geo, rnd[:n])
    keep("fk", first)
    valid = np.asarray(first.valid)
    reach = np.resize(rnd[:n][valid], (n, 6))
    for name, c in (("random", rnd[:n]), ("reachable", reach)):
        out[f"fk_{name}_run_s"] = best(lambda: fk(geo, c), 7)
    out["valid"] = int(valid.sum())
    t0 = time.perf_counter()
    pooled = jax.jit(forward_kinematics).lower(truth, rnd).compile()
    out["pooled_compile_s"] = time.perf_counter() - t0
    keep("pooled", pooled(truth, rnd))
    out["pooled_run_s"] = best(lambda: pooled(truth, rnd), 7)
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
        for part, d in (("campaign", draws), ("verification", ver)):
            for field in ("commands", "translation", "found", "drawn"):
                saved[f"{part}_{field}"] = np.asarray(getattr(d, field))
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
        scored = scores(x, offsets, diag, draws.found, ver)
        saved["pos_err_mean"] = np.asarray(scored.pos_err_mean_m)
        saved["study_valid"] = np.asarray(scored.valid)
    np.savez(sys.argv[2], **saved)
    print(json.dumps(out))
""")

ROWS = [("fk_lower_s", "FK, trace and lower"), ("fk_compile_s", "FK, compile"),
        ("fk_fusions", "FK, fusions in the program"),
        ("fk_random_run_s", "FK, run on random leg sets"),
        ("fk_reachable_run_s", "FK, run on reachable leg sets"),
        ("pooled_compile_s", "FK of 16384 rows, one geometry (the pool; none in 223c64c), "
         "compile"),
        ("pooled_run_s", "that FK, run"),
        ("sampler_lower_s", "sampler, trace and lower"),
        ("sampler_compile_s", "sampler, compile"),
        ("sampler_run_s", "sampler, run (32 trials)"),
        ("scores_lower_s", "scores, trace and lower"),
        ("scores_compile_s", "scores, compile"),
        ("scores_run_s", "scores, run (32 trials)")]  # fmt: skip


def _run(python, study, saved):
    with tempfile.TemporaryDirectory() as tmp:  # no persistent cache, no store
        env = {**os.environ, "STEWART_JAX_NO_CACHE": "1", "XDG_CACHE_HOME": tmp,
               "STEWART_JAX_CACHE_DIR": str(Path(tmp) / "cache")}  # fmt: skip
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        run = subprocess.run([python, "-c", PROBE, "study" if study else "fk", str(saved)],
                             cwd=tmp, env=env, capture_output=True, text=True,
                             check=True)  # fmt: skip
    return json.loads(run.stdout.strip().splitlines()[-1])


def _agreement(saved: Path, runs: dict) -> dict:
    """Each tree's rounds identical; each tree against this tree's first round."""
    out = {}
    load = {t: [dict(np.load(saved / f"{i}-{r}.npz")) for r in range(len(rs))]
            for i, (t, rs) in enumerate(runs.items())}  # fmt: skip
    ref = load["this tree"][0]
    for tree, rounds in load.items():
        same = all(a.keys() == rounds[0].keys() and all(np.array_equal(
            a[k], rounds[0][k], equal_nan=True) for k in a) for a in rounds[1:])  # fmt: skip
        row = {"rounds_identical": same}
        first = rounds[0]
        for name in ("fk", "pooled"):
            row[f"{name}_valid_equal"] = bool(np.array_equal(first[f"{name}_valid"],
                                                             ref[f"{name}_valid"]))
            row[f"{name}_iterations_equal"] = bool(np.array_equal(
                first[f"{name}_iterations"], ref[f"{name}_iterations"]))  # fmt: skip
            row[f"{name}_max_pose_diff"] = float(max(np.nanmax(np.abs(
                first[f"{name}_{f}"] - ref[f"{name}_{f}"])) for f in ("rotation", "translation")))
        if "campaign_commands" in first:
            row["kept_commands_equal"] = all(np.array_equal(
                first[f"{p}_{f}"], ref[f"{p}_{f}"], equal_nan=True)
                for p in ("campaign", "verification") for f in ("commands", "found", "drawn"))
            row["kept_max_pose_diff"] = float(max(np.nanmax(np.abs(
                first[f"{p}_translation"] - ref[f"{p}_translation"]))
                for p in ("campaign", "verification")))
            row["pos_err_mean_sum_relative"] = float(abs(np.nansum(first["pos_err_mean"])
                                                         / np.nansum(ref["pos_err_mean"]) - 1))
            if "study_valid" in first and "study_valid" in ref:
                row["study_valid_differ"] = int((first["study_valid"] != ref["study_valid"]).sum())
                row["study_valid_size"] = int(ref["study_valid"].size)
        out[tree] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", help="python of the commit before")
    parser.add_argument("--before-name", default="before")
    parser.add_argument("--baseline", help="python of 223c64c (FK rows only)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--render", action="store_true",
                        help="only write the tables again from the results JSON")
    parser.add_argument("--fk-only", action="store_true", help="skip the study's programs")
    parser.add_argument("--output", default="fk_compile_results",
                        help="the results files' name, without .json or .md")
    args = parser.parse_args()
    if args.render:
        data = json.loads((HERE / f"{args.output}.json").read_text())
        runs, agree, when = data["runs"], data["agreement"], data["measured"]
    else:
        if not args.before:
            parser.error("--before is required unless --render")
        study = not args.fk_only
        trees = {"this tree": (sys.executable, study), args.before_name: (args.before, study)}
        if args.baseline:
            trees["223c64c"] = (args.baseline, False)
        runs = {t: [] for t in trees}
        with tempfile.TemporaryDirectory() as saved:
            for r in range(args.rounds):
                for i, (tree, (python, study)) in enumerate(trees.items()):
                    runs[tree].append(_run(python, study, Path(saved) / f"{i}-{r}.npz"))
                    print(tree, runs[tree][-1], flush=True)
            agree = _agreement(Path(saved), runs)
        head = subprocess.run(["git", "-C", str(HERE.parent), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(HERE.parent), "status", "--porcelain",
                                "stewart_jax"], capture_output=True, text=True).stdout.strip()
        when = (f"{time.strftime('%Y-%m-%d %H:%M')} at {head}{' (modified)' if dirty else ''}"
                f" on {os.cpu_count()} cores")
        (HERE / f"{args.output}.json").write_text(json.dumps(
            {"measured": when, "runs": runs, "agreement": agree}, indent=1))  # fmt: skip
    _render(runs, agree, when, args.output)


def _render(runs, agree, when, output):
    best = {t: {k: min(r[k] for r in rs) for k in rs[0] if isinstance(rs[0][k], (int, float))}
            for t, rs in runs.items()}  # fmt: skip
    names = list(runs)
    ref, before = best["this tree"], best[names[1]]
    when = when if "cores" in when else f"{when} on 2 cores"  # the JSONs before 0.12.9's last
    lines = [f"Measured {when}: `python benchmarks/fk_compile.py` "
             f"({len(runs['this tree'])} rounds, the trees taking turns, a fresh process each, "
             "no persistent cache; the best of the rounds). Trees: " + "; ".join(
                 f"{t} {rs[0]['version']} ({rs[0]['package']})" for t, rs in runs.items())
             + ".", "", "| | " + " | ".join(names) + f" | this tree / {names[1]} |",
             "|---|" + "---|" * (len(names) + 1)]  # fmt: skip
    for key, label in ROWS:
        cells = []
        for t in names:
            v = best[t].get(key)
            cells.append("" if v is None else f"{v:d}" if key == "fk_fusions" else
                         f"{v * 1e3:.1f} ms" if "run" in key else f"{v:.2f} s")  # fmt: skip
        ratio = f"{ref[key] / before[key]:.2f}x" if key in before and key in ref else ""
        if not any(cells):
            continue
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {ratio} |")
    lines += ["", "What the trees computed (against this tree's first round):", ""]
    for t, a in agree.items():
        text = (f"- {t}: rounds identical {a['rounds_identical']}; FK valid masks equal "
                f"{a['fk_valid_equal']}, iterations equal {a['fk_iterations_equal']}, largest "
                f"pose difference {a['fk_max_pose_diff']:.1e}; pooled valid equal "
                f"{a['pooled_valid_equal']}, iterations equal {a['pooled_iterations_equal']}, "
                f"largest pose difference {a['pooled_max_pose_diff']:.1e}")
        if "kept_commands_equal" in a:  # pose differences: rotation entries and metres
            text += (f"; the sampler's kept commands, counts and draws equal "
                     f"{a['kept_commands_equal']}, their poses within "
                     f"{a['kept_max_pose_diff']:.1e} m")
            if "pos_err_mean_sum_relative" in a:
                text += (f"; the study's mean position errors, summed, within "
                         f"{a['pos_err_mean_sum_relative']:.1e} relative")
            elif "pos_err_mean_max_relative" in a:  # the first format: per element
                text += (f"; the study's mean position errors within "
                         f"{a['pos_err_mean_max_relative']:.1e} relative, element by element")
            if "study_valid_differ" in a:
                text += (f"; its valid flags differ in {a['study_valid_differ']} of "
                         f"{a['study_valid_size']} (trial, point) pairs")
        lines.append(text + ".")
    (HERE / f"{output}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
