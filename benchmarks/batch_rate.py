"""`calibrate_batch`'s rate (issue 56, item 3): joint method, m = 18 (108 rows), a batch
of 200 campaigns, calibrations per second after compiling, best of 5, in a fresh process
per tree, the trees taking turns (this tree against the pinned 223c64c).

    python benchmarks/batch_rate.py --baseline PYTHON [--rounds 3] [--batch 200]

Uses only the public API both trees have (`perturb_geometry`, `simulate_measurements`,
`calibrate_batch`). Writes `batch_rate_results.{json,md}` beside this file.
"""

import argparse
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent

PROBE = textwrap.dedent("""
    import json, sys, time
    import jax, numpy as np
    import stewart_jax as sj
    batch = int(sys.argv[1])
    g = sj.zhuang_roth_1993()
    def campaign(seed):
        truth = sj.perturb_geometry(jax.random.PRNGKey(seed), g, 0.03, 0.01)
        return sj.simulate_measurements(jax.random.PRNGKey(seed + 1), truth,
                                        configurations=18, noise="V").measurements
    sets = [campaign(10 + 2 * k) for k in range(8)]
    stacked = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]),
                           *[sets[k % 8] for k in range(batch)])
    t0 = time.perf_counter()
    first = sj.calibrate_batch(g, stacked)
    jax.block_until_ready(first.covariance)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(sj.calibrate_batch(g, stacked).covariance)
        times.append(time.perf_counter() - t0)
    geo = first.geometry
    x = np.concatenate([np.asarray(geo.base), np.asarray(geo.plate),
                        np.asarray(geo.offsets)[..., None]], axis=-1)
    print(json.dumps({"first_s": compile_s, "best_s": min(times), "times": times,
                      "version": sj.__version__, "x": x.tolist(),
                      "iterations": np.asarray(first.diagnostics.iterations).tolist()}))
""")


def run(python, batch, cwd, path=None):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if path:  # this tree; the others import their own install
        env["PYTHONPATH"] = path
    out = subprocess.run([python, "-c", PROBE, str(batch)], capture_output=True, text=True,
                         cwd=cwd, check=True, env=env)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="python of the pinned commit")
    parser.add_argument("--baseline-name", default="223c64c")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch", type=int, default=200)
    parser.add_argument("--before", help="python of the commit before (optional)")
    parser.add_argument("--before-name", default="before")
    args = parser.parse_args()
    here = str(HERE.parent)  # this tree, whatever the python's own install
    trees = {"this tree": (sys.executable, here), args.baseline_name: (args.baseline, None)}
    if args.before:
        trees = {"this tree": trees["this tree"], args.before_name: (args.before, None),
                 args.baseline_name: trees[args.baseline_name]}  # fmt: skip
    results = {name: [] for name in trees}
    for r in range(args.rounds):
        for name, (python, path) in trees.items():
            # outside the repository, so that each python's own install is imported (this
            # tree's through PYTHONPATH)
            res = run(python, args.batch, "/", path)
            results[name].append(res)
            print(f"round {r + 1} {name}: {args.batch / res['best_s']:.0f} calibrations/s "
                  f"(first call {res['first_s']:.1f} s)", flush=True)
    best = {name: min(r["best_s"] for r in rs) for name, rs in results.items()}
    rate = {name: args.batch / b for name, b in best.items()}
    ours, base = results["this tree"][0], results[args.baseline_name][0]
    import numpy as np

    diff = float(np.max(np.abs(np.asarray(ours["x"]) - np.asarray(base["x"]))))
    it = np.abs(np.asarray(ours["iterations"]) - np.asarray(base["iterations"]))
    summary = {
        "batch": args.batch, "rounds": args.rounds, "rate_per_s": rate,
        "ratio": rate["this tree"] / rate[args.baseline_name],
        "version": ours["version"], "max_parameter_difference_m": diff,
        "max_iteration_difference": int(it.max()),
        "runs": {n: [{k: v for k, v in r.items() if k not in ("x", "iterations")} for r in rs]
                 for n, rs in results.items()},
    }  # fmt: skip
    (HERE / "batch_rate_results.json").write_text(json.dumps(summary, indent=2) + "\n")
    md = [
        "# `calibrate_batch`'s rate (issue 56, item 3)", "",
        f"Joint method, m = 18 (108 rows), batch {args.batch}, after compiling, best of 5 "
        f"calls in each of {args.rounds} fresh processes a tree, taking turns "
        f"(`benchmarks/batch_rate.py`).", "",
        "| tree | calibrations/s |", "|---|---|",
        *[f"| {n} | {rate[n]:.0f} |" for n in trees], "",
        f"Ratio: **{summary['ratio']:.2f}x** (target 1.3x). The identified parameters "
        f"agree with {args.baseline_name}'s to {diff:.1e} m, the iteration counts within "
        f"{summary['max_iteration_difference']}.", "",
    ]  # fmt: skip
    (HERE / "batch_rate_results.md").write_text("\n".join(md))
    print(f"ratio {summary['ratio']:.2f}x, parameters agree to {diff:.1e} m")


if __name__ == "__main__":
    main()
