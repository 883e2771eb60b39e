"""What every benchmark module shares: timing a call, a row's spread, the checkout and
machine a run is measured on, and the README's quick-start."""

import os
import platform
import subprocess
import time
from pathlib import Path

import jax

HERE = Path(__file__).parent


def best_time(fn, repeats=3, spread=None):
    """(compile seconds, best steady-state seconds) of fn(), results blocked on; `spread`
    (a list) receives every repeat's time."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    if spread is not None:
        spread.extend(times)
    return max(first - min(times), 0.0), min(times)


def loop_time(fn, items):
    t0 = time.perf_counter()
    for item in items:
        fn(item)
    return (time.perf_counter() - t0) / len(items)


def wall(cmd, cwd, env, repeats=1):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=cwd, env=env, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return times


def spread_row(row, times, baselines, compile_s, count=1, **extra):
    best = min(times)
    return {"row": row, "project_s": best, "project_per_s": count / best,
            "compile_s": compile_s, "spread_s": [best, max(times)], "baselines": baselines,
            **extra}  # fmt: skip


def readme_quickstart():
    text = (HERE.parent / "README.md").read_text()
    start = text.index("## Python quick-start")
    block = text[start:].split("```python\n", 1)[1].split("```", 1)[0]
    return block


def commit() -> str:
    """The checkout's commit (with "+dirty" for uncommitted changes), or "unknown"."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE.parent,
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=HERE.parent, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def run_meta(q):
    return {
        "date": time.strftime("%Y-%m-%d"),
        "commit": commit(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0].device_kind),
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "quick": q,
    }


def fmt(seconds):
    return f"{seconds * 1e3:.3g} ms" if seconds < 1 else f"{seconds:.3g} s"
