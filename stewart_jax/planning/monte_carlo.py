"""Monte Carlo evaluation of a plan: simulated campaigns of a designed and of random plans,
identified, and their parameter errors compared (`plan_parameter_errors`,
`compare_with_random`)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..calibration.joint import identify_joint
from ..calibration.per_leg import identify_legs
from ..campaign.measurement import noise_half_widths
from ..campaign.simulation import measure_commands
from ..model.geometry import Geometry, as_float64, leg_parameters, perturb_geometry
from .constraints import DesignConstraints, plan_validity
from .optimiser import design
from .sampling import random_plans

# --- Monte Carlo evaluation of a plan ---------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("method", "configurations"))
def _plan_trials(keys, nominal, commands, method, configurations, noise_half_widths,
                 perturbation):  # fmt: skip
    """Per trial (one key each, one plan `commands (T, n, 6)` each): perturb the nominal into
    a true platform, measure the plan on it (FK, Table II-style uniform noise), identify by
    `method` from the nominal and return the RMS error over the 42 `[b, p, Δl]` and the
    share of planned rows the true platform reached."""
    x_nom = jnp.concatenate([leg_parameters(nominal), nominal.offsets[:, None]], -1)

    def one(key, commands):
        k_truth, k_noise = jax.random.split(key)
        truth = perturb_geometry(k_truth, nominal, perturbation[0], perturbation[1])
        rot, trans, reached = measure_commands(k_noise, truth, commands, noise_half_widths)
        mask = reached.astype(jnp.float64)
        if method == "per-leg":
            m = configurations
            rows = commands.reshape(6, m, 6)
            fixed = rows[jnp.arange(6), :, jnp.arange(6)]  # (6, m) group i's leg i
            x, offsets, _ = identify_legs(
                x_nom[:, :6], rot.reshape(6, m, 3, 3), trans.reshape(6, m, 3),
                mask.reshape(6, m), fixed,
            )  # fmt: skip
            x = jnp.concatenate([x, offsets[:, None]], -1)
        else:
            x = identify_joint(x_nom, rot, trans, commands, mask)[0]
        x_true = jnp.concatenate([leg_parameters(truth), truth.offsets[:, None]], -1)
        return jnp.sqrt(jnp.mean((x - x_true) ** 2)), jnp.mean(mask)

    return jax.vmap(one)(keys, commands)


def plan_parameter_errors(
    key: Array,
    nominal: Geometry,
    commands: Array,
    method: str,
    *,
    noise: str | tuple[float, float] = "V",
    perturbation: tuple[float, float] = (0.03, 0.01),
    chunk: int = 250,
) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo of calibrating with plans: `commands (T, n, 6)`, one plan per trial
    (repeat one plan for a fixed design, or draw a random plan per trial). Each trial draws
    a true platform (`perturbation` = joint and offset half-widths, m), measures the plan on
    it with Table II `noise` and identifies by `method` from the nominal. Returns per trial
    the RMS error over the 42 identified `[b, p, Δl]` (m) and the share of rows reached."""
    nominal = as_float64(nominal)
    commands = np.asarray(commands, np.float64)
    trials, n = commands.shape[:2]
    configurations = n // 6
    widths = noise_half_widths(noise)
    keys = jax.random.split(key, trials)
    errors, reached = [], []
    for start in range(0, trials, chunk):
        e, r = _plan_trials(
            keys[start : start + chunk], nominal, jnp.asarray(commands[start : start + chunk]),
            method, configurations, widths, perturbation,
        )  # fmt: skip
        errors.append(np.asarray(e))
        reached.append(np.asarray(r))
    return np.concatenate(errors), np.concatenate(reached)


def compare_with_random(
    key: Array,
    nominal: Geometry,
    configurations: int,
    *,
    method: str = "per-leg",
    objective: str = "a-opt",
    constraints: DesignConstraints = DesignConstraints(),
    trials: int = 1000,
    noise: str = "V",
    perturbation: tuple[float, float] = (0.002, 0.002),
    restarts: int = 8,
    steps: int = 300,
    progress: bool = False,
) -> dict:
    """Design a plan, then Monte Carlo it against uniformly random feasible plans with the
    same configuration count and constraints (a fresh random plan per trial): per trial a
    true platform (`perturbation`, m), Table II `noise`, identification by `method`.

    Returns the designed result, the per-trial RMS parameter errors of both, and summary
    numbers: RMS over trials (trials whose identification failed are counted and left out),
    the ratio random / designed, medians, and the share of planned rows reached."""
    k_design, k_random, k_mc = jax.random.split(key, 3)
    result = design(k_design, nominal, configurations, method=method, objective=objective,
                    constraints=constraints, restarts=restarts, steps=steps,
                    progress=progress)  # fmt: skip
    random = random_plans(k_random, nominal, configurations, method, constraints, trials)
    designed = np.broadcast_to(result.plan.commands, (trials,) + result.plan.commands.shape)
    err_d, reach_d = plan_parameter_errors(k_mc, nominal, designed, method, noise=noise,
                                           perturbation=perturbation)  # fmt: skip
    err_r, reach_r = plan_parameter_errors(k_mc, nominal, random, method, noise=noise,
                                           perturbation=perturbation)  # fmt: skip

    def rms(e):
        ok = np.isfinite(e)
        return float(np.sqrt(np.mean(e[ok] ** 2))), int((~ok).sum())

    (rms_d, failed_d), (rms_r, failed_r) = rms(err_d), rms(err_r)
    validity = {}
    if constraints.has_margin:  # the margin, checked on random platforms within it
        k_valid = jax.random.fold_in(key, 5)
        v_d = plan_validity(k_valid, nominal, jnp.asarray(result.plan.commands), constraints)
        v_r = plan_validity(k_valid, nominal, jnp.asarray(random[0]), constraints)
        validity = {
            "margin_m": constraints.robust_m,
            "designed_rows_valid_home": float(np.mean(v_d["home"])),
            "designed_rows_valid_continued": float(np.mean(v_d["continued"])),
            "designed_worst_row_valid": float(np.min(np.mean(v_d["home"], axis=0))),
            "random_rows_valid_home": float(np.mean(v_r["home"])),
        }
    return {
        "result": result,
        "designed_errors": err_d,
        "random_errors": err_r,
        "summary": {
            "method": method,
            "objective": objective,
            "configurations": int(len(result.plan.fixed_leg)),
            "trials": trials,
            "noise": noise,
            "perturbation_m": list(perturbation),
            "designed_rms_m": rms_d,
            "random_rms_m": rms_r,
            "ratio": rms_r / rms_d,
            "designed_median_m": float(np.nanmedian(err_d)),
            "random_median_m": float(np.nanmedian(err_r)),
            "designed_failed_trials": failed_d,
            "random_failed_trials": failed_r,
            "designed_rows_reached": float(reach_d.mean()),
            "random_rows_reached": float(reach_r.mean()),
            "predicted_designed_rms_m": result.values["a-opt"],
            "predicted_start_rms_m": result.start_values["a-opt"],
            **validity,
        },
    }
