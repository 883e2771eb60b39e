"""`stewart-jax study`: the same numbers in 1 process on 1 device and in 2 processes
(JAX distributed on 127.0.0.1) of 2 devices each, and after an interruption; the files it
writes; the numbers are `calibrate`'s."""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import child_xla_flags

import stewart_jax as sj
from stewart_jax.cli import main
from stewart_jax.studies import platform_trials as ps
from stewart_jax.studies.distributed import BlockStore
from stewart_jax.studies.paper_trials import StudyPoint

pytestmark = pytest.mark.slow  # the full suite only (python -m pytest)

ARGS = ["study", "--noise", "V", "--configurations", "8", "10", "--noise-scale", "1", "3",
        "--trials", "40", "--chunk", "8", "--verification-poses", "10", "--seed", "4"]  # fmt: skip
BLOCKS = 5
TIMEOUT_S = 300


def _spawn(out, *extra, env=None):
    return subprocess.Popen(
        [sys.executable, "-m", "stewart_jax", *ARGS, "--output-dir", str(out), *extra],
        env=dict(os.environ, **(env or {})), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group: a hung run is killed whole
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


class _Interrupted(BaseException):
    pass


def test_study_is_the_same_in_processes_devices_and_after_an_interruption(
    tmp_path, capsys, monkeypatch
):
    a, b, procs_dir, cut = (tmp_path / n for n in ("a", "b", "procs", "cut"))
    # two processes on 127.0.0.1 with two devices each (shard_map inside each process)
    flags = child_xla_flags("--xla_force_host_platform_device_count=2")
    procs = _spawn(procs_dir, "--processes", "2", env={"XLA_FLAGS": flags})
    try:
        assert main(ARGS + ["--output-dir", str(a)]) == 0  # one process, one device
        printed = capsys.readouterr().out

        # interrupted after its second chunk file (as by Ctrl-C), then resumed
        write = BlockStore.write
        calls = []

        def write_then_stop(self, block, arrays):
            write(self, block, arrays)
            calls.append(block)
            if len(calls) == 2:
                raise _Interrupted

        monkeypatch.setattr(BlockStore, "write", write_then_stop)
        with pytest.raises(_Interrupted):
            main(ARGS + ["--output-dir", str(cut)])
        monkeypatch.undo()
        assert len(_blocks(cut)) == 2 and not (cut / "summary.json").exists()
        assert main(ARGS + ["--output-dir", str(cut)]) == 0
        assert f"resumed: 2 of {BLOCKS} chunks were on disk" in capsys.readouterr().out
        procs_out, procs_err = procs.communicate(timeout=TIMEOUT_S)
    finally:
        # the launcher and the processes it started (a killed launcher would leave them
        # holding the pipes, and this test waiting on them for ever)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(procs.pid, signal.SIGKILL)
        procs.communicate()
    assert procs.returncode == 0, procs_err.decode()[-2000:]
    results, run = _results(a)
    assert run["processes"] == 1 and run["devices"] == 1 and run["chunks_computed"] == BLOCKS

    # 2 processes x 2 devices: every chunk and every number equal
    _same_arrays(_arrays(a), _arrays(procs_dir))
    results2, run2 = _results(procs_dir)
    assert results2 == results
    assert run2["processes"] == 2 and run2["devices"] == 4 and run2["local_devices"] == 2
    assert run2["distributed"] and "wrote summary.json" in procs_out.decode()

    # the interrupted run, resumed: the same chunks and numbers
    _same_arrays(_arrays(a), _arrays(cut))
    resumed, run3 = _results(cut)
    assert resumed == results and run3["chunks_computed"] == BLOCKS - 2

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
