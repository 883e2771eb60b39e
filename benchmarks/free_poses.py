"""Free-pose sampling's rate (issue 56, item 2): `simulate_free_poses` of 108 poses after
compiling, best of 7 calls on new keys, in a fresh process per tree, the trees taking turns
(this tree against the pinned 223c64c, and optionally the commit before), on the default
workspace and a wider one (±0.1 m, 30°), where more candidates fail the closed-form
conditions. The poses drawn must be the same in every tree (their commands' sum printed).

    python benchmarks/free_poses.py --baseline PYTHON [--before PYTHON] [--rounds 3]

Writes `free_poses_results.{json,md}` beside this file.
"""

import argparse
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
WORKSPACES = {"default (±0.05 m, 10°)": (0.05, 0.05, 0.05, 10.0),
              "wide (±0.1 m, 30°)": (0.1, 0.1, 0.1, 30.0)}  # fmt: skip

PROBE = textwrap.dedent("""
    import json, sys, time
    import jax, numpy as np
    import stewart_jax as sj
    from stewart_jax.campaign.simulation import simulate_free_poses
    truth = sj.perturb_geometry(jax.random.PRNGKey(0), sj.zhuang_roth_1993(), 0.03, 0.01)
    out = {}
    for name, ws in json.loads(sys.argv[1]).items():
        simulate_free_poses(jax.random.PRNGKey(1), truth, 108, workspace=tuple(ws))
        times, sums = [], []
        for k in range(7):
            t0 = time.perf_counter()
            c = simulate_free_poses(jax.random.PRNGKey(k + 2), truth, 108, workspace=tuple(ws))
            times.append(time.perf_counter() - t0)
            sums.append(float(np.asarray(c.measurements.commands).sum()))
        out[name] = {"best_s": min(times), "commands_sum": sums}
    print(json.dumps(out))
""")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", required=True, help="python of 223c64c")
    parser.add_argument("--before", help="python of the commit before")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    trees = {"this tree": sys.executable, "223c64c": args.baseline}
    if args.before:
        trees["before"] = args.before
    runs = {t: [] for t in trees}
    for _ in range(args.rounds):
        for tree, python in trees.items():
            run = subprocess.run([python, "-c", PROBE, json.dumps(WORKSPACES)], cwd="/tmp",
                                 capture_output=True, text=True, check=True)  # fmt: skip
            runs[tree].append(json.loads(run.stdout.strip().splitlines()[-1]))
    best = {t: {w: min(r[w]["best_s"] for r in rs) for w in WORKSPACES} for t, rs in runs.items()}
    same = {t: all(r[w]["commands_sum"] == runs["this tree"][0][w]["commands_sum"]
                   for r in rs for w in WORKSPACES) for t, rs in runs.items()}  # fmt: skip
    stamp = time.strftime("%Y-%m-%d %H:%M")
    lines = [f"Measured {stamp} on this machine: `python benchmarks/free_poses.py`, "
             f"`simulate_free_poses` of 108 poses after compiling, best of 7 calls x "
             f"{args.rounds} fresh processes a tree, the trees taking turns.", "",
             "| workspace | " + " | ".join(trees) + " | against 223c64c |",
             "|---|" + "---|" * (len(trees) + 1)]  # fmt: skip
    for w in WORKSPACES:
        lines.append(f"| {w} | " + " | ".join(f"{best[t][w] * 1e3:.1f} ms" for t in trees)
                     + f" | {best['223c64c'][w] / best['this tree'][w]:.2f}x |")  # fmt: skip
    lines += ["", "The same poses as this tree's: " + ", ".join(
        f"{t} {'yes' if s else 'NO'}" for t, s in same.items()) + "."]  # fmt: skip
    (HERE / "free_poses_results.md").write_text("\n".join(lines) + "\n")
    (HERE / "free_poses_results.json").write_text(json.dumps(
        {"measured": stamp, "best_s": best, "same_poses": same, "runs": runs}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
