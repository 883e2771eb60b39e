"""The compile profile: what a user waits for in a fresh process, split into its parts.

    python -m benchmarks --compile [--baseline PYTHON] [--only NAME ...]
    python -m benchmarks --compile --suite [--baseline PYTHON]   # the test-suite rows

For each entry point, three fresh processes (`probe.py`):

1. cold: the compilation cache off, the wall time and its parts — backend compilation,
   tracing, lowering (`jax.monitoring` duration events) — and the programs compiled;
2. filling an empty cache, with XLA's HLO dump on: the number of programs and the size of
   each after optimisation (lines of HLO text), the largest three by name;
3. warm: the same cache, now full (what every later run of the command costs).

`--baseline PYTHON` (the interpreter of a venv with the pinned commit installed, e.g. from a
`git worktree`) runs the same entry points on the same data under it, in the same run, and
each row gets the ratio.
"""

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.timing import readme_quickstart

HERE = Path(__file__).parent
PROBE = HERE / "probe.py"


def entry_points(data: Path) -> dict[str, list[str]]:
    """name -> probe arguments (after the result path), on the data prepared in `data`."""
    ex = ["--nominal", f"{data}/ex/nominal.json", "--measurements", f"{data}/ex/measurements.csv"]
    oe = ["--nominal", f"{data}/oe/nominal.json", "--measurements", f"{data}/oe/measurements.csv",
          "--targets", f"{data}/one.json", "--method", "output-error"]  # fmt: skip
    return {
        "calibrate (joint)": ["cli", "calibrate", *ex, "--method", "joint", "--output",
                              "out.json"],  # fmt: skip
        # the CLI's default for full poses with a nominal since 0.10.0 (the pinned: joint)
        "calibrate (default)": ["cli", "calibrate", *ex, "--output", "out.json"],
        "calibrate --method per-leg": ["cli", "calibrate", *ex, "--method", "per-leg",
                                       "--output", "out.json"],  # fmt: skip
        "calibrate --leg-scale --loss huber": ["cli", "calibrate", *ex, "--leg-scale",
                                               "--loss", "huber", "--method", "joint",
                                               "--output", "out.json"],  # fmt: skip
        "calibrate output-error, 1 target, 120 rows": ["cli", "calibrate", *oe,
                                                       "--output", "out.json"],  # fmt: skip
        "design --configurations 18": ["cli", "design", "--configurations", "18",
                                       "--output", "plan.csv"],  # fmt: skip
        "reproduce --quick": ["cli", "reproduce", "--quick", "--output-dir", "rep"],
        "study (64 trials, m = 18, noise V)": ["cli", "study", "--noise", "V",
                                               "--configurations", "18", "--trials", "64",
                                               "--output-dir", "study"],  # fmt: skip
        "README Python quick-start": ["python", f"{data}/quick.py"],
        "import stewart_jax": ["python", f"{data}/import.py"],  # what "beyond import" is
    }


def prepare(data: Path, python: str) -> None:
    """The entry points' inputs: the shipped example, a 120-row one-target campaign (free
    poses, the paper's geometry) and the README block."""
    env = dict(os.environ, STEWART_JAX_NO_CACHE="1")
    cli = [python, "-m", "stewart_jax"]
    subprocess.run([*cli, "example", "--output-dir", str(data / "ex")], env=env, check=True,
                   capture_output=True)  # fmt: skip
    (data / "one.json").write_text(json.dumps({"targets": [[0.1, 0.05, 0.02]], "units": "m"}))
    subprocess.run([*cli, "simulate", "--output-dir", str(data / "oe"), "--free", "120",
                    "--targets", str(data / "one.json"), "--tracker-noise", "1e-5", "--seed", "3"],
                   env=env, check=True, capture_output=True)  # fmt: skip
    (data / "quick.py").write_text(readme_quickstart())
    (data / "import.py").write_text("import stewart_jax\n")


def _probe(python: str, args: list[str], env: dict, cwd: Path) -> dict:
    result = cwd / "probe.json"
    t0 = time.perf_counter()
    run = subprocess.run([python, str(PROBE), str(result), *args], cwd=cwd, env=env,
                         capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - t0
    if run.returncode:
        raise RuntimeError(f"{' '.join(args)}: {run.stderr[-2000:]}")
    out = json.loads(result.read_text())
    result.unlink()
    return out | {"process_wall_s": wall}


def _hlo_sizes(dump: Path) -> dict[str, int]:
    sizes = {}
    for f in sorted(dump.glob("*after_optimizations.txt")):
        name = f.name.split(".", 1)[1].rsplit(".cpu_after", 1)[0]
        with f.open() as fh:
            sizes[name] = sizes.get(name, 0) + sum(1 for _ in fh)
    return sizes


# minutes a run: the cold run only (its programs counted by the compile events)
COLD_ONLY = ("design --configurations 18",)


def profile(python: str, args: list[str], workdir: Path, cold_only: bool = False,
            warm_repeats: int = 1, clean=None) -> dict:
    """The runs of one entry point under `python`: cold (cache off), the run that fills the
    cache, and the warm run (the fastest of `warm_repeats`); the first only, `cold_only`."""
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "STEWART_JAX_NO_CACHE")}
    _clean = clean or _clean_outputs
    cache, dump = workdir / "cache", workdir / "dump"
    for d in (cache, dump):
        shutil.rmtree(d, ignore_errors=True)
    cold = _probe(python, args, dict(base, STEWART_JAX_NO_CACHE="1"), workdir)
    if cold_only:
        _clean(workdir)
        return {"cold": cold, "warm": None, "programs": cold["programs"], "hlo_lines": None,
                "largest": {}, "sizes": {}}  # fmt: skip
    env = dict(base, STEWART_JAX_CACHE_DIR=str(cache))
    _clean(workdir)
    fill = _probe(python, args, dict(env, XLA_FLAGS=f"--xla_dump_to={dump} "
                                     "--xla_dump_hlo_as_text"), workdir)  # fmt: skip
    sizes = _hlo_sizes(dump)
    _clean(workdir)
    warms = []
    for _ in range(warm_repeats):
        warms.append(_probe(python, args, env, workdir))
        _clean(workdir)
    warm = min(warms, key=lambda w: w["process_wall_s"])
    top = sorted(sizes.items(), key=lambda kv: -kv[1])[:3]
    return {
        "cold": cold,
        "warm": warm,
        "programs": fill["programs"],
        "hlo_lines": sum(sizes.values()),
        "largest": dict(top),
        "sizes": sizes,
    }


def _clean_outputs(workdir: Path) -> None:
    for name in ("out.json", "plan.csv", "rep", "study"):
        p = workdir / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


@contextlib.contextmanager
def workspace(prepare_data):
    """`(data, work)`: two fresh folders, `data` filled by `prepare_data(data, python)`."""
    with tempfile.TemporaryDirectory() as tmp:
        data, work = Path(tmp) / "data", Path(tmp) / "work"
        data.mkdir()
        work.mkdir()
        prepare_data(data, sys.executable)
        yield data, work


def compile_rows(baseline: str | None = None, only: list[str] | None = None) -> list[dict]:
    """One row per entry point; with `baseline`, the pinned interpreter's profile and the
    ratios next to it."""
    rows = []
    with workspace(prepare) as (data, work):
        run_id = time.strftime("%Y-%m-%dT%H:%M:%S")  # the rows measured together
        for name, args in entry_points(data).items():
            if only and not any(o in name for o in only):
                continue
            cold_only = name in COLD_ONLY
            # the short ones: the fastest of a few warm runs (a second's noise matters)
            repeats = 3 if name.startswith(("calibrate", "import")) else 1
            ours = profile(sys.executable, args, work, cold_only, repeats)
            row = {"row": f"compile profile: {name}", "profile": ours,
                   "project_s": ours["cold"]["process_wall_s"],
                   "project_per_s": 1 / ours["cold"]["process_wall_s"], "compile_s":
                   ours["cold"]["backend_compile_s"], "baselines": {},
                   "run_id": run_id}  # fmt: skip
            if baseline:
                theirs = profile(baseline, args, work, cold_only, repeats)
                row["baseline_profile"] = theirs
                row["baselines"]["pinned commit, cold"] = theirs["cold"]["process_wall_s"]
            rows.append(row)
            print(_line(row), flush=True)
    return rows


def _line(row: dict) -> str:
    p = row["profile"]
    c, w = p["cold"], p["warm"]
    warm = f"{w['process_wall_s']:.2f} s" if w else "not run"
    text = (f"{row['row']}: cold {c['process_wall_s']:.2f} s (compile "
            f"{c['backend_compile_s']:.2f}, trace {c['tracing_s']:.2f}, lower "
            f"{c['lowering_s']:.2f}; {c['programs']} programs), warm {warm},"
            f" {p['hlo_lines']} HLO lines")  # fmt: skip
    if "baseline_profile" in row:
        b = row["baseline_profile"]["cold"]["process_wall_s"]
        text += f"; pinned {b:.2f} s -> {c['process_wall_s'] / b:.2f}x"
    return text


def _beyond_import(rows: list[dict]) -> list[str]:
    """Issue 36's rows: each entry point's warm and cold wall beyond `import stewart_jax`
    (its own fastest warm run under each interpreter), ours against the pinned commit's,
    for the entry points measured in the same run as the import."""
    imp = next((r for r in rows if r["row"].endswith(": import stewart_jax")
                and "baseline_profile" in r), None)  # fmt: skip
    if imp is None:
        return []
    ours0 = imp["profile"]["warm"]["process_wall_s"]
    theirs0 = imp["baseline_profile"]["warm"]["process_wall_s"]
    lines = ["", f"Beyond the import (`import stewart_jax`: {ours0:.2f} s here, "
             f"{theirs0:.2f} s pinned, warm):", "",
             "| entry point | warm beyond import | pinned | ratio | cold beyond import | "
             "pinned | ratio |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        p, b = r.get("profile"), r.get("baseline_profile")
        if not (p and b and p["warm"] and b["warm"]) or r is imp:
            continue
        if r.get("run_id") != imp.get("run_id"):
            continue
        w, wb = p["warm"]["process_wall_s"] - ours0, b["warm"]["process_wall_s"] - theirs0
        c, cb = p["cold"]["process_wall_s"] - ours0, b["cold"]["process_wall_s"] - theirs0
        lines.append(f"| {r['row'].removeprefix('compile profile: ')} | {w:.2f} s | "
                     f"{wb:.2f} s | {w / wb:.2f}x | {c:.2f} s | {cb:.2f} s | {c / cb:.2f}x |")
    return lines


def table(rows: list[dict]) -> str:
    """Markdown table of the compile-profile rows."""
    head = ("| entry point | cold wall | backend compile | tracing + lowering | programs | "
            "HLO lines (largest) | warm wall | pinned cold | ratio |\n"
            "|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    lines = [head]
    for r in (r for r in rows if "profile" in r):
        p = r["profile"]
        c, w = p["cold"], p["warm"]
        big = ", ".join(f"{k} {v}" for k, v in p["largest"].items())
        hlo = f"{p['hlo_lines']} ({big})" if p["hlo_lines"] is not None else "not dumped"
        warm = f"{w['process_wall_s']:.2f} s" if w else "not run"
        pinned = r.get("baseline_profile")
        pin = f"{pinned['cold']['process_wall_s']:.2f} s" if pinned else "—"
        ratio = f"{c['process_wall_s'] / pinned['cold']['process_wall_s']:.2f}x" if pinned else "—"
        lines.append(
            f"| {r['row'].removeprefix('compile profile: ')} | {c['process_wall_s']:.2f} s | "
            f"{c['backend_compile_s']:.2f} s | {c['tracing_s'] + c['lowering_s']:.2f} s | "
            f"{p['programs']} | {hlo} | {warm} | "
            f"{pin} | {ratio} |"
        )
    lines += _beyond_import(rows)
    lines += ["", "| row | stewart_jax | pinned commit | ratio |", "|---|---|---|---|"]
    for r in (r for r in rows if "profile" not in r):
        pinned = r["baselines"].get("pinned commit")
        if "target_speedup" in r:
            ours, theirs = f"{r['project_per_s']:.4g}/s", pinned and f"{1 / pinned:.4g}/s"
            ratio = pinned and f"{r['project_per_s'] * pinned:.3g}x faster"
        else:
            ours, theirs = f"{r['project_s']:.1f} s", pinned and f"{pinned:.1f} s"
            ratio = pinned and f"{r['project_s'] / pinned:.2f}x"
        lines.append(f"| {r['row']} | {ours} | {theirs or '—'} | {ratio or '—'} |")
    return "\n".join(lines) + "\n"


# --- the issue-25 ratio rows: kernels and the full reproduce, under both interpreters ----

# The kernel scripts, `python -c SCRIPT [OUT.npz [SIZE]]`: they print their rate as JSON;
# with OUT they save their first call's outputs there (targets.py compares two commits'),
# SIZE the batch (`_BATCH`, default 200) or the capacity (`_TRIAL`, default 18).
_BATCH = """
import json, sys, time, jax, numpy as np
import stewart_jax as sj
g = sj.zhuang_roth_1993()
sets = []
for k in range(8):
    t = sj.perturb_geometry(jax.random.PRNGKey(10 + 2 * k), g, 0.03, 0.01)
    sets.append(sj.simulate_measurements(jax.random.PRNGKey(11 + 2 * k), t, configurations=18,
                                         noise="V").measurements)
B = int(sys.argv[2]) if len(sys.argv) > 2 else 200
st = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *[sets[k % 8] for k in range(B)])
t0 = time.perf_counter(); res = sj.calibrate_batch(g, st); first = time.perf_counter() - t0
times = []
for _ in range(5):
    t0 = time.perf_counter()
    jax.block_until_ready(sj.calibrate_batch(g, st).covariance)
    times.append(time.perf_counter() - t0)
if len(sys.argv) > 1:
    np.savez(sys.argv[1], covariance=np.asarray(res.covariance),
             **{f"geometry{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(res.geometry))})
print(json.dumps({"per_s": B / min(times), "first_s": first}))
"""

_TRIAL = """
import json, sys, time, jax, numpy as np
import stewart_jax as sj
from stewart_jax.studies.paper_trials import StudyPoint, StudySettings, run_trials
g = sj.zhuang_roth_1993()
keys = jax.random.split(jax.random.PRNGKey(5), 64)
capacity = int(sys.argv[2]) if len(sys.argv) > 2 else 18
point, settings = [StudyPoint.of(18, "V")], StudySettings(capacity=capacity)
t0 = time.perf_counter()
out = jax.block_until_ready(run_trials(keys, g, point, settings=settings))
first = time.perf_counter() - t0
times = []
for _ in range(3):
    t0 = time.perf_counter()
    jax.block_until_ready(run_trials(keys, g, point, settings=settings))
    times.append(time.perf_counter() - t0)
if len(sys.argv) > 1:
    np.savez(sys.argv[1], **{f"leaf{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(out))})
print(json.dumps({"per_s": 64 / min(times), "first_s": first}))
"""


def _child_env() -> dict:
    """A child's environment for a timed run: the package's own XLA flags (none inherited),
    the compilation cache off."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    return dict(env, STEWART_JAX_NO_CACHE="1")


def _rate(python: str, script: str, *args: str) -> dict:
    """`python -c script *args` in a fresh process: the JSON of its last line."""
    run = subprocess.run([python, "-c", script, *args], env=_child_env(), capture_output=True,
                         text=True, cwd=tempfile.gettempdir())  # fmt: skip
    if run.returncode:
        raise RuntimeError(run.stderr[-2000:])
    return json.loads(run.stdout.strip().splitlines()[-1])


def ratio_rows(baseline: str | None) -> list[dict]:
    """`calibrate_batch` (joint, m = 18, batch 200) and one Monte Carlo trial (the default
    run's row, 64 a batch) in calibrations or trials a second, and `reproduce` (full) cold,
    under this interpreter and, with `baseline`, the pinned one."""
    rows = []
    for name, script, target in (
        ("sj.calibrate_batch, joint, m = 18, batch 200 (fresh process)", _BATCH, 20.0),
        ("Monte Carlo trial, m = 18, noise V, batch 64 (fresh process)", _TRIAL, 3.0),
    ):
        ours = _rate(sys.executable, script)
        row = {"row": name, "project_s": 1 / ours["per_s"], "project_per_s": ours["per_s"],
               "compile_s": ours["first_s"], "baselines": {}, "target_speedup": target}
        if baseline:
            theirs = _rate(baseline, script)
            row["baselines"]["pinned commit"] = 1 / theirs["per_s"]
            row["speedup"] = ours["per_s"] / theirs["per_s"]
        rows.append(row)
        print(row, flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        env = _child_env()
        walls = {}
        for who, python in (("project", sys.executable), ("pinned", baseline)):
            if python is None:
                continue
            out = Path(tmp) / who
            t0 = time.perf_counter()
            subprocess.run([python, "-m", "stewart_jax", "reproduce", "--output-dir", str(out)],
                           env=env, check=True, capture_output=True, cwd=tmp)  # fmt: skip
            walls[who] = time.perf_counter() - t0
    row = {"row": "stewart-jax reproduce (full), cold", "project_s": walls["project"],
           "project_per_s": 1 / walls["project"], "compile_s": 0.0, "baselines": {},
           "target_ratio_of_pinned": 0.6}  # fmt: skip
    if "pinned" in walls:
        row["baselines"]["pinned commit"] = walls["pinned"]
    rows.append(row)
    print(row, flush=True)
    return rows


def _tree_of(python: str) -> Path:
    """The source tree an interpreter's stewart_jax was installed from (pip's record of a
    local install, editable or not: the pinned commit's worktree, its tests beside it)."""
    code = ("import json, importlib.metadata as m; "
            "print(json.loads(m.distribution('stewart-jax').read_text('direct_url.json'))['url'])")
    out = subprocess.run([python, "-c", code], check=True, capture_output=True, text=True,
                         cwd="/")  # fmt: skip
    tree = Path(out.stdout.strip().removeprefix("file://"))
    if not (tree / "tests").is_dir():
        raise SystemExit(f"{python}: its stewart_jax was installed from {tree}, no tests/ there")
    return tree


def suite_rows(baseline: str | None) -> list[dict]:
    """The README's test command (its pytest part: the full suite) in this tree and, with
    `baseline`, in the pinned commit's tree under its interpreter, one after the other in
    the same run; then the fast tier (`-m "not slow"`, which the pinned commit does not
    have) against the pinned full suite."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PYTEST_ADDOPTS")}

    def wall(python, tree, *extra):
        t0 = time.perf_counter()
        run = subprocess.run([python, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra],
                             cwd=tree, env=env, capture_output=True, text=True)  # fmt: skip
        seconds = time.perf_counter() - t0
        tail = run.stdout.strip().splitlines()[-1:] or [""]
        if run.returncode not in (0, 1):  # 1: some test failed (said in the row)
            raise SystemExit(f"{tree}: pytest exited {run.returncode}: {run.stderr[-2000:]}")
        print(f"{tree}: {' '.join(extra) or 'full suite'}: {seconds:.0f} s, {tail[0]}",
              flush=True)  # fmt: skip
        return seconds, tail[0], run.returncode

    pinned = wall(baseline, _tree_of(baseline)) if baseline else None
    rows = []
    for name, extra, target in (("README test command (full suite)", (), 0.5),
                                ('fast tier (-m "not slow") against the full suite',
                                 ("-m", "not slow"), 0.1)):  # fmt: skip
        seconds, summary, rc = wall(sys.executable, HERE.parent, *extra)
        row = {"row": name, "project_s": seconds, "project_per_s": 1 / seconds,
               "compile_s": 0.0, "baselines": {}, "target_ratio_of_pinned": target,
               "pytest": summary, "returncode": rc}  # fmt: skip
        if pinned:
            row["baselines"]["pinned commit"] = pinned[0]
            row["pinned_pytest"] = pinned[1]
        rows.append(row)
    return rows


def soak_rows(calibrations: int, row_counts: int, designs: int, timeout_s: int = 3600,
              settings=("false", "true"), python: str | None = None, label: str = "",
              budget_s: float | None = None):  # fmt: skip
    """`soak.py` in a fresh process under each XLA:CPU scheduler setting (the package's
    default turns the concurrency-optimised one off), by `python` (default this one; a
    pinned commit's venv for its figures): its samples, or those it printed before it
    stalled (the parent's timeout) or crashed."""
    rows = []
    for setting in settings:
        flags = f"--xla_cpu_enable_concurrency_optimized_scheduler={setting}"
        env = dict({k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}, XLA_FLAGS=flags,
                   STEWART_JAX_NO_CACHE="1")  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            result = Path(tmp) / "soak.json"
            cmd = [python or sys.executable, str(HERE / "soak.py"), str(result),
                   str(calibrations), str(row_counts), str(designs)]  # fmt: skip
            if budget_s is not None:
                cmd.append(str(budget_s))
            try:
                run = subprocess.run(cmd, env=env, capture_output=True, text=True,
                                     timeout=timeout_s)  # fmt: skip
                status = "finished" if run.returncode == 0 else f"exit {run.returncode}"
                printed = run.stdout
            except subprocess.TimeoutExpired as e:
                status = f"stalled or cut (no result in {timeout_s} s)"
                printed = e.stdout.decode() if isinstance(e.stdout, bytes) else e.stdout or ""
            if result.exists():
                samples = json.loads(result.read_text())
            else:  # the samples it printed, one JSON line each
                samples = [json.loads(line) for line in printed.splitlines()
                           if line.startswith("{")]  # fmt: skip
            last = printed.strip().splitlines()[-1:] or [""]
            if samples and samples[-1]["stage"].startswith("budget"):
                status = f"stopped at its budget: {samples[-1]['stage']}"
        rows.append({"row": f"soak{label}: {calibrations} calibrations over {row_counts} row "
                     f"counts, {designs} designs, concurrency-optimised scheduler {setting}",
                     "status": status, "samples": samples, "last_stage": last[0]})  # fmt: skip
        print(rows[-1], flush=True)
    return rows
