"""Issue 55's cold and warm rows, this tree against the commit before and the pinned one, in
one run (fresh processes, the trees taking turns at every row and round, best of the
rounds).

    python benchmarks/cold_warm.py --before PYTHON --baseline PYTHON [--rounds 3]

Rows:
- cold (the compilation cache and the store off, `probe.py`): `calibrate` of the shipped
  example (the default method), `--method joint`, `design --configurations 18 --restarts 2
  --steps 100`, `reproduce --quick`;
- warm (a cache of the row's own, filled by a first run): the example's `calibrate`, the
  whole command and `python -c "import stewart_jax"` (beyond the import: their
  difference); the same design.

It also compares what the trees wrote (the last warm runs' files, which the cold runs wrote
too): the calibrated geometry, the design's plan. Writes
`cold_warm_results.{json,md}` beside this file. Run it with nothing else on the machine.
"""

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
EXAMPLE = HERE.parent / "stewart_jax" / "data" / "example"
CALIBRATE = ["calibrate", "--nominal", str(EXAMPLE / "nominal.json"),
             "--measurements", str(EXAMPLE / "measurements.csv")]  # fmt: skip
DESIGN = ["design", "--nominal", str(EXAMPLE / "nominal.json"), "--configurations", "18",
          "--restarts", "2", "--steps", "100"]  # fmt: skip
COLD = {
    "calibrate (example, default method)": (CALIBRATE, "--output", "calibrated.json"),
    "calibrate --method joint": (CALIBRATE + ["--method", "joint"], "--output", "joint.json"),
    "design 18/2/100": (DESIGN, "--output", "plan.csv"),
    "reproduce --quick": (["reproduce", "--quick"], "--output-dir", "reproduced"),
}
WARM = {"calibrate (example)": COLD["calibrate (example, default method)"],
        "design 18/2/100": COLD["design 18/2/100"]}  # fmt: skip
TARGETS = {"calibrate (example, default method)": 0.4, "design 18/2/100": 0.35,
           "reproduce --quick": 0.5}  # fmt: skip


def _env(cache: Path | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("STEWART_JAX")}
    if cache is None:
        env["STEWART_JAX_NO_CACHE"] = "1"
    else:
        env["STEWART_JAX_CACHE_DIR"] = str(cache)
    return env


def _cli(python: str, args: list[str], work: Path, cache: Path | None) -> float:
    """Wall seconds of one `stewart-jax ARGS` process (import included), as its console
    script runs it: `cli.run` where the tree has it (0.12.7: it ends with `os._exit`),
    else `sys.exit(cli.main())`."""
    code = ("import sys\ntry:\n    from stewart_jax.cli import run\nexcept ImportError:\n"
            "    from stewart_jax.cli import main\n    run = lambda: sys.exit(main())\nrun()")
    t0 = time.perf_counter()
    run = subprocess.run([python, "-c", code, *args, "--overwrite"], cwd=work,
                         env=_env(cache), capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - t0
    if run.returncode not in (0, 3):
        raise RuntimeError(f"{python} {' '.join(args)}: exit {run.returncode}\n"
                           f"{run.stderr[-3000:]}")
    return wall


def _import(python: str, work: Path, cache: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([python, "-c", "import stewart_jax"], cwd=work, env=_env(cache), check=True)
    return time.perf_counter() - t0


def _cold(python: str, row: str, work: Path) -> dict:
    base, flag, name = COLD[row]
    result = work / "probe.json"
    result.unlink(missing_ok=True)
    run = subprocess.run([python, str(HERE / "probe.py"), str(result), "cli", *base, flag,
                          name, "--overwrite"], cwd=work, env=_env(None),
                         capture_output=True, text=True)  # fmt: skip
    if run.returncode not in (0, 3) or not result.exists():
        raise RuntimeError(f"{python} {row}: exit {run.returncode}\n{run.stderr[-3000:]}")
    probe = json.loads(result.read_text())
    return {"wall_s": probe["wall_s"], "backend_compile_s": probe["backend_compile_s"],
            "tracing_s": probe["tracing_s"]}  # fmt: skip


def _geometry(path: Path) -> np.ndarray:
    g = json.loads(path.read_text())
    return np.concatenate([np.ravel(g[k]) for k in ("base", "plate", "offsets")])


def _plan(path: Path) -> np.ndarray:
    rows = [r for r in csv.reader(path.open()) if r and not r[0].startswith("#")][1:]
    return np.array(rows, float)


def _verdict(row: str, ratio: float) -> str:
    """The target column of a cold row at `ratio` against the pinned commit."""
    target = TARGETS.get(row)
    return "" if target is None else f"{target}x: {'met' if ratio <= target else 'not met'}"


def _rerun(row: str, trees: dict, rounds: int, root: Path, output: str) -> None:
    """One cold row again, the trees taking turns, best of `rounds`."""
    runs = {t: [] for t in trees}
    for r in range(rounds):
        for i, (tree, python) in enumerate(trees.items()):
            work = root / f"w{i}"
            work.mkdir(exist_ok=True)
            runs[tree].append(_cold(python, row, work))
            print(f"round {r + 1} cold {row} {tree}: {runs[tree][-1]['wall_s']:.2f} s", flush=True)
    (HERE / f"{output}.json").write_text(json.dumps(
        {"row": row, "rounds": rounds, "trees": trees, "cold": runs}, indent=1))  # fmt: skip
    mine, before, pinned = list(trees)
    best = {t: min(x["wall_s"] for x in runs[t]) for t in trees}
    ratio = best[mine] / best[pinned]
    verdict = _verdict(row, ratio)
    lines = [f"Measured {time.strftime('%Y-%m-%d %H:%M')} on {os.cpu_count()} cores: `python "
             f"benchmarks/cold_warm.py --cold-row '{row}'`, best of {rounds}:", "",
             f"| cold {row} | this tree | {before} | {pinned} | against {pinned} | target |",
             "|---|---|---|---|---|---|",
             f"| best | {best[mine]:.2f} s | {best[before]:.2f} s | {best[pinned]:.2f} s | "
             f"{ratio:.2f}x | {verdict} |", "",
             "Every round: " + "; ".join(f"{t} " + ", ".join(
                 f"{x['wall_s']:.1f}" for x in runs[t]) for t in trees)]  # fmt: skip
    (HERE / f"{output}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", required=True, help="python of the commit before")
    parser.add_argument("--baseline", required=True, help="python of the pinned commit")
    parser.add_argument("--before-name", default="0.12.2")
    parser.add_argument("--baseline-name", default="1221951")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cold-row", choices=list(COLD),
                        help="rerun only this cold row (its rounds disagreed by more than "
                             "20 %%): writes --output's {json,md}")  # fmt: skip
    parser.add_argument("--output", default="cold_warm_rerun_results",
                        help="--cold-row's results files, without .json or .md")
    args = parser.parse_args()
    trees = {"this tree": sys.executable, args.before_name: args.before,
             args.baseline_name: args.baseline}
    root = Path(tempfile.mkdtemp(prefix="cold_warm_"))
    if args.cold_row:
        _rerun(args.cold_row, trees, args.rounds, root, args.output)
        shutil.rmtree(root, ignore_errors=True)
        return
    work = {t: root / f"w{i}" for i, t in enumerate(trees)}
    for w in work.values():
        w.mkdir()
    cold = {row: {t: [] for t in trees} for row in COLD}
    warm = {row: {t: [] for t in trees} for row in WARM}
    imports = {t: [] for t in trees}
    for r in range(args.rounds):
        for row in COLD:
            for tree, python in trees.items():
                cold[row][tree].append(_cold(python, row, work[tree]))
                print(f"round {r + 1} cold {row} {tree}: {cold[row][tree][-1]['wall_s']:.2f} s",
                      flush=True)  # fmt: skip
    for tree, python in trees.items():  # each warm row's own cache, filled once
        for row, (base, flag, name) in WARM.items():
            cache = root / f"cache-{list(trees).index(tree)}-{list(WARM).index(row)}"
            _cli(python, base + [flag, name], work[tree], cache)
    for r in range(args.rounds):
        for tree, python in trees.items():
            cache = root / f"cache-{list(trees).index(tree)}-0"
            imports[tree].append(_import(python, work[tree], cache))
            for row, (base, flag, name) in WARM.items():
                cache = root / f"cache-{list(trees).index(tree)}-{list(WARM).index(row)}"
                warm[row][tree].append(_cli(python, base + [flag, name], work[tree], cache))
            print(f"round {r + 1} warm {tree}: import {imports[tree][-1]:.2f} s, "
                  + ", ".join(f"{row} {warm[row][tree][-1]:.2f} s" for row in WARM), flush=True)
    mine, before, pinned = list(trees)
    agree = {
        f"geometry, {t}": float(np.abs(_geometry(work[mine] / "calibrated.json")
                                       - _geometry(work[t] / "calibrated.json")).max())
        for t in (before, pinned)
    } | {
        f"plan, {before}": float(np.abs(_plan(work[mine] / "plan.csv")
                                        - _plan(work[before] / "plan.csv")).max()),
    }  # fmt: skip
    best = lambda runs, key="wall_s": min(x[key] for x in runs)  # noqa: E731
    out = {"rounds": args.rounds, "trees": trees, "cold": cold, "warm": warm,
           "imports": imports, "agreement": agree}  # fmt: skip
    (HERE / "cold_warm_results.json").write_text(json.dumps(out, indent=1))
    head = subprocess.run(["git", "-C", str(HERE.parent), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True).stdout.strip()  # fmt: skip
    lines = [
        f"Measured {time.strftime('%Y-%m-%d %H:%M')} at {head} on {os.cpu_count()} cores: "
        f"`python benchmarks/cold_warm.py`, fresh processes, the trees taking turns, best of "
        f"{args.rounds} (wall inside the process, import included).", "",
        f"| cold: no cache, no store | this tree | {before} | {pinned} | against {pinned} "
        "| target | backend compile (this tree, theirs) |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for row in COLD:
        m, b, p = (best(cold[row][t]) for t in trees)
        verdict = _verdict(row, m / p)
        lines.append(f"| {row} | {m:.2f} s | {b:.2f} s | {p:.2f} s | {m / p:.2f}x | {verdict} | "
                     f"{best(cold[row][mine], 'backend_compile_s'):.1f} s, "
                     f"{best(cold[row][pinned], 'backend_compile_s'):.1f} s |")
    lines += ["", "Every round's cold wall:", ""]
    for row in COLD:
        lines.append(f"- {row}: " + "; ".join(
            f"{t} " + ", ".join(f"{x['wall_s']:.1f}" for x in cold[row][t]) for t in trees))
    lines += ["", f"| warm (a filled cache) | this tree | {before} | {pinned} |",
              "|---|---|---|---|"]
    lines.append("| `import stewart_jax` | " + " | ".join(f"{min(imports[t]):.2f} s" for t in trees)
                 + " |")  # fmt: skip
    for row in WARM:
        lines.append(f"| {row}, whole command | " + " | ".join(
            f"{min(warm[row][t]):.2f} s" for t in trees) + " |")
    lines.append("| calibrate (example), beyond the import (target 0.5 s) | " + " | ".join(
        f"{min(warm['calibrate (example)'][t]) - min(imports[t]):.2f} s" for t in trees) + " |")
    lines += ["", "What the trees wrote (largest absolute difference, m):", ""]
    lines += [f"- {k}: {v:.2g}" for k, v in agree.items()]
    (HERE / "cold_warm_results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
