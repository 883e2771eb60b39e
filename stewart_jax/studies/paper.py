"""The paper's simulation study (section 4.2), reproduced by Monte Carlo: `reproduce`.

Table I (leg 1, noise-free), Fig. 4 (convergence), Fig. 5 (noise types of Table II), Fig. 6
(number of configurations), a noise-amplitude ladder, and the paper's qualitative claims
checked against the numbers. Everything runs as one study: every trial is evaluated at every
point (common random numbers), so one compiled function serves the whole reproduction.
"""

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..campaign.measurement import NOISE_TYPES
from ..model.geometry import Geometry, perturb_geometry, table1_leg1, zhuang_roth_1993
from ..numerics.cache import SEVERAL_RUNS
from .paper_trials import (
    StudyPoint,
    StudySettings,
    local_mesh,
    run_study,
    run_trials,
    split_keys,
    summarize,
)

CONFIGURATIONS = (7, 8, 10, 12, 14, 18, 24, 36)  # Fig. 6 sweep, configurations per leg
NOISE_STUDY_CONFIGURATIONS = 18  # the paper's Fig. 5 setting
CONFIGURATION_STUDY_NOISE = "V"
LADDER = (0.1, 1.0, 10.0)  # noise amplitude factors applied to CONFIGURATION_STUDY_NOISE
CONVERGED_M = 1e-9  # leg 1 counts as converged (Fig. 4) below this RMS error


def paper_truth(key: jax.Array) -> Geometry:
    """A simulated "actual" platform whose leg 1 is Table I's: the paper geometry with
    uniform +-0.03 m joint errors and +-0.01 m offsets, then leg 1 set to Table I."""
    nominal = zhuang_roth_1993()
    truth = perturb_geometry(key, nominal, 0.03, 0.01)
    actual = jnp.asarray(table1_leg1()["actual"])
    return Geometry(
        base=truth.base.at[0].set(actual[:3]),
        plate=truth.plate.at[0].set(actual[3:]),
        offsets=truth.offsets,
        scale=truth.scale,
    )


@functools.partial(jax.jit, compiler_options=SEVERAL_RUNS)
def _reproduction_inputs(seed):
    """The study's key, the Table I draws' key and the Table I platform (`paper_truth` of
    a third key) of `seed`, in one small program at LLVM level 1 (see `_truths_program`):
    eager, each split and fold compiled on its own; as two programs, 0.1 s more."""
    key_study, key_table = jax.random.split(jax.random.PRNGKey(seed))
    return key_study, key_table, paper_truth(jax.random.fold_in(key_table, 1))


def study_points() -> list[StudyPoint]:
    """Every point of the reproduction, named: `fig6:m`, `fig5:TYPE`, `ladder:factor`,
    `fig4` (noise-free, m = 7), `lemma1` (noise-free, m = 6) and `table1:8`."""
    pts = [StudyPoint.of(m, CONFIGURATION_STUDY_NOISE, f"fig6:{m}") for m in CONFIGURATIONS]
    pts += [
        StudyPoint.of(NOISE_STUDY_CONFIGURATIONS, t, f"fig5:{t}")
        for t in NOISE_TYPES
        if t != "none"
    ]
    rot, pos = NOISE_TYPES[CONFIGURATION_STUDY_NOISE]
    pts += [
        StudyPoint.of(NOISE_STUDY_CONFIGURATIONS, (f * rot, f * pos), f"ladder:{f:g}")
        for f in LADDER
    ]
    pts += [
        StudyPoint.of(7, "none", "fig4"),
        StudyPoint.of(6, "none", "lemma1"),
        StudyPoint.of(8, "none", "table1:8"),
    ]
    return pts


def _history_stats(results, index):
    r = results
    ok = np.asarray(r.valid[:, index])
    h = np.asarray(r.leg1_history_rms_m[:, index])[ok]
    return h, np.median(h, axis=0), np.percentile(h, 5, axis=0), np.percentile(h, 95, axis=0)


def reproduce(
    trials: int = 1000,
    *,
    seed: int = 1993,
    chunk: int = 250,
    progress: bool = True,
    settings: StudySettings = StudySettings(),
    while_table_runs=None,
) -> dict:
    """Run the reproduction; returns the report (JSON-ready, metres and radians).

    `while_table_runs`, if given, is called with the study's part of the report (its
    `settings` but the elapsed time, and the noise, configuration, amplitude and Lemma 1
    studies) while the Table I trials compute, after the study: the CLI draws Figs. 5 and
    6 then (on this thread; XLA computes on its own)."""
    from tqdm import tqdm

    start = time.perf_counter()
    nominal = zhuang_roth_1993()
    points = study_points()
    index = {p.name: i for i, p in enumerate(points)}
    key_study, key_table, truth = _reproduction_inputs(seed)
    truth = jax.tree.map(np.asarray, truth)
    mesh = local_mesh()
    table_draws = min(chunk, trials)
    bar = tqdm(total=trials + table_draws, desc="trials", unit="trial", disable=not progress)
    results = run_study(
        key_study, nominal, points, trials, chunk=chunk, settings=settings, mesh=mesh,
        progress=bar, record_history=True,
    )  # fmt: skip
    # Table I: the paper's platform (leg 1 = Table I's actual values), repeated draws
    truths = jax.tree.map(lambda a: np.broadcast_to(a, (table_draws,) + a.shape), truth)
    # dispatched: computed while the study is summarised (and its figures drawn)
    table = run_trials(
        split_keys(key_table, table_draws), nominal, points, settings=settings,
        truths=truths, record_history=True,
    )  # fmt: skip
    summaries = {p.name: summarize(results, i) for i, p in enumerate(points)}
    for p in points:
        summaries[p.name]["noise"] = list(p.noise)
        summaries[p.name]["configurations"] = p.configurations
    run_settings = {
        "trials_per_point": trials,
        "seed": seed,
        "perturbation_m": settings.perturbation_m,
        "offset_perturbation_m": settings.offset_perturbation_m,
        "fixed_length_m": settings.fixed_length_m,
        "span_m": list(settings.span_m),
        "verification_poses": settings.verification_poses,
        "configurations_noise_study": NOISE_STUDY_CONFIGURATIONS,
        "noise_configuration_study": CONFIGURATION_STUDY_NOISE,
        "devices": len(mesh.devices.flat),
        "device_kind": jax.devices()[0].device_kind,
    }
    studies = {
        "noise_study": {t: summaries[f"fig5:{t}"] for t in NOISE_TYPES if t != "none"},
        "configuration_study": {str(m): summaries[f"fig6:{m}"] for m in CONFIGURATIONS},
        "noise_amplitude_study": {f"{f:g}": summaries[f"ladder:{f:g}"] for f in LADDER},
        "lemma1": {"m6": summaries["lemma1"], "m7": summaries["fig4"]},
    }
    called = time.perf_counter()
    try:
        if while_table_runs is not None:
            while_table_runs({"settings": dict(run_settings), **studies})
        drawing_s = time.perf_counter() - called  # the caller's time, not the study's
        table = jax.tree.map(np.asarray, table)
        bar.update(table_draws)
    finally:
        bar.close()
    elapsed = time.perf_counter() - start - drawing_s

    # Table I and Fig. 4
    t1 = table1_leg1()
    true_leg1 = np.r_[truth.base[0], truth.plate[0]]
    err7 = np.asarray(table.param_err_max_m[:, index["fig4"]])  # all legs, max abs
    hist7 = np.asarray(table.leg1_history_rms_m[:, index["fig4"]])
    hist8 = np.asarray(table.leg1_history_rms_m[:, index["table1:8"]])
    recovered7 = hist7[:, -1] <= CONVERGED_M
    recovered8 = hist8[:, -1] <= CONVERGED_M
    leg1_first = np.asarray(table.parameters_m[0, index["fig4"], 0])
    h, med, p5, p95 = _history_stats(results, index["fig4"])
    iterations_to_converge = [
        int(np.argmax(row <= CONVERGED_M)) for row in h if row[-1] <= CONVERGED_M
    ]

    report = {
        "settings": {
            **run_settings,
            "elapsed_s": elapsed,
            "units": {"length": "m", "angle": "rad"},
        },
        "table1": {
            "columns": ["b1x", "b1y", "b1z", "p1x", "p1y", "p1z"],
            "nominal": t1["nominal"].tolist(),
            "actual": t1["actual"].tolist(),
            "identified": leg1_first.tolist(),
            "max_abs_error_m": float(np.max(np.abs(leg1_first - true_leg1))),
            "configurations": 7,
            "draws": int(table_draws),
            "draws_recovered": int(recovered7.sum()),
            "draws_recovered_with_8_configurations": int(recovered8.sum()),
            "all_legs_max_abs_error_m_median": float(np.median(err7)),
        },
        "fig4": {
            "iterations": list(range(med.shape[0])),
            "rms_param_error_m": med.tolist(),
            "rms_param_error_m_p5": p5.tolist(),
            "rms_param_error_m_p95": p95.tolist(),
            "table1_platform_rms_param_error_m": hist7[0].tolist(),
            "trials": int(h.shape[0]),
            "iterations_to_1e-9_m_median": (
                float(np.median(iterations_to_converge)) if iterations_to_converge else None
            ),
            "share_converged": float(len(iterations_to_converge) / max(h.shape[0], 1)),
        },
        **studies,
    }
    report["claims"] = check_claims(report)
    return report


def check_claims(report: dict) -> list[dict]:
    """The paper's qualitative claims, each with our numbers and whether they hold."""
    f4 = report["fig4"]
    noise = report["noise_study"]
    conf = report["configuration_study"]
    ladder = report["noise_amplitude_study"]
    lemma = report["lemma1"]
    claims = []

    its = f4["iterations_to_1e-9_m_median"]
    claims.append({
        "claim": "noise-free, the identification converges in about three iterations (Fig. 4)",
        "measured": f"median {its} iterations to 1e-9 m RMS over {f4['trials']} trials "
                    f"({100 * f4['share_converged']:.0f} % converged)",
        "holds": its is not None and its <= 4,
    })  # fmt: skip
    m6 = lemma["m6"]
    m7 = lemma["m7"]
    claims.append({
        "claim": "at least seven configurations per leg are needed (Lemma 1)",
        "measured": f"m = 6: {m6['invalid_causes']['rank_deficient']} of {m6['trials']} trials "
                    f"rank-deficient; m = 7: {m7['invalid']} of {m7['trials']} invalid",
        "holds": m6["invalid_causes"]["rank_deficient"] == m6["trials"]
        and m7["invalid"] <= 0.1 * m7["trials"],
    })  # fmt: skip
    ratios = {
        "I -> II (orientation x10)": noise["II"]["rot_err_mean_rad"]
        / noise["I"]["rot_err_mean_rad"],
        "III -> IV (position x10)": noise["IV"]["pos_err_mean_m"] / noise["III"]["pos_err_mean_m"],
        "V x0.1 -> x1": ladder["1"]["pos_err_mean_m"] / ladder["0.1"]["pos_err_mean_m"],
        "V x1 -> x10": ladder["10"]["pos_err_mean_m"] / ladder["1"]["pos_err_mean_m"],
    }
    claims.append({
        "claim": "when the noise grows 10x, the pose errors grow roughly 10x (Fig. 5)",
        "measured": "; ".join(f"{k}: {v:.2f}x" for k, v in ratios.items()),
        "holds": all(7 <= v <= 13 for v in ratios.values()),
    })  # fmt: skip
    e7, e14, e36 = (conf[m]["pos_err_mean_m"] for m in ("7", "14", "36"))
    claims.append({
        "claim": "about twice the minimum number of configurations (14) gives a robust "
                 "estimate (rule of thumb)",
        "measured": f"mean position error {e7:.3g} m at m = 7, {e14:.3g} m at m = 14 "
                    f"({e7 / e14:.1f}x better), {e36:.3g} m at m = 36 ({e14 / e36:.1f}x "
                    f"better again); invalid trials {conf['7']['invalid']} at m = 7, "
                    f"{conf['14']['invalid']} at m = 14",
        "holds": e7 / e14 >= 3 and conf["14"]["invalid"] <= 0.01 * conf["14"]["trials"],
    })  # fmt: skip
    v = noise["V"]
    rot, pos = v["noise"]
    claims.append({
        "claim": "the measuring device must be about 50x more accurate than the calibration "
                 "(section 5)",
        "measured": f"noise V (±{pos:g} m, ±{rot:g} rad): calibrated mean position error "
                    f"{v['pos_err_mean_m']:.3g} m = {v['pos_err_mean_m'] / pos:.0f}x the "
                    f"position noise, orientation {v['rot_err_mean_rad'] / rot:.0f}x",
        "holds": 25 <= v["pos_err_mean_m"] / pos <= 100,
    })  # fmt: skip
    return claims


def table1_markdown(report: dict) -> str:
    """Table I (leg 1 nominal / actual / identified, metres) as markdown."""
    t = report["table1"]
    head = "| parameter | " + " | ".join(t["columns"]) + " |"
    rule = "|---" * (len(t["columns"]) + 1) + "|"
    rows = [
        f"| {name} | " + " | ".join(f"{v:.6f}" for v in t[name]) + " |"
        for name in ("nominal", "actual", "identified")
    ]
    note = (
        f"Leg 1, noise-free, {t['configurations']} configurations (first of {t['draws']} "
        f"random campaigns on the Table I platform): max |identified - actual| = "
        f"{t['max_abs_error_m']:.2e} m. Over the {t['draws']} campaigns, "
        f"{t['draws_recovered']} recovered leg 1 to 1e-9 m; with m = 7 the six equations are "
        "square and the others reached another exact root or stopped short (Lemma 1 gives "
        f"local identifiability only). With m = 8, {t['draws_recovered_with_8_configurations']}"
        f" of {t['draws']} recovered it."
    )
    return "\n".join(["# Table I: first leg's parameters (m)", "", head, rule, *rows, "", note, ""])


def _row(name, s):
    return (
        f"| {name} | {s['trials']} | {s['invalid']} | {s['pos_err_mean_m']:.3e} "
        f"[{s['pos_err_mean_m_p5']:.2e}, {s['pos_err_mean_m_p95']:.2e}] | "
        f"{s['rot_err_mean_rad']:.3e} [{s['rot_err_mean_rad_p5']:.2e}, "
        f"{s['rot_err_mean_rad_p95']:.2e}] | {s['param_err_rms_m']:.3e} |"
    )


_HEAD = (
    "| {} | trials | invalid | position error (m), mean [5 %, 95 %] | orientation error (rad),"
    " mean [5 %, 95 %] | RMS parameter error (m) |\n|---|---|---|---|---|---|"
)


def report_markdown(report: dict) -> str:
    """The whole report as markdown: settings, Table I, the studies, the claims."""
    st = report["settings"]
    lines = [
        "# Zhuang & Roth (1993), section 4.2, reproduced by Monte Carlo",
        "",
        f"{st['trials_per_point']} trials per point, seed {st['seed']}; true platforms: paper "
        f"geometry + U(±{st['perturbation_m']} m) joint errors, U(±{st['offset_perturbation_m']}"
        f" m) offsets; each leg fixed at {st['fixed_length_m']} m in its group, others in "
        f"[{st['span_m'][0]}, {st['span_m'][1]}] m; {st['verification_poses']} verification "
        f"poses per trial. Ran in {st['elapsed_s']:.1f} s on {st['devices']} "
        f"{st['device_kind']} device(s).",
        "",
        table1_markdown(report),
        "## Paper's claims against ours",
        "",
        "| claim | measured | holds |",
        "|---|---|---|",
        *(
            f"| {c['claim']} | {c['measured']} | {'yes' if c['holds'] else 'NO'} |"
            for c in report["claims"]
        ),  # fmt: skip
        "",
        f"## Fig. 5: noise types of Table II "
        f"({st['configurations_noise_study']} configurations a leg)",
        "",
        _HEAD.format("noise type"),
        *(_row(t, s) for t, s in report["noise_study"].items()),
        "",
        f"## Fig. 6: configurations per leg (noise type {st['noise_configuration_study']})",
        "",
        _HEAD.format("m"),
        *(_row(m, s) for m, s in report["configuration_study"].items()),
        "",
        "## Noise amplitude ladder (type V scaled)",
        "",
        _HEAD.format("factor"),
        *(_row(f, s) for f, s in report["noise_amplitude_study"].items()),
        "",
        "Invalid trials (never dropped silently) are counted per cause in report.json; the "
        "statistics are over the valid ones.",
        "",
    ]
    return "\n".join(lines)
