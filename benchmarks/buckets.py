"""Does a campaign that shares a bucket with one already run start warm? (issue 55)

For each campaign below, a fresh cache is filled by a first campaign of the same bucket,
then the campaign itself runs twice (`stewart-jax calibrate`, fresh processes): its first
run against its own second run (target at most 1.25x). Best of `--repeats` (each repeat a
cache of its own, so every first run is a first run), for this checkout and, with
`--baseline PYTHON` (a venv of a pinned commit, e.g. 1221951), for that one in the same
run. The campaigns are `compile_audit.campaigns`' (the shipped example, one property
changed).

    python benchmarks/buckets.py [--repeats 3] [--baseline /path/to/venv/bin/python]

Writes `buckets_results.{json,md}` beside this file.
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
sys.path.insert(0, str(HERE.parent))
from benchmarks.compile_audit import EXAMPLE, campaigns  # noqa: E402

# (the campaign, the campaign that filled the cache before it, options)
CASES = [
    ("first102", "all", []),
    ("17/leg", "all", []),
    ("outlier", "all", ["--reject-outliers"]),
    ("sessions60", "sessions54", []),
    ("first102", "all", ["--method", "joint"]),
    ("first102", "all", ["--method", "per-leg"]),
]


def _run(python, csv, options, cache, out):
    env = dict(os.environ, STEWART_JAX_CACHE_DIR=str(cache))
    argv = [python, "-m", "stewart_jax", "calibrate", "--nominal", str(EXAMPLE / "nominal.json"),
            "--measurements", str(csv), "--output", str(out), "--overwrite", *options]
    t0 = time.perf_counter()  # run outside the checkout: `-m` imports from the cwd first
    subprocess.run(argv, env=env, check=True, capture_output=True, cwd=cache.parent)
    return time.perf_counter() - t0


def measure(python, files, root, repeats) -> list[dict]:
    rows = []
    for campaign, filler, options in CASES:
        firsts, seconds = [], []
        try:
            for _ in range(repeats):
                cache = root / f"cache-{time.monotonic_ns()}"
                out = root / "out.json"
                _run(python, files[filler], options, cache, out)  # the bucket's programs
                firsts.append(_run(python, files[campaign], options, cache, out))
                seconds.append(_run(python, files[campaign], options, cache, out))
        except subprocess.CalledProcessError as e:  # e.g. no session column before 0.11
            why = (e.stderr or b"").decode().strip().splitlines()[-1:] or ["failed"]
            rows.append({"campaign": campaign, "after": filler, "options": options,
                         "error": why[0][:160]})  # fmt: skip
            print(f"{python}: {campaign}: {why[0][:160]}", flush=True)
            continue
        rows.append({"campaign": campaign, "after": filler, "options": options,
                     "first_s": min(firsts), "second_s": min(seconds),
                     "firsts_s": firsts, "seconds_s": seconds,
                     "ratio": min(firsts) / min(seconds)})  # fmt: skip
        r = rows[-1]
        print(f"{python}: {campaign} {' '.join(options)}: first {r['first_s']:.2f} s, "
              f"second {r['second_s']:.2f} s, {r['ratio']:.2f}x", flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", help="a pinned commit's venv python, measured alike")
    ap.add_argument("--baseline-name", default="1221951")
    ap.add_argument("--baseline-only", action="store_true",
                    help="keep this checkout's rows of the last results file")
    args = ap.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix="buckets-"))
    files = campaigns(root)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=HERE).stdout.strip()  # fmt: skip
    kept = HERE / "buckets_results.json"
    if args.baseline_only and kept.exists():  # this checkout's rows from an earlier run
        results = {k: v for k, v in json.loads(kept.read_text())["results"].items()
                   if k != args.baseline_name}  # fmt: skip
    else:
        results = {commit: measure(sys.executable, files, root, args.repeats)}
    if args.baseline:
        results[args.baseline_name] = measure(args.baseline, files, root, args.repeats)
    (HERE / "buckets_results.json").write_text(json.dumps(
        {"date": time.strftime("%Y-%m-%d"), "results": results}, indent=1))
    lines = [f"Measured {time.strftime('%Y-%m-%d')} on {os.cpu_count()} cores, one run of "
             "`python benchmarks/buckets.py`: a fresh cache filled by a campaign of the same "
             "bucket ('after'), then the campaign's first and second runs (`stewart-jax "
             f"calibrate`, fresh processes), best of {args.repeats} (a cache each). Target: "
             "first at most 1.25x second.", "",
             "| commit | campaign | after | options | first | second | first / second |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, rows in results.items():
        for r in rows:
            if "error" in r:
                lines.append(f"| {name} | {r['campaign']} | {r['after']} | "
                             f"{' '.join(r['options']) or '-'} | not run: {r['error']} | | |")
                continue
            lines.append(f"| {name} | {r['campaign']} | {r['after']} | "
                         f"{' '.join(r['options']) or '-'} | {r['first_s']:.2f} s | "
                         f"{r['second_s']:.2f} s | {r['ratio']:.2f}x |")
    (HERE / "buckets_results.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
