"""The launch soak: `stewart-jax study --processes 2` (two processes of two CPU devices each,
on 127.0.0.1, one round of the study) started again and again, each beside a concurrent
one-process study (the multi-process test's), as in the test that hung. Per start: the
exit status, the wall time, the start time (until both processes had joined), the one-line
reason of a failure, and the processes left behind after the launcher returned.

    python -m benchmarks --launch-soak [--quick]     # 50 starts (--quick: 5)
"""

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

# one round: a chunk of 8 trials on each of the 4 devices (2 processes x 2 devices)
STUDY = ["study", "--noise", "V", "--configurations", "8", "--trials", "32", "--chunk", "8",
         "--verification-poses", "10", "--seed", "4"]  # fmt: skip
# beside it, the multi-process test's own one-process study, again and again
BESIDE = ["study", "--noise", "V", "--configurations", "8", "10", "--noise-scale", "1", "3",
          "--trials", "40", "--chunk", "8", "--verification-poses", "10"]  # fmt: skip
TIMEOUT_S = 300  # a start that takes longer is a hang
FAST_COMPILE = "--xla_backend_optimization_level=0"  # as the test suite compiles


def _joined_at(tmp: Path, t0: float, seen: dict) -> None:
    """Record when each process's start status first reads `joined` (the launcher's
    status files are in its TMPDIR, `tmp`)."""
    for f in tmp.glob("stewart-jax-start-*/process-*"):
        if f.name not in seen:
            try:
                if f.read_text().strip() == "joined":
                    seen[f.name] = time.monotonic() - t0
            except OSError:
                pass


def _left_behind(marker: str) -> list[int]:
    out = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            if marker in " ".join(p.info["cmdline"] or []):
                out.append(p.info["pid"])
        except psutil.Error:
            pass
    return out


def launch_soak(starts: int = 50) -> dict:
    env_base = dict(os.environ)
    env_base.pop("STEWART_JAX_NO_CACHE", None)  # the starts load their compiled programs
    runs = []
    with tempfile.TemporaryDirectory(prefix="launch-soak-") as root:
        root = Path(root)
        cache = root / "cache"
        env_base["STEWART_JAX_CACHE_DIR"] = str(cache)
        beside = None
        for i in range(starts):
            if beside is None or beside.poll() is not None:  # the concurrent study, again
                side = root / f"beside-{i}"
                beside = subprocess.Popen(
                    [sys.executable, "-m", "stewart_jax", *BESIDE, "--seed", str(100 + i),
                     "--output-dir", str(side)],
                    env=dict(os.environ, STEWART_JAX_NO_CACHE="1",
                             XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}"),
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL, start_new_session=True,
                )  # fmt: skip
            out, tmp = root / f"start-{i}", root / f"tmp-{i}"
            tmp.mkdir()
            flags = (f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE} "
                     "--xla_force_host_platform_device_count=2")
            env = dict(env_base, TMPDIR=str(tmp), XLA_FLAGS=flags.strip())
            t0, seen = time.monotonic(), {}
            launcher = subprocess.Popen(
                [sys.executable, "-m", "stewart_jax", *STUDY, "--output-dir", str(out),
                 "--processes", "2"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                start_new_session=True,
            )  # fmt: skip
            while launcher.poll() is None and time.monotonic() - t0 < TIMEOUT_S:
                _joined_at(tmp, t0, seen)
                time.sleep(0.05)
            hung = launcher.poll() is None
            if hung:
                os.killpg(launcher.pid, 9)
            stdout, stderr = launcher.communicate()
            wall = time.monotonic() - t0
            time.sleep(0.5)
            left = _left_behind(str(out))
            lines = [ln for ln in stderr.decode(errors="replace").splitlines() if ln.strip()]
            runs.append({
                "start": i, "status": "hung" if hung else launcher.returncode,
                "wall_s": wall, "start_s": max(seen.values()) if len(seen) == 2 else None,
                "reason": lines[-1] if launcher.returncode else None,
                "left_behind": len(left),
                "summary": (out / "summary.json").exists(),
            })  # fmt: skip
            print(json.dumps(runs[-1]), flush=True)
            for pid in left:  # never let one start's leftovers disturb the next
                try:
                    psutil.Process(pid).kill()
                except psutil.Error:
                    pass
            shutil.rmtree(out, ignore_errors=True)
        if beside.poll() is None:
            os.killpg(beside.pid, 9)
            beside.wait()
    starts_s = [r["start_s"] for r in runs if r["start_s"] is not None]
    return {
        "row": f"launch soak: study --processes 2 (2 CPU devices each) started {starts} times "
               "beside a one-process study",
        "starts": starts,
        "finished": sum(r["status"] == 0 for r in runs),
        "hangs": sum(r["status"] == "hung" for r in runs),
        "failures": [{"start": r["start"], "status": r["status"], "reason": r["reason"]}
                     for r in runs if r["status"] not in (0, "hung")],
        "left_behind": sum(r["left_behind"] for r in runs),
        "start_s_median": statistics.median(starts_s) if starts_s else None,
        "start_s_max": max(starts_s) if starts_s else None,
        "wall_s_median": statistics.median(r["wall_s"] for r in runs),
        "wall_s_max": max(r["wall_s"] for r in runs),
        "runs": runs,
    }  # fmt: skip
