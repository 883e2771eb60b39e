"""The tables, the figure and the summary of `fit_checks.py` (issue 54): its campaign
cells and constants, the Clopper-Pearson bounds, the summary of the campaigns' outcomes,
`fit_checks_results.md` and `fit_checks_detection.png` (numpy and matplotlib, no fit)."""

import math
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
V = (2e-4, 2e-5)  # Table II V half-widths (rad, m)
NOISES = {"V": V, "mocap": (2e-3, 1.7e-3)}  # uniform half-widths
FREE_POSES = 110
CONFIGURATIONS = 18
HELD_BACK = 30
SIZES = (1, 2, 3, 5, 8, 12, 20)
MODELS = ("station", "tool", "target")
ROW_TOLERANCE = 2
# cell: (layout, noise, method, stated, campaigns at scale 1)
CLEAN_CELLS = [
    ("free", "V", "output-error", True, 110),
    ("free", "V", "output-error", False, 110),
    ("free", "mocap", "output-error", True, 120),
    ("free", "V", "joint", True, 120),
    ("free", "V", "joint", False, 120),
    ("free", "mocap", "joint", False, 80),
    ("fixed", "V", "output-error", True, 120),
    ("fixed", "V", "joint", True, 120),
    ("fixed", "V", "joint", False, 120),
    ("fixed", "V", "per-leg", True, 120),
    ("fixed", "V", "per-leg", False, 120),
    ("fixed", "mocap", "per-leg", True, 120),
    # appended (cells keep their numbers, so their seeds): chi2 on at least 1000 campaigns
    ("free", "mocap", "joint", True, 120),
    ("fixed", "mocap", "joint", True, 120),
]
# power rows: (method, stated, campaigns)
POWER_ROWS = [("output-error", True, 200), ("output-error", False, 200), ("joint", True, 200),
              ("joint", False, 200)]  # fmt: skip
DETECTION_METHOD = ("output-error", True)
DETECTION_CAMPAIGNS = 40
AUTO_CAMPAIGNS = 20
# the per-leg open point: clean fits with the cross-validation, the prediction check's rate
# (layout, noise, method, stated, campaigns, legacy: the fold inflation k/(k-1), seeds)
PREDICTION_CELLS = [("fixed", "V", "per-leg", True, 60, False, 0),
                    ("fixed", "V", "per-leg", True, 60, True, 0),
                    ("fixed", "V", "joint", True, 60, False, 1)]  # fmt: skip


def clopper_pearson_upper(k, n, level=0.95):
    """The exact one-sided upper `level` bound of a binomial rate with k of n."""
    from scipy.stats import beta

    return 1.0 if k >= n else float(beta.ppf(level, k + 1, n - k))


def _named(r, tol=ROW_TOLERANCE, which=("steps",)):
    hits = [e for w in which for e in r.get(w, []) if abs(e["row_index"] - r["first"]) <= tol]
    return hits


def _quartiles(rs, stat, which=""):
    q = np.array([r[f"pred_{stat}{which}_m"] / r[f"true_{stat}_m"] for r in rs
                  if r.get(f"pred_{stat}{which}_m") and r[f"true_{stat}_m"] > 0])  # fmt: skip
    return np.percentile(q, [25, 50, 75]).tolist() if q.size else None


def summarise(results):
    done = [r for r in results if "skipped" not in r and "error" not in r]
    bad = [r for r in results if "skipped" in r or "error" in r]
    out = {"failures": [{k: r.get(k) for k in ("item", "method", "seed", "skipped", "error")}
                        for r in bad]}  # fmt: skip
    # 1 false alarms, 4 uncertainty
    cells, total = [], {"campaigns": 0, "step": 0, "chi2_campaigns": 0, "chi2": 0}
    ratios = {}
    for i, (layout, noise, method, stated, _) in enumerate(CLEAN_CELLS):
        rs = [r for r in done if r["item"] == "clean" and r["cell"] == i]
        n = len(rs)
        step = sum(("row order" in r["failed"]) or ("drift" in r["failed"]) for r in rs)
        chi = sum("chi2" in r["failed"] for r in rs) if stated else None
        cell = {
            "layout": layout,
            "noise": noise,
            "method": method,
            "stated": stated,
            "campaigns": n,
            "step_alarms": step,
            "step_rate": step / max(n, 1),
            "step_upper95": clopper_pearson_upper(step, n),
            "drift_alarms": sum("drift" in r["failed"] for r in rs),
            "seconds_median": float(np.median([r["seconds"] for r in rs])) if rs else None,
        }
        if stated:
            cell |= {
                "chi2_alarms": chi,
                "chi2_rate": chi / max(n, 1),
                "chi2_upper95": clopper_pearson_upper(chi, n),
                "birge_median": float(np.median([r["birge"] for r in rs])),
            }
            total["chi2_campaigns"] += n
            total["chi2"] += chi
        total["campaigns"] += n
        total["step"] += step
        key = f"{method}, {layout}, {noise}, {'stated' if stated else 'estimated'} noise"
        ratios[key] = {"campaigns": len(rs), "mean": _quartiles(rs, "mean"),
                       "rms": _quartiles(rs, "rms"),
                       "rms_all_rows": _quartiles(rs, "rms", "_all"),
                       "mean_leg_blocks": _quartiles(rs, "mean", "_blocks"),
                       "with_unsolved_rows": sum(r["nan_rows"] > 0 for r in rs),
                       "unreliable": sum(r["reliable"] is False for r in rs),
                       "scaled": sum((r["scaled_by"] or 1) > 1 for r in rs)}  # fmt: skip
        cells.append(cell)
    total |= {
        "step_rate": total["step"] / max(total["campaigns"], 1),
        "step_upper95": clopper_pearson_upper(total["step"], total["campaigns"]),
        "chi2_rate": total["chi2"] / max(total["chi2_campaigns"], 1),
        "chi2_upper95": clopper_pearson_upper(total["chi2"], total["chi2_campaigns"]),
    }
    out["false_alarms"] = {"cells": cells, "overall": total}
    out["uncertainty"] = ratios
    # the prediction check on clean fits with the cross-validation
    pc = []
    for i, (layout, noise, method, stated, _, legacy, _) in enumerate(PREDICTION_CELLS):
        rs = [r for r in done if r["item"] == "prediction" and r["cell"] == i]
        p = [r["prediction"] for r in rs if r["prediction"]]
        obs = np.array([x["cross_validated_rms_m"] / x["expected_rms_m"] for x in p])
        pc.append({"layout": layout, "noise": noise, "method": method, "stated": stated,
                   "inflation": "k/(k-1)" if legacy else "the folds' designs",
                   "inflation_median": float(np.median([x.get("fold_inflation", 1.25)
                                                        for x in p])) if p else None,
                   "campaigns": len(rs), "failed": sum(not x["passed"] for x in p),
                   "cv_over_expected_quartiles": np.percentile(obs, [25, 50, 75]).tolist()
                   if obs.size else None,
                   "predicted_over_true_mean_quartiles": _quartiles(rs, "mean")})  # fmt: skip
    out["prediction_check"] = pc
    # 2 power
    power = []
    for i, (method, stated, _) in enumerate(POWER_ROWS):
        rs = [r for r in done if r["item"] == "power" and r["row"] == i]
        named = [bool(_named(r)) for r in rs]
        right = [any(e["model"] == "station" for e in _named(r)) for r in rs]
        power.append({"method": method, "stated": stated, "campaigns": len(rs),
                      "named": sum(named), "named_share": sum(named) / max(len(rs), 1),
                      "right_model": sum(right), "right_model_share": sum(right) / max(len(rs), 1),
                      "named_elsewhere": sum(bool(r["steps"]) and not h for r, h in zip(rs, named)),
                      "drift_named": sum(r["drift_named"] for r in rs),
                      "missed": [{"seed": r["seed"], "first": r["first"], "sizes": r["sizes"],
                                  "steps": r["steps"], "notes": r["notes"], "p": r["p"],
                                  "drift": r["drift_named"]}
                                 for r, h in zip(rs, named) if not h][:10],
                      "seconds_median": float(np.median([r["seconds"] for r in rs]))
                      if rs else None})  # fmt: skip
    out["power"] = power
    # 3 detection
    det = {}
    for model in MODELS:
        rows = []
        for size in SIZES:
            rs = [r for r in done if r["item"] == "detection" and r["model"] == model
                  and r["size"] == size]  # fmt: skip
            n = max(len(rs), 1)
            rows.append({"size_sigmas": size, "campaigns": len(rs),
                         "named": sum(bool(_named(r)) for r in rs) / n,
                         "significant": sum(bool(_named(r, which=("steps", "notes")))
                                            for r in rs) / n,
                         "right_model": sum(any(e["model"] == model for e in _named(r))
                                            for r in rs) / n,
                         "drift_named": sum(r["drift_named"] for r in rs) / n})  # fmt: skip
        det[model] = rows
    out["detection"] = det
    # 5 auto sessions
    rs = [r for r in done if r["item"] == "auto"]
    ratio = np.array([r["auto_error_m"] / r["true_error_m"] for r in rs])
    out["auto"] = {"campaigns": len(rs),
                   "ratio_median": float(np.median(ratio)) if ratio.size else None,
                   "ratio_max": float(np.max(ratio)) if ratio.size else None,
                   "found_right_row": sum(any(abs(f - r["first"]) <= ROW_TOLERANCE
                                              for f in r["auto_first_rows"]) for r in rs),
                   "unmodelled_over_true_median": float(np.median(
                       [r["none_error_m"] / r["true_error_m"] for r in rs])) if rs else None,
                   "rows": [{k: r[k] for k in ("seed", "first", "auto_first_rows",
                                               "auto_error_m", "true_error_m", "none_error_m")}
                            for r in rs]}  # fmt: skip
    return out


def figure(detection, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharey=True)
    for ax, model in zip(axes, MODELS):
        rows = detection[model]
        x = [r["size_sigmas"] for r in rows]
        ax.plot(x, [r["named"] for r in rows], "o-", label="named (a suspected session)")
        ax.plot(x, [r["significant"] for r in rows], "s--", label="significant (step or note)")
        ax.plot(x, [r["right_model"] for r in rows], "^:", label="named, right model")
        ax.axvline(20, color="0.7", lw=0.8)
        ax.set_xscale("log")
        ax.set_xticks(x, [str(int(v)) for v in x])
        ax.set_title(model)
        ax.set_xlabel("move size, noise standard deviations")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share of campaigns, row within ±2")
    axes[0].legend(fontsize=7, loc="upper left")
    method, stated = DETECTION_METHOD
    fig.suptitle(f"Row-order test: detection against the step's size ({method}, "
                 f"{'stated' if stated else 'estimated'} noise V, {FREE_POSES} free poses)",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _pct(x):
    return f"{100 * x:.2f} %"


def markdown(s, meta):
    lines = [f"Measured {meta['date']} at {meta.get('commit')} on {meta['cpus']} CPU cores "
             f"({meta['seconds'] / 60:.0f} "
             f"min; jax {meta['jax']}); `python benchmarks/fit_checks.py --scale "
             f"{meta['scale']:g}`. Machines centimetres off the paper's nominal; free poses: "
             f"{FREE_POSES}, fixed-leg: {CONFIGURATIONS} configurations a leg. Noise V: Table II "
             "(uniform ±0.2 mrad, ±0.02 mm); mocap: uniform ±2 mrad, ±1.7 mm. Stated noise: "
             "the standard deviation, a/√3.", ""]  # fmt: skip
    fa = s["false_alarms"]
    o = fa["overall"]
    lines += ["## 1. False alarms on clean data", "",
              f"Overall: step test {o['step']} of {o['campaigns']} ({_pct(o['step_rate'])}, "
              f"upper 95 % {_pct(o['step_upper95'])}); chi2 test {o['chi2']} of "
              f"{o['chi2_campaigns']} ({_pct(o['chi2_rate'])}, upper 95 % "
              f"{_pct(o['chi2_upper95'])}). Target: each at most 1 %.", "",
              "| layout | noise | method | noise stated | campaigns | step alarms (upper 95 %) "
              "| chi2 alarms (upper 95 %) | median S | median s a fit |",
              "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in fa["cells"]:
        chi = f"{c['chi2_alarms']} ({_pct(c['chi2_upper95'])})" if c["stated"] else "-"
        lines.append(
            f"| {c['layout']} | {c['noise']} | {c['method']} | "
            f"{'yes' if c['stated'] else 'no'} | {c['campaigns']} | {c['step_alarms']} "
            f"({_pct(c['step_upper95'])}) | {chi} | "
            f"{c.get('birge_median', float('nan')):.3f} | {c['seconds_median']:.2f} |"
        )
    lines += ["", "## 2. Power: a moved station, 20-40 noise std", "",
              "| method | noise stated | campaigns | named at the row ±2 | right model | "
              "a step elsewhere | drift named | median s a fit |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for p in s["power"]:
        lines.append(
            f"| {p['method']} | {'yes' if p['stated'] else 'no'} | {p['campaigns']} | "
            f"{_pct(p['named_share'])} | {_pct(p['right_model_share'])} | "
            f"{p['named_elsewhere']} | {p['drift_named']} | {p['seconds_median']:.2f} |"
        )
    method, stated = DETECTION_METHOD
    lines += ["", f"## 3. Detection against the move's size ({method}, noise "
              f"{'stated' if stated else 'estimated'})", "",
              "Named: a suspected session at the row ±2; significant: a step or a note there; "
              "right model: named with the move's own model. "
              "![detection](fit_checks_detection.png)",
              "", "| model | size (sigma) | campaigns | named | significant | right model |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for model, rows in s["detection"].items():
        for r in rows:
            lines.append(
                f"| {model} | {r['size_sigmas']:g} | {r['campaigns']} | "
                f"{_pct(r['named'])} | {_pct(r['significant'])} | "
                f"{_pct(r['right_model'])} |"
            )
    lines += ["", "## 4. Uncertainty that holds", "",
              "Predicted plate position error at the measured readings (`cal.predicted`, "
              "scaled by max(1, S)) over the true error there (FK of the truth against FK of "
              "the calibration): the mean of the error's norm over the rows on both sides "
              "(rows where an FK solve has no solution left out of both), quartiles over the "
              "campaigns; the RMS beside it (one near-singular row can dominate an RMS). "
              "Target: median in [0.7, 1.4].", "",
              "The joint method's prediction propagates its full covariance "
              "(`full_covariance`: a row's six leg residuals share its pose's noise, so the "
              "legs' estimates correlate). Its cells' last column: the same from the legs' "
              "own blocks alone, as before.", "",
              "| cell | campaigns | mean: 25 % | median | 75 % | RMS: median | campaigns "
              "with unsolved rows | scaled (S > 1) | unreliable | legs' blocks alone: median |",
              "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    nan3 = [float("nan")] * 3
    for k, r in s["uncertainty"].items():
        q, rq = r["mean"] or nan3, r["rms"] or nan3
        full = f"{r['mean_leg_blocks'][1]:.2f}" if r.get("mean_leg_blocks") else "-"
        lines.append(
            f"| {k} | {r['campaigns']} | {q[0]:.2f} | {q[1]:.2f} | {q[2]:.2f} | "
            f"{rq[1]:.2f} | {r['with_unsolved_rows']} | {r['scaled']} | "
            f"{r['unreliable']} | {full} |"
        )
    lines += ["", "Misfits (output-error, free poses, noise V; means as above):", "",
              "| case | failed | S | predicted | scaled by | reliable | true | ratio |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in s["misfits"]:
        lines.append(
            f"| {r['case']} | {', '.join(r['failed'])} | {r['birge_ratio']:.2f} | "
            f"{r['pred_mean_m'] * 1e6:.2f} um | {r['scaled_by']:.2f} | "
            f"{r['reliable']} | {r['true_mean_m'] * 1e6:.2f} um | {r['ratio']:.2f} |"
        )
    lines += ["", "The prediction check (`checks[\"prediction\"]`, folds=5) on clean fits:", "",
              "| method | noise stated | fold inflation of the prediction variance (median) "
              "| campaigns | failed | CV / expected (25/50/75 %) | "
              "predicted / true, means (25/50/75 %) |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in s["prediction_check"]:
        cv = r["cv_over_expected_quartiles"] or [float("nan")] * 3
        pt = r["predicted_over_true_mean_quartiles"] or [float("nan")] * 3
        lines.append(
            f"| {r['method']} | {'yes' if r['stated'] else 'no'} | {r['inflation']} "
            f"({r['inflation_median']:.2f}) | {r['campaigns']} | {r['failed']} | "
            f"{cv[0]:.2f} / {cv[1]:.2f} / {cv[2]:.2f} | "
            f"{pt[0]:.2f} / {pt[1]:.2f} / {pt[2]:.2f} |"
        )
    a = s["auto"]
    lines += ["", "## 5. sessions=\"auto\"", "",
              f"{a['campaigns']} campaigns (output-error, stated noise V, a station move of "
              f"20-40 sigma): true mean plate position error at {HELD_BACK} held-back readings, "
              f"auto over the true session column: median {a['ratio_median']:.3f}, max "
              f"{a['ratio_max']:.3f} (target 1.2); the move found within ±2 rows in "
              f"{a['found_right_row']}; without any session the error is "
              f"{a['unmodelled_over_true_median']:.1f}x (median).", ""]  # fmt: skip
    c = s["cost"]
    lines += [f"## 6. Cost (the shipped example, warm, in-process, best of {c['repeats']})", "",
              f"- output-error (the CLI's default), folds=5: calibrate "
              f"{c['output_error_calibrate_s']:.3f} s, without the checks "
              f"{c['output_error_without_checks_s']:.3f} s: the checks "
              f"{c['output_error_checks_s']:.3f} s "
              f"({_pct(c['output_error_checks_share_of_calibrate'])} of calibrate); a warm "
              f"CLI `stewart-jax calibrate` of the example "
              f"{c['cli_output_error_warm_s']:.2f} s: the checks are "
              f"{_pct(c['output_error_checks_share_of_cli'])} of it",
              f"- joint, folds=5: `timings_s[\"checks\"]` {c['joint_checks_s']:.3f} s of a "
              f"{c['joint_calibrate_s']:.3f} s calibrate; a warm CLI `stewart-jax calibrate "
              f"--method joint` {c['cli_joint_warm_s']:.2f} s: the checks are "
              f"{_pct(c['joint_checks_share_of_cli'])} of it",
              "", "Target: at most 25 % of the warm CLI run. Timings on a shared 2-core "
              f"machine (load average {c['load_average'][0]:.1f} when measured), in a fresh "
              "process after the study."]  # fmt: skip
    if s["failures"]:
        lines += [
            "",
            f"{len(s['failures'])} campaigns skipped or failed: "
            + "; ".join(
                f"{f['item']} {f['method']} seed {f['seed']}: {f.get('skipped') or f.get('error')}"
                for f in s["failures"][:10]
            ),
        ]
    return "\n".join(lines) + "\n"


def std_of(noise):
    a = np.asarray(NOISES[noise] if isinstance(noise, str) else noise, float)
    return tuple(a / math.sqrt(3.0))


def _rms(a):
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")
