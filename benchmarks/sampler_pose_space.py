"""How far a certified pose-space proposal is from issue 56's acceptance target (groundwork).

    python benchmarks/sampler_pose_space.py [--proposals 400000]

The chart of issue 56: the fixed leg k's plate joint at `P_k = b_k + l_k n` (n on the unit
sphere, `l_k` its actual length), the plate's rotation R, `t = P_k - R p_k`; the five free
readings follow in closed form. Its Jacobian weight, derived here: in the increments
`(delta, dP_k)` (R <- exp(delta) R, `dt = dP_k - delta x R p_k`, a unit-determinant change
of the increments `fk_jacobian` uses), leg k's row is `(0, n)`, so the five free lengths'
Jacobian in `(delta, the tangent part of dP_k)` has `|det| = |det J6|`; with n in solid
angle (`dP_k = l_k^2 dOmega`) and readings `c_j = (L_j - dl_j) / (1 + s_j)`,

    |det d c_free / d(R, n)| = l_k^2 |det J6| / prod_{j != k} (1 + s_j).

The script checks that against central differences of the closed form, then measures the
proposal whose coverage the working mode itself certifies: the plate normal uniform in the
45-degree tilt cap, the yaw uniform in (-pi, pi] (together Haar on that part of SO(3)),
and n uniform in the narrowest of the five spherical bands that the free legs' spans cut
for this R (every pose with those lengths lies in every band). Per fixed leg: its cost a
proposal, the share of rotations with a non-empty band, the share of proposals inside the
support (every free reading in its span, the working mode), the weight's spread there,
and the acceptance with the bound M at the largest weight seen; beside it, the joint-space
sampler's acceptance and the cost of one Newton iteration (FK over random leg sets).
Writes `sampler_pose_space_results.{json,md}` beside this file.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import stewart_jax as sj
from stewart_jax.campaign.measurement import PAPER_FIXED_LENGTH_M, PAPER_SPAN_M
from stewart_jax.model.geometry import actual_lengths, perturb_geometry
from stewart_jax.model.kinematics import (
    WorkingMode,
    fk_jacobian,
    forward_kinematics,
    in_working_mode,
)
from stewart_jax.model.rotations import so3_exp

HERE = Path(__file__).resolve().parent
SPAN = PAPER_SPAN_M  # the paper's setup (section 4.2), as the study samples it
FIXED = PAPER_FIXED_LENGTH_M
MODE = WorkingMode()


def _frame(z):
    """A rotation whose third column is the unit vector z (any z but -e3's neighbourhood
    for z_3 >= 0; the flipped frame below it)."""
    flip = z[2] < 0
    s = jnp.where(flip, -z, z)
    k = 1.0 / (1.0 + s[2])
    f = jnp.array([[1 - k * s[0] ** 2, -k * s[0] * s[1], s[0]],
                   [-k * s[0] * s[1], 1 - k * s[1] ** 2, s[1]],
                   [-s[0], -s[1], s[2]]])  # fmt: skip
    return jnp.where(flip, f @ jnp.diag(jnp.array([1.0, -1.0, -1.0])), f)


def _pose(g, k, rotation, n):
    lk = actual_lengths(g, jnp.full(6, FIXED))[k]
    t = g.base[k] + lk * n - rotation @ g.plate[k]
    lengths = jnp.linalg.norm(g.base - g.plate @ rotation.T - t, axis=-1)
    return t, (lengths - g.offsets) / (1.0 + g.scale)


def _weight(g, k, rotation, t):
    lk = actual_lengths(g, jnp.full(6, FIXED))[k]
    others = jnp.arange(6) != k
    det = jnp.abs(jnp.linalg.det(fk_jacobian(g, rotation, t)))
    return lk**2 * det / jnp.prod(jnp.where(others, 1.0 + g.scale, 1.0))


def _free_readings(g, k, chart, u):
    """The five free readings at the chart's increment `u` (rotation vector, n's tangent
    steps) from `(R0, n0)`, tangent basis `(e1, e2)`."""
    r0, n0, e1, e2 = chart
    n = n0 + u[3] * e1 + u[4] * e2
    readings = _pose(g, k, so3_exp(jnp.asarray(u[:3])) @ r0, n / jnp.linalg.norm(n))[1]
    return np.asarray(readings)[np.arange(6) != k]


def check_weight(g, k, rng):
    """Relative difference of the derived weight and `|det|` of central differences of the
    closed form in (rotation vector, two tangent angles of n) at random poses."""
    worst = 0.0
    for _ in range(20):
        r0 = np.asarray(so3_exp(jnp.asarray(rng.normal(scale=0.3, size=3))))
        n0 = np.array([*rng.normal(scale=0.3, size=2), 1.0])
        n0 /= np.linalg.norm(n0)
        e1 = np.cross(n0, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n0, e1)
        chart = (r0, n0, e1, e2)
        h = 1e-6
        jac = np.stack([(_free_readings(g, k, chart, h * e) - _free_readings(g, k, chart, -h * e))
                        / (2 * h) for e in np.eye(5)], axis=1)  # fmt: skip
        t0, _ = _pose(g, k, jnp.asarray(r0), jnp.asarray(n0))
        derived = float(_weight(g, k, jnp.asarray(r0), t0))
        worst = max(worst, abs(abs(np.linalg.det(jac)) - derived) / derived)
    return worst


def propose(g, k, key):
    """One proposal of the certified chart: `(in_support, weight / q, feasible)`."""
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    cos_tilt = jnp.cos(MODE.max_tilt_rad)
    zc = jax.random.uniform(k1, minval=cos_tilt, maxval=1.0)
    phi = jax.random.uniform(k2, minval=-jnp.pi, maxval=jnp.pi)
    sz = jnp.sqrt(1.0 - zc**2)
    normal = jnp.array([sz * jnp.cos(phi), sz * jnp.sin(phi), zc])
    psi = jax.random.uniform(k3, minval=-jnp.pi, maxval=jnp.pi)
    yaw = jnp.array([[jnp.cos(psi), -jnp.sin(psi), 0.0], [jnp.sin(psi), jnp.cos(psi), 0.0],
                     [0.0, 0.0, 1.0]])  # fmt: skip
    rotation = _frame(normal) @ yaw
    lk = actual_lengths(g, jnp.full(6, FIXED))[k]
    lo, hi = (actual_lengths(g, jnp.full(6, s)) for s in SPAN)
    c = g.base - g.base[k] - (g.plate - g.plate[k]) @ rotation.T  # P_j - b_j = l_k n - c_j
    cn = jnp.linalg.norm(c, axis=-1)
    a = jnp.clip((lk**2 + cn**2 - hi**2) / (2 * lk * cn), -1.0, 1.0)
    b = jnp.clip((lk**2 + cn**2 - lo**2) / (2 * lk * cn), -1.0, 1.0)
    width = jnp.where(jnp.arange(6) == k, jnp.inf, b - a)
    j = jnp.argmin(width)
    axial = a[j] + width[j] * jax.random.uniform(k4)  # uniform on the band (Archimedes)
    azimuth = jax.random.uniform(k5, minval=-jnp.pi, maxval=jnp.pi)
    ring = jnp.sqrt(jnp.maximum(1.0 - axial**2, 0.0))
    n = _frame(c[j] / cn[j]) @ jnp.array([ring * jnp.cos(azimuth), ring * jnp.sin(azimuth),
                                          axial])  # fmt: skip
    t, readings = _pose(g, k, rotation, n)
    others = jnp.arange(6) != k
    in_span = jnp.all(jnp.where(others, (readings >= SPAN[0]) & (readings <= SPAN[1]), True))
    feasible = width[j] > 0
    inside = feasible & in_span & in_working_mode(g, rotation, t, MODE)
    # q = 1 / (area of the tilt cap x 2 pi x the band's area): the weight over q, up to the
    # constant of the rotation's part
    return inside, _weight(g, k, rotation, t) * 2 * jnp.pi * width[j], feasible


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--proposals", type=int, default=400_000)
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", True)
    g = perturb_geometry(jax.random.PRNGKey(3), sj.zhuang_roth_1993(), 0.03, 0.01)
    rng = np.random.default_rng(0)

    # the cost of one Newton iteration: FK over random leg sets, per iteration run
    cmds = jax.random.uniform(jax.random.PRNGKey(9), (100_000, 6), minval=SPAN[0],
                              maxval=SPAN[1]).at[:, 0].set(FIXED)  # fmt: skip
    fk = jax.jit(lambda c: forward_kinematics(g, c, mode=MODE))
    jax.block_until_ready(fk(cmds))
    t0 = time.perf_counter()
    out = jax.block_until_ready(fk(cmds))
    per_iteration_us = (time.perf_counter() - t0) / float(jnp.sum(out.iterations)) * 1e6

    rows = []
    for k in range(6):
        keys = jax.random.split(jax.random.PRNGKey(k), args.proposals)
        run = jax.jit(jax.vmap(lambda key, k=k: propose(g, k, key)))
        jax.block_until_ready(run(keys))
        t0 = time.perf_counter()
        inside, w, feasible = jax.block_until_ready(run(keys))
        cost_us = (time.perf_counter() - t0) / args.proposals * 1e6
        inside, w = np.asarray(inside), np.asarray(w)
        joint = forward_kinematics(g, jax.random.uniform(
            jax.random.PRNGKey(50 + k), (100_000, 6), minval=SPAN[0], maxval=SPAN[1]
        ).at[:, k].set(FIXED), mode=MODE)  # fmt: skip
        wi = w[inside]
        rows.append({
            "fixed_leg": k + 1, "weight_check_rel": check_weight(g, k, rng),
            "proposal_us": cost_us, "proposal_in_newton_iterations": cost_us / per_iteration_us,
            "feasible_rotation": float(np.mean(np.asarray(feasible))),
            "in_support": float(inside.mean()),
            "weight_max_over_mean": float(wi.max() / wi.mean()) if wi.size else None,
            "acceptance": float(inside.mean() * wi.mean() / wi.max()) if wi.size else 0.0,
            "joint_space_acceptance": float(np.mean(np.asarray(joint.valid))),
        })  # fmt: skip
        print(rows[-1], flush=True)
    result = {"proposals": args.proposals, "newton_iteration_us": per_iteration_us,
              "rows": rows}  # fmt: skip
    (HERE / "sampler_pose_space_results.json").write_text(json.dumps(result, indent=2))
    lines = [
        f"`python benchmarks/sampler_pose_space.py --proposals {args.proposals}` "
        f"({time.strftime('%Y-%m-%d %H:%M')}, 2 cores): one perturbed paper platform, the "
        "certified chart of the module's docstring. One Newton iteration of FK over random "
        f"leg sets costs {per_iteration_us:.3f} us.", "",
        "| fixed leg | weight vs differences | a proposal (us / Newton iterations) | "
        "rotations with a band | in the support | max / mean weight there | acceptance "
        "(M = max seen) | joint-space acceptance |", "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        ratio = r["weight_max_over_mean"]
        lines.append(
            f"| {r['fixed_leg']} | {r['weight_check_rel']:.1e} | {r['proposal_us']:.2f} / "
            f"{r['proposal_in_newton_iterations']:.1f} | {100 * r['feasible_rotation']:.1f} % "
            f"| {100 * r['in_support']:.3f} % | {'-' if ratio is None else f'{ratio:.1f}'} | "
            f"{100 * r['acceptance']:.4f} % | {100 * r['joint_space_acceptance']:.1f} % |"
        )
    (HERE / "sampler_pose_space_results.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
