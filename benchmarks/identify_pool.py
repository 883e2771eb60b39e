"""Where a chunk of the paper's study goes, and the identification in a pool of LM slots
against one vmapped loop (0.12.11, issue 56's full `reproduce` line).

    python benchmarks/identify_pool.py [--trials 250] [--pools 512 1024 2048 4096]

One process, the compilation cache off: `reproduce`'s first chunk (its study key and
points, seed 1993, 250 trials, 19 points: 28500 per-leg LM solves with the iterates
recorded, as `reproduce` runs them), each stage timed best of 3 after its compiling call:

- **the stages**: the sampler (`_sample_trials`), the identification
  (`_identify_trials`) with its LM as one vmapped loop (`pool=None`, 0.12.10's) and in a
  pool of each size, and the scores (`_score_trials`);
- **the profile that motivated the pool**: the LM iterations of the solves (mean,
  quantiles, the largest and the share of solves that reach it): a vmapped while loop
  runs every solve for the slowest one's iterations;
- **the bits**: each pool's solutions, iterations, diagnostics and iterates against the
  vmapped loop's (equal, or the largest difference).

Writes `identify_pool_results.{json,md}` beside this file.
"""

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

os.environ["STEWART_JAX_NO_CACHE"] = "1"
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import stewart_jax as sj  # noqa: E402
from benchmarks.timing import best_time, run_meta  # noqa: E402
from stewart_jax.model.geometry import as_float64, zhuang_roth_1993  # noqa: E402
from stewart_jax.studies import paper_trials as pt  # noqa: E402
from stewart_jax.studies.paper import _reproduction_inputs, study_points  # noqa: E402


def _difference(a, b) -> float | None:
    """None where `a` and `b` are equal (NaN in the same places), else the largest
    absolute difference."""
    a, b = np.asarray(a), np.asarray(b)
    if np.array_equal(a, b, equal_nan=True):
        return None
    both = np.isfinite(a) & np.isfinite(b)
    return float(np.max(np.abs(a[both].astype(float) - b[both].astype(float)), initial=0.0)
                 ) if np.array_equal(np.isfinite(a), np.isfinite(b)) else float("inf")  # fmt: skip


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=250)
    parser.add_argument("--pools", type=int, nargs="+", default=[512, 1024, 2048, 4096])
    args = parser.parse_args()
    settings = pt.StudySettings()
    nominal = as_float64(zhuang_roth_1993())
    points = tuple(study_points())
    key_study, _, _ = _reproduction_inputs(1993)
    keys = pt.split_keys(key_study, 1000)[: args.trials]
    truths = pt._truths_program(keys, nominal, settings)
    ms = np.array([p.configurations for p in points])
    noises = np.array([p.noise for p in points], np.float64)

    rows, outputs = {}, {}
    compile_s, sample_s = best_time(lambda: pt._sample_trials(keys, truths, settings))
    rows["sampler"] = {"compile_s": compile_s, "s": sample_s}
    unit, draws, ver = pt._sample_trials(keys, truths, settings)
    for pool in [None, *args.pools]:
        def identify(pool=pool):
            return pt._identify_trials(unit, draws, nominal, ms, noises, settings, True,
                                       pool=pool)  # fmt: skip
        compile_s, s = best_time(identify)
        name = "vmapped loop" if pool is None else f"pool of {pool}"
        rows[f"identification, {name}"] = {"compile_s": compile_s, "s": s, "pool": pool}
        outputs[pool] = jax.tree.map(np.asarray, identify())
        print(f"{name}: {s:.3f} s (compile {compile_s:.2f} s)", flush=True)
    x, offsets, diag = outputs[None]
    compile_s, score_s = best_time(lambda: pt._score_trials(
        x, offsets, diag, draws.found, ver, nominal, truths, ms, settings, True))  # fmt: skip
    rows["scores"] = {"compile_s": compile_s, "s": score_s}

    its = np.asarray(diag.iterations)
    profile = {
        "solves": int(its.size),
        "mean": float(its.mean()),
        "quantiles_50_90_99": np.quantile(its, [0.5, 0.9, 0.99]).tolist(),
        "largest": int(its.max()),
        "share_at_largest": float(np.mean(its == its.max())),
        "mean_by_point": {p.name: float(its[:, i].mean()) for i, p in enumerate(points)},
        "largest_by_point": {p.name: int(its[:, i].max()) for i, p in enumerate(points)},
    }
    names = ("x", "offsets", *(f.name for f in dataclasses.fields(diag)))
    bits = {}
    for pool in args.pools:
        flat = [*outputs[pool][:2], *(getattr(outputs[pool][2], n) for n in names[2:])]
        ref = [x, offsets, *(getattr(diag, n) for n in names[2:])]
        bits[pool] = {n: _difference(a, b) for n, a, b in zip(names, flat, ref)
                      if a is not None}  # fmt: skip
    result = {"version": sj.__version__, **run_meta(False), "trials": args.trials,
              "points": len(points), "stages": rows, "iterations": profile, "bits": bits}
    (HERE / "identify_pool_results.json").write_text(json.dumps(result, indent=2) + "\n")

    vm = rows["identification, vmapped loop"]["s"]
    lines = [f"# The study's identification in a pool of LM slots ({sj.__version__})", "",
             f"`python benchmarks/identify_pool.py --trials {args.trials}`: `reproduce`'s first "
             f"chunk ({args.trials} trials, {len(points)} points, "
             f"{profile['solves']} LM solves with their iterates recorded), one process, "
             "cache off, best of 3 after compiling.", "",
             "| stage | s | compile s | against the vmapped loop |", "|---|---|---|---|"]
    for name, row in rows.items():
        ratio = f"{vm / row['s']:.2f}x as fast" if "pool of" in name else ""
        lines.append(f"| {name} | {row['s']:.3f} | {row['compile_s']:.2f} | {ratio} |")
    lines += ["", f"LM iterations a solve: mean {profile['mean']:.2f}, median / 90 % / 99 % "
              f"{' / '.join(f'{q:g}' for q in profile['quantiles_50_90_99'])}, the largest "
              f"{profile['largest']} ({100 * profile['share_at_largest']:.2f} % of the solves): "
              f"the vmapped loop runs all {profile['solves']} for {profile['largest']}.", "",
              "| pool | equal to the vmapped loop |", "|---|---|"]
    for pool, diff in bits.items():
        off = {n: d for n, d in diff.items() if d is not None}
        lines.append(f"| {pool} | {'every field, bit for bit' if not off else ', '.join(f'{n} {d:.2g}' for n, d in off.items())} |")  # noqa: E501
    (HERE / "identify_pool_results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
