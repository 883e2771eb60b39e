"""Running and summarising a platform study: blocks of trials (`block_computation`,
`run_calibration_study`) and their statistics (`study_summary`, `summary_markdown`)."""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..model.geometry import Geometry
from .distributed import BlockStore, run_blocks
from .paper_trials import StudyPoint, stats
from .platform_trials import RESULT_FIELDS, CalibrationStudy, _check, _trials_call, trial_keys

_STAT_FIELDS = (
    "pos_err_mean_m",
    "rot_err_mean_rad",
    "param_err_rms_m",
    "offset_err_max_m",
    "scale_err_max",
    "pos_err_max_m",
    "rot_err_max_rad",
)


def summarize_point(results: dict, point: int) -> dict:
    """Statistics of one point over its valid trials (arrays of `CalibrationTrials`' fields
    as numpy, `(T, P)`): for each error its mean, median, 5th and 95th percentiles; the
    invalid trials by cause. Metres and radians."""
    ok = results["valid"][:, point]
    complete = results["campaign_complete"][:, point]
    out = {
        "trials": int(ok.size),
        "valid": int(ok.sum()),
        "invalid_causes": {
            "campaign_incomplete": int((~complete).sum()),
            "verification_incomplete": int((~results["verification_complete"][:, point]).sum()),
            "legs_failed": int((complete & (results["legs_failed"][:, point] > 0)).sum()),
        },
    }
    for name in _STAT_FIELDS:
        out[name] = stats(results[name][:, point][ok])
    for name in ("rows_used", "iterations_max", "condition_number_max", "verification_scored"):
        v = results[name][:, point][ok]
        out[name + "_median"] = float(np.median(v)) if v.size else None
    for name in ("nominal_pos_err_mean_m", "nominal_rot_err_mean_rad"):
        out[name] = stats(results[name][ok])
    return out


def block_computation(key: Array, nominal: Geometry, points: Sequence[StudyPoint],
                      study: CalibrationStudy, *, plan=None, block: int = 64):  # fmt: skip
    """`compute(ids)` for `distributed.run_blocks`: the trials of blocks `ids` (one per local
    device) as numpy `{field: (len(ids), block, ...)}`."""
    points = tuple(points)
    _check(study, points, plan)
    run, args = _trials_call(nominal, points, study, plan, jax.local_device_count())

    def compute(ids):
        keys = jnp.concatenate([trial_keys(key, b * block, block) for b in ids])
        out = jax.device_get(run(keys, *args))
        return {k: np.asarray(v).reshape((len(ids), block) + v.shape[1:])
                for k, v in vars(out).items()}  # fmt: skip

    return compute


def run_calibration_study(
    key: Array,
    nominal: Geometry,
    points: Sequence[StudyPoint],
    trials: int,
    study: CalibrationStudy = CalibrationStudy(),
    *,
    plan=None,
    block: int = 64,
    store: BlockStore | None = None,
    done: np.ndarray | None = None,
    progress=None,
) -> dict:
    """`trials` platform-study trials at every point, in blocks of `block` over every
    device of every process (see `distributed`); with a `store`, blocks already on disk are
    not recomputed (`done`: process 0's `store.done`, when read already); `progress(blocks)`
    is called after each round. Trial i's key is `fold_in(key, i)`: the numbers depend on
    neither the split over devices nor the number of processes. Returns the run's
    `{"blocks_on_disk", "blocks_computed", "rounds", "results"}`, `"results"` (process 0)
    being `{field: (trials, P) array}`."""
    n_blocks = -(-trials // block)
    compute = block_computation(key, nominal, points, study, plan=plan, block=block)
    info = run_blocks(compute, n_blocks, store, RESULT_FIELDS, done=done,
                      progress=progress)  # fmt: skip
    if jax.process_index() == 0:
        if store is not None:
            info["results"] = store.load(n_blocks, trials)
        else:
            info["results"] = {k: v[:trials] for k, v in info["results"].items()}
    return info


def study_summary(results: dict, points: Sequence[StudyPoint], labels: Sequence[dict]) -> list:
    """Per point: `labels[p]` (what the point is, e.g. its configurations and noise scale)
    with `summarize_point` of it."""
    return [{**labels[p], "noise_half_widths": list(pt.noise), **summarize_point(results, p)}
            for p, pt in enumerate(points)]  # fmt: skip


def _fmt(st: dict, unit: str = "") -> str:
    if st["mean"] is None:
        return "-"
    return f"{st['mean']:.3g} ({st['p5']:.3g} - {st['p95']:.3g}){unit}"


def summary_markdown(summary: dict) -> str:
    """`summary.md` of a study's `summary.json`."""
    c, run = summary["campaign"], summary["run"]
    lines = [
        f"# Monte Carlo study: {summary['nominal']['name']}",
        "",
        f"- method: {summary['method']}" + (" with the reading scale" if summary["leg_scale"]
                                             else ""),  # fmt: skip
        f"- campaign: {c['description']}",
        f"- fixed length and span: {c['source']}",
        f"- noise: Table II type {summary['noise']['type']} "
        f"{tuple(summary['noise']['half_widths'])} (rad, m) times "
        f"{', '.join(f'{s:g}' for s in summary['noise']['scales'])}",
        f"- true platform: joints +-{summary['truth']['perturbation_m']:g} m, offsets "
        f"+-{summary['truth']['offset_perturbation_m']:g} m, reading scales "
        f"+-{summary['truth']['scale_perturbation']:g}",
        f"- trials: {summary['trials']} (seed {summary['seed']}); {run['processes']} "
        f"process(es), {run['devices']} device(s), {run['elapsed_s']:.1f} s",
        "",
        "Errors: mean (5 - 95 %) over the valid trials; pose errors on "
        f"{summary['verification_poses']} fresh poses a trial against the true platform.",
        "",
        "| configurations | noise scale | valid / trials | position error (m) | orientation "
        "error (rad) | RMS joint error (m) | max offset error (m) |",
        "|---:|---:|---:|---|---|---|---|",
    ]
    for p in summary["points"]:
        lines.append(
            f"| {p['configurations']} | {p['noise_scale']:g} | {p['valid']} / {p['trials']} "
            f"| {_fmt(p['pos_err_mean_m'])} | {_fmt(p['rot_err_mean_rad'])} "
            f"| {_fmt(p['param_err_rms_m'])} | {_fmt(p['offset_err_max_m'])} |"
        )
    nominal = summary["points"][0]["nominal_pos_err_mean_m"]
    lines += ["", f"Uncalibrated (the nominal on the true platforms): position error "
              f"{_fmt(nominal)} m.", ""]  # fmt: skip
    invalid = [p for p in summary["points"] if p["valid"] < p["trials"]]
    for p in invalid:
        causes = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in p["invalid_causes"].items()
                           if v)  # fmt: skip
        lines.append(f"- {p['name']}: {p['trials'] - p['valid']} invalid trials ({causes})")
    if summary.get("figures"):
        lines += ["", *[f"![{f}]({f})" for f in summary["figures"]]]
    return "\n".join(lines) + "\n"
