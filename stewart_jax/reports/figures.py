"""The report's figures, drawn from its data (`content.py`), as matplotlib `Figure`s.

Figures are built without pyplot (no global state, no backend switch in a notebook); each
function takes the report dictionary and returns one figure, or None when it has nothing to
show.
"""

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import NullLocator

OUTLIER = "#d62728"
REJECTED = "0.45"
NOMINAL = "0.55"


def _arr(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], np.float64)


def _symlog_if_wide(ax, values, limit):
    """A symmetric log axis, linear inside ±`limit` (the outlier threshold), when values
    reach more than ten times beyond it."""
    big = np.nanmax(np.abs(values)) if np.isfinite(values).any() else 0.0
    if limit > 0 and big > 10 * limit:
        ax.set_yscale("symlog", linthresh=limit, linscale=2.0)
        ax.yaxis.set_minor_locator(NullLocator())


def _chi2_text(g) -> str:
    if not g or not g.get("tested"):
        return "χ²: no stated noise, not tested"
    return (f"χ² {g['chi_square']:.4g} on {g['dof']} dof: χ²/dof {g['reduced_chi_square']:.3g}, "
            f"Birge ratio {g['birge_ratio']:.3g}, p = {g['p_value']:.2g}: "
            + ("passed" if g["passed"] else "FAILED"))


def _row_order_text(fc) -> str:
    ro, d, steps = fc["row_order"], fc["drift"], fc["steps"]
    if not ro or not ro["tested"]:
        return "row order: not tested" + (f" ({ro['skipped']})" if ro and ro["skipped"] else "")
    if d and d["named"]:
        return (f"row order FAILED: a drift over the rows ({d['chi_square_percent']:.3g} % "
                "of χ²)")  # fmt: skip
    if steps:
        return ("row order FAILED: a suspected new session from row "
                + ", ".join(str(e["row"]) for e in steps))
    if fc["notes"]:
        return ("row order: passed, a small step of no consequence from row "
                + ", ".join(str(e["row"]) for e in fc["notes"]))
    return f"row order: no step or drift (p = {ro['p_value']:.2g}): passed"


def _move_text(e) -> str:
    move = [f"{e['rotation_deg']:.3g}°"] if e["rotation_deg"] is not None else []
    if e["translation_mm"] is not None:
        move.append(f"{e['translation_mm']:.3g} mm")
    return f"{e['model']} moved " + ", ".join(move)


def fit_checks(data: dict) -> Figure:
    """Per row: its residual size (whitened by the stated noise, else in metres) against
    its row number, each suspected step a vertical line labelled with its model and move,
    the median between the steps, the χ² and row-order verdicts in the title (red when a
    check failed)."""
    fc = data["fit_checks"]
    rows = np.asarray(fc["rows"], np.float64)
    v = _arr(fc["size"])
    about = fc["about"]
    out, rej = set(fc["outlier_rows"]), set(fc["rejected_rows"])
    marked = np.array([r in out for r in rows], bool)
    dropped = np.array([r in rej for r in rows], bool)
    ok = np.isfinite(v)
    fig = Figure(figsize=(10, 4.6))
    ax = fig.subplots()
    keep = ok & ~marked & ~dropped
    ax.plot(rows[keep], v[keep], ".", ms=4, color="C0", label="row")
    edges = [-np.inf] + [e["line_x"] for e in fc["steps"]] + [np.inf]
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        sel = ok & ~dropped & (rows > a) & (rows < b)
        if sel.any():
            ax.hlines(np.median(v[sel]), rows[sel].min(), rows[sel].max(), color="C1", lw=1.6,
                      label=(None if k else "median between the steps" if fc["steps"]
                             else "median"))  # fmt: skip
    ref = about["reference"]
    if ref is not None:
        ax.axhline(ref, color="0.3", ls="--", lw=0.9, label="the stated noise (1)")
    for mask, color, mark, label in ((marked, OUTLIER, "o", "suspected outlier"),
                                     (dropped, REJECTED, "x", "rejected")):  # fmt: skip
        sel = mask & ok
        if sel.any():
            ax.plot(rows[sel], v[sel], mark, ms=6, mfc="none", color=color, label=label)
            for r, y in zip(rows[sel][:12], v[sel][:12]):
                ax.annotate(str(int(r)), (r, y), xytext=(4, 3), textcoords="offset points",
                            fontsize=7, color=color)  # fmt: skip
    pos = v[ok & (v > 0)]
    room = bool(fc["steps"] or fc["notes"])  # headroom for the steps' labels
    if pos.size and (pos.max() > 10 * (ref or np.inf) or pos.max() > 30 * np.median(pos)):
        ax.set_yscale("log")
        if room:
            ax.set_ylim(top=pos.max() * 6)
    elif pos.size:
        ax.set_ylim(0, max(pos.max(), ref or 0) * (1.3 if room else 1.05))
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4))
    span = (np.nanmin(rows), np.nanmax(rows)) if rows.size else (0, 1)
    for entries, style, tag in ((fc["steps"], "-", ""), (fc["notes"], ":", "small step, ")):
        for e in entries:
            ax.axvline(e["line_x"], color=OUTLIER if not tag else "0.4", ls=style, lw=1.6,
                       gid=f"step row {e['row']}")  # fmt: skip
            right = e["line_x"] > span[0] + 0.7 * (span[1] - span[0])
            ax.annotate(f"{tag}from row {e['row']}\n{_move_text(e)}", (e["line_x"], 1),
                        xycoords=("data", "axes fraction"), xytext=(-4 if right else 4, -4),
                        textcoords="offset points", ha="right" if right else "left", va="top",
                        fontsize=8, color=OUTLIER if not tag else "0.3",
                        bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none",
                              "alpha": 0.85})  # fmt: skip
    ax.set_xlabel(fc["row_label"])
    ax.set_ylabel(f"{about['label']} ({about['unit']})", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    bad = bool(fc["failed"])
    title = (f"Residual size per row: {len(rows)} rows"
             + f"\n{_chi2_text(fc['goodness'])}; {_row_order_text(fc)}"
             + (f"\nfailed checks: {', '.join(fc['failed'])}" if bad else ""))  # fmt: skip
    fig.suptitle(title, fontsize=9.5, color=OUTLIER if bad else "black")
    fig.tight_layout()
    return fig


def residuals(data: dict) -> Figure:
    """Per row and leg (or measured quantity): the residuals, outliers marked with their row
    numbers, the outlier threshold as dashed lines."""
    res = data["residuals"]
    rows = np.asarray(res["rows"])
    out, rej = set(res["outlier_rows"]), set(res["rejected_rows"])
    panels = res["panels"]
    fig = Figure(figsize=(10, 1.45 * len(panels) + 1.3))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    marked = np.array([r in out for r in rows])
    dropped = np.array([r in rej for r in rows])
    for ax, p in zip(axes, panels):
        v = _arr(p["values"])
        keep = np.isfinite(v) & ~marked & ~dropped
        ax.plot(rows[keep], v[keep], ".", ms=3.5, color="C0", label="row used")
        lim = p["limit"]
        if lim is not None:
            for s in (-1, 1):
                ax.axhline(s * lim, color="0.3", ls="--", lw=0.8,
                           label=f"±{res['threshold']:g} robust std" if s > 0 else None)
        if p["signed"]:
            ax.axhline(0, color="0.7", lw=0.6)
            _symlog_if_wide(ax, v, lim or 0)
        elif (v > 0).any() and np.nanmax(v) > 100 * np.nanmin(v[v > 0]):
            ax.set_yscale("log")
        for mask, color, mark, label in ((marked, OUTLIER, "o", "suspected outlier"),
                                         (dropped, REJECTED, "x", "rejected")):  # fmt: skip
            sel = mask & np.isfinite(v)
            if sel.any():
                ax.plot(rows[sel], v[sel], mark, ms=6, mfc="none", color=color, label=label)
                for r, y in zip(rows[sel][:12], v[sel][:12]):
                    ax.annotate(str(r), (r, y), xytext=(4, 3), textcoords="offset points",
                                fontsize=7, color=color)  # fmt: skip
        ax.set_ylabel(f"{p['label']} ({p['unit']})", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4, loc="upper right")
    axes[-1].set_xlabel(res["row_label"])
    legs = panels[0]["label"].startswith("leg")
    what = f"{len(panels)} legs" if legs else (
        "the measured quantity" if len(panels) == 1 else f"{len(panels)} measured quantities")
    fig.suptitle(
        f"Residuals per row: {len(rows)} rows, {what}; {len(out)} suspected outliers, "
        f"{len(rej)} rejected (threshold {res['threshold']:g} robust std)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def residual_histogram(data: dict) -> Figure:
    """The normalised residuals' histogram against the standard normal of the expected
    noise (log counts, so the tails show)."""
    res = data["residuals"]
    hist = res["histogram"]
    z = _arr(hist["normalised"])
    k = res["threshold"]
    edge = max(6.0, k + 2.0)
    inside = np.clip(z, -edge, edge)
    bins = np.linspace(-edge, edge, 49)
    fig = Figure(figsize=(7.5, 4.2))
    ax = fig.subplots()
    counts, _, _ = ax.hist(inside, bins=bins, color="C0", alpha=0.7,
                           label="residuals (beyond the axis: in the end bins)")  # fmt: skip
    x = np.linspace(-edge, edge, 400)
    width = bins[1] - bins[0]
    ax.plot(x, len(z) * width * np.exp(-0.5 * x**2) / np.sqrt(2 * np.pi), color="C3",
            label="expected: standard normal")  # fmt: skip
    for s in (-1, 1):
        ax.axvline(s * k, color="0.3", ls="--", lw=0.8,
                   label=f"outlier threshold ±{k:g}" if s > 0 else None)  # fmt: skip
    ax.set_yscale("log")
    ax.set_ylim(0.5, max(counts.max(), 1) * 3)
    beyond = int(np.sum(np.abs(z) > edge))
    ax.set_xlabel("residual / expected std (dimensionless)")
    ax.set_ylabel("count (log)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Residual histogram: {hist['count']} residuals of the rows used"
                 + (f", {beyond} beyond ±{edge:g}" if beyond else ""), fontsize=10)  # fmt: skip
    fig.text(0.5, 0.005, f"expected std: {hist['basis']}", ha="center", fontsize=7, color="0.3")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return fig


def parameters(data: dict) -> Figure:
    """Every leg parameter's correction from the nominal with its 95 % interval, and its
    std against the flag threshold (log)."""
    params = [p for leg in data["legs"] for p in leg["parameters"]]
    names = [p["name"] for p in params]
    x = np.arange(len(params))
    std = _arr([p["std"] for p in params])
    flagged = np.array([p["flagged"] for p in params])
    has_nominal = params[0]["correction"] is not None
    fig = Figure(figsize=(11, 6.2 if has_nominal else 3.6))
    axes = fig.subplots(2 if has_nominal else 1, 1, sharex=True, squeeze=False)[:, 0]
    scale = 1e3  # lengths in mm, the reading scale s in units of 1e-3
    if has_nominal:
        ax = axes[0]
        c = _arr([p["correction"] for p in params]) * scale
        ax.errorbar(x[~flagged], c[~flagged], yerr=1.959964 * std[~flagged] * scale,
                    fmt="o", ms=3, color="C0", capsize=2, label="correction, 95 % interval")
        if flagged.any():
            ax.errorbar(x[flagged], c[flagged], yerr=1.959964 * std[flagged] * scale,
                        fmt="o", ms=4, color=OUTLIER, capsize=2, label="flagged")
        ax.axhline(0, color="0.6", lw=0.6)
        ax.set_ylabel("identified − nominal (mm; s: 1e-3)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[-1]
    ax.semilogy(x[~flagged], std[~flagged] * scale, "o", ms=3, color="C0",
                label="std")  # fmt: skip
    if flagged.any():
        ax.semilogy(x[flagged], std[flagged] * scale, "o", ms=4, color=OUTLIER,
                    label="flagged")  # fmt: skip
    ax.axhline(data["thresholds"]["std_m"] * 1e3, color="0.3", ls="--", lw=0.8,
               label=f"flag threshold {data['thresholds']['std_m'] * 1e3:g} mm")  # fmt: skip
    ax.set_ylabel("std (mm; s: 1e-3)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_xticks(x, names, rotation=90, fontsize=6.5)
    per = len(params) // 6
    for ax_ in axes:
        for i in range(1, 6):
            ax_.axvline(i * per - 0.5, color="0.8", lw=0.8)
    fig.suptitle(f"Identified parameters: {len(params)} ({per} a leg), "
                 f"{int(flagged.sum())} flagged", fontsize=10)  # fmt: skip
    fig.tight_layout()
    return fig


def correlation(data: dict) -> Figure:
    """Each leg's parameter correlation matrix as a heat map; |ρ| above the limit
    annotated."""
    lim = data["correlation_limit"]
    fig = Figure(figsize=(11, 7.2))
    axes = fig.subplots(2, 3)
    image = None
    for ax, leg in zip(axes.ravel(), data["legs"]):
        rho = _arr(np.ravel(leg["correlation"])).reshape(len(leg["correlation"]), -1)
        names = [p["name"] for p in leg["parameters"]]
        image = ax.imshow(rho, cmap="RdBu_r", vmin=-1, vmax=1)
        ax.set_xticks(range(len(names)), names, rotation=90, fontsize=7)
        ax.set_yticks(range(len(names)), names, fontsize=7)
        for i, j in zip(*np.nonzero(np.abs(np.triu(rho, 1)) > lim)):
            for a, b in ((i, j), (j, i)):
                ax.text(b, a, f"{rho[a, b]:.2f}", ha="center", va="center", fontsize=6,
                        color="white")  # fmt: skip
        ax.set_title(f"leg {leg['leg']}", fontsize=9)
    fig.colorbar(image, ax=axes, shrink=0.8, label="correlation ρ (dimensionless)")
    fig.suptitle(f"Parameter correlations per leg: {len(data['correlated_pairs'])} pairs with "
                 f"|ρ| > {lim:g} (annotated)", fontsize=10)  # fmt: skip
    return fig


def pose_error_map(data: dict) -> Figure | None:
    """The predicted RMS position and orientation error over a slice of the workspace, with
    the measured positions and the region inside the measured leg ranges."""
    m = data.get("pose_error_map")
    if m is None:
        return None
    xs, ys = np.asarray(m["x_m"]), np.asarray(m["y_m"])
    inside = np.asarray(m["inside_measured_ranges"], bool)
    fig = Figure(figsize=(11, 4.6))
    axes = fig.subplots(1, 2)
    for ax, key, unit, what in ((axes[0], "position_rms_m", "m", "position"),
                                (axes[1], "rotation_rms_rad", "rad", "orientation")):  # fmt: skip
        z = _arr(np.ravel(m[key])).reshape(len(ys), len(xs))
        pos = z[np.isfinite(z) & (z > 0)]
        norm = LogNorm(vmin=pos.min(), vmax=pos.max()) if pos.size and pos.max() > pos.min() \
            else None  # fmt: skip
        shown = np.where(z > 0, z, np.nan)
        shading = "gouraud" if np.isfinite(shown).all() else "nearest"
        mesh = ax.pcolormesh(xs, ys, shown, norm=norm, cmap="viridis", shading=shading)
        fig.colorbar(mesh, ax=ax, label=f"predicted RMS {what} error ({unit})")
        if inside.any() and not inside.all():
            ax.contour(xs, ys, inside.astype(float), levels=[0.5], colors="white",
                       linewidths=1.2, linestyles="--")  # fmt: skip
        ax.plot(m["measured_x_m"], m["measured_y_m"], ".", ms=2.5, color="white", alpha=0.7)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.locator_params(nbins=6)
        ax.set_aspect("equal")
        ax.set_title(f"{what} (log colour scale)", fontsize=9)
    fig.suptitle(
        f"Predicted RMS pose error: slice at height {m['height_m']:.3f} m in the {m['frame']}, "
        f"{m['orientation']}\ndots: measured positions; dashed line: the poses whose leg "
        "readings are inside the measured ranges",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def _verify_keys(data):
    """`(key, unit, label)` of the verification errors shown: position, orientation."""
    keys = [("error_m", "m", data["summary"]["quantity"])]
    if data["per_row"].get("rotation_rad") is not None:
        keys.append(("rotation_rad", "rad", "orientation error"))
    return keys


def verify_errors(data: dict) -> Figure:
    """Per row: the verification errors of the calibrated geometry (and of the nominal when
    given), log scale, unreachable rows marked."""
    pr = data["per_row"]
    rows = np.asarray(pr["rows"])
    keys = _verify_keys(data)
    fig = Figure(figsize=(10, 2.6 * len(keys) + 0.9))
    axes = fig.subplots(len(keys), 1, sharex=True, squeeze=False)[:, 0]
    bad = set(data["unreachable_rows"])
    for ax, (key, unit, what) in zip(axes, keys):
        v = _arr(pr[key])
        if pr.get(f"nominal_{key}") is not None:
            ax.semilogy(rows, _arr(pr[f"nominal_{key}"]), "s", ms=3, color=NOMINAL,
                        label="nominal")  # fmt: skip
        ax.semilogy(rows, v, "o", ms=3, color="C0", label="calibrated")
        worst = [w["row"] for w in data["worst_rows"][:5]]
        sel = np.isin(rows, worst)
        for r, y in zip(rows[sel], v[sel]):
            ax.annotate(str(r), (r, y), xytext=(3, 3), textcoords="offset points", fontsize=7)
        if bad:
            lo = np.nanmin(v) if np.isfinite(v).any() else 1e-9
            sel = np.isin(rows, list(bad))
            ax.plot(rows[sel], np.full(sel.sum(), lo), "x", color=OUTLIER, ms=6,
                    label="unreachable")  # fmt: skip
        ax.set_ylabel(f"{what} ({unit})", fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel(data["row_label"])
    s = data["summary"]
    fig.suptitle(f"Verification errors per row: {s['reached']} of {s['rows']} rows reached"
                 + (", nominal beside the calibrated" if s["nominal"] else ""), fontsize=10)
    fig.tight_layout()
    return fig


def verify_histogram(data: dict) -> Figure:
    """Histogram of the verification errors (log-spaced bins), calibrated and nominal."""
    pr = data["per_row"]
    keys = _verify_keys(data)
    fig = Figure(figsize=(5.2 * len(keys), 3.9))
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    for ax, (key, unit, what) in zip(axes, keys):
        series = [("calibrated", _arr(pr[key]), "C0")]
        if pr.get(f"nominal_{key}") is not None:
            series.append(("nominal", _arr(pr[f"nominal_{key}"]), NOMINAL))
        vals = np.concatenate([v[np.isfinite(v) & (v > 0)] for _, v, _ in series])
        bins = np.geomspace(vals.min() / 1.2, vals.max() * 1.2, 40) if vals.size else 10
        for label, v, color in series:
            ax.hist(v[np.isfinite(v) & (v > 0)], bins=bins, color=color, alpha=0.7, label=label)
        ax.set_xscale("log")
        ax.set_xlabel(f"{what} ({unit}, log)")
        ax.set_ylabel("rows")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Verification error histogram: {data['summary']['reached']} rows",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    return fig


DRAW = {
    "fit_checks": fit_checks,
    "residuals": residuals,
    "residual_histogram": residual_histogram,
    "parameters": parameters,
    "correlation": correlation,
    "pose_error_map": pose_error_map,
    "verify_errors": verify_errors,
    "verify_histogram": verify_histogram,
}
