"""Issue 55, item 5: what a cold `design` waits for, against a pinned commit in the same run.

    python benchmarks/design_compile.py --baseline /path/to/pinned/venv/bin/python [--repeats 3]

The issue's row, `stewart-jax design --configurations 18 --restarts 2 --steps 100`, in fresh
processes (`probe.py`), each interpreter in turn, `--repeats` rounds:

- cold: the compilation cache and the store off (`STEWART_JAX_NO_CACHE=1`), the issue's
  "empty cache and no store";
- first run: an empty cache directory, as a new user's first command (the store on);
- warm: that directory again, now full.

The best of the rounds per row, with the backend compile seconds of the largest programs
(by the name JAX compiles them under) of the best cold run. Writes
`design_compile_results.{json,md}` beside this file.
"""

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent))
from benchmarks.compile import _probe  # noqa: E402

ARGS = ["cli", "design", "--configurations", "18", "--restarts", "2", "--steps", "100",
        "--output", "plan.csv", "--overwrite"]  # fmt: skip


def _design_probe(python: str, env: dict, cwd: Path) -> dict:
    """One fresh-process design (`compile._probe`), with the plan it wrote."""
    return _probe(python, ARGS, env, cwd) | {"plan": (cwd / "plan.csv").read_text()}


def measure(pythons: dict[str, str], repeats: int) -> dict:
    base = {k: v for k, v in os.environ.items()
            if k not in ("XLA_FLAGS", "STEWART_JAX_NO_CACHE", "STEWART_JAX_CACHE_DIR")}  # fmt: skip
    runs = {name: {"cold": [], "first": [], "warm": []} for name in pythons}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for _ in range(repeats):
            for name, python in pythons.items():
                cold = dict(base, STEWART_JAX_NO_CACHE="1")
                runs[name]["cold"].append(_design_probe(python, cold, work))
                cache = work / f"cache-{name}"
                shutil.rmtree(cache, ignore_errors=True)
                env = dict(base, STEWART_JAX_CACHE_DIR=str(cache))
                runs[name]["first"].append(_design_probe(python, env, work))
                runs[name]["warm"].append(_design_probe(python, env, work))
    return runs


def summarise(runs: dict) -> dict:
    out = {}
    for name, rows in runs.items():
        best = {k: min(v, key=lambda r: r["process_wall_s"]) for k, v in rows.items()}
        out[name] = {
            **{f"{k}_s": best[k]["process_wall_s"] for k in best},
            **{f"{k}_all_s": [r["process_wall_s"] for r in rows[k]] for k in rows},
            "cold_compile_s": best["cold"]["backend_compile_s"],
            "cold_tracing_s": best["cold"]["tracing_s"],
            "first_compile_s": best["first"]["backend_compile_s"],
            "programs": best["cold"]["programs"],
            "largest": dict(list(best["cold"]["compiled"].items())[:6]),
            "plans_identical": len({r["plan"] for k in rows for r in rows[k]}) == 1,
            "plan": best["cold"]["plan"],
        }
    return out


def markdown(summary: dict, names: list[str], when: str) -> str:
    ours, pinned = names
    a, b = summary[ours], summary[pinned]
    lines = [f"Measured {when} on {os.cpu_count()} cores: `python benchmarks/design_compile.py`, "
             "`design --configurations 18 --restarts 2 --steps 100`, fresh processes, the best "
             f"of {len(a['cold_all_s'])} rounds (each round both interpreters in turn).", "",
             f"| run | {ours} | {pinned} | ratio | {ours}, every round | {pinned}, every round |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for key, label in (("cold", "cold: no cache, no store"),
                       ("first", "first run: an empty cache"), ("warm", "warm")):  # fmt: skip
        x, y = a[f"{key}_s"], b[f"{key}_s"]
        lines.append(f"| {label} | {x:.1f} s | {y:.1f} s | {x / y:.2f}x | "
                     f"{', '.join(f'{v:.1f}' for v in a[f'{key}_all_s'])} | "
                     f"{', '.join(f'{v:.1f}' for v in b[f'{key}_all_s'])} |")  # fmt: skip
    lines += ["", "| the best cold run | " + ours + " | " + pinned + " |", "|---|---|---|",
              f"| backend compile | {a['cold_compile_s']:.1f} s | {b['cold_compile_s']:.1f} s |",
              f"| tracing | {a['cold_tracing_s']:.1f} s | {b['cold_tracing_s']:.1f} s |",
              f"| compile, the first run (store on) | {a['first_compile_s']:.1f} s | "
              f"{b['first_compile_s']:.1f} s |",
              f"| programs | {a['programs']} | {b['programs']} |", ""]  # fmt: skip
    for name in names:
        top = ", ".join(f"{k} {v:.1f} s" for k, v in summary[name]["largest"].items())
        lines.append(f"- {name}, the largest compiles (cold): {top}.")
    same = a["plan"] == b["plan"]
    lines += ["", f"- Every run of {ours} wrote the same plan: {a['plans_identical']}; "
              f"the same plan as {pinned}: {same}."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="the pinned venv's python")
    parser.add_argument("--baseline-name", default="1221951")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    names = ["this tree", args.baseline_name]
    runs = measure(dict(zip(names, [sys.executable, args.baseline])), args.repeats)
    summary = summarise(runs)
    when = time.strftime("%Y-%m-%d %H:%M")
    (HERE / "design_compile_results.json").write_text(json.dumps(
        {"measured": when, "rows": {k: {kk: vv for kk, vv in v.items() if kk != "plan"}
                                    for k, v in summary.items()}}, indent=1))  # fmt: skip
    text = markdown(summary, names, when)
    (HERE / "design_compile_results.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
