"""The rows a user waits for in a fresh process: the README's quick-start and a design from
an empty and a warm compilation cache, a calibration's cold start, the README's test
command."""

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.timing import HERE, readme_quickstart, spread_row, wall


def fresh_process_rows(quick=False):
    """The README's Python quick-start and `stewart-jax design --configurations 18`, each in
    a fresh process: the first run (empty persistent compilation cache, which it fills) and
    a later run (warm cache)."""
    exe = shutil.which("stewart-jax") or str(Path(sys.executable).with_name("stewart-jax"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "quick.py").write_text(readme_quickstart())
        env = dict(os.environ, STEWART_JAX_CACHE_DIR=str(tmp / "cache"))
        for row, cmd, target in (
            ("README Python quick-start, fresh process, empty cache", [sys.executable, "quick.py"],
             15),
            ("stewart-jax design --configurations 18, fresh process, empty cache",
             [exe, "design", "--configurations", "18", "--output", "plan.csv"], 30),
        ):  # fmt: skip
            shutil.rmtree(tmp / "cache", ignore_errors=True)
            cold = wall(cmd, tmp, env)
            slow = target >= 30
            warm = [] if slow and quick else wall(cmd, tmp, env, repeats=1 if slow else 2)
            base = {"same, warm compilation cache": min(warm)} if warm else {}
            rows.append(spread_row(row, cold, base, 0.0, target_s=target))
    return rows


def suite_row():
    """The README's test command (pytest part), wall time on this machine."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"],
                   cwd=HERE.parent, check=True, capture_output=True)  # fmt: skip
    wall = time.perf_counter() - t0
    return spread_row("README test command (python -m pytest)", [wall], {}, 0.0,
                       target_s=360)


# --- cold start -------------------------------------------------------------------------


def cold_start_row():
    exe = shutil.which("stewart-jax") or str(Path(sys.executable).with_name("stewart-jax"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, STEWART_JAX_CACHE_DIR=str(tmp / "cache"))
        subprocess.run([exe, "simulate", "--output-dir", str(tmp / "d"), "--noise", "V"],
                       env=env, check=True, capture_output=True)  # fmt: skip
        args = [exe, "calibrate", "--nominal", str(tmp / "d" / "nominal.json"),
                "--measurements", str(tmp / "d" / "measurements.csv"),
                "--output", str(tmp / "out.json")]  # fmt: skip
        shutil.rmtree(tmp / "cache", ignore_errors=True)

        def run(extra_env):
            t0 = time.perf_counter()
            subprocess.run(args, env=dict(env, **extra_env), check=True, capture_output=True)
            return time.perf_counter() - t0

        no_cache = run({"STEWART_JAX_NO_CACHE": "1"})
        cold = run({})
        warm = [run({}) for _ in range(3)]
    return spread_row("cold start: stewart-jax calibrate, 108 rows, fresh process, warm cache",
                       warm, {"same, compilation cache off": no_cache, "same, empty cache": cold},
                       cold - min(warm), target_s=2.0, target_no_cache_s=4.0)  # fmt: skip
