"""`stewart-jax reproduce`: the paper's simulation study, its tables and figures."""

import concurrent.futures
import importlib
import importlib.util
import json
import os
import tempfile
from pathlib import Path

from ..campaign.io.parsing import InputError
from ..campaign.io.writing import atomic_write_text
from .common import _output_dir

REPRODUCE_FILES = [
    "table1.md",
    "fig4_convergence.png",
    "fig5_noise.png",
    "fig6_configurations.png",
    "report.json",
    "report.md",
]


def cmd_reproduce(args) -> int:
    from ..studies.paper import report_markdown, reproduce, table1_markdown

    out = _output_dir(args.output_dir, REPRODUCE_FILES, [], args.overwrite)
    if args.trials is not None and args.trials < 1:
        raise InputError(f"--trials: must be at least 1, got {args.trials}")
    trials = args.trials or (32 if args.quick else 1000)
    if importlib.util.find_spec("matplotlib") is None:  # before the study, not after it
        raise InputError("reproduce draws its figures with matplotlib, which is not installed")
    # matplotlib's import (about 1.2 s) on a second thread, while XLA compiles the study
    # (which releases the GIL); the figures are drawn after the study, on this thread
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        figures = pool.submit(importlib.import_module, "stewart_jax.studies.figures")
        report = reproduce(trials, seed=args.seed, chunk=min(trials, 250))
        plots = figures.result()
    out.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out) as tmp:  # figures: written, then renamed
        tmp = Path(tmp)
        plots.fig4_convergence(report, tmp / "fig4_convergence.png")
        plots.fig5_noise(report, tmp / "fig5_noise.png")
        plots.fig6_configurations(report, tmp / "fig6_configurations.png")
        for name in ("fig4_convergence.png", "fig5_noise.png", "fig6_configurations.png"):
            os.replace(tmp / name, out / name)
    atomic_write_text(out / "table1.md", table1_markdown(report))
    atomic_write_text(out / "report.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    text = report_markdown(report)
    atomic_write_text(out / "report.md", text)
    for c in report["claims"]:
        print(f"[{'holds' if c['holds'] else 'DOES NOT HOLD'}] {c['claim']}: {c['measured']}")
    print(f"wrote {', '.join(REPRODUCE_FILES)} in {out}/ ({report['settings']['elapsed_s']:.0f} s)")
    return 0
