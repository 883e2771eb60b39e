"""Side-by-side benchmarks: stewart_jax against scipy baselines, measured in the same run.

    python -m benchmarks [--quick]

Each row times its baseline, then the project (compile apart from steady state,
`block_until_ready`), on the same data, and prints the ratio. Writes benchmarks/results.json and
benchmarks/results.md. Needs scipy (`pip install -e ".[dev]"`).
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.identification import group_by_leg

HERE = Path(__file__).parent


def _time(fn, repeats=5):
    """(first call seconds, best steady-state seconds) of fn(), results blocked on."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best


def bench_fk(n, geometry, subset):
    rng = np.random.default_rng(0)
    lengths = rng.uniform(1.075, 1.325, (n, 6))
    base, plate = np.asarray(geometry.base), np.asarray(geometry.plate)

    def res(x, target):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return np.linalg.norm(base - plate @ R.T - x[3:], axis=1) - target

    k = min(subset, n)
    t0 = time.perf_counter()
    for i in range(k):
        least_squares(
            res,
            np.r_[0, 0, 0, 0, 0, 1.1],
            args=(lengths[i],),
            method="lm",
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
        )
    per_solve = (time.perf_counter() - t0) / k
    first, steady = _time(lambda: sj.forward_kinematics(geometry, lengths))
    fk = sj.forward_kinematics(geometry, lengths)
    valid = np.asarray(fk.valid)
    return {
        "row": f"FK, N = {n:.0e}",
        "project_compile_s": first - steady,
        "project_s": steady,
        "project_per_s": n / steady,
        "baseline": f"scipy least_squares loop ({k} solves, scaled)",
        "baseline_s": per_solve * n,
        "ratio": per_solve * n / steady,
        "valid_share": float(valid.mean()),
        "worst_valid_residual_m": float(np.max(np.asarray(fk.residual)[valid])),
    }


def _per_leg_scipy(x0, rot, trans, mask):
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

        out.append(least_squares(h, x0[i], jac=jac, method="lm", xtol=1e-15, ftol=1e-15).x)
    return np.array(out)


def bench_identification(batch, geometry):
    truth = sj.perturb_geometry(jax.random.PRNGKey(1), geometry, 0.03, 0.01)
    camp = sj.simulate_measurements(jax.random.PRNGKey(2), truth, configurations=18)
    m = camp.measurements
    keys = jax.random.split(jax.random.PRNGKey(3), batch * m.rotation.shape[0])
    noisy = jax.vmap(lambda k, r, t: sj.add_pose_noise(k, r, t, 2e-4, 2e-5))(
        keys, jnp.tile(m.rotation, (batch, 1, 1)), jnp.tile(m.translation, (batch, 1))
    )
    rows = m.rotation.shape[0]
    x0 = sj.geometry.leg_parameters(geometry)
    sets = []
    for b in range(min(batch, 20)):  # the scipy baseline, on the first data sets
        mb = sj.Measurements(
            m.fixed_leg,
            m.commands,
            noisy[0][b * rows : (b + 1) * rows],
            noisy[1][b * rows : (b + 1) * rows],
        )
        sets.append(group_by_leg(mb))
    t0 = time.perf_counter()
    for rot, trans, mask, _ in sets:
        _per_leg_scipy(np.asarray(x0), rot, trans, mask)
    per_set = (time.perf_counter() - t0) / len(sets)

    rot, trans, mask, fixed = group_by_leg(m)
    R = np.asarray(noisy[0]).reshape(batch, 6, -1, 3, 3)
    T = np.asarray(noisy[1]).reshape(batch, 6, -1, 3)
    if batch == 1:
        fn = lambda: sj.identify_legs(x0, R[0], T[0], mask, fixed)  # noqa: E731
    else:
        solve = jax.jit(jax.vmap(sj.identify_legs, in_axes=(None, 0, 0, None, None)))
        fn = lambda: solve(x0, R, T, mask, fixed)  # noqa: E731
    first, steady = _time(fn)
    return {
        "row": "six-leg identification, m = 18" + (f", batch {batch}" if batch > 1 else ""),
        "project_compile_s": first - steady,
        "project_s": steady,
        "project_per_s": batch / steady,
        "baseline": "scipy least_squares(lm) per leg, eq. (13) Jacobian",
        "baseline_s": per_set * batch,
        "ratio": per_set * batch / steady,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    g = sj.zhuang_roth_1993()
    sizes = [1000, 10000] if args.quick else [1000, 10000, 100000]
    rows = [bench_fk(n, g, subset=200 if args.quick else 500) for n in sizes]
    rows += [bench_identification(b, g) for b in ([1, 100] if args.quick else [1, 1000])]
    meta = {
        "date": time.strftime("%Y-%m-%d"),
        "jax": jax.__version__,
        "device": str(jax.devices()[0].device_kind),
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "quick": args.quick,
    }
    (HERE / "results.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    lines = [
        f"Measured {meta['date']} on {meta['cores']} {meta['machine']} cores ({meta['device']}),"
        f" jax {meta['jax']}.",
        "",
        "| benchmark | stewart_jax | per second | compile | baseline | baseline time | ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['row']} | {r['project_s'] * 1e3:.3g} ms | {r['project_per_s']:.3g} "
            f"| {r['project_compile_s']:.2g} s | {r['baseline']} | {r['baseline_s']:.3g} s "
            f"| {r['ratio']:.0f}x |"
        )
    text = "\n".join(lines) + "\n"
    (HERE / "results.md").write_text(text)
    print(text)
