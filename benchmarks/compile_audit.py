"""Which programs does each verb compile, and which property of the data selects them?

Issue 55's compile audit. One fresh process, an empty compilation cache and store of its
own, the verbs run in-process one after another (`stewart_jax.cli.main`), each on campaigns
made from the shipped example that differ in one property at a time: the per-leg groups'
sizes, the rows' bucket, session labels and where they split, rejected rows, the method,
`--leg-scale`. JAX's own compile log (`jax_log_compiles`, `jax_explain_cache_misses`) names
every program each run compiles, its argument shapes, its compile time and, for a program
already compiled under another key, what differs (a static argument, an input shape). A
run that shares its bucket, method and options with one before it should compile nothing:
whatever it compiles is keyed by what the data contain, and the table says by what.

    python benchmarks/compile_audit.py [--runs "NAME;..."]

Writes `compile_audit_results.json` and `compile_audit_results.md` beside this file.
"""

import argparse
import contextlib
import io
import json
import logging
import os
import re
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
EXAMPLE = HERE.parent / "stewart_jax" / "data" / "example"

# (name, verb arguments with {m} the campaign CSV, the campaign, what it shares with which
# run before it: the run whose programs it should reuse)
RUNS = [
    ("example", "calibrate", "all", None, []),
    ("example again", "calibrate", "all", "example", []),
    ("17 a leg (102 rows, bucket 112)", "calibrate", "17/leg", "example", []),
    ("first 102 rows (leg 6 keeps 12)", "calibrate", "first102", "example", []),
    ("sessions day1/day2 at row 54", "calibrate", "sessions54", None, []),
    ("sessions A/B at row 60", "calibrate", "sessions60", "sessions day1/day2 at row 54", []),
    ("an outlier rejected", "calibrate", "outlier", "example", ["--reject-outliers"]),
    ("16 a leg (96 rows, bucket 96)", "calibrate", "16/leg", None, []),
    ("joint", "calibrate", "all", None, ["--method", "joint"]),
    ("joint, first 102 rows", "calibrate", "first102", "joint", ["--method", "joint"]),
    ("per-leg", "calibrate", "all", None, ["--method", "per-leg"]),
    ("per-leg, first 102 rows", "calibrate", "first102", "per-leg", ["--method", "per-leg"]),
    ("leg scale", "calibrate", "all", None, ["--method", "joint", "--leg-scale"]),
    ("leg scale, first 102 rows", "calibrate", "first102", "leg scale",
     ["--method", "joint", "--leg-scale"]),
    ("free poses, 110 rows", "calibrate", "free110", None, []),
    ("free poses, 100 rows (bucket 112)", "calibrate", "free100", "free poses, 110 rows", []),
    ("verify", "verify", "holdout", None, []),
    ("verify, 36 rows (bucket 40)", "verify", "holdout36", "verify", []),
    ("compensate, 40 poses", "compensate", "poses40", None, []),
    ("compensate, 35 poses (bucket 40)", "compensate", "poses35", "compensate, 40 poses", []),
    ("export", "export", None, None, []),
    ("simulate --free 110", "simulate", None, None, ["--free", "110"]),
    ("simulate --free 100 (bucket 112)", "simulate", None, "simulate --free 110",
     ["--free", "100"]),
]


def _rows(path):
    lines = path.read_text().splitlines()
    return lines[0], lines[1:]


def campaigns(root: Path) -> dict:
    """The campaign CSVs, each one property away from the shipped example."""
    header, rows = _rows(EXAMPLE / "measurements.csv")
    leg = [int(r.split(",")[0]) for r in rows]
    out = {}

    def write(name, head, body):
        path = root / f"{name.replace('/', '_')}.csv"
        path.write_text("\n".join([head] + body) + "\n")
        out[name] = path

    write("all", header, rows)
    seen = {}
    keep17 = []
    for r, k in zip(rows, leg):  # the last row of each leg's group dropped
        seen[k] = seen.get(k, 0) + 1
        if seen[k] <= 17:
            keep17.append(r)
    write("17/leg", header, keep17)
    seen = {}
    keep16 = []
    for r, k in zip(rows, leg):
        seen[k] = seen.get(k, 0) + 1
        if seen[k] <= 16:
            keep16.append(r)
    write("16/leg", header, keep16)
    write("first102", header, rows[:102])
    for name, split, labels in (("sessions54", 54, ("day1", "day2")),
                                ("sessions60", 60, ("A", "B"))):  # fmt: skip
        write(name, header + ",session",
              [f"{r},{labels[0] if i < split else labels[1]}" for i, r in enumerate(rows)])
    bad = list(rows)
    fields = bad[40].split(",")
    fields[7] = repr(float(fields[7]) + 0.01)  # 1 cm in x: a gross outlier
    bad[40] = ",".join(fields)
    write("outlier", header, bad)
    import jax
    import numpy as np

    import stewart_jax as sj
    from stewart_jax.campaign.simulation import simulate_free_poses

    truth = sj.load_geometry(EXAMPLE / "truth.json")
    free = simulate_free_poses(jax.random.PRNGKey(55), truth, 110, noise="V").measurements
    for name, n in (("free110", 110), ("free100", 100)):
        path = root / f"{name}.csv"
        sj.save_measurements(jax.tree.map(lambda a, n=n: np.asarray(a)[:n], free), path)
        out[name] = path
    h_head, h_rows = _rows(EXAMPLE / "holdout.csv")
    poses = ["x,y,z,qw,qx,qy,qz"] + [",".join(r.split(",")[7:]) for r in h_rows]
    write("poses40", poses[0], poses[1:41])
    write("poses35", poses[0], poses[1:36])
    write("holdout", h_head, h_rows)
    write("holdout36", h_head, h_rows[:36])
    return out


class _Log(logging.Handler):
    """JAX's compile log, parsed: the programs compiled and why a key missed."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.compiled, self.misses, self._shapes = [], [], {}

    def emit(self, record):
        text = record.getMessage()
        m = re.match(r"Compiling (\S+) with global shapes and types \((.*)\)\. Argument", text,
                     re.S)
        if m:
            self._shapes[m.group(1)] = m.group(2)
            return
        m = re.match(r"Finished XLA compilation of (\S+) in ([0-9.e-]+) sec", text)
        if m:
            shapes = self._shapes.pop(m.group(1), "")
            self.compiled.append({"program": m.group(1), "seconds": float(m.group(2)),
                                  "arguments": len(re.findall(r"ShapedArray", shapes)),
                                  "shapes": _short(shapes)})  # fmt: skip
            return
        if text.startswith("TRACING CACHE MISS"):
            self.misses.append(_reason(text))


def _short(shapes: str) -> str:
    found = re.findall(r"ShapedArray\((\w+\[[0-9,]*\])", shapes)
    sizes = sorted({s for s in found if "[" in s and s.split("[")[1] != "]"})
    return ", ".join(sizes[:12]) + (" ..." if len(sizes) > 12 else "")


def _reason(text: str) -> dict:
    lines = [s.strip() for s in text.splitlines()]
    where = re.search(r"for (\S+) defined at", text) or re.search(r"never seen function:\s+(\S+)",
                                                                 text)
    why = "a function never seen"
    for s in lines:
        if s.startswith("* at") or s.startswith("different"):
            why = s
            if s.startswith("* at"):
                break
    return {"function": where.group(1) if where else "?", "why": why[:240]}


def run(verb, args, csv, out_dir, log):
    from stewart_jax.cli import main

    out = out_dir / f"out-{time.monotonic_ns()}.json"
    data = EXAMPLE
    geometry = out_dir / "verify-geometry.json"
    if verb != "calibrate" and not geometry.exists():
        with contextlib.redirect_stdout(io.StringIO()):
            main(["calibrate", "--nominal", str(data / "nominal.json"), "--measurements",
                  str(data / "measurements.csv"), "--output", str(geometry)])
    if verb == "calibrate":
        argv = ["calibrate", "--nominal", str(data / "nominal.json"), "--measurements",
                str(csv), "--output", str(out), *args]
    elif verb == "verify":
        argv = ["verify", "--geometry", str(geometry), "--measurements", str(csv), *args]
    elif verb == "compensate":
        argv = ["compensate", "--geometry", str(geometry), "--poses", str(csv), "--output",
                str(out.with_suffix(".csv")), *args]
    elif verb == "export":
        argv = ["export", "--geometry", str(geometry), "--output-dir", str(out.with_suffix("")),
                *args]
    else:  # simulate
        argv = ["simulate", "--nominal", str(data / "nominal.json"), "--output-dir",
                str(out.with_suffix("")), "--noise", "V", *args]
    from stewart_jax.numerics import store

    log.compiled.clear()
    log.misses.clear()
    first = len(store.ACTIVITY.keys)
    clock = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return {"exit": code, "seconds": time.perf_counter() - clock,
            "compiled": list(log.compiled), "misses": list(log.misses),
            "keys": [list(k) for k in store.ACTIVITY.keys[first:]]}


def _key_diff(new, old) -> list[str]:
    """What differs between two keys `(statics, shapes, tree)` of one stored program."""
    (statics, shapes, tree), (s_old, sh_old, tree_old) = new, old
    d = [f"{k}={statics.get(k)} (was {s_old.get(k)})"
         for k in sorted(set(statics) | set(s_old)) if statics.get(k) != s_old.get(k)]
    old_map = {p: sh for p, sh, _ in sh_old}
    d += [f"{p} {sh} (was {old_map.get(p)})" for p, sh, _ in shapes if old_map.get(p) != sh]
    if tree != tree_old:
        d.append("the arguments' structure (static fields of a pytree)")
    return d


def key_changes(keys, seen) -> list[dict]:
    """Each stored program's new key against the closest key it had before (`seen`: name
    -> list of (statics, shapes, tree)): the static arguments and shapes that differ."""
    out = []
    for name, statics, shapes, how, tree in keys:
        before = seen.setdefault(name, [])
        short = name.rsplit(".", 1)[-1]
        if not before:
            out.append({"program": short, "how": how, "selected_by": "first use"})
        else:
            best = min((_key_diff((statics, shapes, tree), o) for o in before), key=len)
            out.append({"program": short, "how": how,
                        "selected_by": "; ".join(best[:4]) + (" ..." if len(best) > 4 else "")})
        before.append((statics, shapes, tree))
    return out


def _interesting(c):  # a program of the fit's, not a one-op dispatch of numpy-like glue
    return c["seconds"] > 0.05 or c["arguments"] > 3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="", help="run names separated by ; (default all)")
    args = ap.parse_args(argv)
    chosen = [r for r in RUNS if not args.runs or r[0] in args.runs.split(";")]
    work = Path(tempfile.mkdtemp(prefix="compile-audit-"))
    os.environ["STEWART_JAX_CACHE_DIR"] = str(work / "cache")
    import jax

    import stewart_jax as sj

    sj.use_compilation_cache(work / "cache")
    jax.config.update("jax_log_compiles", True)
    jax.config.update("jax_explain_cache_misses", True)
    log = _Log()
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla",
                 "jax._src.interpreters.partial_eval", "jax._src.pjit",
                 "jax._src.compiler", "jax._src.compilation_cache"):  # fmt: skip
        lg = logging.getLogger(name)
        lg.addHandler(log)
        lg.propagate = False
        lg.setLevel(logging.WARNING)
    files = campaigns(work)
    results, seen = [], {}
    for name, verb, campaign, shares, extra in chosen:
        r = run(verb, extra, files.get(campaign), work, log)
        big = [c for c in r["compiled"] if _interesting(c)]
        changes = key_changes(r["keys"], seen)
        results.append({"run": name, "verb": verb, "campaign": campaign, "options": extra,
                        "shares_with": shares, "exit": r["exit"], "seconds": r["seconds"],
                        "compiled": len(r["compiled"]),
                        "compile_s": sum(c["seconds"] for c in r["compiled"]),
                        "programs": big, "misses": r["misses"],
                        "stored_keys": changes})  # fmt: skip
        print(f"{name}: exit {r['exit']}, {r['seconds']:.1f} s, {len(r['compiled'])} compiled "
              f"({len(big)} beyond one-op glue, {results[-1]['compile_s']:.1f} s)", flush=True)
        for c in big:
            print(f"    {c['program']} {c['seconds']:.2f} s [{c['shapes']}]")
        for c in changes:
            print(f"    key: {c['program']} ({c['how']}): {c['selected_by']}")
    write(results)


def _selector(run):
    """What selected this run's new programs: the stored programs' key changes, then JAX's
    own miss reasons for plain jit programs."""
    keys = [f"{c['program']}: {c['selected_by']}" for c in run["stored_keys"]]
    reasons = sorted({f"{m['function']}: {m['why']}" for m in run["misses"]
                      if m["why"] != "a function never seen"})  # fmt: skip
    out = keys + reasons[:3]
    return "<br>".join(out) if out else "-"


def write(results):
    import jax

    (HERE / "compile_audit_results.json").write_text(json.dumps(results, indent=1))
    lines = [f"Measured {time.strftime('%Y-%m-%d')} on {os.cpu_count()} cores (jax "
             f"{jax.__version__}), one process, an empty cache: `python "
             "benchmarks/compile_audit.py`.", "",
             "A run that shares its bucket, method and options with the run named in 'should "
             "reuse' should compile nothing; what it compiles is keyed by the data.", "",
             "| run | should reuse | wall | programs compiled (beyond one-op glue) | compile s "
             "| stored programs' new keys: what differs |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in results:
        names = ", ".join(sorted({c["program"] for c in r["programs"]})) or "none"
        lines.append(f"| {r['run']} | {r['shares_with'] or '-'} | {r['seconds']:.1f} s | "
                     f"{len(r['programs'])}: {names} | {r['compile_s']:.1f} | "
                     f"{_selector(r)} |")
    (HERE / "compile_audit_results.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
