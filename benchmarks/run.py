"""Side-by-side benchmarks: stewart_jax against its baselines, measured in the same run.

    pip install -e ".[bench]"
    python -m benchmarks [--quick]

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
from stewart_jax.identification import group_by_leg, leg_residuals
from stewart_jax.studies import StudyPoint, StudySettings, run_trials

HERE = Path(__file__).parent


def _time(fn, repeats=3):
    """(compile seconds, best steady-state seconds) of fn(), results blocked on."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return max(first - best, 0.0), best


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
    x0 = jnp.asarray(sj.geometry.leg_parameters(geometry))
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
    x = _scipy_per_leg(np.asarray(sj.geometry.leg_parameters(nominal)), rots, trans,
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
    }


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
        warm = run({})
    return {
        "row": "cold start: stewart-jax calibrate, 108 rows, fresh process",
        "project_s": warm,
        "project_per_s": 1 / warm,
        "compile_s": cold - warm,
        "baselines": {"same, compilation cache off": no_cache, "same, empty cache": cold},
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    g = sj.zhuang_roth_1993()
    q = args.quick
    rows = fk_rows(g, [1000, 10000, 100000] if q else [1000, 10000, 100000, 1000000],
                   subset=100 if q else 300)  # fmt: skip
    rows += identification_rows(g, [1000] if q else [1000, 10000], scipy_sets=5 if q else 20)
    rows.append(monte_carlo_row(g, 64 if q else 250, 1 if q else 2))
    rows.append(cold_start_row())
    meta = {
        "date": time.strftime("%Y-%m-%d"),
        "jax": jax.__version__,
        "device": str(jax.devices()[0].device_kind),
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "quick": q,
    }
    (HERE / "results.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    lines = [
        f"Measured {meta['date']} on {meta['cores']} {meta['machine']} cores ({meta['device']}),"
        f" jax {meta['jax']}{' (--quick)' if q else ''}.",
        "",
        "| benchmark | stewart_jax | per second | compile | baseline | baseline time | ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for i, (name, t) in enumerate(r["baselines"].items()):
            head = (
                f"| {r['row']} | {_fmt(r['project_s'])} | {r['project_per_s']:.3g} "
                f"| {r['compile_s']:.2g} s"
                if i == 0 else "| | | |"
            )  # fmt: skip
            lines.append(f"{head} | {name} | {_fmt(t)} | {t / r['project_s']:.3g}x |")
    text = "\n".join(lines) + "\n"
    (HERE / "results.md").write_text(text)
    print(text)


def _fmt(seconds):
    return f"{seconds * 1e3:.3g} ms" if seconds < 1 else f"{seconds:.3g} s"
