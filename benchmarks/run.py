"""Side-by-side benchmarks: stewart_jax against its baselines, measured in the same run.

    pip install -e ".[bench]"
    python -m benchmarks [--quick]
    python -m benchmarks --compile [--baseline PINNED/.venv/bin/python]   # compile profile
    python -m benchmarks --soak                                          # a long session
    python -m benchmarks --soak-designs [--baseline PINNED/.venv/bin/python]  # designs alone
    python -m benchmarks --launch-soak                                   # 50 2-process starts
    python -m benchmarks --stages                                        # the stage profile
    python -m benchmarks [--compile] --compare OLD.json                  # ratios to a run

Every row times a baseline and the project on the same data, reports the project's compile
time apart from its steady state (best of several runs, `block_until_ready`), and prints
the ratio. Python-loop baselines run on a subset and are scaled per solve. Writes
benchmarks/results.json and benchmarks/results.md.
"""

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import fsolve, least_squares
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.calibration.per_leg import group_by_leg, leg_residuals
from stewart_jax.studies.paper_trials import StudyPoint, StudySettings, run_trials

HERE = Path(__file__).parent


def _time(fn, repeats=3, spread=None):
    """(compile seconds, best steady-state seconds) of fn(), results blocked on; `spread`
    (a list) receives every repeat's time."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    if spread is not None:
        spread.extend(times)
    return max(first - min(times), 0.0), min(times)


def _loop_time(fn, items):
    t0 = time.perf_counter()
    for item in items:
        fn(item)
    return (time.perf_counter() - t0) / len(items)


# --- forward kinematics -----------------------------------------------------------------


def fk_rows(geometry, sizes, subset):
    rng = np.random.default_rng(0)
    lengths = rng.uniform(1.075, 1.325, (max(sizes), 6))
    base, plate = np.asarray(geometry.base), np.asarray(geometry.plate)
    home = np.r_[0, 0, 0, 0, 0, 1.1]

    def res(x, target):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return np.linalg.norm(base - plate @ R.T - x[3:], axis=1) - target

    sub = lengths[:subset]
    lsq = _loop_time(
        lambda c: least_squares(res, home, args=(c,), method="lm", xtol=1e-15, ftol=1e-15),
        sub,
    )
    with warnings.catch_warnings():  # fsolve warns on the unreachable leg sets
        warnings.simplefilter("ignore", RuntimeWarning)
        fs = _loop_time(lambda c: fsolve(res, home, args=(c,), xtol=1e-13), sub)
    rows = []
    for n in sizes:
        data = jnp.asarray(lengths[:n])
        compile_s, steady = _time(
            lambda d=data: sj.forward_kinematics(geometry, d), repeats=3 if n <= 10**4 else 1
        )
        fk = sj.forward_kinematics(geometry, data)
        valid = np.asarray(fk.valid)
        rows.append({
            "row": f"FK, N = {n:.0e}",
            "project_s": steady,
            "project_per_s": n / steady,
            "compile_s": compile_s,
            "baselines": {
                f"scipy least_squares loop ({subset}, scaled)": lsq * n,
                f"scipy fsolve loop ({subset}, scaled)": fs * n,
            },
            "valid_share": float(valid.mean()),
            **({"target_fk_per_s": 3e5} if n == 10**6 else {}),
            "worst_valid_residual_m": float(np.max(np.asarray(fk.residual)[valid])),
        })  # fmt: skip
    return rows


# --- six-leg identification -------------------------------------------------------------


def _scipy_per_leg(x0, rot, trans, mask, analytic):
    out = []
    for i in range(6):
        sel = mask[i] > 0
        R, t = rot[i][sel], trans[i][sel]
        j, k = np.triu_indices(len(t), 1)

        def h(x, R=R, t=t, j=j, k=k):
            f = np.sum((x[:3] - R @ x[3:] - t) ** 2, -1)
            return f[j] - f[k]

        def jac(x, R=R, t=t, j=j, k=k):  # eq. (13)
            v = x[:3] - R @ x[3:] - t
            db = 2 * (v[j] - v[k])
            dp = -2 * (np.einsum("mji,mj->mi", R[j], v[j]) - np.einsum("mji,mj->mi", R[k], v[k]))
            return np.concatenate([db, dp], axis=1)

        kw = dict(jac=jac) if analytic else {}
        out.append(least_squares(h, x0[i], method="lm", xtol=1e-12, ftol=1e-12, **kw).x)
    return np.array(out)


def _library_solvers():
    import optimistix as optx

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import jaxopt

    def optimistix_one(x0, r, t, m):
        solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-14)
        sol = optx.least_squares(leg_residuals, solver, x0, args=(r, t, m), max_steps=100,
                                 throw=False)  # fmt: skip
        return sol.value

    def jaxopt_one(x0, r, t, m):
        lm = jaxopt.LevenbergMarquardt(
            residual_fun=lambda x: leg_residuals(x, (r, t, m)), maxiter=100, tol=1e-12,
            xtol=1e-12, gtol=1e-12,
        )  # fmt: skip
        return lm.run(x0).params

    return {"optimistix.LevenbergMarquardt, vmapped": optimistix_one,
            "jaxopt.LevenbergMarquardt, vmapped": jaxopt_one}  # fmt: skip


def identification_rows(geometry, batches, scipy_sets):
    truth = sj.perturb_geometry(jax.random.PRNGKey(1), geometry, 0.03, 0.01)
    m = sj.simulate_measurements(jax.random.PRNGKey(2), truth, configurations=18).measurements
    rot0, trans0, mask, fixed = group_by_leg(m)
    x0 = jnp.asarray(sj.model.geometry.leg_parameters(geometry))
    big = max(batches)
    keys = jax.random.split(jax.random.PRNGKey(3), big)
    rows_per_set = rot0.shape[0] * rot0.shape[1]
    flat_r = jnp.broadcast_to(rot0.reshape(-1, 3, 3), (big, rows_per_set, 3, 3))
    flat_t = jnp.broadcast_to(trans0.reshape(-1, 3), (big, rows_per_set, 3))
    noisy = jax.vmap(jax.vmap(lambda k, r, t: sj.add_pose_noise(k, r, t, 2e-4, 2e-5)))(
        jax.vmap(lambda k: jax.random.split(k, rows_per_set))(keys), flat_r, flat_t
    )
    R = np.asarray(noisy[0]).reshape((big,) + rot0.shape)
    T = np.asarray(noisy[1]).reshape((big,) + trans0.shape)
    scipy_fd = _loop_time(lambda b: _scipy_per_leg(np.asarray(x0), R[b], T[b], mask, False),
                          range(scipy_sets))  # fmt: skip
    scipy_an = _loop_time(lambda b: _scipy_per_leg(np.asarray(x0), R[b], T[b], mask, True),
                          range(scipy_sets))  # fmt: skip
    libs = _library_solvers()
    rows = []
    for batch in [1, *batches]:
        Rb, Tb = jnp.asarray(R[:batch]), jnp.asarray(T[:batch])
        solve = jax.jit(jax.vmap(lambda r, t: sj.identify_legs(x0, r, t, mask, fixed, 50)))
        compile_s, steady = _time(lambda s=solve, r=Rb, t=Tb: s(r, t))
        ours = np.asarray(solve(Rb, Tb)[0])
        baselines = {
            f"scipy least_squares(lm) per leg, finite differences ({scipy_sets} sets, scaled)":
                scipy_fd * batch,
            f"scipy least_squares(lm) per leg, eq. (13) Jacobian ({scipy_sets} sets, scaled)":
                scipy_an * batch,
        }  # fmt: skip
        agreement = {}
        for name, one in libs.items():
            f = jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, 0, 0, 0)), in_axes=(None, 0, 0, None)))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _, t_lib = _time(
                    lambda f=f, r=Rb, t=Tb: f(x0, r, t, jnp.asarray(mask)),
                    repeats=3 if batch <= 1000 else 1,
                )
                agreement[name] = float(
                    np.abs(np.asarray(f(x0, Rb, Tb, jnp.asarray(mask))) - ours).max()
                )
            baselines[name] = t_lib
        rows.append({
            "row": "six-leg identification, m = 18" + (f", batch {batch}" if batch > 1 else ""),
            "project_s": steady,
            "project_per_s": batch / steady,
            "compile_s": compile_s,
            "baselines": baselines,
            "max_difference_from_project_m": agreement,
        })  # fmt: skip
    return rows


# --- one Monte Carlo trial end to end ---------------------------------------------------


def _numpy_trial(rng, nominal):
    """The same trial in numpy/scipy: perturb, rejection-sample the campaign with scipy FK,
    identify per leg with scipy, verify 30 poses with scipy FK."""
    base = np.asarray(nominal.base) + rng.uniform(-0.03, 0.03, (6, 3))
    plate = np.asarray(nominal.plate) + rng.uniform(-0.03, 0.03, (6, 3))
    offs = rng.uniform(-0.01, 0.01, 6)
    home = np.r_[0, 0, 0, 0, 0, 1.1]

    def fk(b, p, o, cmd):
        def res(x):
            R = Rotation.from_rotvec(x[:3]).as_matrix()
            return np.linalg.norm(b - p @ R.T - x[3:], axis=1) - cmd - o

        sol = least_squares(res, home, method="lm", xtol=1e-15, ftol=1e-15)
        R = Rotation.from_rotvec(sol.x[:3]).as_matrix()
        ok = np.max(np.abs(sol.fun)) < 1e-11 and R[2, 2] >= np.cos(np.radians(45))
        return ok, R, sol.x[3:]

    rots, trans = np.zeros((6, 18, 3, 3)), np.zeros((6, 18, 3))
    for leg in range(6):
        got = 0
        for _ in range(256 * 18):
            cmd = rng.uniform(1.075, 1.325, 6)
            cmd[leg] = 1.0
            ok, R, t = fk(base, plate, offs, cmd)
            if ok:
                w = rng.uniform(-2e-4, 2e-4, 3)
                rots[leg, got] = Rotation.from_rotvec(w).as_matrix() @ R
                trans[leg, got] = t + rng.uniform(-2e-5, 2e-5, 3)
                got += 1
                if got == 18:
                    break
    x = _scipy_per_leg(np.asarray(sj.model.geometry.leg_parameters(nominal)), rots, trans,
                       np.ones((6, 18)), True)  # fmt: skip
    errs = []
    while len(errs) < 30:
        cmd = rng.uniform(1.075, 1.325, 6)
        ok, R, t = fk(base, plate, offs, cmd)
        if ok:
            ok2, R2, t2 = fk(x[:, :3], x[:, 3:], offs, cmd)
            errs.append(np.linalg.norm(t - t2) if ok2 else np.nan)
    return np.nanmean(errs)


def monte_carlo_row(geometry, trials, baseline_trials):
    rng = np.random.default_rng(4)
    base_s = _loop_time(lambda _: _numpy_trial(rng, geometry), range(baseline_trials))
    point = [StudyPoint.of(18, "V")]
    keys = jax.random.split(jax.random.PRNGKey(5), trials)
    settings = StudySettings(capacity=18)  # sample exactly the 18 configurations a leg
    compile_s, steady = _time(lambda: run_trials(keys, geometry, point, settings=settings), 2)
    return {
        "row": f"Monte Carlo trial end to end (m = 18, noise V; batch of {trials})",
        "project_s": steady / trials,
        "project_per_s": trials / steady,
        "compile_s": compile_s,
        "baselines": {f"numpy/scipy pipeline ({baseline_trials} trials)": base_s},
        "target_baseline_ratio": 600,
    }


def study_processes_row(trials, chunk):
    """`stewart-jax study` (m = 18, noise V, joint) in 1 and 2 processes on 127.0.0.1, each
    a fresh command with the compilation cache off: the steady trials per second after the
    first round (which compiles), from each run's summary, and the scaling efficiency."""
    exe = shutil.which("stewart-jax") or str(Path(sys.executable).with_name("stewart-jax"))
    rates, walls = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, STEWART_JAX_NO_CACHE="1")
        for n in (1, 2):
            out = Path(tmp) / f"p{n}"
            cmd = [exe, "study", "--noise", "V", "--configurations", "18", "--trials",
                   str(trials), "--chunk", str(chunk), "--output-dir", str(out),
                   "--processes", str(n)]  # fmt: skip
            walls[n] = _wall(cmd, tmp, env)[0]
            run = json.loads((out / "summary.json").read_text())["run"]
            rates[n] = run["steady_trials_per_s"]
    speedup = rates[2] / rates[1]
    return {
        "row": f"stewart-jax study, {trials} trials (m = 18, noise V), 2 processes vs 1",
        "project_s": 1.0 / rates[2],
        "project_per_s": rates[2],
        "compile_s": 0.0,
        "baselines": {"1 process (per trial)": 1.0 / rates[1]},
        "speedup": speedup,
        "efficiency": speedup / 2,
        "wall_s": walls,
        "target": f"efficiency {speedup / 2:.0%}",
    }


# --- the public API -----------------------------------------------------------------------


def _scipy_joint(x0, m):
    """Independent joint fit: scipy least_squares(lm) on ||b - R p - t|| - l - Δl per leg."""
    R, t, cmds = (np.asarray(a) for a in (m.rotation, m.translation, m.commands))
    out = []
    for i in range(6):

        def r(x, i=i):
            return np.linalg.norm(x[:3] - np.einsum("nij,j->ni", R, x[3:6]) - t, axis=1) - (
                cmds[:, i] + x[6])  # fmt: skip

        out.append(least_squares(r, x0[i], method="lm", xtol=1e-12, ftol=1e-12).x)
    return np.array(out)


def _campaign(geometry, seed=1):
    truth = sj.perturb_geometry(jax.random.PRNGKey(seed), geometry, 0.03, 0.01)
    return sj.simulate_measurements(jax.random.PRNGKey(seed + 1), truth, configurations=18,
                                    noise="V").measurements  # fmt: skip


def _spread_row(row, times, baselines, compile_s, count=1, **extra):
    best = min(times)
    return {"row": row, "project_s": best, "project_per_s": count / best,
            "compile_s": compile_s, "spread_s": [best, max(times)], "baselines": baselines,
            **extra}  # fmt: skip


def public_api_rows(geometry, repeats):
    """`sj.calibrate` as a user calls it (108 rows, after compilation), next to the same
    fit by scipy, and its compiled kernel alone."""
    from stewart_jax.calibration.kernel import _fit_kernel, _kernel_inputs

    m = _campaign(geometry)
    x_nom = np.asarray(sj.model.geometry.joint_parameters(geometry))
    scipy_joint = _loop_time(lambda _: _scipy_joint(x_nom, m), range(repeats))
    rot, trans, mask, fixed = group_by_leg(m)
    scipy_per_leg = _loop_time(
        lambda _: _scipy_per_leg(x_nom[:, :6], rot, trans, mask, True), range(repeats))
    groups, rows_in, _ = _kernel_inputs(m, np.ones(len(np.asarray(m.fixed_leg)), bool))
    rows = []
    for method, base in (("joint", scipy_joint), ("per-leg", scipy_per_leg)):
        times = []
        compile_s, _ = _time(lambda method=method: sj.calibrate(geometry, m, method=method),
                             repeats=repeats, spread=times)  # fmt: skip
        ours = sj.calibrate(geometry, m, method=method)
        ref = _scipy_joint(x_nom, m) if method == "joint" else None
        kt = []
        _time(lambda method=method: _fit_kernel(
            x_nom, groups, rows_in, None, None, method=method, leg_scale=False,
            loss="linear", max_iterations=100, per_leg=True, lifts=(True, True)),
            repeats=repeats, spread=kt)  # fmt: skip
        name = "scipy joint fit (least_squares lm, 6 legs)" if method == "joint" else (
            "scipy per-leg fit (eqs. 7-10, eq. 13 Jacobian)")  # fmt: skip
        extra = {}
        if ref is not None:
            extra["max_difference_from_scipy_m"] = float(
                np.abs(np.asarray(sj.model.geometry.joint_parameters(ours.geometry)) - ref).max())
        rows.append(_spread_row(
            f"sj.calibrate(g0, m{'' if method == 'joint' else ', method=per-leg'}), 108 rows",
            times, {name: base}, compile_s, kernel_s=min(kt), target_ratio=20, **extra))
    return rows


def batch_row(geometry, batch, scipy_sets):
    """`sj.calibrate_batch` over `batch` campaigns of 108 rows (joint, m = 18)."""
    sets = [_campaign(geometry, seed=10 + 2 * k) for k in range(8)]
    x_nom = np.asarray(sj.model.geometry.joint_parameters(geometry))
    scipy_joint = _loop_time(lambda k: _scipy_joint(x_nom, sets[k % 8]), range(scipy_sets))
    stacked = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]),
                           *[sets[k % 8] for k in range(batch)])  # fmt: skip
    times = []
    compile_s, _ = _time(lambda: sj.calibrate_batch(geometry, stacked).covariance, repeats=3,
                         spread=times)  # fmt: skip
    return _spread_row(f"sj.calibrate_batch, joint, m = 18, batch {batch}", times,
                       {f"scipy joint fit loop ({scipy_sets} sets, scaled)":
                        scipy_joint * batch}, compile_s, count=batch,
                       target_per_s=2e4)  # fmt: skip


# --- what a user waits for in a fresh process ---------------------------------------------


def _readme_quickstart():
    text = (HERE.parent / "README.md").read_text()
    start = text.index("## Python quick-start")
    block = text[start:].split("```python\n", 1)[1].split("```", 1)[0]
    return block


def _wall(cmd, cwd, env, repeats=1):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=cwd, env=env, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return times


def fresh_process_rows(quick=False):
    """The README's Python quick-start and `stewart-jax design --configurations 18`, each in
    a fresh process: the first run (empty persistent compilation cache, which it fills) and
    a later run (warm cache)."""
    exe = shutil.which("stewart-jax") or str(Path(sys.executable).with_name("stewart-jax"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "quick.py").write_text(_readme_quickstart())
        env = dict(os.environ, STEWART_JAX_CACHE_DIR=str(tmp / "cache"))
        for row, cmd, target in (
            ("README Python quick-start, fresh process, empty cache", [sys.executable, "quick.py"],
             15),
            ("stewart-jax design --configurations 18, fresh process, empty cache",
             [exe, "design", "--configurations", "18", "--output", "plan.csv"], 30),
        ):  # fmt: skip
            shutil.rmtree(tmp / "cache", ignore_errors=True)
            cold = _wall(cmd, tmp, env)
            slow = target >= 30
            warm = [] if slow and quick else _wall(cmd, tmp, env, repeats=1 if slow else 2)
            base = {"same, warm compilation cache": min(warm)} if warm else {}
            rows.append(_spread_row(row, cold, base, 0.0, target_s=target))
    return rows


def suite_row():
    """The README's test command (pytest part), wall time on this machine."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"],
                   cwd=HERE.parent, check=True, capture_output=True)  # fmt: skip
    wall = time.perf_counter() - t0
    return _spread_row("README test command (python -m pytest)", [wall], {}, 0.0,
                       target_s=360)


# --- cold start -------------------------------------------------------------------------


def cold_start_row():
    exe = shutil.which("stewart-jax") or str(Path(sys.executable).with_name("stewart-jax"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, STEWART_JAX_CACHE_DIR=str(tmp / "cache"))
        subprocess.run([exe, "simulate", "--output-dir", str(tmp / "d"), "--noise", "V"],
                       env=env, check=True, capture_output=True)  # fmt: skip
        args = [exe, "calibrate", "--nominal", str(tmp / "d" / "nominal.json"),
                "--measurements", str(tmp / "d" / "measurements.csv"),
                "--output", str(tmp / "out.json")]  # fmt: skip
        shutil.rmtree(tmp / "cache", ignore_errors=True)

        def run(extra_env):
            t0 = time.perf_counter()
            subprocess.run(args, env=dict(env, **extra_env), check=True, capture_output=True)
            return time.perf_counter() - t0

        no_cache = run({"STEWART_JAX_NO_CACHE": "1"})
        cold = run({})
        warm = [run({}) for _ in range(3)]
    return _spread_row("cold start: stewart-jax calibrate, 108 rows, fresh process, warm cache",
                       warm, {"same, compilation cache off": no_cache, "same, empty cache": cold},
                       cold - min(warm), target_s=2.0, target_no_cache_s=4.0)  # fmt: skip


def _target(r):
    """The issue-13 target of a row and whether it is met."""
    if "target_ratio" in r:
        ratio = min(t for t in r["baselines"].values()) / r["project_s"]
        return f"≥ {r['target_ratio']}x", ratio >= r["target_ratio"]
    if "target_per_s" in r:
        return f"≥ {r['target_per_s']:.0e}/s", r["project_per_s"] >= r["target_per_s"]
    if "target_s" in r:
        text, met = f"≤ {r['target_s']:g} s", r["project_s"] <= r["target_s"]
        if "target_no_cache_s" in r:
            off = r["baselines"]["same, compilation cache off"]
            text += f" (cache off ≤ {r['target_no_cache_s']:g} s)"
            met = met and off <= r["target_no_cache_s"]
        return text, met
    if "target_fk_per_s" in r:
        return f"≥ {r['target_fk_per_s']:.0e}/s", r["project_per_s"] >= r["target_fk_per_s"]
    if "target_baseline_ratio" in r:
        ratio = max(r["baselines"].values()) / r["project_s"]
        return f"≥ {r['target_baseline_ratio']}x", ratio >= r["target_baseline_ratio"]
    return "", None


def _commit() -> str:
    """The checkout's commit (with "+dirty" for uncommitted changes), or "unknown"."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE.parent,
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=HERE.parent, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def compare(new_path: Path, old_path: Path) -> str:
    """Each row of `new_path` next to the same row of `old_path` (an earlier run's JSON):
    the ratio of the project's times, new / old (below 1: faster)."""
    new, old = (json.loads(Path(p).read_text()) for p in (new_path, old_path))
    before = {r["row"]: r for r in old["rows"]}
    lines = [f"{new['meta'].get('commit', '?')} ({new['meta']['date']}) against "
             f"{old['meta'].get('commit', '?')} ({old['meta']['date']}): project time, new / old",
             "", "| row | new | old | new / old |", "|---|---|---|---|"]  # fmt: skip
    for r in new["rows"]:
        o = before.get(r["row"])
        if o is None:
            lines.append(f"| {r['row']} | {_fmt(r['project_s'])} | — | — |")
        else:
            lines.append(f"| {r['row']} | {_fmt(r['project_s'])} | {_fmt(o['project_s'])} | "
                         f"{r['project_s'] / o['project_s']:.3g}x |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _meta(q):
    return {
        "date": time.strftime("%Y-%m-%d"),
        "commit": _commit(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0].device_kind),
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "quick": q,
    }


PINNED_DESIGNS = 60  # --soak-designs --baseline: the pinned commit's designs


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--compile", action="store_true",
                        help="the compile profile of each entry point (benchmarks/compile.py) "
                        "and the ratio rows; writes compile_results.json and .md")
    parser.add_argument("--baseline", metavar="PYTHON",
                        help="with --compile: the interpreter of a venv with the pinned commit "
                        "installed; every row is measured under it too, in the same run")
    parser.add_argument("--only", nargs="+", metavar="NAME",
                        help="with --compile: only the entry points whose name contains NAME")
    parser.add_argument("--soak", action="store_true",
                        help="the long-session row (benchmarks/soak.py) under both XLA:CPU "
                        "scheduler settings; writes soak_results.json")
    parser.add_argument("--launch-soak", action="store_true",
                        help="start study --processes 2 50 times beside a one-process study "
                        "(benchmarks/launch.py); writes launch_results.json")
    parser.add_argument("--targets", action="store_true",
                        help="the hot-loop targets (benchmarks/targets.py), with --baseline "
                        "the pinned commit's figures from the same run")
    parser.add_argument("--stages", action="store_true",
                        help="the stage profile (benchmarks/stages.py): FK per solve, a Monte "
                        "Carlo trial's and a design step's stages; writes stage_results.json")
    parser.add_argument("--soak-designs", action="store_true",
                        help="the designs' long session alone (200 designs over configurations "
                        "7..48, both methods, two objectives); with --baseline, the pinned "
                        "commit's too; merged into soak_results.json")
    parser.add_argument("--budget", type=float, default=7200, metavar="SECONDS",
                        help="with --soak-designs: stop our designs after this long (sampled)")
    parser.add_argument("--compare", metavar="OLD.json",
                        help="print each row's ratio to an earlier run's JSON and exit")
    parser.add_argument("--suite", action="store_true",
                        help="also time the README's test command (minutes); with --compile, "
                        "only the suite rows (the full suite, the fast tier, and the pinned "
                        "commit's suite under --baseline), merged into compile_results")
    parser.add_argument("--only-study", action="store_true",
                        help="run only the study processes row and update the saved tables")
    args = parser.parse_args(argv)
    if args.compare:
        latest = "compile_results.json" if args.compile else "results.json"
        print(compare(HERE / latest, Path(args.compare)))
        return
    if args.compile:
        from benchmarks.compile import compile_rows, ratio_rows, suite_rows, table

        if args.suite:  # the suite rows alone, merged into the last profile's results
            saved = json.loads((HERE / "compile_results.json").read_text())
            rows = [r for r in saved["rows"]
                    if not r["row"].startswith(("README test", "fast tier"))]
            rows += suite_rows(args.baseline)
            meta = saved["meta"] | {"suite": _meta(args.quick) | {"baseline": args.baseline}}
        else:
            rows = compile_rows(args.baseline, args.only)
            rows += ratio_rows(args.baseline)
            meta = _meta(args.quick) | {"baseline": args.baseline}
        (HERE / "compile_results.json").write_text(
            json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
        suite = meta.get("suite")
        text = (f"Measured {meta['date']} at {meta['commit']} on {meta['cores']} "
                f"{meta['machine']} cores, jax {meta['jax']}; the pinned commit in the same "
                "run" + (f" (the test-suite rows {suite['date']} at {suite['commit']}, the "
                         "pinned suite in their run)" if suite else "") + ".\n\n"
                + table(rows))  # fmt: skip
        (HERE / "compile_results.md").write_text(text)
        print(text)
        return
    if args.launch_soak:
        from benchmarks.launch import launch_soak

        row = launch_soak(5 if args.quick else 50)
        (HERE / "launch_results.json").write_text(
            json.dumps({"meta": _meta(args.quick), "rows": [row]}, indent=2) + "\n")
        print(json.dumps({k: v for k, v in row.items() if k != "runs"}, indent=2))
        return
    if args.targets:
        from benchmarks.targets import table as targets_table
        from benchmarks.targets import target_rows

        rows = target_rows(args.baseline, args.quick)
        meta = _meta(args.quick) | {"baseline": args.baseline}
        (HERE / "targets_results.json").write_text(
            json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
        text = (f"Measured {meta['date']} on {meta['cores']} {meta['machine']} cores"
                f"{' (--quick)' if args.quick else ''}: this commit and the pinned one "
                "in the same run, one after the other, fresh processes, cache off.\n\n"
                + targets_table(rows))  # fmt: skip
        (HERE / "targets_results.md").write_text(text)
        print(text)
        return
    if args.stages:
        from benchmarks.stages import stage_rows

        rows = stage_rows(args.quick)
        (HERE / "stage_results.json").write_text(
            json.dumps({"meta": _meta(args.quick), "rows": rows}, indent=2) + "\n")
        print(json.dumps(rows, indent=2))
        return
    if args.soak_designs:
        from benchmarks.compile import soak_rows

        # designs alone, under the package's scheduler setting; the pinned commit's first
        # PINNED_DESIGNS too: its designs compile one by one, its growth is linear, and 200
        # would pass vm.max_map_count (65530) there
        designs = 200 if not args.quick else 12
        rows = soak_rows(0, 1, designs, settings=("false",), timeout_s=int(args.budget) + 600,
                         budget_s=args.budget)  # fmt: skip
        if args.baseline:
            rows += soak_rows(0, 1, min(designs, PINNED_DESIGNS), settings=("false",),
                              python=args.baseline, label=" (pinned commit)", timeout_s=7200)
        saved = json.loads((HERE / "soak_results.json").read_text())
        keep = [r for r in saved["rows"] if not r["row"].startswith("soak") or
                not r["row"].split(": ")[1].startswith("0 calibrations")]  # fmt: skip
        (HERE / "soak_results.json").write_text(json.dumps(
            {"meta": saved["meta"] | {"designs": _meta(args.quick)}, "rows": keep + rows},
            indent=2) + "\n")  # fmt: skip
        print(json.dumps(rows, indent=2))
        return
    if args.soak:
        from benchmarks.compile import soak_rows

        rows = soak_rows(2000 if not args.quick else 200, 40 if not args.quick else 8,
                         200 if not args.quick else 12)  # fmt: skip
        (HERE / "soak_results.json").write_text(
            json.dumps({"meta": _meta(args.quick), "rows": rows}, indent=2) + "\n")
        print(json.dumps(rows, indent=2))
        return
    g = sj.zhuang_roth_1993()
    q = args.quick
    if args.only_study:  # one row, merged into the last full run's results
        saved = json.loads((HERE / "results.json").read_text())
        row = study_processes_row(512 if q else 2048, 64)
        rows = [r for r in saved["rows"] if not r["row"].startswith("stewart-jax study")]
        meta = saved["meta"] | {"study_row_date": time.strftime("%Y-%m-%d")}
        _write(meta, rows + [row], meta.get("quick", False))
        return
    rows = public_api_rows(g, repeats=5 if q else 20)
    rows.append(batch_row(g, 200 if q else 1000, scipy_sets=4 if q else 10))
    rows.append(cold_start_row())
    rows += fresh_process_rows(q)
    rows += fk_rows(g, [1000, 10000, 100000] if q else [1000, 10000, 100000, 1000000],
                    subset=100 if q else 300)  # fmt: skip
    rows += identification_rows(g, [1000] if q else [1000, 10000], scipy_sets=5 if q else 20)
    rows.append(monte_carlo_row(g, 64 if q else 250, 1 if q else 2))
    rows.append(study_processes_row(512 if q else 2048, 64))
    if args.suite:
        rows.append(suite_row())
    _write(_meta(q), rows, q)


def _write(meta, rows, q):
    for r in rows:
        if "efficiency" in r:  # a measurement, not a target
            r["target_met"] = None
            continue
        r["target"], r["target_met"] = _target(r)
    (HERE / "results.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    study = f" (the study row {meta['study_row_date']})" if "study_row_date" in meta else ""
    lines = [
        f"Measured {meta['date']}{study} on {meta['cores']} {meta['machine']} cores "
        f"({meta['device']}), jax {meta['jax']}{' (--quick)' if q else ''}. Times are the best "
        "of the repeats (their range in brackets); every baseline ran in the same run on the "
        "same machine.",
        "",
        "| benchmark | stewart_jax | per second | compile | baseline | baseline time | ratio "
        "| target | met |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        spread = r.get("spread_s")
        ours = _fmt(r["project_s"]) + (
            f" [{_fmt(spread[0])}-{_fmt(spread[1])}]" if spread and len(spread) > 1
            and spread[1] > spread[0] else "")  # fmt: skip
        if "kernel_s" in r:
            ours += f"; kernel {_fmt(r['kernel_s'])}"
        met = {True: "yes", False: "no", None: ""}[r["target_met"]]
        items = list(r["baselines"].items()) or [("—", None)]
        for i, (name, t) in enumerate(items):
            head = (f"| {r['row']} | {ours} | {r['project_per_s']:.3g} | {r['compile_s']:.2g} s"
                    if i == 0 else "| | | |")  # fmt: skip
            tail = f"| {r['target']} | {met} |" if i == 0 else "| | |"
            if t is None:
                lines.append(f"{head} | — | — | — {tail}")
            else:
                lines.append(f"{head} | {name} | {_fmt(t)} | {t / r['project_s']:.3g}x {tail}")
    text = "\n".join(lines) + "\n"
    (HERE / "results.md").write_text(text)
    print(text)


def _fmt(seconds):
    return f"{seconds * 1e3:.3g} ms" if seconds < 1 else f"{seconds:.3g} s"
