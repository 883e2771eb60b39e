"""What each of the study's three programs costs to compile and to run, at each candidate
set of compiler options (issue 55: the cold `reproduce --quick`).

The programs of a batch of trials (`studies.paper_trials`): the sampler with the noise
draws (`_sample_trials`), the identification (`_identify_trials`) and the verification
with its scores (`_score_trials`), at `reproduce --quick`'s shapes (32 trials, the paper's
19 points, Fig. 4's history recorded). Each is lowered once and compiled at XLA's default
options, with the classic emitters (`cache.FEW_RUNS`), at LLVM level 1 (`SAMPLER_RUNS`) and
both (`SEVERAL_RUNS`), and the classic emitters at LLVM level 0 (`ONE_SHOT`); then run
twice, the second timed; and its outputs compared bit for bit with the default's.
Writes `study_compile_results.{json,md}` beside this file.

    python benchmarks/study_compile.py
"""

import json
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from stewart_jax.numerics.cache import (  # noqa: E402
    FEW_RUNS,
    ONE_SHOT,
    SAMPLER_RUNS,
    SEVERAL_RUNS,
)
from stewart_jax.studies import paper  # noqa: E402
from stewart_jax.studies import paper_trials as pt  # noqa: E402

HERE = Path(__file__).resolve().parent
OPTIONS = {"default": None, "classic emitters": FEW_RUNS, "LLVM level 1": SAMPLER_RUNS,
           "both": SEVERAL_RUNS, "classic, LLVM level 0": ONE_SHOT}  # fmt: skip


def _programs():
    nominal = paper.zhuang_roth_1993()
    points = paper.study_points()
    settings = pt.StudySettings()
    keys = jax.random.split(jax.random.PRNGKey(0), 32)
    truths = pt._truths_program(keys, nominal, settings)
    ms = np.array([p.configurations for p in points])
    noises = np.array([p.noise for p in points], np.float64)
    unit, draws, ver = pt._sample_trials(keys, truths, settings)
    x, offsets, diag = pt._identify_trials(unit, draws, nominal, ms, noises, settings, True)
    return {
        "sampler": (lambda k, t: pt._sample_trials.__wrapped__(k, t, settings), (keys, truths)),
        "identification": (lambda u, d: pt._identify_trials.__wrapped__(
            u, d, nominal, ms, noises, settings, True), (unit, draws)),
        "verification and scores": (lambda x, o, g, f, v: pt._score_trials.__wrapped__(
            x, o, g, f, v, nominal, truths, ms, settings, True),
            (x, offsets, diag, draws.found, ver)),
    }  # fmt: skip


def main() -> None:
    rows = {}
    programs = _programs()
    fn, args = programs["sampler"]  # a first compile in a process pays XLA's own start-up
    jax.jit(fn).lower(*args).compile(compiler_options={"xla_backend_optimization_level": 0})
    for name, (fn, args) in programs.items():
        t0 = time.perf_counter()
        lowered = jax.jit(fn).lower(*args)
        rows[name] = {"trace_and_lower_s": time.perf_counter() - t0}
        reference = None
        for label, options in OPTIONS.items():
            t0 = time.perf_counter()
            compiled = lowered.compile(compiler_options=options)
            compile_s = time.perf_counter() - t0
            jax.block_until_ready(compiled(*args))
            t0 = time.perf_counter()
            out = jax.tree.map(np.asarray, jax.block_until_ready(compiled(*args)))
            run_s = time.perf_counter() - t0
            reference = out if reference is None else reference
            same = all(np.array_equal(a, b, equal_nan=True) for a, b in
                       zip(jax.tree.leaves(reference), jax.tree.leaves(out)))  # fmt: skip
            rows[name][label] = {"compile_s": compile_s, "run_s": run_s, "same_bits": same}
            print(name, label, f"compile {compile_s:.2f} s, run {run_s:.3f} s, same bits {same}",
                  flush=True)  # fmt: skip
    (HERE / "study_compile_results.json").write_text(json.dumps(rows, indent=2))
    lines = [f"Measured {time.strftime('%Y-%m-%d %H:%M')} on 2 cores (jax {jax.__version__}): "
             "`python benchmarks/study_compile.py`, `reproduce --quick`'s shapes (32 trials).",
             "", "| program | options | compile s | run s | the default's bits |",
             "|---|---|---|---|---|"]  # fmt: skip
    for name, row in rows.items():
        for label in OPTIONS:
            r = row[label]
            lines.append(f"| {name} | {label} | {r['compile_s']:.2f} | {r['run_s']:.3f} | "
                         f"{'yes' if r['same_bits'] else 'no'} |")  # fmt: skip
    lines += ["", "Shipped: the sampler at LLVM level 1 (`SAMPLER_RUNS`), the identification "
              "at level 1 with the classic emitters (`SEVERAL_RUNS`), the scores with the "
              "classic emitters (`FEW_RUNS`) (`docs/decisions.md`)."]  # fmt: skip
    (HERE / "study_compile_results.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
