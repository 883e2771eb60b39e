"""XLA:CPU's fusion emitters: what each costs to compile, how fast what it compiles runs, and
whether it computes the same (issue 55: what a cold run compiles).

    python benchmarks/emitters.py --before PYTHON --baseline PYTHON [--rounds 3]

Fresh processes, the settings taking turns at every row and round, best of the rounds:

- after: this tree (the classic emitters for the programs a command runs a few times,
  `cache.FEW_RUNS`; jaxlib's MLIR emitters for the rest);
- before: `--before`, the same code without that (the commit before it, MLIR everywhere);
- global: this tree with `XLA_FLAGS=--xla_cpu_use_fusion_emitters=false`, the classic
  emitters for every program (what the package does not do, and why);
- pinned: `--baseline`, the issue's pinned commit (cold rows only: the targets' ratios).

Rows: cold runs (the compilation cache and the store off) of the verbs the issue names,
wall and backend compile (`probe.py`); the hot loops' rates after compiling (FK from home on
random leg sets and on reachable poses, `calibrate_batch`, 64 Monte Carlo trials; `--rate-
rounds`); and how far each setting's results are from before's (the rates' outputs, the
calibrated geometry, the design's plan). Writes `emitters_results.{json,md}` beside this
file.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import stewart_jax as sj  # noqa: E402
from benchmarks.compile import _BATCH, _TRIAL, prepare  # noqa: E402
from benchmarks.targets import _FK, _FK_REACHABLE, _agreement  # noqa: E402

CLASSIC_FLAG = "--xla_cpu_use_fusion_emitters=false"
PYTHONS = {}  # setting -> interpreter (main fills it)


def _env(setting: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["STEWART_JAX_NO_CACHE"] = "1"
    if setting == "global":
        env["XLA_FLAGS"] = CLASSIC_FLAG
    return env


def _cold(setting: str, args: list[str], work: Path) -> dict:
    """One cold run of the CLI under `probe.py`: its wall and backend compile seconds."""
    result = work / "probe.json"
    result.unlink(missing_ok=True)
    run = subprocess.run([PYTHONS[setting], str(HERE / "probe.py"), str(result), "cli", *args],
                         env=_env(setting), cwd=work, capture_output=True, text=True)  # fmt: skip
    if run.returncode or not result.exists():
        raise RuntimeError(f"{args}: {run.stderr[-2000:]}")
    out = json.loads(result.read_text())
    return {"wall_s": out["wall_s"], "compile_s": out["backend_compile_s"],
            "tracing_s": out["tracing_s"]}  # fmt: skip


def _rate(setting: str, script: str, npz: Path, *args: str) -> dict:
    run = subprocess.run([PYTHONS[setting], "-c", script, str(npz), *args], env=_env(setting),
                         capture_output=True, text=True, cwd=tempfile.gettempdir())  # fmt: skip
    if run.returncode:
        raise RuntimeError(run.stderr[-2000:])
    return json.loads(run.stdout.strip().splitlines()[-1])


def verbs(data: Path) -> dict[str, list[str]]:
    ex = ["--nominal", f"{data}/ex/nominal.json", "--measurements", f"{data}/ex/measurements.csv"]
    rows = {
        "calibrate (default: output-error)": ["calibrate", *ex, "--output", "out.json",
                                              "--overwrite"],  # fmt: skip
        "calibrate --method joint": ["calibrate", *ex, "--method", "joint", "--output",
                                     "out.json", "--overwrite"],  # fmt: skip
        "calibrate --leg-scale --loss huber": ["calibrate", *ex, "--leg-scale", "--loss",
                                               "huber", "--method", "joint", "--output",
                                               "out.json", "--overwrite"],  # fmt: skip
        "reproduce --quick": ["reproduce", "--quick", "--output-dir", "rep", "--overwrite"],
    }
    rows["design --configurations 18 --restarts 2 --steps 100"] = [
        "design", "--configurations", "18", "--restarts", "2", "--steps", "100",
        "--output", "plan.csv", "--overwrite"]  # fmt: skip
    return rows


RATES = {  # name -> (script, argv beyond the npz, unit)
    "FK from home, random leg sets, N = 1e5": (_FK, ("100000",), "solves/s"),
    "FK, reachable poses, N = 1e5": (_FK_REACHABLE, ("100000",), "solves/s"),
    "calibrate_batch, joint, m = 18, batch 200": (_BATCH, ("200",), "calibrations/s"),
    "Monte Carlo trials, m = 18, noise V, batch 64": (_TRIAL, (), "trials/s"),
}


def _output(name: str, work: Path):
    """The run's result to compare across settings: the geometry, the plan, or None."""
    if name.startswith("calibrate"):
        geometry = sj.load_geometry(work / "out.json")
        return np.concatenate([np.ravel(a) for a in jax.tree.leaves(geometry)])
    if name.startswith("design"):
        return np.genfromtxt(work / "plan.csv", delimiter=",", skip_header=1)
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="python of the commit before")
    parser.add_argument("--baseline", required=True, help="python of the pinned commit")
    parser.add_argument("--baseline-name", default="1221951")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--rate-rounds", type=int, default=2)
    args = parser.parse_args()
    PYTHONS.update(after=sys.executable, before=args.before, pinned=args.baseline)
    PYTHONS["global"] = sys.executable
    work = Path(tempfile.mkdtemp(prefix="emitters-"))
    prepare(work, sys.executable)
    settings = ("after", "before", "global", "pinned")
    cold = {name: {s: [] for s in settings} for name in verbs(work)}
    rates = {name: {s: [] for s in settings[:3]} for name in RATES}
    agreement = {}
    for r in range(args.rounds):
        for name, argv in verbs(work).items():
            outputs = {}
            for setting in settings:
                cold[name][setting].append(_cold(setting, argv, work))
                print(f"round {r + 1} {name} {setting}: {cold[name][setting][-1]}", flush=True)
                result = _output(name, work) if r == 0 and setting != "pinned" else None
                if result is not None:
                    outputs[setting] = result
            for setting in ("after", "global"):
                if outputs:
                    agreement[f"{name}: {setting}"] = {"max_abs_diff_m": float(np.max(np.abs(
                        outputs[setting] - outputs["before"])))}  # fmt: skip
        if r >= args.rate_rounds:
            continue
        for name, (script, argv, _) in RATES.items():
            for setting in settings[:3]:
                npz = work / f"{setting}.npz"
                rates[name][setting].append(_rate(setting, script, npz, *argv)["per_s"])
                print(f"round {r + 1} {name} {setting}: {rates[name][setting][-1]:.1f}/s",
                      flush=True)  # fmt: skip
            if r == 0:
                for setting in ("after", "global"):
                    agreement[f"{name}: {setting}"] = _agreement(work / f"{setting}.npz",
                                                                 work / "before.npz")
    results = {
        "date": time.strftime("%Y-%m-%d"),
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                 text=True, cwd=HERE).stdout.strip(),  # fmt: skip
        "baseline": args.baseline_name,
        "rounds": args.rounds,
        "rate_rounds": args.rate_rounds,
        "cold": {n: {s: min(v, key=lambda x: x["wall_s"]) for s, v in d.items()}
                 for n, d in cold.items()},  # fmt: skip
        "cold_all": cold,
        "rates": {n: {s: max(v) for s, v in d.items()} for n, d in rates.items()},
        "rates_all": rates,
        "agreement": agreement,
    }
    (HERE / "emitters_results.json").write_text(json.dumps(results, indent=1) + "\n")
    (HERE / "emitters_results.md").write_text(_markdown(results))
    print(_markdown(results))


def _markdown(res: dict) -> str:
    pinned = res["baseline"]
    lines = [
        f"Measured {res['date']} at {res['commit']} on {os.cpu_count()} cores, "
        "`python benchmarks/emitters.py`: the settings in fresh processes taking turns, best "
        f"of {res['rounds']} (the rates: of {res['rate_rounds']}); cold = the compilation "
        "cache and the store off. after: this commit (the classic emitters for the programs "
        "a command runs a few times); before: the commit before it (MLIR emitters "
        "everywhere); global: this commit with the classic emitters for every program "
        f"(`XLA_FLAGS={CLASSIC_FLAG}`); {pinned}: the issue's pinned commit.",
        "",
        f"| cold run | after | before | global | {pinned} | after / before | after / {pinned} "
        "| compile: after | before | global |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, d in res["cold"].items():
        a, b, g, p = (d[s] for s in ("after", "before", "global", "pinned"))
        lines.append(
            f"| {name} | {a['wall_s']:.2f} s | {b['wall_s']:.2f} s | {g['wall_s']:.2f} s | "
            f"{p['wall_s']:.2f} s | {a['wall_s'] / b['wall_s']:.2f}x | "
            f"{a['wall_s'] / p['wall_s']:.2f}x | {a['compile_s']:.2f} s | "
            f"{b['compile_s']:.2f} s | {g['compile_s']:.2f} s |")  # fmt: skip
    lines += ["", "| after compiling | after | before | global | after / before | "
              "global / before |", "|---|---|---|---|---|---|"]  # fmt: skip
    for name, d in res["rates"].items():
        unit = RATES[name][2]
        lines.append(f"| {name} | {d['after']:.1f} {unit} | {d['before']:.1f} {unit} | "
                     f"{d['global']:.1f} {unit} | {d['after'] / d['before']:.2f}x | "
                     f"{d['global'] / d['before']:.2f}x |")  # fmt: skip
    lines += ["", "| results against before's | difference |", "|---|---|"]
    for name, d in res["agreement"].items():
        text = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                         for k, v in d.items())  # fmt: skip
        lines.append(f"| {name} | {text} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
