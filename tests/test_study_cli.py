"""`stewart-jax study`: the same numbers in 1 and 2 processes (JAX distributed on
127.0.0.1), on 1 and 2 devices, and after an interruption; the files it writes."""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax import platform_study as ps
from stewart_jax.cli import main
from stewart_jax.studies import StudyPoint

ARGS = ["study", "--noise", "V", "--configurations", "8", "10", "--noise-scale", "1", "3",
        "--trials", "40", "--chunk", "8", "--verification-poses", "10", "--seed", "4"]  # fmt: skip
BLOCKS = 5
TIMEOUT_S = 300


def _spawn(out, *extra, env=None):
    return subprocess.Popen(
        [sys.executable, "-m", "stewart_jax", *ARGS, "--output-dir", str(out), *extra],
        env=dict(os.environ, **(env or {})), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip


def _blocks(out):
    return sorted((out / "chunks").glob("block-*.npz")) if (out / "chunks").exists() else []


def _arrays(out):
    data = {}
    for f in _blocks(out):
        with np.load(f) as z:
            data[f.name] = {k: z[k] for k in z.files}
    return data


def _same_arrays(a, b):
    assert sorted(a) == sorted(b)
    for name in a:
        assert sorted(a[name]) == sorted(b[name])
        for k in a[name]:
            assert np.array_equal(a[name][k], b[name][k], equal_nan=True), (name, k)


def _results(out):
    s = json.loads((out / "summary.json").read_text())
    return {k: v for k, v in s.items() if k != "run"}, s["run"]


def _interrupt(out, proc, result):
    """Kill `proc` (SIGKILL) as soon as its first chunk file is on disk (a thread); then
    `result["left"]` is the chunk files it left, or `result["error"]` what went wrong."""
    deadline = time.monotonic() + TIMEOUT_S
    while not _blocks(out):
        if proc.poll() is not None:
            result["error"] = proc.stderr.read().decode()[-2000:]
            return
        if time.monotonic() > deadline:
            result["error"] = "no chunk file in time"
            return
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    result["left"] = len(_blocks(out))


def test_study_is_the_same_in_processes_devices_and_after_an_interruption(tmp_path, capsys):
    a, b, two_processes, two_devices = (tmp_path / n for n in ("a", "b", "procs", "devs"))
    # two processes on 127.0.0.1, and one process with two devices that is killed mid-run
    procs = _spawn(two_processes, "--processes", "2")
    devs = _spawn(two_devices, env={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    killed = {}
    watcher = threading.Thread(target=_interrupt, args=(two_devices, devs, killed))
    watcher.start()
    try:
        assert main(ARGS + ["--output-dir", str(a)]) == 0  # one process, one device
        printed = capsys.readouterr().out
        watcher.join(TIMEOUT_S)
        procs_out, procs_err = procs.communicate(timeout=TIMEOUT_S)
    finally:
        for p in (procs, devs):
            if p.poll() is None:
                p.kill()
            p.communicate()
    assert "error" not in killed, killed.get("error")
    left = killed["left"]
    assert procs.returncode == 0, procs_err.decode()[-2000:]
    results, run = _results(a)
    assert run["processes"] == 1 and run["devices"] == 1 and run["chunks_computed"] == BLOCKS

    # 2 processes: every chunk and every number equal
    _same_arrays(_arrays(a), _arrays(two_processes))
    results2, run2 = _results(two_processes)
    assert results2 == results
    assert run2["processes"] == 2 and run2["devices"] == 2 and run2["distributed"]
    assert "wrote summary.json" in procs_out.decode()

    # interrupted on 2 devices, resumed here on 1: the chunks it wrote are this run's
    assert 0 < left < BLOCKS
    _same_arrays({k: v for k, v in _arrays(a).items() if k in _arrays(two_devices)},
                 _arrays(two_devices))  # fmt: skip
    assert main(ARGS + ["--output-dir", str(two_devices)]) == 0
    assert f"resumed: {left} of {BLOCKS} chunks were on disk" in capsys.readouterr().out
    _same_arrays(_arrays(a), _arrays(two_devices))
    resumed, run3 = _results(two_devices)
    assert resumed == results and run3["chunks_computed"] == BLOCKS - left

    # chunks lost (or never written) are computed again, to the same numbers
    shutil.copytree(a, b)
    for name in ("block-000001.npz", "block-000003.npz", "summary.json"):
        (b / "chunks" / name if name.startswith("block") else b / name).unlink()
    assert main(ARGS + ["--output-dir", str(b)]) == 0
    _same_arrays(_arrays(a), _arrays(b))
    assert _results(b)[0] == results

    # what was written
    assert sorted(p["name"] for p in results["points"]) == sorted(
        f"m={m} noise V x{k}" for m in (8, 10) for k in (1, 3))
    for p in results["points"]:
        assert p["trials"] == 40 and p["valid"] == 40
        st = p["pos_err_mean_m"]
        assert st["p5"] < st["median"] < st["p95"] and st["p5"] < st["mean"] < st["p95"]
    by = {(p["configurations"], p["noise_scale"]): p["pos_err_mean_m"]["mean"]
          for p in results["points"]}  # fmt: skip
    assert by[(8, 3.0)] == pytest.approx(3 * by[(8, 1.0)], rel=0.1)  # error ~ noise
    assert by[(10, 1.0)] < by[(8, 1.0)]
    assert results["campaign"]["fixed_length_m"] == 1.0
    assert results["campaign"]["source"].endswith("the paper's (section 4.2)")
    assert results["figures"] == ["error_vs_configurations.png", "error_vs_noise.png"]
    for f in results["figures"]:
        assert (a / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (a / "summary.md").read_text()
    assert md.count("| 40 / 40 |") == 4 and "![error_vs_noise.png]" in md
    assert "m=10 noise V x3: position error" in printed

    # the numbers are calibrate's on each trial's campaign (same compiled shapes as above)
    study = ps.CalibrationStudy(capacity=10, verification_poses=10)
    points = [StudyPoint.of(m, (2e-4 * k, 2e-5 * k)) for m in (8, 10) for k in (1, 3)]
    key = jax.random.PRNGKey(4)
    trials = ps.calibration_trials(ps.trial_keys(key, 8, 8), sj.zhuang_roth_1993(), points,
                                   study)  # fmt: skip
    block = _arrays(a)["block-000001.npz"]
    assert np.array_equal(np.asarray(trials.pos_err_mean_m), block["pos_err_mean_m"])
    for i in (0, 5):
        truth, m = ps.trial_campaign(key, 8 + i, sj.zhuang_roth_1993(), points[1], study)
        cal = sj.calibrate(sj.zhuang_roth_1993(), m, predict=False)
        x = np.concatenate([np.asarray(cal.geometry.base), np.asarray(cal.geometry.plate)], -1)
        err = np.sqrt(np.mean((x - np.concatenate([truth.base, truth.plate], -1)) ** 2))
        assert block["param_err_rms_m"][i, 1] == pytest.approx(err, rel=1e-9)
