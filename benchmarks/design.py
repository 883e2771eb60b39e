"""Designed vs random calibration configurations: a Monte Carlo at equal configuration count
and the same constraints (issue: gradient-based configuration design).

    python -m benchmarks.design [--quick]

For each case, `stewart_jax.planning.compare_with_random` designs a plan (Adam, vmapped
restarts) and runs 1000 trials (Table II noise V, true platforms within +-2 mm of the
nominal): the designed plan against a fresh uniformly random feasible plan per trial.
Writes benchmarks/design_results.json and benchmarks/design_results.md.
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax

import stewart_jax as sj
from stewart_jax.planning.constraints import DesignConstraints
from stewart_jax.planning.monte_carlo import compare_with_random

HERE = Path(__file__).parent
CASES = [  # (method, configurations, objective, margin m or None: platforms within +-2 mm)
    ("per-leg", 8, "a-opt", None),
    ("per-leg", 18, "a-opt", None),
    ("per-leg", 8, "d-opt", None),
    ("joint", 3, "a-opt", None),
    ("per-leg", 8, "a-opt", 0.01),  # the margin guarantee: platforms anywhere within +-1 cm
]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="200 trials, short designs")
    args = parser.parse_args(argv)
    trials, restarts, steps = (200, 4, 100) if args.quick else (1000, 8, 300)
    nominal = sj.zhuang_roth_1993()
    rows = []
    for k, (method, m, objective, margin) in enumerate(CASES):
        t0 = time.perf_counter()
        extra = {}
        if margin is not None:
            extra = dict(constraints=DesignConstraints(stroke=(1.075, 1.325), robust_m=margin),
                         perturbation=(margin, margin))  # fmt: skip
        out = compare_with_random(jax.random.PRNGKey(k), nominal, m, method=method,
                                  objective=objective, trials=trials, restarts=restarts,
                                  steps=steps, progress=True, **extra)  # fmt: skip
        s = out["summary"] | {"seconds": time.perf_counter() - t0}
        rows.append(s)
        print(
            f"{method} M={m} {objective}: RMS parameter error designed {s['designed_rms_m']:.3g} m"
            f" vs random {s['random_rms_m']:.3g} m: {s['ratio']:.1f}x ({s['seconds']:.0f} s)"
        )
    meta = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{os.cpu_count()} {platform.machine()} cores ({jax.devices()[0].platform})",
        "jax": jax.__version__,
        "trials": trials,
        "restarts": restarts,
        "steps": steps,
    }
    (HERE / "design_results.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        f"Measured {meta['date']} on {meta['machine']}, jax {meta['jax']}; {trials} trials a "
        f"case, Table II noise V; design: {restarts} restarts x "
        f"{steps} Adam steps.",
        "",
        "| method | configurations | objective | true platforms | designed RMS error | "
        "random RMS error | ratio | median ratio | rows reached (designed) | rows valid on "
        "1000 platforms in the margin (designed / random) | failed trials (designed / random) "
        "| time |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in rows:
        lines.append(
            f"| {s['method']} | {s['configurations']} | {s['objective']} | "
            f"+-{1000 * s['perturbation_m'][0]:g} mm | "
            f"{s['designed_rms_m']:.3g} m | {s['random_rms_m']:.3g} m | {s['ratio']:.1f}x | "
            f"{s['random_median_m'] / s['designed_median_m']:.1f}x | "
            f"{100 * s['designed_rows_reached']:.2f} % | "
            + (f"{100 * s['designed_rows_valid_home']:.2f} % / "
               f"{100 * s['random_rows_valid_home']:.2f} % | " if "margin_m" in s else "- | ")
            + f"{s['designed_failed_trials']} / {s['random_failed_trials']} | "
            f"{s['seconds']:.0f} s |"
        )
    (HERE / "design_results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
