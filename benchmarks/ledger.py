"""The compile ledger: what every CLI verb and the test suite's slowest tests spend on XLA
against what they spend on work, ours beside the pinned commit's from the same run.

    python -m benchmarks --ledger [--baseline PYTHON] [--only NAME ...]
    python -m benchmarks --ledger --suite-ledger DIR    # + the suite's 20 slowest tests

For each verb (`verbs`), fresh processes per interpreter, the interpreters taking turns at
every step (`interleaved_profiles`): a cold run with XLA's HLO dump on (each program's size,
lines of HLO text after optimisation, by its own name), the run that fills an empty cache,
then rounds of a cold run (the compilation cache off: the wall time, its tracing, lowering
and backend compile seconds from `jax.monitoring`, each program's compile seconds) and a
warm one (the cache full, as every later run of the verb), the fastest of each kept:
`COLD_REPEATS` rounds for the short verbs, one for the long ones (`LONG_VERBS`).

The run column is the warm wall less the warm `import stewart_jax` (what a verb costs when
nothing is compiled); `other` is the cold wall less the import, tracing, lowering and
compile (the work and the Python around it, cold).

The suite's rows come from a run of the README's test command with `STEWART_JAX_LEDGER=DIR`
(`tests/conftest.py` writes one JSON line per test and worker there: its wall seconds,
setup included, and the tracing, lowering and compile seconds and programs inside it).
"""

import json
import os
import shutil
import sys
import time
from pathlib import Path

from benchmarks.compile import _child_env, _hlo_sizes, _probe, prepare, workspace

COLD_REPEATS = 3  # the short verbs' rounds of a cold and a warm run (the long ones: one)
LONG_VERBS = ("design", "reproduce", "study")
_PYTHON = {"ours": None, "pinned": None, "second": None}  # who -> interpreter, this run's




def verbs(data: Path) -> dict[str, list[str]]:
    """name -> probe arguments, every CLI verb on the data `prepare_ledger` made."""
    ex = ["--nominal", f"{data}/ex/nominal.json", "--measurements", f"{data}/ex/measurements.csv"]
    cal = f"{data}/cal.json"
    return {
        "import stewart_jax": ["python", f"{data}/import.py"],
        "example": ["cli", "example", "--output-dir", "out"],
        "simulate --configurations 18 --noise V": ["cli", "simulate", "--output-dir", "out",
                                                    "--configurations", "18", "--noise", "V"],
        "calibrate (default: output-error)": ["cli", "calibrate", *ex, "--output", "out.json"],
        "calibrate --method joint": ["cli", "calibrate", *ex, "--method", "joint",
                                     "--output", "out.json"],  # fmt: skip
        "calibrate --method per-leg": ["cli", "calibrate", *ex, "--method", "per-leg",
                                       "--output", "out.json"],  # fmt: skip
        "verify (held-back rows)": ["cli", "verify", "--geometry", cal, "--measurements",
                                    f"{data}/ex/holdout.csv", "--output", "out.json"],
        "compensate (24 poses)": ["cli", "compensate", "--geometry", cal, "--poses",
                                  f"{data}/poses.csv", "--output", "out.csv"],  # fmt: skip
        "export --format linuxcnc": ["cli", "export", "--geometry", cal, "--format",
                                     "linuxcnc", "--output-dir", "out"],  # fmt: skip
        "design --configurations 18 --restarts 2 --steps 100": [
            "cli", "design", "--configurations", "18", "--restarts", "2", "--steps", "100",
            "--output", "plan.csv"],  # fmt: skip
        "reproduce --quick": ["cli", "reproduce", "--quick", "--output-dir", "rep"],
        "study (64 trials, m = 18, noise V)": ["cli", "study", "--noise", "V",
                                               "--configurations", "18", "--trials", "64",
                                               "--output-dir", "study"],  # fmt: skip
    }


def prepare_ledger(data: Path, python: str) -> None:
    """`compile.prepare`'s inputs, a calibration of the example (the verbs that take one:
    joint, so that it is the same under any commit) and 24 desired poses (the example's
    held-back poses)."""
    import subprocess

    prepare(data, python)
    env = {"STEWART_JAX_NO_CACHE": "1", "PATH": "/usr/bin:/bin"}
    subprocess.run([python, "-m", "stewart_jax", "calibrate", "--nominal",
                    str(data / "ex/nominal.json"), "--measurements",
                    str(data / "ex/measurements.csv"), "--method", "joint", "--output",
                    str(data / "cal.json")], env=env, check=True, capture_output=True)  # fmt: skip
    lines = (data / "ex/holdout.csv").read_text().splitlines()
    head = lines[0].split(",")
    cols = [head.index(c) for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    rows = [",".join(r.split(",")[i] for i in cols) for r in lines[1:25]]
    (data / "poses.csv").write_text("x,y,z,qw,qx,qy,qz\n" + "\n".join(rows) + "\n")


def _clean(work: Path) -> None:
    for p in work.iterdir():
        if not p.name.startswith(("cache", "dump")):
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def _fastest(a: dict | None, b: dict) -> dict:
    return b if a is None or b["process_wall_s"] < a["process_wall_s"] else a


def interleaved_profiles(pythons: dict[str, str], args: list[str], work: Path,
                         repeats: int) -> dict[str, dict]:  # fmt: skip
    """Each interpreter's runs of one verb, the interpreters taking turns at every step (a
    machine that drifts during the row weighs on all alike):

    1. a cold run with XLA's HLO dump on (cache off): each program's size by its own name
       (with the cache on, a stored program compiles as `jit_call`, the exported call);
    2. the run that fills the interpreter's own empty cache;
    3. `repeats` rounds of a cold run (cache off) and a warm one (its cache full), the
       fastest of each kept.
    """
    out = {who: {"cold": None, "warm": None} for who in pythons}
    for who, python in pythons.items():
        dump, cache = work / f"dump-{who}", work / f"cache-{who}"
        for d in (dump, cache):
            shutil.rmtree(d, ignore_errors=True)
        env = dict(_child_env(), XLA_FLAGS=f"--xla_dump_to={dump} --xla_dump_hlo_as_text")
        _probe(python, args, env, work)
        _clean(work)
        out[who]["sizes"] = _hlo_sizes(dump)
        out[who]["hlo_lines"] = sum(out[who]["sizes"].values())
        shutil.rmtree(dump, ignore_errors=True)
        _probe(python, args, _warm_env(cache), work)
        _clean(work)
    for _ in range(repeats):
        for who, python in pythons.items():
            out[who]["cold"] = _fastest(out[who]["cold"], _probe(python, args, _child_env(), work))
            _clean(work)
            warm = _probe(python, args, _warm_env(work / f"cache-{who}"), work)
            out[who]["warm"] = _fastest(out[who]["warm"], warm)
            _clean(work)
    return out


def _warm_env(cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "STEWART_JAX_NO_CACHE")}
    return dict(env, STEWART_JAX_CACHE_DIR=str(cache))


def _entry(p: dict, import_warm: float | None) -> dict:
    """One interpreter's ledger entry of a verb from its `compile.profile`."""
    cold, warm = p["cold"], p["warm"]
    compiled = cold.get("compiled", {})
    programs = []
    for name, lines in sorted(p["sizes"].items(), key=lambda kv: -kv[1]):
        programs.append({"program": name, "hlo_lines": lines,
                         "compile_s": compiled.get(f"jit({name.removeprefix('jit_')})")})
    beyond = None if import_warm is None else warm["process_wall_s"] - import_warm
    other = cold["process_wall_s"] - cold["tracing_s"] - cold["lowering_s"] - cold[
        "backend_compile_s"] - (import_warm or 0.0)  # fmt: skip
    return {
        "cold_s": cold["process_wall_s"], "tracing_s": cold["tracing_s"],
        "lowering_s": cold["lowering_s"], "compile_s": cold["backend_compile_s"],
        "programs": cold["programs"], "hlo_lines": p["hlo_lines"], "warm_s":
        warm["process_wall_s"], "run_s": beyond, "cold_other_s": other,
        "program_list": programs,
    }  # fmt: skip


# the verbs measured under a second pinned commit too (`--second-baseline`: the issue's
# calibrate targets name 223c64c beside the pinned 1221951)
SECOND_VERBS = ("import", "calibrate")


def ledger_rows(baseline: str | None = None, only: list[str] | None = None,
                second: str | None = None) -> list[dict]:  # fmt: skip
    """One row a verb: ours and, with `baseline`, the pinned commit's, measured one after the
    other in this run; with `second`, a second pinned commit's for `SECOND_VERBS`."""
    rows = []
    _PYTHON.update(ours=sys.executable, pinned=baseline, second=second)
    with workspace(prepare_ledger) as (data, work):
        imports = {}
        for name, args in verbs(data).items():
            if only and name != "import stewart_jax" and not any(o in name for o in only):
                continue
            row = {"row": f"ledger: {name}", "run_id": time.strftime("%Y-%m-%dT%H:%M:%S")}
            pythons = {who: python for who, python in _PYTHON.items() if python is not None
                       and (who != "second" or name.startswith(SECOND_VERBS))}  # fmt: skip
            repeats = 1 if name.startswith(LONG_VERBS) else COLD_REPEATS
            profiles = interleaved_profiles(pythons, args, work, repeats)
            if name == "import stewart_jax":
                imports = {who: p["warm"]["process_wall_s"] for who, p in profiles.items()}
            for who, p in profiles.items():
                row[who] = _entry(p, None if name == "import stewart_jax" else imports[who])
            rows.append(row)
            print(_line(row), flush=True)
    return rows


def _line(row: dict) -> str:
    o = row["ours"]
    text = (f"{row['row']}: cold {o['cold_s']:.2f} s (trace {o['tracing_s']:.2f}, compile "
            f"{o['compile_s']:.2f}; {o['programs']} programs, {o['hlo_lines']} HLO lines), warm "
            f"{o['warm_s']:.2f} s")  # fmt: skip
    if "pinned" in row:
        text += f"; pinned cold {row['pinned']['cold_s']:.2f} s"
    return text


def suite_ledger(directory: Path, top: int = 20) -> list[dict]:
    """The `top` slowest tests of a suite run with `STEWART_JAX_LEDGER=directory`."""
    tests = []
    for f in sorted(Path(directory).glob("*.jsonl")):
        tests += [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    return sorted(tests, key=lambda t: -t["wall_s"])[:top]


def _f(x, unit=" s"):
    return "—" if x is None else f"{x:.2f}{unit}"


def table(rows: list[dict], suite: list[dict] | None = None, meta: dict | None = None) -> str:
    """The ledger as Markdown: a line a verb (ours, the pinned commit's, the ratios), each
    verb's programs, and the suite's slowest tests."""
    out = ["| verb | cold wall | tracing + lowering | backend compile | programs | HLO lines "
           "| run (warm beyond import) | pinned cold | cold ratio | pinned run | run ratio |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        o, p = r["ours"], r.get("pinned")
        ratio = f"{o['cold_s'] / p['cold_s']:.2f}x" if p else "—"
        run_ratio = (f"{o['run_s'] / p['run_s']:.2f}x" if p and o["run_s"] and p["run_s"]
                     else "—")  # fmt: skip
        out.append(f"| {r['row'].removeprefix('ledger: ')} | {o['cold_s']:.2f} s | "
                   f"{o['tracing_s'] + o['lowering_s']:.2f} s | {o['compile_s']:.2f} s | "
                   f"{o['programs']} | {o['hlo_lines']} | {_f(o['run_s'])} | "
                   f"{_f(p and p['cold_s'])} | {ratio} | {_f(p and p['run_s'])} | "
                   f"{run_ratio} |")  # fmt: skip
    out += ["", "Each verb's programs (ours, the five largest; the pinned commit's largest "
            "beside it):", "", "| verb | programs (HLO lines, compile s) | pinned |",
            "|---|---|---|"]  # fmt: skip
    for r in rows:
        def progs(e, k=5):
            return ", ".join(f"{q['program']} {q['hlo_lines']} ({_f(q['compile_s'], '')})"
                             for q in e["program_list"][:k]) or "none"  # fmt: skip
        p = r.get("pinned")
        out.append(f"| {r['row'].removeprefix('ledger: ')} | {progs(r['ours'])} | "
                   f"{progs(p, 2) if p else '—'} |")
    second = [r for r in rows if "second" in r and "ours" in r]
    if second:
        label = (meta or {}).get("verbs", {}).get("second_label", "the second pinned commit")
        out += ["", f"Against {label} (same run):", "",
                "| verb | cold wall | theirs | ratio | run | theirs | ratio |",
                "|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in second:
            o, p = r["ours"], r["second"]
            run = (f"{_f(o['run_s'])} | {_f(p['run_s'])} | {o['run_s'] / p['run_s']:.2f}x"
                   if o["run_s"] and p["run_s"] else "— | — | —")  # fmt: skip
            out.append(f"| {r['row'].removeprefix('ledger: ')} | {o['cold_s']:.2f} s | "
                       f"{p['cold_s']:.2f} s | {o['cold_s'] / p['cold_s']:.2f}x | {run} |")
    if suite:
        where = (meta or {}).get("suite_run", "")
        out += ["", f"The suite's {len(suite)} slowest tests{where} (wall with setup; the "
                "tracing, lowering and compile inside it; programs compiled or loaded):", "",
                "| test | wall | tracing + lowering | compile | programs | other |",
                "|---|---|---|---|---|---|"]  # fmt: skip
        for t in suite:
            xla = t["tracing_s"] + t["lowering_s"]
            out.append(f"| {t['test']} | {t['wall_s']:.1f} s | {xla:.1f} s | "
                       f"{t['compile_s']:.1f} s | {t['programs']} | "
                       f"{t['wall_s'] - xla - t['compile_s']:.1f} s |")
    return "\n".join(out) + "\n"
