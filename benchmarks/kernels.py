"""The kernel rows: forward kinematics, the six-leg identification, one Monte Carlo trial
end to end, a multi-process study, and the public API (`sj.calibrate`, `sj.calibrate_batch`),
each next to its baselines (scipy, numpy loops, jaxopt, optimistix) in the same run."""

import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import fsolve, least_squares
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from benchmarks.timing import best_time, loop_time, spread_row, wall
from stewart_jax.calibration.per_leg import group_by_leg, leg_residuals
from stewart_jax.studies.paper_trials import StudyPoint, StudySettings, run_trials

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
    lsq = loop_time(
        lambda c: least_squares(res, home, args=(c,), method="lm", xtol=1e-15, ftol=1e-15),
        sub,
    )
    with warnings.catch_warnings():  # fsolve warns on the unreachable leg sets
        warnings.simplefilter("ignore", RuntimeWarning)
        fs = loop_time(lambda c: fsolve(res, home, args=(c,), xtol=1e-13), sub)
    rows = []
    for n in sizes:
        data = jnp.asarray(lengths[:n])
        compile_s, steady = best_time(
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
    scipy_fd = loop_time(lambda b: _scipy_per_leg(np.asarray(x0), R[b], T[b], mask, False),
                          range(scipy_sets))  # fmt: skip
    scipy_an = loop_time(lambda b: _scipy_per_leg(np.asarray(x0), R[b], T[b], mask, True),
                          range(scipy_sets))  # fmt: skip
    libs = _library_solvers()
    rows = []
    for batch in [1, *batches]:
        Rb, Tb = jnp.asarray(R[:batch]), jnp.asarray(T[:batch])
        solve = jax.jit(jax.vmap(lambda r, t: sj.identify_legs(x0, r, t, mask, fixed, 50)))
        compile_s, steady = best_time(lambda s=solve, r=Rb, t=Tb: s(r, t))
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
                _, t_lib = best_time(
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
    base_s = loop_time(lambda _: _numpy_trial(rng, geometry), range(baseline_trials))
    point = [StudyPoint.of(18, "V")]
    keys = jax.random.split(jax.random.PRNGKey(5), trials)
    settings = StudySettings(capacity=18)  # sample exactly the 18 configurations a leg
    compile_s, steady = best_time(lambda: run_trials(keys, geometry, point, settings=settings), 2)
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
            walls[n] = wall(cmd, tmp, env)[0]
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


def public_api_rows(geometry, repeats):
    """`sj.calibrate` as a user calls it (108 rows, after compilation), next to the same
    fit by scipy, and its compiled kernel alone."""
    from stewart_jax.calibration.kernel import _fit_kernel, _kernel_inputs

    m = _campaign(geometry)
    x_nom = np.asarray(sj.model.geometry.joint_parameters(geometry))
    scipy_joint = loop_time(lambda _: _scipy_joint(x_nom, m), range(repeats))
    rot, trans, mask, fixed = group_by_leg(m)
    scipy_per_leg = loop_time(
        lambda _: _scipy_per_leg(x_nom[:, :6], rot, trans, mask, True), range(repeats))
    groups, rows_in, _ = _kernel_inputs(m, np.ones(len(np.asarray(m.fixed_leg)), bool))
    rows = []
    for method, base in (("joint", scipy_joint), ("per-leg", scipy_per_leg)):
        times = []
        compile_s, _ = best_time(lambda method=method: sj.calibrate(geometry, m, method=method),
                             repeats=repeats, spread=times)  # fmt: skip
        ours = sj.calibrate(geometry, m, method=method)
        ref = _scipy_joint(x_nom, m) if method == "joint" else None
        kt = []
        best_time(lambda method=method: _fit_kernel(
            x_nom, groups, rows_in, None, None, method=method, leg_scale=False,
            loss="linear", max_iterations=100, per_leg=True, lifts=(True, True)),
            repeats=repeats, spread=kt)  # fmt: skip
        name = "scipy joint fit (least_squares lm, 6 legs)" if method == "joint" else (
            "scipy per-leg fit (eqs. 7-10, eq. 13 Jacobian)")  # fmt: skip
        extra = {}
        if ref is not None:
            extra["max_difference_from_scipy_m"] = float(
                np.abs(np.asarray(sj.model.geometry.joint_parameters(ours.geometry)) - ref).max())
        rows.append(spread_row(
            f"sj.calibrate(g0, m{'' if method == 'joint' else ', method=per-leg'}), 108 rows",
            times, {name: base}, compile_s, kernel_s=min(kt), target_ratio=20, **extra))
    return rows


def batch_row(geometry, batch, scipy_sets):
    """`sj.calibrate_batch` over `batch` campaigns of 108 rows (joint, m = 18)."""
    sets = [_campaign(geometry, seed=10 + 2 * k) for k in range(8)]
    x_nom = np.asarray(sj.model.geometry.joint_parameters(geometry))
    scipy_joint = loop_time(lambda k: _scipy_joint(x_nom, sets[k % 8]), range(scipy_sets))
    stacked = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]),
                           *[sets[k % 8] for k in range(batch)])  # fmt: skip
    times = []
    compile_s, _ = best_time(lambda: sj.calibrate_batch(geometry, stacked).covariance, repeats=3,
                         spread=times)  # fmt: skip
    return spread_row(f"sj.calibrate_batch, joint, m = 18, batch {batch}", times,
                       {f"scipy joint fit loop ({scipy_sets} sets, scaled)":
                        scipy_joint * batch}, compile_s, count=batch,
                       target_per_s=2e4)  # fmt: skip
