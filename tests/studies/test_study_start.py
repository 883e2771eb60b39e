"""A multi-process study's start never hangs: a process that cannot join the others exits 2
within its deadline with one line naming the process, the stage and what it waited for; the
launcher then ends every process it started and writes nothing."""

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from stewart_jax.studies import distributed

ARGS = ["study", "--noise", "V", "--configurations", "8", "--trials", "8", "--chunk", "8",
        "--verification-poses", "4"]  # fmt: skip
DEADLINE_S = 6


def _one_line(stderr: bytes) -> str:
    lines = [ln for ln in stderr.decode().splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize("rank", [pytest.param(0, marks=pytest.mark.slow), 1])
def test_a_process_whose_peer_never_comes_fails_in_one_line(tmp_path, rank):
    """One of two processes started (as the launcher starts them), the other never comes."""
    env = dict(os.environ, **{
        distributed.ENV_COORDINATOR: f"127.0.0.1:{distributed._free_port()}",
        distributed.ENV_PROCESSES: "2", distributed.ENV_PROCESS_ID: str(rank),
    })  # fmt: skip
    out = tmp_path / "study"
    t0 = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "stewart_jax", *ARGS, "--output-dir", str(out),
                          "--start-timeout", str(DEADLINE_S)], env=env, capture_output=True,
                         timeout=120)  # fmt: skip
    elapsed = time.monotonic() - t0
    assert run.returncode == 2
    line = _one_line(run.stderr)
    assert line.startswith(f"stewart-jax: error: process {rank} of 2 could not join")
    assert f"in {DEADLINE_S} s: waiting for" in line and "--start-timeout" in line
    assert ("the other 1 process(es) to connect" if rank == 0 else "process 0's coordinator") \
        in line
    assert DEADLINE_S < elapsed < DEADLINE_S + 60  # the import, then the deadline
    assert not out.exists() and run.stdout == b""


@pytest.mark.slow
def test_a_cluster_task_whose_peer_never_comes_fails_in_one_line(tmp_path):
    """`--cluster` under SLURM's environment for two tasks, only one of them started."""
    env = dict(os.environ, SLURM_JOB_ID=str(4000 + os.getpid() % 90), SLURM_NTASKS="2",
               SLURM_PROCID="1", SLURM_LOCALID="1", SLURM_STEP_NODELIST="localhost",
               SLURM_NODELIST="localhost")  # fmt: skip
    out = tmp_path / "study"
    run = subprocess.run([sys.executable, "-m", "stewart_jax", *ARGS, "--output-dir", str(out),
                          "--cluster", "--start-timeout", str(DEADLINE_S)], env=env,
                         capture_output=True, timeout=120)  # fmt: skip
    assert run.returncode == 2
    line = _one_line(run.stderr)
    assert line.startswith("stewart-jax: error: this process could not join")
    assert f"in {DEADLINE_S} s: waiting for the coordinator the cluster launcher" in line
    assert not out.exists()


def _children(launcher: subprocess.Popen, count: int, timeout_s: float = 60):
    """The launcher's `count` children as `{rank: psutil.Process}`, once they are there."""
    parent, t0 = psutil.Process(launcher.pid), time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        found = {}
        for child in parent.children():
            try:
                found[int(child.environ()[distributed.ENV_PROCESS_ID])] = child
            except (psutil.Error, KeyError):
                pass
        if len(found) == count:
            return found
        time.sleep(0.01)
    raise AssertionError("the launcher did not start its processes")


@pytest.mark.slow
@pytest.mark.parametrize("stopped", [(1,), (0, 1)], ids=["one stopped", "all stopped"])
def test_the_launcher_ends_every_process_when_one_cannot_join(tmp_path, stopped):
    """`--processes 2` with process 1 (or both) stopped (SIGSTOP) as soon as it starts: a
    process that cannot run at all. With one stopped, process 0's own deadline speaks;
    with both, neither can, and the launcher's does (its deadline plus a grace)."""
    out = tmp_path / "study"
    t0 = time.monotonic()
    launcher = subprocess.Popen(
        [sys.executable, "-m", "stewart_jax", *ARGS, "--output-dir", str(out), "--processes",
         "2", "--start-timeout", str(DEADLINE_S)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    try:
        children = _children(launcher, 2)
        for rank in stopped:
            children[rank].send_signal(signal.SIGSTOP)
        stdout, stderr = launcher.communicate(timeout=180)
    finally:
        if launcher.poll() is None:  # a hung launcher: fail, never wait
            os.killpg(launcher.pid, signal.SIGKILL)
    elapsed = time.monotonic() - t0
    assert launcher.returncode == 2
    line = _one_line(stderr)
    if stopped == (1,):
        assert line.startswith("stewart-jax: error: process 0 of 2 could not join the study's "
                               f"other processes in {DEADLINE_S} s: waiting for the other 1 "
                               "process(es)")  # fmt: skip
        assert elapsed < DEADLINE_S + 60
    else:
        assert line.startswith("stewart-jax: error: process 0 of 2 did not join the others in "
                               f"{DEADLINE_S} s and did not answer: ")  # fmt: skip
        assert DEADLINE_S + distributed.GRACE_S < elapsed < DEADLINE_S + distributed.GRACE_S + 60
    # every process it started is gone (killed and reaped), nothing was written
    for child in children.values():
        assert not psutil.pid_exists(child.pid) or child.status() == psutil.STATUS_ZOMBIE
    with pytest.raises(ProcessLookupError):
        os.killpg(children[0].pid, 0)  # the children's process group is empty
    assert not out.exists() and b"wrote" not in stdout


@pytest.mark.slow
def test_a_launcher_stopped_by_sigterm_ends_its_processes(tmp_path):
    """`timeout`, `kill` or a closed terminal stop the launcher: its processes go with it."""
    launcher = subprocess.Popen(
        [sys.executable, "-m", "stewart_jax", *ARGS, "--output-dir", str(tmp_path / "study"),
         "--processes", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    try:
        children = _children(launcher, 2)
        launcher.send_signal(signal.SIGTERM)
        launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
    assert launcher.returncode == 128 + signal.SIGTERM
    for child in children.values():
        assert not psutil.pid_exists(child.pid) or child.status() == psutil.STATUS_ZOMBIE
