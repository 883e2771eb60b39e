"""A long session in one process: many calibrations over many row counts, every method and
model, then designs over every configuration count 7..48, both methods and two objectives
(every shape bucket compiled in the first 28 designs, then revisited),
with the programs compiled, the memory mappings and the resident memory recorded at the
start, the middle of the calibrations, every 10 designs and the end (a child of
`python -m benchmarks --soak`, run once per XLA:CPU scheduler setting, and of
`--soak-designs`, without calibrations).

    python soak.py RESULT.json CALIBRATIONS ROW_COUNTS DESIGNS [BUDGET_S]

With BUDGET_S the designs stop (sampled, "budget reached") once that many seconds have
passed; RESULT.json is rewritten after every sample, so a cut run keeps what it measured.

A stall shows as the parent's timeout: the last stage the child printed is the program
that never returned.
"""

import json
import sys
import time

from jax import monitoring

compiled = [0]


def _count(event, seconds, **_):
    if event == "/jax/core/compile/backend_compile_duration":
        compiled[0] += 1


monitoring.register_event_duration_secs_listener(_count)

import jax  # noqa: E402
import numpy as np  # noqa: E402

import stewart_jax as sj  # noqa: E402
from stewart_jax.planning import bucket_configurations  # noqa: E402


def _mappings() -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f)


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def design_sequence(designs: int):
    """`(method, configurations, objective)` of each design: the four method-objective pairs
    in turn, each over the counts 7..48 in an order that opens with one count of every
    shape bucket (7, 8, 12, 16, 24, 32, 48), so the first 28 designs compile every program
    a design can need (the warm-up) and the rest revisit them all, interleaved, with every
    count 7..48 used by every pair."""
    counts = list(range(7, 49))
    firsts = sorted({bucket_configurations(m) for m in counts})
    order = firsts + [m for m in counts if m not in firsts]
    combos = [(method, objective) for objective in ("a-opt", "pose")
              for method in ("per-leg", "joint")]  # fmt: skip
    for k in range(designs):
        method, objective = combos[k % len(combos)]
        yield method, order[(k // len(combos)) % len(order)], objective


def main():
    result, calibrations, row_counts, designs = sys.argv[1], *map(int, sys.argv[2:5])
    budget_s = float(sys.argv[5]) if len(sys.argv) > 5 else float("inf")
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(0), nominal, 0.02, 0.005)
    free = sj.simulate_free_poses(jax.random.PRNGKey(1), truth, 400, noise="V")
    fixed = sj.simulate_measurements(jax.random.PRNGKey(2), truth, configurations=30,
                                     noise="V").measurements  # fmt: skip
    counts = np.unique(np.linspace(40, 180, row_counts).astype(int))
    models = [dict(method="joint"), dict(method="joint", leg_scale=True),
              dict(method="joint", loss="huber"), dict(method="per-leg"),
              dict(method="output-error")]  # fmt: skip
    samples, t0 = [], time.perf_counter()

    def sample(stage):
        samples.append({"stage": stage, "done": len(samples), "programs": compiled[0],
                        "mappings": _mappings(), "rss_mb": _rss_mb(),
                        "seconds": time.perf_counter() - t0})  # fmt: skip
        print(json.dumps(samples[-1]), flush=True)
        with open(result, "w") as f:
            json.dump(samples, f)

    sample("start")
    rng = np.random.default_rng(3)
    for k in range(calibrations):
        model = models[k % len(models)]
        n = int(counts[k % len(counts)])
        if model["method"] == "per-leg":  # fixed-leg groups: 7..30 rows a leg
            m = 7 + n % 24
            rows = np.flatnonzero(np.asarray(fixed.fixed_leg) > 0).reshape(6, 30)[:, :m].ravel()
            data = jax.tree.map(lambda a, rows=rows: np.asarray(a)[rows], fixed)
        else:
            rows = rng.choice(400, n, replace=False)
            data = jax.tree.map(lambda a, rows=rows: np.asarray(a)[rows], free.measurements)
        sj.calibrate(nominal, data, **model)
        if k == calibrations // 2:
            sample("middle of the calibrations")
    sample("calibrations done")
    for k, (method, m, objective) in enumerate(design_sequence(designs)):
        sj.design(jax.random.PRNGKey(k), nominal, m, method=method, objective=objective,
                  restarts=2, steps=10)  # fmt: skip
        if (k + 1) % 10 == 0 and k + 1 < designs:
            sample(f"{k + 1} designs")
        if time.perf_counter() - t0 > budget_s:
            sample(f"budget reached after {k + 1} designs")
            return
    sample("end")


if __name__ == "__main__":
    main()
