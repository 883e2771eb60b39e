"""Where a warm `stewart-jax calibrate` spends its time, stage by stage (issue 55, item 4).

A first process fills a cache of its own; then fresh processes (best of `--repeats`) run
the same command in-process under `cProfile`, after timing `import stewart_jax`. Each
profiled function's own time (`tottime`, exclusive) is put in one bucket:

- import: `import stewart_jax` (timed apart, before the profile);
- the CLI's stages (`cli.common._Clock`: reading, calibrate, prediction and diagnostics,
  writing), inclusive wall time;
- within them, exclusively: arithmetic (waiting for a program's result: `numpy.asarray`
  and `block_until_ready` on a running computation), executables from the persistent
  cache (`compilation_cache`), the exported-program store (reading and deserialising
  StableHLO), tracing and lowering (the rest of `jax._src`), XLA/jaxlib calls, the
  package's own Python, numpy and the rest.

    python benchmarks/warm_profile.py [--repeats 3] [--case example|leg-scale]

The leg-scale case is a 108-row campaign of the example's machine with reading scale
errors (`simulate --free 108 --scale-perturbation`), calibrated with `--method joint
--leg-scale`. Writes `warm_profile_results.{json,md}` beside this file.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
EXAMPLE = HERE.parent / "stewart_jax" / "data" / "example"

CHILD = r"""
import cProfile, io, json, pstats, sys, time, contextlib
t0 = time.perf_counter()
import stewart_jax
t1 = time.perf_counter()
from stewart_jax.cli import common, main
laps = []
lap = common._Clock.lap
def timed_lap(self, name):
    lap(self, name)
    laps.append((name, self.stages[name]))
common._Clock.lap = timed_lap
argv = json.loads(sys.argv[1])
pr = cProfile.Profile()
t2 = time.perf_counter()
pr.enable()
with contextlib.redirect_stdout(io.StringIO()):
    code = main(argv)
pr.disable()
t3 = time.perf_counter()
stats = pstats.Stats(pr).stats
rows = [(f[0], f[2], tt, ct) for f, (cc, nc, tt, ct, callers) in stats.items()]
print(json.dumps({"exit": code, "import_s": t1 - t0, "run_s": t3 - t2, "laps": laps,
                  "functions": rows}))
"""


def bucket(path: str, name: str) -> str:
    """The bucket of a profiled function by where it is defined."""
    if name in ("<method 'block_until_ready' of 'jaxlib._jax.ArrayImpl' objects>",) or (
            name == "<built-in method numpy.asarray>") or "_single_device_array_to_np" in name:
        return "arithmetic (waiting for results)"
    if "compilation_cache" in path or "compiler.py" in path:
        return "executables from the persistent cache"
    if "stewart_jax/numerics/store" in path or "jax/_src/export" in path or (
            "deserialize" in name):
        return "the store (StableHLO read, deserialised)"
    if "/jax/_src/" in path or "/jax/" in path:
        return "tracing, lowering, dispatch (jax Python)"
    if "jaxlib" in path or "<built-in method jaxlib" in name or "mlir" in name.lower():
        return "jaxlib / XLA calls"
    if "stewart_jax" in path:
        return "stewart_jax Python"
    if "numpy" in path or "scipy" in path:
        return "numpy, scipy"
    return "other (I/O, json, Python built-ins)"


def profile(argv, env, repeats) -> dict:
    runs = []
    for _ in range(repeats):
        out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(argv)], env=env,
                             capture_output=True, text=True, check=True)  # fmt: skip
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    best = min(runs, key=lambda r: r["import_s"] + r["run_s"])
    buckets = {}
    for path, name, tottime, _ in best["functions"]:
        key = bucket(path, name)
        buckets[key] = buckets.get(key, 0.0) + tottime
    top = sorted(best["functions"], key=lambda f: -f[2])[:15]
    laps = [(name, total) for name, total in best["laps"]]
    return {"exit": best["exit"], "import_s": best["import_s"], "run_s": best["run_s"],
            "all_runs_s": [r["import_s"] + r["run_s"] for r in runs], "stages": laps,
            "buckets": dict(sorted(buckets.items(), key=lambda kv: -kv[1])),
            "top_functions": [{"function": f"{p}:{n}", "tottime_s": t} for p, n, t, _ in top]}


def best_wall(command, env, repeats) -> float:
    """The best wall time of `repeats` runs of a whole command (a fresh process each)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(command, env=env, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return min(times)


def leg_scale_campaign(root: Path) -> Path:
    env = dict(os.environ)
    subprocess.run([sys.executable, "-m", "stewart_jax", "simulate", "--nominal",
                    str(EXAMPLE / "nominal.json"), "--output-dir", str(root / "scale"),
                    "--free", "108", "--noise", "V", "--scale-perturbation", "0.002",
                    "--seed", "55"], env=env, check=True, capture_output=True)  # fmt: skip
    return root / "scale" / "measurements.csv"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--case", choices=("example", "leg-scale", "both"), default="both")
    args = ap.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix="warm-profile-"))
    env = dict(os.environ, STEWART_JAX_CACHE_DIR=str(root / "cache"))
    cases = {}
    if args.case in ("example", "both"):
        cases["example"] = ["calibrate", "--nominal", str(EXAMPLE / "nominal.json"),
                            "--measurements", str(EXAMPLE / "measurements.csv"), "--output",
                            str(root / "example.json"), "--overwrite"]  # fmt: skip
    if args.case in ("leg-scale", "both"):
        csv = leg_scale_campaign(root)
        cases["leg-scale"] = ["calibrate", "--nominal", str(EXAMPLE / "nominal.json"),
                              "--measurements", str(csv), "--method", "joint", "--leg-scale",
                              "--output", str(root / "scale.json"), "--overwrite"]  # fmt: skip
    results = {}
    for name, cli in cases.items():
        subprocess.run([sys.executable, "-m", "stewart_jax", *cli], env=env, check=True,
                       capture_output=True)  # fmt: skip  (fills the cache)
        results[name] = profile(cli, env, args.repeats)
        r = results[name]
        r["whole_s"] = best_wall([sys.executable, "-m", "stewart_jax", *cli], env,
                                 args.repeats)  # fmt: skip
        if name == "leg-scale":  # the user's own scipy script, whole, imports included
            r["scipy_script_s"] = best_wall([sys.executable, str(HERE / "scipy_leg_scale.py"),
                                             str(EXAMPLE / "nominal.json"), str(csv)], env,
                                            args.repeats)  # fmt: skip
        print(f"{name}: import {r['import_s']:.2f} s, run {r['run_s']:.2f} s, whole "
              f"{r['whole_s']:.2f} s" + (f", scipy script {r['scipy_script_s']:.2f} s"
                                         if "scipy_script_s" in r else ""))  # fmt: skip
        for k, v in r["buckets"].items():
            print(f"    {k}: {v:.3f} s")
    write(results)


def write(results):
    import jax

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=HERE).stdout.strip()  # fmt: skip
    (HERE / "warm_profile_results.json").write_text(json.dumps(
        {"date": time.strftime("%Y-%m-%d"), "commit": commit, "cases": results}, indent=1))
    lines = [f"Measured {time.strftime('%Y-%m-%d')} at {commit} on {os.cpu_count()} cores "
             f"(jax {jax.__version__}): `python benchmarks/warm_profile.py`, a warm cache, "
             "fresh processes, the best of the repeats.", ""]  # fmt: skip
    for name, r in results.items():
        lines += [f"## {name}", "",
                  f"import {r['import_s']:.2f} s; the command beyond it {r['run_s']:.2f} s "
                  f"(runs, import included: {', '.join(f'{s:.2f}' for s in r['all_runs_s'])} s"
                  "; profiled)", "",
                  f"The whole command, a fresh process, not profiled: {r['whole_s']:.2f} s"
                  + (f"; the scipy script (`scipy_leg_scale.py`, whole): "
                     f"{r['scipy_script_s']:.2f} s, ratio "
                     f"{r['whole_s'] / r['scipy_script_s']:.2f}x (target at most 3x)"
                     if "scipy_script_s" in r else ""), "",
                  "| stage (the CLI's clock, inclusive) | s |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in r["stages"]]
        lines += ["", "| where, exclusive (cProfile tottime) | s |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in r["buckets"].items()]
        lines += ["", "| top functions (tottime) | s |", "|---|---|"]
        lines += [f"| `{f['function'][-90:]}` | {f['tottime_s']:.3f} |"
                  for f in r["top_functions"]]
        lines.append("")
    (HERE / "warm_profile_results.md").write_text("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
