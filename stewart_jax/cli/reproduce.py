"""`stewart-jax reproduce`: the paper's simulation study, its tables and figures."""

import concurrent.futures
import importlib
import importlib.util
import io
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
    # (which releases the GIL); Figs. 5 and 6 are drawn (in memory) on this thread while
    # XLA computes the Table I trials, Fig. 4 after them
    drawn = {}

    def draw_study(study):
        plots = figures.result()
        for name, draw in (("fig5_noise.png", plots.fig5_noise),
                           ("fig6_configurations.png", plots.fig6_configurations)):  # fmt: skip
            buffer = io.BytesIO()
            draw(study, buffer)
            drawn[name] = buffer.getvalue()

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        figures = pool.submit(importlib.import_module, "stewart_jax.studies.figures")
        report = reproduce(trials, seed=args.seed, chunk=min(trials, 250),
                           while_table_runs=draw_study)  # fmt: skip
        plots = figures.result()
    out.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out) as tmp:  # figures: written, then renamed
        tmp = Path(tmp)
        plots.fig4_convergence(report, tmp / "fig4_convergence.png")
        for name, data in drawn.items():
            (tmp / name).write_bytes(data)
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
