"""The report's HTML page: one self-contained file (inline style, no script, no network)
that shows the figures beside it and the numbers of its JSON.

Every number shown is a `<span class="num" data-key="PATH" data-value="JSON">` whose
`data-key` is its dotted path in the report JSON and whose `data-value` is the JSON value
itself, so a reader (or a test) can check the page against the data.
"""

import html
import json

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Helvetica, Arial, sans-serif;
       margin: 2em auto; max-width: 1180px; padding: 0 1em; color: #1d1d1f; line-height: 1.4; }
h1 { font-size: 1.55em; margin-bottom: 0.2em; }
h2 { font-size: 1.2em; border-bottom: 1px solid #ddd; padding-bottom: 0.2em; margin-top: 1.8em; }
h3 { font-size: 1.0em; margin: 1.2em 0 0.3em; }
.meta { color: #555; font-size: 0.88em; }
table { border-collapse: collapse; font-size: 0.86em; margin: 0.4em 0 0.8em; }
th, td { border: 1px solid #ddd; padding: 0.22em 0.55em; text-align: right; white-space: nowrap; }
th { background: #f4f4f6; }
td.l, th.l { text-align: left; }
tr.flag td { background: #fff1f0; }
ul.verdicts { list-style: none; padding-left: 0; }
ul.verdicts li { margin: 0.25em 0; padding: 0.35em 0.7em; border-radius: 4px; }
li.problem { background: #fde2e1; border-left: 5px solid #c62828; }
li.warning { background: #fff4d6; border-left: 5px solid #e6a100; }
li.ok { background: #e3f4e6; border-left: 5px solid #2e7d32; }
li.note { background: #eef2f8; border-left: 5px solid #5b7db1; }
figure { margin: 0.8em 0 1.4em; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.85em; color: #444; }
code { background: #f4f4f6; padding: 0 0.2em; }
ul.checks { list-style: none; padding-left: 0; }
ul.checks li { margin: 0.25em 0; padding: 0.35em 0.7em; border-radius: 4px; }
li.failed { background: #fde2e1; border-left: 5px solid #c62828; font-weight: 600; }
li.passed { background: #e3f4e6; border-left: 5px solid #2e7d32; }
li.untested, li.info { background: #eef2f8; border-left: 5px solid #5b7db1; }
.pair { display: flex; flex-wrap: wrap; gap: 0 1.5em; align-items: flex-start; }
"""


def _text(value, fmt) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return format(value, fmt)
    if isinstance(value, list):
        return ", ".join(_text(v, fmt) for v in value) or "none"
    return str(value)


def num(data: dict, path: str, fmt: str = ".4g") -> str:
    """The value at dotted `path` of `data`, shown with `fmt`, tagged with its path and
    exact JSON value."""
    value = data
    for part in path.split("."):
        value = value[int(part)] if isinstance(value, list) else value[part]
    return (f'<span class="num" data-key="{html.escape(path)}" '
            f"data-value='{html.escape(json.dumps(value), quote=True)}'>"
            f"{html.escape(_text(value, fmt))}</span>")  # fmt: skip


def _table(header, rows, cls=None) -> str:
    head = "".join(f'<th class="{"l" if i == 0 else ""}">{h}</th>' for i, h in enumerate(header))
    body = []
    for k, r in enumerate(rows):
        c = f' class="{cls[k]}"' if cls and cls[k] else ""
        body.append(f"<tr{c}>" + "".join(
            f'<td class="{"l" if i == 0 else ""}">{v}</td>' for i, v in enumerate(r)) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _verdicts(data) -> str:
    items = [f'<li class="{v["level"]}">{html.escape(v["text"])}</li>' for v in data["verdicts"]]
    return f'<ul class="verdicts">{"".join(items)}</ul>'


def _figure(images, name, caption) -> str:
    if name not in images:
        return ""
    return (f'<figure><img src="{html.escape(images[name])}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")  # fmt: skip


def _summary_rows(data, keys) -> list:
    labels = {
        "method": "method", "model": "model", "loss": "loss", "rows": "rows in the file",
        "rows_used": "rows used", "rows_rejected": "rows rejected",
        "rejected_rows": "rejected rows", "outlier_rows": "suspected outlier rows",
        "outlier_threshold": "outlier threshold (robust std)",
        "legs_converged": "legs converged (of 6)", "pose_noise": "pose noise σ_rot rad, σ_pos m",
        "chi_square": "normalised chi-square per leg",
        "chi_square_range": "consistent range (99 %)",
        "cross_validated_rms_m": "cross-validated RMS leg residual (m)",
        "cross_validation_folds": "cross-validation folds",
        "predicted_pos_err_mean_m": "predicted position error at the commands, mean (m)",
        "predicted_pos_err_p95_m": "predicted position error, 95 % (m)",
        "predicted_rot_err_mean_rad": "predicted orientation error, mean (rad)",
        "predicted_rot_err_p95_rad": "predicted orientation error, 95 % (rad)",
        "measurement": "measurement", "converged": "converged", "iterations": "iterations",
        "rms_error": "RMS error (m; poses m and rad)", "rank": "rank",
        "unknowns": "unknowns", "gauge_dimension": "frame gauge directions",
        "unusable_rows": "unusable rows",
        "predicted_error_mean_m": "predicted error at the readings, mean (m)",
        "predicted_error_p95_m": "predicted error, 95 % (m)",
        "cross_validated_error_rms_m": "cross-validated RMS error of held-out rows (m; poses: "
                                       "position)",
        "cross_validated_rotation_rms_rad": "cross-validated RMS orientation error (rad)",
    }  # fmt: skip
    return [[labels.get(k, k), num(data, f"summary.{k}")] for k in keys if k in data["summary"]]


def _timings(data) -> str:
    rows = [[html.escape(k), num(data, f"timings_s.{k}", ".3g")] for k in data["timings_s"]]
    if not rows:
        return ""
    return ("<h2>Stage timings</h2>" + _table(["stage", "wall-clock s"], rows)
            + '<p class="meta">The report\'s own figures are timed up to the page itself.</p>')


def _header(data) -> str:
    meta = " · ".join(f"{html.escape(k)}: {html.escape(str(v))}" for k, v in data["meta"].items())
    return f"<h1>{html.escape(data['title'])}</h1><p class=\"meta\">{meta}</p>"


def _page(title, body) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head>"
            f"<body>{body}</body></html>\n")  # fmt: skip


def _leg_table(data, i) -> str:
    leg = data["legs"][i]
    base = f"legs.{i}"
    diag = []
    for key, label in (("configurations", "configurations"), ("iterations", "iterations"),
                       ("converged", "converged"), ("rank", "rank"),
                       ("condition_number", "condition number"), ("start", "start"),
                       ("chi_square", "chi²/dof")):  # fmt: skip
        if key in leg and leg[key] is not None:
            diag.append(f"{label} {num(data, f'{base}.{key}', '.3g')}")
    rows, cls = [], []
    for k, p in enumerate(leg["parameters"]):
        pb = f"{base}.parameters.{k}"
        rows.append([
            f"<code>{p['name']}</code> ({p['unit']})",
            num(data, f"{pb}.nominal", ".6f"),
            num(data, f"{pb}.identified", ".6f"),
            num(data, f"{pb}.correction", "+.3e"),
            f"[{num(data, f'{pb}.ci95.0', '.6f')}, {num(data, f'{pb}.ci95.1', '.6f')}]",
            num(data, f"{pb}.std", ".2e"),
            num(data, f"{pb}.relative_std", ".2e"),
            html.escape(p["flag"]),
        ])  # fmt: skip
        cls.append("flag" if p["flagged"] else "")
    return (f"<h3>Leg {leg['leg']}</h3><p class='meta'>{' · '.join(diag)}</p>"
            + _table(["parameter", "nominal", "identified", "correction", "95 % interval",
                      "std", "relative std", "flag"], rows, cls))  # fmt: skip


def _check_items(data) -> list[tuple[str, str]]:
    """`(status, html)` of each check line: the χ² test, the row order's steps or drift or
    its pass, its small steps, the prediction."""
    fc = data["fit_checks"]
    st = fc["status"]
    g, ro, d = fc["goodness"], fc["row_order"], fc["drift"]
    items = []
    if st["chi2"] == "untested":
        dof = f" ({num(data, 'fit_checks.goodness.dof')} degrees of freedom)" if g else ""
        items.append(("untested", "χ² test: no stated noise, so not tested: the fit's own "
                      f"residual scale is its noise{dof}; state it with --pose-noise, "
                      "--point-noise or --distance-noise"))  # fmt: skip
    else:
        k = "fit_checks.goodness"
        text = (f"χ² {num(data, f'{k}.chi_square')} on {num(data, f'{k}.dof')} degrees of "
                f"freedom under the stated {html.escape(g['what'])} noise: χ²/dof "
                f"{num(data, f'{k}.reduced_chi_square', '.3g')}, Birge ratio "
                f"{num(data, f'{k}.birge_ratio', '.3g')}, p = "
                f"{num(data, f'{k}.p_value', '.3g')}")  # fmt: skip
        if st["chi2"] == "failed":
            text = ("χ² test FAILED: the model does not explain the data. " + text
                    + f"; the standard deviations and predicted errors are scaled by "
                    f"{num(data, f'{k}.scaled_by', '.3g')} and unreliable")  # fmt: skip
        else:
            text = "χ² test passed: " + text
        items.append((st["chi2"], text))
        if g.get("too_small"):
            items.append(("info", "the stated noise is larger than the data show (χ²/dof "
                          f"{num(data, f'{k}.reduced_chi_square', '.3g')}): the standard "
                          "deviations are conservative"))  # fmt: skip
    if st["row_order"] == "untested":
        why = f" ({html.escape(ro['skipped'])})" if ro and ro["skipped"] else ""
        items.append(("untested", f"row order: not tested{why}"))
    else:
        p = num(data, "fit_checks.row_order.p_value", ".3g")
        p = (f"p ≤ {p}" if ro["p_value"] == ro["p_floor"] else f"p = {p}") + (
            f", a bootstrap of {num(data, 'fit_checks.row_order.draws')} scans corrected for "
            f"the {num(data, 'fit_checks.row_order.rows')} rows scanned")  # fmt: skip
        for k, e in enumerate(fc["steps"]):
            b = f"fit_checks.steps.{k}"
            move = (f"rotation {num(data, f'{b}.rotation_deg', '.3g')} deg, "
                    if e["rotation_deg"] is not None else "")
            move += f"translation {num(data, f'{b}.translation_mm', '.3g')} mm"
            model = f" ({html.escape(e['model'])})" if e["model"].startswith("target ") else ""
            items.append(("failed", f"row order FAILED: the rows change from row "
                          f"{num(data, f'{b}.row')} on (the red line): a suspected new session, "
                          f"{html.escape(e['model_text'])}{model}, {move}; "
                          f"it explains {num(data, f'{b}.chi_square_percent', '.3g')} % of χ² "
                          f"({p}); add a session column from that row on, or pass --sessions "
                          "auto"))  # fmt: skip
        if d and d["named"]:
            items.append(("failed", "row order FAILED: the residuals drift over the rows: a "
                          "frame that moves steadily explains "
                          f"{num(data, 'fit_checks.drift.chi_square_percent', '.3g')} % of χ² "
                          f"(p = {num(data, 'fit_checks.drift.p_value', '.3g')}): a slow drift, "
                          "not a session"))  # fmt: skip
        if not fc["steps"] and not (d and d["named"]):
            what = "no step that matters" if fc["notes"] else "no step or drift"
            items.append(("passed", f"row order passed: {what} ({p})"))
        for k, _ in enumerate(fc["notes"]):
            b = f"fit_checks.notes.{k}"
            items.append(("info", f"a small step from row {num(data, f'{b}.row')} "
                          f"({html.escape(fc['notes'][k]['model'])}, the dotted line) is "
                          "significant but of no practical consequence: "
                          f"{num(data, f'{b}.chi_square_percent', '.3g')} % of χ²"))  # fmt: skip
    pr = fc["prediction"]
    if pr is not None:
        b = "fit_checks.prediction"
        items.append((st["prediction"], f"prediction {st['prediction']}: cross-validated RMS "
                      f"error {num(data, f'{b}.cross_validated_rms_m', '.3g')} m against the "
                      f"{num(data, f'{b}.expected_rms_m', '.3g')} m the noise and the predicted "
                      f"error explain (folds' standard error "
                      f"{num(data, f'{b}.fold_standard_error_m', '.3g')} m)"))  # fmt: skip
    return items


def _checks(data, images) -> str:
    """The "Fit checks" section: the check lines (a failed one in red), the figure."""
    fc = data["fit_checks"]
    items = "".join(f'<li class="{s}">{t}</li>' for s, t in _check_items(data))
    about = fc["about"]
    caption = (f"Each row's residual size against its {fc['row_label']}: "
               f"{about['quantity']}"
               + (" (1 for a fit within the stated noise, dashed)" if about["reference"]
                  else " (no noise stated, so in metres)")
               + ("; orange: the median between the steps; red line: a suspected new session "
                  "from the row it names, labelled with the step's model and move" if fc["steps"]
                  else "; orange: the median")
               + ("; dotted: a small significant step" if fc["notes"] else "")
               + ("; the row-order test names a drift: the residuals' frame moves steadily "
                  "over the rows" if (fc["drift"] or {}).get("named") else "")
               + "; suspected outliers circled, rejected rows crossed.")  # fmt: skip
    if fc["unusable_rows"]:
        caption += f" {len(fc['unusable_rows'])} unusable rows are not shown."
    return ("<h2>Fit checks</h2>" + f'<ul class="checks">{items}</ul>'
            + _figure(images, "fit_checks", caption))


def calibration_page(data: dict) -> str:
    """The page of a calibration report; `data["figures"]` maps figure names to files."""
    images = data["figures"]
    s = data["summary"]
    keys = list(s)
    rows = _summary_rows(data, keys)
    half = (len(rows) + 1) // 2
    body = [_header(data), "<h2>Verdict</h2>", _verdicts(data), "<h2>Summary</h2>",
            '<div class="pair">' + _table(["", "value"], rows[:half])
            + _table(["", "value"], rows[half:]) + "</div>"]  # fmt: skip
    body.append(_checks(data, images))
    body.append("<h2>Residuals</h2>")
    what = ("Leg residuals" if s["method"] != "output-error" else
            "Errors of the measured quantity (predicted − measured)")  # fmt: skip
    body.append(_figure(images, "residuals", f"{what} per row under the identified geometry; "
                        "suspected outliers circled with their row numbers, rejected rows "
                        "crossed."))  # fmt: skip
    body.append(_figure(images, "residual_histogram", "Residuals divided by their expected std "
                        "against the standard normal; log counts show the tails."))
    body.append("<h2>Identified parameters</h2>")
    body.append(f"<p>Per leg, nominal → identified, with the 95 % interval (±1.96 std) from the "
                f"covariance of the rows used. Flagged: std above "
                f"{num(data, 'thresholds.std_m', 'g')} m (the scale: "
                f"{num(data, 'thresholds.std_scale', 'g')}) or above "
                f"{num(data, 'thresholds.relative_std', 'g')} of its scale (relative std: the std "
                f"over the base radius for b, the plate radius for p, the leg's mean length "
                f"for Δl, 1 for s).</p>")
    body.append("".join(_leg_table(data, i) for i in range(6)))
    if data["instrument_parameters"]:
        rows = [[html.escape(p["name"]), num(data, f"instrument_parameters.{k}.identified", ".6g"),
                 num(data, f"instrument_parameters.{k}.std", ".2e")]
                for k, p in enumerate(data["instrument_parameters"])]  # fmt: skip
        body.append("<h3>Instrument and frame unknowns</h3>"
                    + _table(["unknown", "identified", "std"], rows))
    body.append(_figure(images, "parameters", "Corrections from the nominal with 95 % "
                        "intervals (top) and standard deviations against the flag threshold "
                        "(bottom, log)."))  # fmt: skip
    body.append("<h2>Correlations</h2>")
    pairs = data["correlated_pairs"]
    if pairs:
        rows = [[num(data, f"correlated_pairs.{k}.leg") if "leg" in p else "—",
                 f"<code>{p['a']}</code>", f"<code>{p['b']}</code>",
                 num(data, f"correlated_pairs.{k}.rho", "+.4f")]
                for k, p in enumerate(pairs[:60])]  # fmt: skip
        body.append(f"<p>{len(pairs)} parameter pairs with |ρ| > "
                    f"{num(data, 'correlation_limit', 'g')}"
                    + (" (the first 60)" if len(pairs) > 60 else "") + ":</p>"
                    + _table(["leg", "parameter", "parameter", "ρ"], rows))  # fmt: skip
    else:
        body.append(f"<p>No parameter pair has |ρ| > {num(data, 'correlation_limit', 'g')}.</p>")
    body.append(_figure(images, "correlation", "Correlation matrix of each leg's parameters."))
    m = data["pose_error_map"]
    if m is not None:
        body.append("<h2>Predicted pose error over the workspace</h2>")
        body.append(f"<p>First-order RMS pose error that the parameters' covariance causes when "
                    f"the identified geometry commands a pose (accuracy compensation), on a "
                    f"{len(m['x_m'])}×{len(m['y_m'])} grid at height "
                    f"{num(data, 'pose_error_map.height_m', '.4f')} m in the "
                    f"{html.escape(m['frame'])}, at {html.escape(m['orientation'])}. Position: "
                    f"{num(data, 'pose_error_map.position_rms_m_range.0', '.3g')} to "
                    f"{num(data, 'pose_error_map.position_rms_m_range.1', '.3g')} m; "
                    f"orientation: {num(data, 'pose_error_map.rotation_rms_rad_range.0', '.3g')}"
                    f" to {num(data, 'pose_error_map.rotation_rms_rad_range.1', '.3g')} rad. "
                    "Outside the dashed line a pose needs a leg reading outside the measured "
                    "range: the calibration extrapolates there.</p>")  # fmt: skip
        body.append(_figure(images, "pose_error_map", "Predicted RMS pose error on a slice of "
                            "the workspace (log colour scale)."))  # fmt: skip
    body.append(_timings(data))
    body.append('<p class="meta">The numbers and the data behind every figure: '
                '<a href="report.json">report.json</a>.</p>')
    return _page(data["title"], "\n".join(body))


def verification_page(data: dict) -> str:
    """The page of a verification report."""
    images = data["figures"]
    s = data["summary"]
    body = [_header(data), "<h2>Verdict</h2>", _verdicts(data), "<h2>Summary</h2>"]
    rows = [["measurement", num(data, "summary.measurement")],
            ["error shown", num(data, "summary.quantity")],
            ["rows", num(data, "summary.rows")],
            ["rows reached", num(data, "summary.reached")],
            ["rows unreachable", num(data, "summary.unreachable")]]  # fmt: skip
    if s["nominal"] is not None:
        rows.append(["rows the nominal reaches", num(data, "summary.nominal.reached")])
    if "improvement_mean_error" in s:
        rows.append(["mean error, nominal / calibrated", num(data, "summary.improvement_mean_error",
                                                              ".3g")])  # fmt: skip
    body.append(_table(["", "value"], rows))
    stats_rows = []
    for key, label, unit in (("error_m", s["quantity"], "m"),
                             ("rotation_rad", "orientation error", "rad")):  # fmt: skip
        if s.get(key) is None:
            continue
        row = [f"{html.escape(label)} ({unit}), calibrated"]
        row += [num(data, f"summary.{key}.{k}", ".3e") for k in ("mean", "rms", "p95", "max")]
        stats_rows.append(row)
        if s["nominal"] is not None and key in s["nominal"]:
            row = [f"{html.escape(label)} ({unit}), nominal"]
            row += [num(data, f"summary.nominal.{key}.{k}", ".3e")
                    for k in ("mean", "rms", "p95", "max")]  # fmt: skip
            stats_rows.append(row)
    body.append(_table(["error", "mean", "RMS", "95 %", "max"], stats_rows))
    body.append(_figure(images, "verify_errors", "Verification errors per row (log scale); "
                        "the worst rows are labelled with their row numbers."))  # fmt: skip
    body.append(_figure(images, "verify_histogram", "Histogram of the verification errors "
                        "(log-spaced bins)."))  # fmt: skip
    body.append("<h2>Worst rows</h2>")
    header = ["row", f"{html.escape(s['quantity'])} (m)"]
    if data["worst_rows"] and "rotation_rad" in data["worst_rows"][0]:
        header.append("orientation error (rad)")
    if data["worst_rows"] and "nominal_error_m" in data["worst_rows"][0]:
        header.append("nominal (m)")
    rows = []
    for k, w in enumerate(data["worst_rows"]):
        r = [num(data, f"worst_rows.{k}.row"), num(data, f"worst_rows.{k}.error_m", ".3e")]
        if "rotation_rad" in w:
            r.append(num(data, f"worst_rows.{k}.rotation_rad", ".3e"))
        if "nominal_error_m" in w:
            r.append(num(data, f"worst_rows.{k}.nominal_error_m", ".3e"))
        rows.append(r)
    body.append(_table(header, rows))
    body.append("<h2>Unreachable rows</h2>")
    body.append(f"<p>{num(data, 'unreachable_rows')}</p>")
    body.append(_timings(data))
    body.append('<p class="meta">The numbers per row: <a href="report.json">report.json</a>.</p>')
    return _page(data["title"], "\n".join(body))
