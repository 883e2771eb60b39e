"""Whether the sampler's failed Newton runs could end early by an exact certificate: a
loop that returns to a state it was in (bit for bit) never converges (issue 56, item 1).

    python benchmarks/sampler_cycles.py [--draws 100000] [--iterations 40]

The FK Newton loop's state is the pose alone (quaternion and translation: the residuals,
the Jacobian and the step caps are functions of it), so a solve whose pose after k steps
equals, bit for bit, its pose after k - p steps repeats that cycle forever: it is rejected,
and the sampler could stop it at k instead of 20 without changing a kept draw. The
iterates of a set with no solution approach a 2-cycle (issue 48's notes), so this asks how
many of the rejected draws enter an exact cycle (periods 1 to 4) by each iteration, and how
far they are from one (`max |x_k - x_{k-2}|`).

Draws: the nominal paper platform, leg k fixed at 1 m, the others uniform in 1.2 +- 0.125
m (the study's campaigns), Newton from home as `forward_kinematics` runs it (the same
step, `kinematics._newton_update`), recorded for `--iterations` steps. Writes
`sampler_cycles_results.{json,md}` beside this file.
"""

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import stewart_jax as sj  # noqa: E402
from benchmarks.timing import run_meta  # noqa: E402
from stewart_jax.model import kinematics as kin  # noqa: E402
from stewart_jax.model.geometry import zhuang_roth_1993  # noqa: E402
from stewart_jax.model.rotations import matrix_to_quaternion  # noqa: E402


def _trajectory(geometry, actual, iterations):
    """The poses `(iterations + 1, 7)` of FK's Newton loop from home, and whether each
    met the tolerance."""
    base, plate = kin._scalars(geometry)
    rotation0, translation0 = kin.home_pose(geometry, actual)
    q0 = matrix_to_quaternion(rotation0)
    q, t = tuple(q0[k] for k in range(4)), tuple(translation0[k] for k in range(3))
    bad = jnp.asarray(False)
    poses, done = [], []
    for _ in range(iterations + 1):
        r, jac, _, ok = kin._evaluated(base, plate, actual, q, t, 1e-13)
        poses.append(jnp.stack(q + t))
        done.append(ok)
        q1, t1, bad1 = kin._newton_update(q, t, r, jac, bad, jnp.asarray(False))
        q = tuple(jnp.where(bad1, a, b) for a, b in zip(q, q1))
        t = tuple(jnp.where(bad1, a, b) for a, b in zip(t, t1))
        bad = bad1
    return jnp.stack(poses), jnp.stack(done)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=100000)
    parser.add_argument("--iterations", type=int, default=40)
    args = parser.parse_args()
    geometry = zhuang_roth_1993()
    run = jax.jit(jax.vmap(lambda a: _trajectory(geometry, a, args.iterations)))
    checks = (10, 14, 20, 30, args.iterations)
    legs = []
    for leg in range(6):
        c = jax.random.uniform(jax.random.PRNGKey(leg), (args.draws, 6), minval=1.075,
                               maxval=1.325).at[:, leg].set(1.0)  # fmt: skip
        poses, done = map(np.asarray, run(c))
        first_done = np.where(done.any(1), done.argmax(1), args.iterations + 1)
        rejected = first_done > 20
        cycle_at = np.full(args.draws, args.iterations + 1)
        for k in range(1, args.iterations + 1):
            for p in (1, 2, 3, 4):
                if k >= p:
                    same = np.all(poses[:, k] == poses[:, k - p], axis=1)
                    cycle_at = np.where(same & (cycle_at > k), k, cycle_at)
        step2 = np.max(np.abs(poses[rejected, 2:] - poses[rejected, :-2]), axis=2)
        gap = {k: np.quantile(step2[:, k - 2], [0.1, 0.5, 0.9]).tolist() for k in checks}
        legs.append({
            "fixed_leg": leg + 1, "rejected": float(rejected.mean()),
            "converged_after_20": float(np.mean((first_done > 20)
                                                & (first_done <= args.iterations))),
            "rejected_in_a_cycle_by": {k: float(np.mean(cycle_at[rejected] <= k))
                                       for k in (8, 12, 16, 20, 30, args.iterations)},  # fmt: skip
            "cycle_gap_quantiles_10_50_90": gap,
        })  # fmt: skip
        print(legs[-1], flush=True)
    result = {"version": sj.__version__, **run_meta(False), "draws": args.draws,
              "iterations": args.iterations, "legs": legs}  # fmt: skip
    (HERE / "sampler_cycles_results.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# Exact cycles in the sampler's failed Newton runs ({sj.__version__})", "",
             f"`python benchmarks/sampler_cycles.py --draws {args.draws} --iterations "
             f"{args.iterations}`: the nominal paper platform, one fixed leg at 1 m.", "",
             "| fixed leg | not converged in 20 steps | of them in an exact cycle by step "
             f"8 / 12 / 16 / 20 / 30 / {args.iterations} | "
             + " | ".join(f"median max abs(x_k - x_k-2), k = {k}" for k in checks) + " |",
             "|---" * (3 + len(checks)) + "|"]
    for r in legs:
        cyc = " / ".join(f"{100 * v:.2f} %" for v in r["rejected_in_a_cycle_by"].values())
        gaps = " | ".join(f"{r['cycle_gap_quantiles_10_50_90'][k][1]:.1e}" for k in checks)
        lines.append(f"| {r['fixed_leg']} | {100 * r['rejected']:.1f} % | {cyc} | {gaps} |")
    (HERE / "sampler_cycles_results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
