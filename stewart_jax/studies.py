"""The paper's simulation study (section 4.2), as a short demonstration run.

`paper_demo` is what `stewart-jax reproduce` runs: the embedded paper geometry, a true
platform whose leg 1 is Table I's "actual" leg, the noise-free Table I identification with
m = 7, and a Table II noise V campaign with m = 18 verified on 30 fresh poses.
"""

import jax
import jax.numpy as jnp
import numpy as np

from .geometry import Geometry, perturb_geometry, table1_leg1, zhuang_roth_1993
from .identification import calibrate
from .measurement import sample_commands, simulate_measurements
from .verification import pose_errors

VERIFICATION_POSES = 30
TABLE1_DRAWS = 50


def paper_truth(key: jax.Array) -> Geometry:
    """The simulated "actual" platform: the paper geometry with uniform +-0.03 m joint
    errors and +-0.01 m offsets, and leg 1 set to Table I's actual values."""
    nominal = zhuang_roth_1993()
    truth = perturb_geometry(key, nominal, 0.03, 0.01)
    actual = jnp.asarray(table1_leg1()["actual"])
    return Geometry(
        base=truth.base.at[0].set(actual[:3]),
        plate=truth.plate.at[0].set(actual[3:]),
        offsets=truth.offsets,
    )


def _error_summary(errors) -> dict:
    pos = np.asarray(errors.position_m)
    rot = np.asarray(errors.rotation_rad)
    ok = np.asarray(errors.valid)
    return {
        "pos_err_mean_m": float(np.mean(pos[ok])),
        "pos_err_max_m": float(np.max(pos[ok])),
        "rot_err_mean_rad": float(np.mean(rot[ok])),
        "rot_err_max_rad": float(np.max(rot[ok])),
        "valid_poses": int(ok.sum()),
    }


def paper_demo(key: jax.Array, configurations: int = 18, noise: str = "V") -> dict:
    """Run the demonstration; returns a JSON-ready report (metres, radians)."""
    k_truth, k_t1, k_noisy, k_verify = jax.random.split(key, 4)
    nominal = zhuang_roth_1993()
    truth = paper_truth(k_truth)
    t1 = table1_leg1()

    # Table I: m = 7 gives six equations in six unknowns (Lemma 1), a square system that can
    # have several exact roots; count how often LM from the nominal finds the actual one.
    complete = True

    def leg1_draws(m):
        nonlocal complete
        runs, iterations, costs = [], [], []
        for k in jax.random.split(k_t1, TABLE1_DRAWS):
            table = simulate_measurements(k, truth, configurations=m, noise="none")
            complete &= bool(np.all(table.complete))
            d = calibrate(nominal, table.measurements)
            runs.append(np.r_[d.geometry.base[0], d.geometry.plate[0]])
            iterations.append(int(d.diagnostics.iterations[0]))
            costs.append(float(d.diagnostics.cost[0]))
        errors = np.max(np.abs(np.array(runs) - t1["actual"]), axis=1)
        return runs, iterations, errors, np.array(costs)

    leg1_runs, iterations, errors, costs = leg1_draws(7)
    _, _, errors8, _ = leg1_draws(8)
    leg1 = leg1_runs[0]

    campaign = simulate_measurements(k_noisy, truth, configurations=configurations, noise=noise)
    cal = calibrate(nominal, campaign.measurements)
    commands, _, _, reachable = sample_commands(k_verify, truth, VERIFICATION_POSES)
    before = pose_errors(truth, nominal, commands)
    after = pose_errors(truth, cal.geometry, commands)
    params = np.concatenate([np.asarray(cal.geometry.base), np.asarray(cal.geometry.plate)])
    true_params = np.concatenate([np.asarray(truth.base), np.asarray(truth.plate)])
    return {
        "table1": {
            "columns": ["b1x", "b1y", "b1z", "p1x", "p1y", "p1z"],
            "nominal": t1["nominal"].tolist(),
            "actual": t1["actual"].tolist(),
            "identified": leg1.tolist(),
            "max_abs_error_m": float(errors[0]),
            "iterations": iterations[0],
            "configurations": 7,
            "draws": TABLE1_DRAWS,
            "draws_recovered": int(np.sum(errors <= 1e-9)),
            "draws_other_exact_root": int(np.sum((errors > 1e-9) & (costs < 1e-20))),
            "draws_recovered_with_8_configurations": int(np.sum(errors8 <= 1e-9)),
            "iterations_median": float(np.median(iterations)),
        },
        "noisy_calibration": {
            "noise_type": noise,
            "configurations_per_leg": configurations,
            "iterations": np.asarray(cal.diagnostics.iterations).tolist(),
            "condition_numbers": np.asarray(cal.diagnostics.condition_number).tolist(),
            "param_err_rms_m": float(np.sqrt(np.mean((params - true_params) ** 2))),
            "offset_err_max_m": float(
                np.max(np.abs(np.asarray(cal.geometry.offsets) - np.asarray(truth.offsets)))
            ),
            "verification_uncalibrated": _error_summary(before),
            "verification_calibrated": _error_summary(after),
            "verification_reachable_draws": int(reachable),
        },
        "complete": complete and bool(np.all(campaign.complete)),
    }


def table1_markdown(report: dict) -> str:
    """Table I (leg 1 nominal / actual / identified, metres) as a markdown table."""
    t = report["table1"]
    head = "| parameter | " + " | ".join(t["columns"]) + " |"
    rule = "|---" * (len(t["columns"]) + 1) + "|"
    rows = [
        f"| {name} | " + " | ".join(f"{v:.6f}" for v in t[name]) + " |"
        for name in ("nominal", "actual", "identified")
    ]
    note = (
        f"\nLeg 1, noise-free, {t['configurations']} configurations, {t['iterations']} LM "
        f"iterations; max |identified - actual| = {t['max_abs_error_m']:.2e} m.\n"
        f"Over {t['draws']} random 7-configuration campaigns, {t['draws_recovered']} recovered "
        f"the actual leg to 1e-9 m (median {t['iterations_median']:g} iterations) and "
        f"{t['draws_other_exact_root']} reached another exact root (zero cost): with m = 7 the "
        "six equations are square and Lemma 1 gives local identifiability only. With m = 8, "
        f"{t['draws_recovered_with_8_configurations']} of {t['draws']} recovered it.\n"
    )
    return "\n".join(["# Table I: first leg's parameters (m)", "", head, rule, *rows]) + "\n" + note


def report_markdown(report: dict) -> str:
    """A human-readable summary of `paper_demo`'s report."""
    n = report["noisy_calibration"]
    b, a = n["verification_uncalibrated"], n["verification_calibrated"]
    return "\n".join(
        [
            "# Zhuang & Roth (1993) demonstration",
            "",
            table1_markdown(report),
            f"## Noise type {n['noise_type']}, {n['configurations_per_leg']} configurations a leg",
            "",
            f"RMS parameter error {n['param_err_rms_m']:.3e} m; LM iterations per leg "
            f"{n['iterations']}.",
            "",
            "| verification (30 poses) | mean position (m) | max position (m) "
            "| mean orientation (rad) | max orientation (rad) |",
            "|---|---|---|---|---|",
            f"| nominal geometry | {b['pos_err_mean_m']:.3e} | {b['pos_err_max_m']:.3e} "
            f"| {b['rot_err_mean_rad']:.3e} | {b['rot_err_max_rad']:.3e} |",
            f"| calibrated | {a['pos_err_mean_m']:.3e} | {a['pos_err_max_m']:.3e} "
            f"| {a['rot_err_mean_rad']:.3e} | {a['rot_err_max_rad']:.3e} |",
            "",
        ]
    )
