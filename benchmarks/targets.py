"""The hot-loop targets (issue 35), this commit against a pinned one in the same run.

    python -m benchmarks --targets [--baseline PINNED/.venv/bin/python] [--quick]

Each row runs one child script under each interpreter (the FK one here, the trial and
batch ones of `compile.py` with their outputs saved), fresh, the compilation cache off, one
after the other on the same machine: forward kinematics of reachable poses and of random leg
sets from home (N = 1e5), a batch of 64 Monte Carlo trials (m = 18, noise V, capacity 36),
`calibrate_batch` (joint, m = 18, 200 sets), `stewart-jax design --configurations 18
--restarts 2 --steps 100` and `stewart-jax reproduce` (both cold, wall time). The kernel
rows also save their outputs, and the row says how far the two commits' results are apart
(the targets ask for the same poses, trials and calibrations to 1e-9 m) and whether their
flags agree.

Writes `benchmarks/targets_results.json` and `benchmarks/targets_results.md`.
"""

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.compile import _BATCH, _TRIAL, _child_env, _rate

# a child script's timed FK of `lengths` (N, 6) under `g`, after its setup: best of 3 after
# the first (compiling) call; the poses saved to argv[1]; `checked(fk)` adds to the JSON
_FK_TIMED = """
solve = jax.jit(lambda x: sj.forward_kinematics(g, x))
t0 = time.perf_counter()
fk = jax.block_until_ready(solve(lengths))
first = time.perf_counter() - t0
times = []
for _ in range(3):
    t0 = time.perf_counter()
    jax.block_until_ready(solve(lengths))
    times.append(time.perf_counter() - t0)
np.savez(sys.argv[1], translation=np.asarray(fk.translation), valid=np.asarray(fk.valid),
         rotation=np.asarray(fk.rotation))
print(json.dumps({"per_s": n / min(times), "first_s": first} | checked(fk)))
"""

_FK = """
import json, sys, time, jax, numpy as np
import stewart_jax as sj
g = sj.zhuang_roth_1993()
n = int(sys.argv[2])
lengths = jax.random.uniform(jax.random.PRNGKey(0), (n, 6), minval=1.075, maxval=1.325)
checked = lambda fk: {}
""" + _FK_TIMED

# the poses users solve (compensation, verify, every draw the sampler keeps): tilt up to 10
# degrees about a random axis, the plate within +-8 cm of its home position, readings by IK
_FK_REACHABLE = """
import json, sys, time, jax, jax.numpy as jnp, numpy as np
import stewart_jax as sj
from stewart_jax.model.kinematics import home_pose
from stewart_jax.model.rotations import so3_exp
g = sj.zhuang_roth_1993()
n = int(sys.argv[2])
rng = np.random.default_rng(0)
axis = rng.normal(size=(n, 3))
axis /= np.linalg.norm(axis, axis=1, keepdims=True)
angle = np.radians(10.0) * np.sqrt(rng.uniform(0, 1, n))
rotation = jax.vmap(so3_exp)(jnp.asarray(axis * angle[:, None]))
translation = np.asarray(home_pose(g, jnp.full(6, 1.2))[1]) + rng.uniform(-0.08, 0.08, (n, 3))
lengths = sj.inverse_kinematics(g, rotation, jnp.asarray(translation))

def checked(fk):
    assert bool(np.all(fk.valid)), "a reachable pose had no valid FK solution"
    return {"max_error_m": float(np.max(np.abs(np.asarray(fk.translation) - translation)))}
""" + _FK_TIMED


def _agreement(ours: Path, theirs: Path) -> dict:
    """The largest difference of the float outputs (NaN where both are NaN counts as equal)
    and whether every boolean output is identical."""
    a, b = np.load(ours), np.load(theirs)
    worst, flags = 0.0, True
    for k in a.files:
        x, y = a[k], b[k]
        if x.shape != y.shape:
            return {"max_abs_diff": float("inf"), "flags_identical": False,
                    "note": f"{k}: shapes {x.shape} and {y.shape}"}  # fmt: skip
        if x.dtype == bool or not np.issubdtype(x.dtype, np.floating):
            flags &= bool(np.array_equal(x, y))
            continue
        both = np.isnan(x) & np.isnan(y)
        if np.any(np.isnan(x) != np.isnan(y)):
            flags = False
        d = np.abs(np.where(both, 0.0, x - y))
        worst = max(worst, float(np.nanmax(d)) if d.size else 0.0)
    return {"max_abs_diff": worst, "flags_identical": flags}


def _wall(python: str, args: list[str], tmp: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([python, "-m", "stewart_jax", *args], env=_child_env(), check=True,
                   capture_output=True, cwd=tmp)  # fmt: skip
    return time.perf_counter() - t0


def target_rows(baseline: str | None, quick: bool = False) -> list[dict]:
    pythons = {"project": sys.executable} | ({"pinned": baseline} if baseline else {})
    kernels = (
        ("FK, N = 1e5, reachable poses (tilt <= 10 deg, +-8 cm, readings by IK)",
         _FK_REACHABLE, 10_000 if quick else 100_000, "solves", 2.0),
        ("FK, N = 1e5, random leg sets of the paper's span, from home", _FK,
         10_000 if quick else 100_000, "solves", 3.0),
        ("Monte Carlo trial, m = 18, noise V, batch 64, capacity 36", _TRIAL, 36, "trials",
         3.0),
        ("sj.calibrate_batch, joint, m = 18, 200 sets", _BATCH, 50 if quick else 200,
         "calibrations", 3.0),
    )  # fmt: skip
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, script, arg, unit, target in kernels:
            row = {"row": name, "unit": unit, "target": f">= {target}x {unit}/s", "runs": {}}
            for who, python in pythons.items():
                row["runs"][who] = _rate(python, script, str(tmp / f"{who}.npz"), str(arg))
            if baseline:
                row["ratio"] = row["runs"]["project"]["per_s"] / row["runs"]["pinned"]["per_s"]
                row["met"] = row["ratio"] >= target
                row["agreement"] = _agreement(tmp / "project.npz", tmp / "pinned.npz")
            rows.append(row)
            print(json.dumps(row), flush=True)
        walls = (
            ("stewart-jax design --configurations 18 --restarts 2 --steps 100, cold",
             ["design", "--configurations", "7" if quick else "18", "--restarts", "2",
              "--steps", "10" if quick else "100", "--output", "plan.csv"], 0.3),
            ("stewart-jax reproduce (full), cold",
             ["reproduce", "--output-dir", "out"] + (["--quick"] if quick else []), 0.4),
        )  # fmt: skip
        for name, args, target in walls:
            row = {"row": name, "target": f"<= {target}x wall", "runs": {}}
            for who, python in pythons.items():
                work = tmp / f"{who}-{args[0]}"
                work.mkdir()
                row["runs"][who] = {"wall_s": _wall(python, args, work)}
            if baseline:
                row["ratio"] = row["runs"]["project"]["wall_s"] / row["runs"]["pinned"]["wall_s"]
                row["met"] = row["ratio"] <= target
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| target row | this commit | pinned commit | ratio | target | met | results apart |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        ours, theirs = r["runs"]["project"], r["runs"].get("pinned")
        unit = r.get("unit")

        def fmt(x, unit=unit):
            return f"{x['per_s']:.4g} {unit}/s" if unit else f"{x['wall_s']:.1f} s"

        if theirs:
            ratio = f"{r['ratio']:.2f}x faster" if unit else f"{r['ratio']:.2f}x the wall"
        else:
            ratio = "—"
        agree = r.get("agreement")
        apart = (f"{agree['max_abs_diff']:.1e}, flags "
                 f"{'identical' if agree['flags_identical'] else 'DIFFER'}") if agree else "—"
        met = ("yes" if r["met"] else "no") if "met" in r else "—"
        lines.append(f"| {r['row']} | {fmt(ours)} | {fmt(theirs) if theirs else '—'} | "
                     f"{ratio} | {r['target']} | {met} | {apart} |")  # fmt: skip
    return "\n".join(lines) + "\n"
