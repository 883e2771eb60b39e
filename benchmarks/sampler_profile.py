"""What the joint-space rejection sampler spends its Newton iterations on, and what a
pose-space sampler would have to cover (issue 56's groundwork).

    python benchmarks/sampler_profile.py [--draws 200000]

The paper's setup (section 4.2): the nominal perturbed by +-3 cm joints and +-1 cm offsets
(one true platform for all six legs here), leg k held at 1 m, the five others uniform in 1.2 +-
0.125 m, FK from the home pose (20 iterations at most, the working mode). For each fixed
leg it reports the acceptance, the share of the FK iterations spent on rejected draws and
why they were rejected (no convergence in 20 iterations, converged outside the working
mode, a non-finite step), and, over the kept draws, the spread of the poses in the chart a
pose-space proposal would use (the fixed leg's direction n and the plate's rotation R),
and `|det J6|` against its Hadamard bound `prod_i sqrt(1 + |p_i|^2)` (the acceptance factor
of that envelope). Writes `sampler_profile_results.{json,md}` beside this file.
"""

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import stewart_jax as sj
from stewart_jax.campaign.measurement import PAPER_FIXED_LENGTH_M, PAPER_SPAN_M
from stewart_jax.model.geometry import actual_lengths
from stewart_jax.model.kinematics import (
    WorkingMode,
    _newton_scalar_form,
    fk_jacobian,
    home_pose,
    in_working_mode,
)
from stewart_jax.model.rotations import rotation_angle

HERE = Path(__file__).resolve().parent
SPAN = PAPER_SPAN_M  # the paper's setup (section 4.2), as the study samples it
FIXED = PAPER_FIXED_LENGTH_M


@jax.jit
def _solve(geometry, commands):
    mode = WorkingMode()

    def one(c):
        actual = actual_lengths(geometry, c)
        r0, t0 = home_pose(geometry, c)
        rot, trans, it, res, finite = _newton_scalar_form(geometry, actual, r0, t0, 20, 1e-13)
        converged = (res <= 1e-13) & finite
        in_mode = in_working_mode(geometry, rot, trans, mode)
        return rot, trans, it, converged, in_mode, finite

    return jax.vmap(one)(commands)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=200_000, help="draws per fixed leg")
    args = parser.parse_args()
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(5), nominal, 0.03, 0.01)
    plate = np.asarray(truth.plate)
    hadamard = float(np.prod(np.sqrt(1.0 + np.sum(plate**2, axis=-1))))
    rows, out = [], {"draws_per_leg": args.draws, "hadamard_bound": hadamard, "legs": {}}
    total_it, rejected_it = 0, 0
    for k in range(6):
        c = np.array(jax.random.uniform(jax.random.PRNGKey(100 + k), (args.draws, 6),
                                          minval=SPAN[0], maxval=SPAN[1]))  # fmt: skip
        c[:, k] = FIXED
        rot, trans, it, conv, in_mode, finite = (np.asarray(a) for a in _solve(truth, c))
        kept = conv & in_mode
        it = it.astype(np.int64)
        total_it += it.sum()
        rejected_it += it[~kept].sum()
        no_conv = ~conv & finite
        out_of_mode = conv & ~in_mode
        bad = ~finite
        # the chart of the kept poses: n = the fixed leg's unit vector base -> plate joint
        r, t = rot[kept], trans[kept]
        base = np.asarray(truth.base)
        pk = np.einsum("nij,j->ni", r, plate[k]) + t
        n = (pk - base[k]) / np.linalg.norm(pk - base[k], axis=-1, keepdims=True)
        n_mean = n.mean(axis=0) / np.linalg.norm(n.mean(axis=0))
        n_angle = np.degrees(np.arccos(np.clip(n @ n_mean, -1, 1)))
        angle = np.degrees(np.asarray(jax.vmap(rotation_angle)(jnp.asarray(r))))
        yaw = np.degrees(np.arctan2(r[:, 1, 0], r[:, 0, 0]))
        tilt = np.degrees(np.arccos(np.clip(r[:, 2, 2], -1, 1)))
        det = np.abs(np.linalg.det(np.asarray(jax.vmap(lambda R, T: fk_jacobian(truth, R, T))(
            jnp.asarray(r), jnp.asarray(t)))))  # fmt: skip
        leg = {
            "acceptance": float(kept.mean()),
            "iterations_kept_mean": float(it[kept].mean()),
            "iterations_rejected_mean": float(it[~kept].mean()),
            "rejected_share_of_iterations": float(it[~kept].sum() / it.sum()),
            "rejected_no_convergence_in_20": float(no_conv.sum() / max((~kept).sum(), 1)),
            "rejected_converged_outside_mode": float(out_of_mode.sum() / max((~kept).sum(), 1)),
            "rejected_non_finite": float(bad.sum() / max((~kept).sum(), 1)),
            "kept_n_angle_from_mean_deg_max": float(n_angle.max()),
            "kept_rotation_angle_deg_max": float(angle.max()),
            "kept_tilt_deg_max": float(tilt.max()),
            "kept_yaw_deg_range": [float(yaw.min()), float(yaw.max())],
            "kept_det_over_hadamard_mean": float(det.mean() / hadamard),
            "kept_det_over_hadamard_max": float(det.max() / hadamard),
        }
        out["legs"][str(k + 1)] = leg
        rows.append(
            f"| {k + 1} | {100 * leg['acceptance']:.1f} % | {leg['iterations_kept_mean']:.1f} | "
            f"{leg['iterations_rejected_mean']:.1f} | "
            f"{100 * leg['rejected_share_of_iterations']:.0f} % | "
            f"{100 * leg['rejected_no_convergence_in_20']:.0f} / "
            f"{100 * leg['rejected_converged_outside_mode']:.0f} / "
            f"{100 * leg['rejected_non_finite']:.0f} % | "
            f"{leg['kept_n_angle_from_mean_deg_max']:.1f} | "
            f"{leg['kept_rotation_angle_deg_max']:.1f} (tilt {leg['kept_tilt_deg_max']:.1f}, "
            f"yaw {leg['kept_yaw_deg_range'][0]:.1f} to {leg['kept_yaw_deg_range'][1]:.1f}) | "
            f"{leg['kept_det_over_hadamard_mean']:.3f} (max "
            f"{leg['kept_det_over_hadamard_max']:.3f}) |"
        )
    out["rejected_share_of_all_iterations"] = float(rejected_it / total_it)
    (HERE / "sampler_profile_results.json").write_text(json.dumps(out, indent=2) + "\n")
    md = [
        "# What the joint-space sampler's Newton iterations go to (issue 56)", "",
        f"`python benchmarks/sampler_profile.py --draws {args.draws}` at {sj.__version__}: "
        "one perturbed paper platform, leg k at 1 m, the others uniform in 1.2 +- 0.125 m, FK "
        "from home (at most 20 iterations, the working mode). Rejected: no convergence / "
        "converged outside the mode / a non-finite step. The chart columns are over the "
        "kept draws: the fixed leg's direction n (largest angle from its mean) and the "
        "plate's rotation; `|det J6|` over its Hadamard bound "
        f"{hadamard:.3f} is the acceptance factor of that envelope.", "",
        "| fixed leg | kept | iterations, kept | iterations, rejected | rejected share of "
        "the iterations | why rejected | n spread (deg) | rotation (deg) | det / Hadamard |",
        "|---|---|---|---|---|---|---|---|---|", *rows, "",
        f"Over all six legs, rejected draws take "
        f"**{100 * out['rejected_share_of_all_iterations']:.0f} %** of the Newton iterations.",
        "",
    ]  # fmt: skip
    (HERE / "sampler_profile_results.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
