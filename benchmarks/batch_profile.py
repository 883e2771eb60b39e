"""Where `calibrate_batch`'s time goes (issue 56, item 3), stage by stage, in one process:
the joint method, m = 18 (108 rows), a batch of 200 campaigns, after compiling, best of 5.

    python benchmarks/batch_profile.py

Each row is one jitted program over the whole batch (vmapped as `calibrate_batch` vmaps its
kernel), on the inputs the kernel sees, so the rows are the kernel's own parts:
- the whole call (`sj.calibrate_batch`, host side included);
- the kernel alone (`_fit_batch`, its inputs prepared);
- the per-leg stage (the joint method's start: LM from the nominal on each leg's group);
- the joint stage's LM solves alone (from the per-leg solution);
- the joint stage's Jacobian decompositions (one QR and the SVD of its R a leg; before
  0.12.4 a tall SVD, the pinv of JᵀJ, and a QR and SVD for the equilibrated SVD).
Writes `batch_profile_results.{json,md}` beside this file.
"""

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import stewart_jax as sj
from stewart_jax.calibration import batch as batch_mod
from stewart_jax.calibration import kernel
from stewart_jax.calibration.joint import identify_joint
from stewart_jax.model.geometry import joint_parameters
from stewart_jax.numerics.linalg import jacobian_decomposition

HERE = Path(__file__).resolve().parent
BATCH = 200


def best(fn, repeats=5):
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    g = sj.zhuang_roth_1993()

    def campaign(seed):
        truth = sj.perturb_geometry(jax.random.PRNGKey(seed), g, 0.03, 0.01)
        return sj.simulate_measurements(jax.random.PRNGKey(seed + 1), truth, configurations=18,
                                        noise="V").measurements  # fmt: skip

    sets = [campaign(10 + 2 * k) for k in range(8)]
    stacked = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]),
                           *[sets[k % 8] for k in range(BATCH)])  # fmt: skip
    used = np.ones(np.shape(stacked.fixed_leg), bool)
    groups, rows, counts = kernel._kernel_inputs(stacked, used)
    per_leg, lifts, _ = kernel._stages("joint", True, counts.min(), used.shape[1])
    nominal_x = np.asarray(joint_parameters(g))
    static = dict(method="joint", leg_scale=False, loss="linear", max_iterations=100,
                  per_leg=per_leg)  # fmt: skip

    timings = {}
    timings["calibrate_batch, whole call"] = best(
        lambda: sj.calibrate_batch(g, stacked).covariance)
    timings["kernel (_fit_batch)"] = best(
        lambda: batch_mod._fit_batch(nominal_x, groups, rows, None, None, lifts=(False, False),
                                     **static))  # fmt: skip

    per_leg_stage = jax.jit(jax.vmap(lambda gr: kernel._per_leg_stage(
        nominal_x, gr, False, "linear", None, 100, full=False, batch=True)))
    timings["per-leg stage (the start)"] = best(lambda: per_leg_stage(groups)["x"])
    start = per_leg_stage(groups)["x"]

    def joint_solve(x0, r):
        rot, trans, cmds, mask = r
        return identify_joint(x0, rot, trans, cmds, mask, None, 100, singular_values=False)

    solve = jax.jit(jax.vmap(joint_solve))
    timings["joint stage: LM solves"] = best(lambda: solve(start, rows)[0])
    _, diag, jac, res, _ = solve(start, rows)
    decompose = jax.jit(jax.vmap(jax.vmap(lambda j: jacobian_decomposition(j, equilibrated=False))))
    timings["joint stage: Jacobian decompositions (QR + SVD of R a leg)"] = best(
        lambda: decompose(jac)[1])
    legacy = jax.jit(jax.vmap(jax.vmap(lambda j: (
        jnp.linalg.svd(j, compute_uv=False), jnp.linalg.pinv(j.T @ j)))))
    timings["(before 0.12.4: the tall SVD and pinv alone)"] = best(lambda: legacy(jac)[1])
    iterations = np.asarray(diag.iterations)

    whole = timings["calibrate_batch, whole call"]
    rows_md = [f"| {name} | {1e3 * t:.1f} ms | {100 * t / whole:.0f} % |"
               for name, t in timings.items()]  # fmt: skip
    out = {"batch": BATCH, "version": sj.__version__, "seconds": timings,
           "joint_iterations_mean": float(iterations.mean()),
           "joint_iterations_max": int(iterations.max()),
           "calibrations_per_s": BATCH / whole}  # fmt: skip
    (HERE / "batch_profile_results.json").write_text(json.dumps(out, indent=2) + "\n")
    md = [
        "# Where `calibrate_batch`'s time goes (issue 56, item 3)", "",
        f"`python benchmarks/batch_profile.py` at {sj.__version__}: the joint method, m = 18 "
        f"(108 rows), batch {BATCH}, best of 5 after compiling, each part a jitted program "
        "over the whole batch on the inputs the kernel sees.", "",
        "| part | time | of the whole call |", "|---|---|---|", *rows_md, "",
        f"The joint stage took {iterations.mean():.1f} LM iterations a leg on average (at "
        f"most {iterations.max()}); {BATCH / whole:.0f} calibrations/s.", "",
    ]  # fmt: skip
    (HERE / "batch_profile_results.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
