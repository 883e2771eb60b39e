"""Figures of the paper's simulation study (Figs. 4-6), drawn from a reproduction report, and
of a platform study (`stewart-jax study`).

Matplotlib with the non-interactive Agg backend; each function writes one PNG.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

FLOOR = 1e-16  # plotted in place of exact zeros on log axes


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=130, format="png")  # a path or a binary file
    plt.close(fig)


def fig4_convergence(report: dict, path) -> None:
    """Leg 1's RMS parameter error vs LM iteration, noise-free, m = 7 (Fig. 4)."""
    f = report["fig4"]
    it = np.asarray(f["iterations"])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    band = np.maximum(np.asarray([f["rms_param_error_m_p5"], f["rms_param_error_m_p95"]]), FLOOR)
    ax.fill_between(it, band[0], band[1], alpha=0.25, color="C0", label="5-95 % of trials")
    ax.semilogy(it, np.maximum(f["rms_param_error_m"], FLOOR), "o-", color="C0",
                label=f"median of {f['trials']} random platforms")  # fmt: skip
    ax.semilogy(it, np.maximum(f["table1_platform_rms_param_error_m"], FLOOR), "s--",
                color="C3", label="Table I platform")  # fmt: skip
    ax.set_xlabel("LM iteration")
    ax.set_ylabel("leg 1 RMS parameter error (m)")
    ax.set_xlim(0, min(len(it) - 1, 10))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title(f"Fig. 4: leg 1 convergence, noise-free, m = 7 ({f['trials']} trials)")
    _save(fig, path)


def _two_panels(title):
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    fig.suptitle(title)
    return fig, axes


def _errors(ax, x, stats, key, unit, label, color, nominal=None):
    mean = np.array([s[key] for s in stats], float)
    lo = np.array([s[f"{key}_p5"] for s in stats], float)
    hi = np.array([s[f"{key}_p95"] for s in stats], float)
    ax.fill_between(x, lo, hi, alpha=0.25, color=color, label="5-95 % of trials")
    ax.semilogy(x, mean, "o-", color=color, label=label)
    if nominal is not None:
        ax.axhline(nominal, color="0.4", ls="--", label="uncalibrated (nominal)")
    ax.set_ylabel(f"{'position' if unit == 'm' else 'orientation'} error ({unit})")
    ax.grid(True, which="both", alpha=0.3)


def fig5_noise(report: dict, path) -> None:
    """Verification errors vs Table II noise type, m = 18 (Fig. 5): categories, so markers
    with 5-95 % bars, not a line."""
    study = report["noise_study"]
    types = list(study)
    stats = [study[t] for t in types]
    x = np.arange(len(types))
    n = stats[0]["trials"]
    fig, axes = _two_panels(
        f"Fig. 5: verification error vs measurement noise "
        f"({report['settings']['configurations_noise_study']} configurations a leg, "
        f"{n} trials per point)"
    )
    for ax, key, unit in ((axes[0], "pos_err_mean_m", "m"), (axes[1], "rot_err_mean_rad", "rad")):
        mean = np.array([s[key] for s in stats], float)
        lo = np.array([s[f"{key}_p5"] for s in stats], float)
        hi = np.array([s[f"{key}_p95"] for s in stats], float)
        ax.errorbar(x, mean, yerr=[mean - lo, hi - mean], fmt="o", color="C0", capsize=5,
                    label="mean, 5-95 % of trials")  # fmt: skip
        ax.axhline(stats[0]["nominal_" + key], color="0.4", ls="--", label="uncalibrated (nominal)")
        ax.set_yscale("log")
        ax.set_ylabel(f"{'position' if unit == 'm' else 'orientation'} error ({unit})")
        ax.grid(True, which="major", alpha=0.3)
        ax.set_xticks(x, [f"{t}\n{_noise_label(study[t]['noise'])}" for t in types], fontsize=8)
        ax.set_xlim(-0.5, len(types) - 0.5)
        ax.set_xlabel("Table II noise type")
    axes[0].legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, 0.92))
    _save(fig, path)


def _noise_label(noise):
    rot, pos = noise
    parts = []
    if rot:
        parts.append(f"±{rot:g} rad")
    if pos:
        parts.append(f"±{pos * 1e3:g} mm")
    return "\n".join(parts) or "none"


def fig6_configurations(report: dict, path) -> None:
    """Verification errors vs configurations per leg, noise type V (Fig. 6)."""
    study = report["configuration_study"]
    ms = [int(m) for m in study]
    stats = [study[str(m)] for m in ms]
    n = stats[0]["trials"]
    fig, axes = _two_panels(
        f"Fig. 6: verification error vs configurations per leg (noise type "
        f"{report['settings']['noise_configuration_study']}, {n} trials per point)"
    )
    for ax, key, unit in ((axes[0], "pos_err_mean_m", "m"), (axes[1], "rot_err_mean_rad", "rad")):
        _errors(
            ax, ms, stats, key, unit, "mean over valid trials", "C2", stats[0]["nominal_" + key]
        )
        ax.axvline(7, color="C3", ls=":", label="minimum (Lemma 1)")
        ax.axvline(14, color="C1", ls=":", label="twice the minimum")
        ax.set_xscale("log")
        ax.set_xticks(ms, [str(m) for m in ms])
        ax.minorticks_off()
        ax.set_xlabel("configurations per leg, m")
    axes[0].legend(fontsize=8, loc="upper right")
    _save(fig, path)


def _band(ax, x, points, key, label, color):
    st = [p[key] for p in points]
    mean = np.array([s["mean"] if s["mean"] is not None else np.nan for s in st], float)
    lo = np.array([s["p5"] if s["p5"] is not None else np.nan for s in st], float)
    hi = np.array([s["p95"] if s["p95"] is not None else np.nan for s in st], float)
    ax.fill_between(x, np.maximum(lo, FLOOR), np.maximum(hi, FLOOR), alpha=0.2, color=color)
    ax.semilogy(x, np.maximum(mean, FLOOR), "o-", color=color, label=label)


def study_figures(summary: dict, directory) -> list[str]:
    """The figures of a platform study (`stewart-jax study`): position and joint errors
    against the configurations a leg (one line a noise scale) and against the noise scale
    (one line a configuration count), means with 5-95 % bands; a figure is drawn when its
    axis has two values or more. Returns the file names written."""
    pts = summary["points"]
    configs = sorted({p["configurations"] for p in pts})
    scales = sorted({p["noise_scale"] for p in pts})
    written = []
    panels = (("pos_err_mean_m", "mean position error (m)"),
              ("param_err_rms_m", "RMS joint-centre error (m)"))  # fmt: skip
    for name, axis, other, key_x, key_line, fmt in (
        ("error_vs_configurations.png", configs, scales, "configurations", "noise_scale",
         "noise x{:g}"),
        ("error_vs_noise.png", scales, configs, "noise_scale", "configurations", "m = {}"),
    ):  # fmt: skip
        if len(axis) < 2:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
        for k, value in enumerate(other):
            line = sorted((p for p in pts if p[key_line] == value), key=lambda p: p[key_x])
            x = [p[key_x] for p in line]
            for ax, (key, _) in zip(axes, panels):
                _band(ax, x, line, key, fmt.format(value), f"C{k}")
        for ax, (_, ylabel) in zip(axes, panels):
            ax.set_ylabel(ylabel)
            ax.set_xlabel("configurations a leg" if key_x == "configurations" else
                          f"noise scale (x Table II type {summary['noise']['type']})")  # fmt: skip
            if key_x == "noise_scale" and min(axis) > 0:
                ax.set_xscale("log")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(title="mean, 5-95 % band", fontsize=8)
        fig.suptitle(f"{summary['nominal']['name']}: {summary['method']} method, "
                     f"{summary['trials']} trials a point")  # fmt: skip
        _save(fig, Path(directory) / name)
        written.append(name)
    return written
