"""Blocks of trials over devices, processes and hosts, written as resumable chunk files.

A study is `n_blocks` blocks of `block` trials; block b holds trials `b block .. (b + 1)
block - 1`, and a trial is a pure function of its key. Each round, every device of every
process computes one block (the same compiled program on the same shape everywhere, so the
numbers are bitwise those of one device), the results are gathered to process 0 with JAX's
collectives (`multihost_utils.process_allgather`; on CPU the gloo backend), and process 0
writes one `.npz` chunk file a block, atomically. A rerun finds the blocks on disk and
computes only the rest: an interrupted study resumes to the same numbers.

Processes join through JAX's distributed runtime (`jax.distributed.initialize`): spawned on
127.0.0.1 by `launch_local` (`stewart-jax study --processes N`), or started by a cluster
launcher (`srun`), whose environment `jax.distributed.initialize()` detects.
"""

import contextlib
import io as _io
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, PartitionSpec

from ..campaign.io.writing import atomic_write_bytes, atomic_write_text
from ..numerics.store import stored_jit

# A spawned process finds its coordinator, count and rank here (see `launch_local`), and
# the file it reports its start's stages to.
ENV_COORDINATOR = "STEWART_JAX_COORDINATOR"
ENV_PROCESSES = "STEWART_JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "STEWART_JAX_PROCESS_ID"
ENV_START_STATUS = "STEWART_JAX_START_STATUS"
START_TIMEOUT_S = 60.0  # a process that has not joined the others by then exits 2
JOINED = "joined"


class StartFailed(Exception):
    """A process could not join the others: `str()` is the one line that says which
    process, at which stage, waiting for what."""


class _Start:
    """The stages of one process's start, each recorded (for a launcher's status file) and
    watched: a process still inside its start after `deadline_s` prints one line naming
    itself, the stage and what it waits for, and exits 2 (from a watchdog thread, since
    the main thread is blocked inside JAX's runtime)."""

    def __init__(self, who: str, deadline_s: float, status_file: str | None):
        self.who, self.deadline_s, self.status_file = who, deadline_s, status_file
        self.stage = "starting"
        self.t0 = time.monotonic()
        self._joined = threading.Event()
        threading.Thread(target=self._watch, daemon=True, name="stewart-jax start").start()

    def enter(self, stage: str) -> None:
        self.stage = stage
        if self.status_file:
            atomic_write_text(Path(self.status_file), stage + "\n")

    def message(self) -> str:
        return (f"{self.who} could not join the study's other processes in "
                f"{self.deadline_s:g} s: {self.stage} (a slow cluster: raise --start-timeout)")

    def joined(self) -> None:
        self._joined.set()
        self.enter(JOINED)

    def _watch(self) -> None:
        if not self._joined.wait(self.deadline_s):
            sys.stderr.write(f"stewart-jax: error: {self.message()}\n")
            sys.stderr.flush()
            os._exit(2)


def initialize(cluster: bool = False, start_timeout_s: float = START_TIMEOUT_S) -> bool:
    """Join the distributed runtime when this process was spawned by `launch_local` (its
    environment says so) or, with `cluster`, as the cluster launcher's environment says
    (SLURM, Open MPI, ...; `jax.distributed.initialize()`). Returns whether it joined. Must
    run before JAX's backends start.

    Joining is three stages, each waiting for the other processes: the coordinator's
    connect, the CPU backend's start (the processes exchange their devices), and a first
    collective over every device (the gloo rendezvous). A process that has not passed all
    three within `start_timeout_s` exits 2 with one line on stderr naming the process, the
    stage and what it waited for; an error JAX raises in a stage becomes `StartFailed`,
    worded the same way."""
    coordinator = os.environ.get(ENV_COORDINATOR)
    if coordinator is None and not cluster:
        return False
    if coordinator is None:
        who, count = "this process", "the other processes"
        where = "the coordinator the cluster launcher's environment names"
    else:
        rank, n = int(os.environ[ENV_PROCESS_ID]), int(os.environ[ENV_PROCESSES])
        who, count = f"process {rank} of {n}", f"the other {n - 1} process(es)"
        where = (f"process 0's coordinator on {coordinator}" if rank else
                 f"{count} to connect to this coordinator on {coordinator}")  # fmt: skip
    start = _Start(who, start_timeout_s, os.environ.get(ENV_START_STATUS))
    # CPU processes exchange results through gloo (JAX's CPU collectives)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # JAX's own connect timeout is ours: its connect may hold the GIL (the watchdog then
    # cannot speak), and its error becomes the same one line
    timeout = max(1, math.ceil(start_timeout_s))
    stages = (
        (f"waiting for {where} (jax.distributed.initialize)", lambda: _connect(coordinator,
                                                                               timeout)),
        (f"waiting for {count} to start their CPU backends (the device exchange)",
         jax.devices),
        (f"waiting for {count} at the first collective over every device (the gloo "
         "rendezvous)", _first_collective),
    )  # fmt: skip
    for stage, run in stages:
        start.enter(stage)
        try:
            run()
        except Exception as e:  # JAX's runtime errors: one line, then exit 2 at the CLI
            start.stage = f"{stage}: {type(e).__name__}: {str(e).splitlines()[0][:200]}"
            raise StartFailed(start.message()) from None
    start.joined()
    return True


def _connect(coordinator: str | None, timeout: int) -> None:
    if coordinator is None:
        jax.distributed.initialize(initialization_timeout=timeout)
    else:
        jax.distributed.initialize(
            coordinator_address=coordinator,
            num_processes=int(os.environ[ENV_PROCESSES]),
            process_id=int(os.environ[ENV_PROCESS_ID]),
            coordinator_bind_address=coordinator,  # loopback only
            initialization_timeout=timeout,
        )


def _first_collective() -> None:
    counts = np.asarray(multihost_utils.process_allgather(np.array([jax.local_device_count()])))
    if np.any(counts != jax.local_device_count()):
        raise ValueError(f"every process needs the same local device count, got {counts.ravel()}")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_HELD = (b"[Gloo]", b"stewart-jax: error:")


def _relay(stream, out, keep: list) -> None:
    """Copy a child's stderr to `out` as it comes (a progress bar's updates have no
    newline), less the collectives' connection chatter; its error lines are kept in
    `keep` instead, for the launcher's one line."""
    pending = b""
    for chunk in iter(lambda: stream.read1(65536), b""):
        pending += chunk
        *lines, pending = pending.split(b"\n")
        for line in lines:
            _relay_line(line + b"\n", out, keep)
        held = any(pending[: len(m)] == m[: len(pending)] for m in _HELD)
        if pending and not held:  # not (the start of) a line that is filtered or kept
            if out is not None:
                out.buffer.write(pending)
                out.flush()
            pending = b""
    if pending:
        _relay_line(pending, out, keep)


def _relay_line(line: bytes, out, keep: list) -> None:
    if line.startswith(b"[Gloo]"):
        return
    text = line.decode(errors="replace").rstrip("\n")
    if text.startswith("stewart-jax: error:") or out is None:
        keep.append(text)
    else:
        out.buffer.write(line)
        out.flush()


def _start_stage(status_dir: Path, rank: int) -> str:
    try:
        return (status_dir / f"process-{rank}").read_text().strip() or "starting"
    except OSError:
        return "starting (importing Python and JAX)"


def launch_local(argv: list[str], processes: int, timeout_s: float | None = None,
                 start_timeout_s: float = START_TIMEOUT_S) -> int:  # fmt: skip
    """Run `stewart-jax argv` in `processes` processes on this machine, joined on
    127.0.0.1, all in one new process group; process 0's output is this one's. Returns the
    exit status: 0, or the first failure's, after every process is ended (the whole group,
    so nothing is left behind): on one's failure, when one has not joined within
    `start_timeout_s` (plus a grace for its own watchdog to speak first), after
    `timeout_s`, and on Ctrl-C. A failure is one line on stderr, the failing process's
    own (`process 1 of 2 could not join ...: waiting for ...`) or the launcher's."""
    env = dict(os.environ, **{ENV_COORDINATOR: f"127.0.0.1:{_free_port()}",
                              ENV_PROCESSES: str(processes)})  # fmt: skip
    command = [sys.executable, "-m", "stewart_jax", *argv]
    children, relays, errors = [], [], [[] for _ in range(processes)]
    status_dir = Path(tempfile.mkdtemp(prefix="stewart-jax-start-"))
    group = None
    # a launcher stopped by SIGTERM or SIGHUP (`timeout`, `kill`, a closed terminal) ends
    # its processes too: the signal exits through the `finally` below
    previous = {sig: signal.signal(sig, _exit_on_signal) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        for rank in range(processes):
            child = subprocess.Popen(
                command, stdin=subprocess.DEVNULL,
                env=dict(env, **{ENV_PROCESS_ID: str(rank),
                                 ENV_START_STATUS: str(status_dir / f"process-{rank}")}),
                stdout=subprocess.PIPE if rank == 0 else subprocess.DEVNULL,
                stderr=subprocess.PIPE, process_group=0 if group is None else group,
            )  # fmt: skip
            group = child.pid if group is None else group
            children.append(child)
            streams = [(child.stderr, sys.stderr if rank == 0 else None, errors[rank])]
            if rank == 0:
                streams.append((child.stdout, sys.stdout, []))
            for args in streams:
                t = threading.Thread(target=_relay, args=args, daemon=True)
                t.start()
                relays.append(t)
        status, line = _wait_all(children, timeout_s, start_timeout_s, status_dir, errors)
        if status:
            _end_group(group, children)
        for t in relays:
            t.join(timeout=10)
        if status:
            rank = next((r for r, c in enumerate(children) if c.returncode == status), None)
            if line is None and rank is not None:
                mine = errors[rank]
                line = mine[-1] if mine else f"stewart-jax: error: process {rank} of " \
                    f"{processes} failed (exit {status})"
            if line:
                print(line, file=sys.stderr)
        return status
    finally:  # also on Ctrl-C and on SIGTERM / SIGHUP
        _end_group(group, children)
        shutil.rmtree(status_dir, ignore_errors=True)
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _exit_on_signal(signum, frame):
    raise SystemExit(128 + signum)


def _end_group(group, children) -> None:
    """SIGKILL the launched process group (the children and anything they started) and
    reap the children."""
    if group is not None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(group, signal.SIGKILL)
    for child in children:
        if child.poll() is None:
            child.kill()
        child.wait()


GRACE_S = 15.0  # the launcher's start deadline: the children's own, plus this


def _wait_all(children, timeout_s, start_timeout_s, status_dir, errors):
    """Wait for every child. Returns `(status, line)`: 0, or the first non-zero exit
    (`line` None: the child's own error line is reported), 2 when a child has not joined
    by `start_timeout_s + GRACE_S` (its watchdog should have spoken: it is wedged), or 124
    after `timeout_s`, with the launcher's line."""
    t0 = time.monotonic()
    while True:
        codes = [c.poll() for c in children]
        failed = [c for c in codes if c not in (None, 0)]
        if failed:
            return failed[0], None
        if all(c == 0 for c in codes):
            return 0, None
        elapsed = time.monotonic() - t0
        if elapsed > start_timeout_s + GRACE_S:
            stages = [_start_stage(status_dir, r) for r in range(len(children))]
            late = [r for r, s in enumerate(stages) if s != JOINED and codes[r] is None]
            if late:
                r = late[0]
                return 2, (f"stewart-jax: error: process {r} of {len(children)} did not join "
                           f"the others in {start_timeout_s:g} s and did not answer: "
                           f"{stages[r]} (a slow cluster: raise --start-timeout)")  # fmt: skip
        if timeout_s is not None and elapsed > timeout_s:
            return 124, f"stewart-jax: error: the study's processes stopped after {timeout_s:g} s"
        time.sleep(0.05)


# --- chunk files ------------------------------------------------------------------------


class BlockStore:
    """The chunk files of one study in `directory`: `study.json` (what the study is: a rerun
    must describe the same study) and `chunks/block-NNNNNN.npz` (one block's arrays)."""

    MANIFEST = "study.json"

    def __init__(self, directory: Path, identity: dict, block: int):
        self.directory = Path(directory)
        self.identity = identity
        self.block = block

    @property
    def chunks(self) -> Path:
        return self.directory / "chunks"

    def path(self, b: int) -> Path:
        return self.chunks / f"block-{b:06d}.npz"

    def mismatch(self) -> str | None:
        """What differs from the study already in the directory (None when it is new or
        the same): the first differing key."""
        f = self.directory / self.MANIFEST
        if not f.exists():
            return None
        try:
            old = json.loads(f.read_text())
        except (OSError, ValueError):
            return f"{f} is not a study manifest"
        mine = {"block": self.block, **self.identity}
        for key in sorted(set(old) | set(mine)):
            if old.get(key) != mine.get(key):
                was, now = (json.dumps(d.get(key))[:60] for d in (old, mine))
                return f"{key}: {was} on disk, {now} now"
        return None

    def open(self) -> None:
        """Create the directory and the manifest (process 0)."""
        self.chunks.mkdir(parents=True, exist_ok=True)
        f = self.directory / self.MANIFEST
        if not f.exists():
            atomic_write_text(f, json.dumps({"block": self.block, **self.identity}, indent=2)
                              + "\n")  # fmt: skip

    def done(self, n_blocks: int, fields: tuple[str, ...]) -> np.ndarray:
        """`(n_blocks,)` whether each block is on disk with every field (files are written
        by rename, so one on disk is whole; an unreadable one is computed again)."""
        out = np.zeros(n_blocks, bool)
        for b in range(n_blocks):
            try:
                with np.load(self.path(b)) as z:
                    out[b] = set(fields) <= set(z.files)
            except (OSError, ValueError, EOFError):
                pass
        return out

    def write(self, b: int, arrays: dict) -> None:
        buf = _io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(self.path(b), buf.getvalue())

    def load(self, n_blocks: int, trials: int) -> dict:
        """The first `trials` trials of blocks 0 .. n_blocks - 1, field by field."""
        parts = []
        for b in range(n_blocks):
            with np.load(self.path(b)) as z:
                parts.append({k: z[k] for k in z.files})
        return {k: np.concatenate([p[k] for p in parts])[:trials] for k in parts[0]}


# --- blocks over devices and processes --------------------------------------------------


def block_function(fn: Callable, devices: int) -> Callable:
    """`fn(keys (block, 2), *args) -> pytree (block, ...)` jitted for `devices` local
    devices at once: keys `(devices block, 2)`, each device computing its own block
    (`over_devices`). On one device, or CPU devices in turn, it is a stored program
    (`stored_jit`: a later process loads it instead of tracing it), so `fn` is a
    module-level function or a partial of one with keywords; sharded over several
    accelerators it is traced (the shardings are not in the store's key)."""
    if devices == 1:
        return stored_jit(fn)
    return over_devices(fn, Mesh(np.array(jax.local_devices()[:devices]), ("blocks",)),
                        stored=True)  # fmt: skip


def over_devices(fn: Callable, mesh: Mesh, stored: bool = False, own: bool = False) -> Callable:
    """`fn(keys, *args)` jitted over the devices of `mesh` (one axis): the leading axis of
    `keys` and of every output split over them, the other arguments replicated, no
    communication (`shard_map`). When every device is a CPU device of this process, they
    compute their slices one after another instead (`one_device_at_a_time`), each slice
    through the store when `stored` (`block_function`), or, with `own`, through `fn` as it
    is: `fn` calls its own top-level program, so each slice runs the program (and its
    compiler options) that one device runs, not a second jit around it."""
    here = jax.process_index()
    if all(d.platform == "cpu" and d.process_index == here for d in mesh.devices.flat):
        program = fn if own else (stored_jit if stored else jax.jit)(fn)
        return one_device_at_a_time(program, mesh.devices.size)
    axis = PartitionSpec(mesh.axis_names[0])

    def sharded(keys, *args):
        specs = (axis,) + (PartitionSpec(),) * len(args)
        # check_vma=False: the solvers start loops from constants (not device-varying)
        return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=axis,
                             check_vma=False)(keys, *args)  # fmt: skip

    return jax.jit(sharded)


def one_device_at_a_time(jitted: Callable, devices: int) -> Callable:
    """`jitted(keys, *args)` over `devices` equal slices of `keys`, one slice after the
    other, outputs concatenated: what `shard_map` over `devices` CPU devices computes,
    bitwise (the same program on each slice), without running them at once.

    Why: jaxlib's CPU LAPACK kernels (SVD, eigh, solves) split a batched call over XLA's
    intra-op thread pool (`ParallelBatchMap`) and block the calling pool thread until the
    parts are done. That pool has one thread a core; when every thread runs a device's
    program and each reaches a batched LAPACK call at once, each waits for parts queued
    behind the others, for ever. Seen here as a two-process study of two CPU devices each,
    on 2 cores, hung in its first round: both device threads of one process inside
    `lapack_dgesdd_ffi` -> `ParallelBatchMap` -> `BlockingCounter::Wait`, the other process
    in the round's allgather waiting for it. CPU devices of one process share that pool
    (they are slices of one machine, `--xla_force_host_platform_device_count`), so in turn
    they lose only the overlap of their programs' serial parts."""

    def run(keys, *args):
        outs = []
        for part in jnp.split(keys, devices):
            outs.append(jax.block_until_ready(jitted(part, *args)))
        return jax.tree.map(lambda *a: jnp.concatenate(a), *outs)

    return run


def run_blocks(
    compute: Callable[[list[int]], dict],
    n_blocks: int,
    store: BlockStore | None,
    fields: tuple[str, ...],
    *,
    done: np.ndarray | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Compute the blocks not yet in `store` and write them (process 0); every process
    runs this with the same arguments. `compute(ids)` returns the arrays of the blocks
    `ids` (one per local device) as `{field: (k, block, ...)}`. `done`: process 0's
    `store.done(...)` when already read. `progress(blocks)` is called on process 0 after
    each round. Returns `{"blocks_on_disk", "blocks_computed", "rounds"}` and,
    without a store, `"results"`: the computed blocks' arrays, concatenated in block order
    (process 0)."""
    rank, processes = jax.process_index(), jax.process_count()
    local = jax.local_device_count()
    if done is None:
        done = np.zeros(n_blocks, bool)
        if store is not None and rank == 0:
            done = store.done(n_blocks, fields)
    if processes > 1:
        done = np.asarray(multihost_utils.broadcast_one_to_all(done))
    todo = [int(b) for b in np.flatnonzero(~done)]
    width = local * processes
    rounds = -(-len(todo) // width)
    kept, seconds = {}, []
    for r in range(rounds):
        t0 = time.perf_counter()
        ids = todo[r * width : (r + 1) * width]
        mine = ids[rank * local : (rank + 1) * local]
        mine = (mine + [ids[-1]] * local)[:local]  # a short last round repeats a block
        out = compute(mine)
        if processes > 1:
            out = multihost_utils.process_allgather(out)  # (processes, local, block, ...)
            out = {k: np.asarray(v).reshape((width,) + v.shape[2:]) for k, v in out.items()}
        if rank == 0:
            for j, b in enumerate(ids):
                arrays = {k: np.asarray(v[j]) for k, v in out.items()}
                if store is None:
                    kept[b] = arrays
                else:
                    store.write(b, arrays)
            if progress is not None:
                progress(len(ids))
        seconds.append((len(ids), time.perf_counter() - t0))
    info = {"blocks_on_disk": int(done.sum()), "blocks_computed": len(todo), "rounds": rounds,
            "round_s": seconds}  # fmt: skip
    if store is None and rank == 0 and kept:
        info["results"] = {k: np.concatenate([kept[b][k] for b in sorted(kept)])
                           for k in kept[min(kept)]}  # fmt: skip
    return info
