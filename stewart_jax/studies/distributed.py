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

import io as _io
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, PartitionSpec

from ..campaign.io.writing import atomic_write_bytes, atomic_write_text

# A spawned process finds its coordinator, count and rank here (see `launch_local`).
ENV_COORDINATOR = "STEWART_JAX_COORDINATOR"
ENV_PROCESSES = "STEWART_JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "STEWART_JAX_PROCESS_ID"
INITIALIZATION_TIMEOUT_S = 120


def initialize(cluster: bool = False) -> bool:
    """Join the distributed runtime when this process was spawned by `launch_local` (its
    environment says so) or, with `cluster`, as the cluster launcher's environment says
    (SLURM, Open MPI, ...; `jax.distributed.initialize()`). Returns whether it joined. Must
    run before JAX's backends start."""
    coordinator = os.environ.get(ENV_COORDINATOR)
    if coordinator is None and not cluster:
        return False
    # CPU processes exchange results through gloo (JAX's CPU collectives)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator is None:
        jax.distributed.initialize(initialization_timeout=INITIALIZATION_TIMEOUT_S)
    else:
        jax.distributed.initialize(
            coordinator_address=coordinator,
            num_processes=int(os.environ[ENV_PROCESSES]),
            process_id=int(os.environ[ENV_PROCESS_ID]),
            coordinator_bind_address=coordinator,  # loopback only
            initialization_timeout=INITIALIZATION_TIMEOUT_S,
        )
    return True


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _relay(stream, out) -> None:
    """Copy a child's output lines, less the collectives' connection chatter."""
    for line in iter(stream.readline, b""):
        if not line.startswith(b"[Gloo]"):
            out.buffer.write(line)
            out.flush()


def launch_local(argv: list[str], processes: int, timeout_s: float | None = None) -> int:
    """Run `stewart-jax argv` in `processes` processes on this machine, joined on
    127.0.0.1; process 0's output is this one's, the others' errors are shown if they
    fail. Returns the exit status (the first failure's). All are stopped if one fails, on
    timeout or on Ctrl-C."""
    env = dict(os.environ, **{ENV_COORDINATOR: f"127.0.0.1:{_free_port()}",
                              ENV_PROCESSES: str(processes)})  # fmt: skip
    command = [sys.executable, "-m", "stewart_jax", *argv]
    children, logs, relays = [], [], []
    try:
        for rank in range(processes):
            log = tempfile.TemporaryFile()
            logs.append(log)
            child = subprocess.Popen(
                command, env=dict(env, **{ENV_PROCESS_ID: str(rank)}),
                stdout=subprocess.PIPE if rank == 0 else subprocess.DEVNULL,
                stderr=None if rank == 0 else log,
            )  # fmt: skip
            children.append(child)
            if rank == 0:
                t = threading.Thread(target=_relay, args=(child.stdout, sys.stdout), daemon=True)
                t.start()
                relays.append(t)
        status = _wait_all(children, timeout_s)
        for t in relays:
            t.join(timeout=10)
        for rank, (child, log) in enumerate(zip(children, logs)):
            if rank and child.returncode:
                log.seek(0)
                tail = log.read().decode(errors="replace").strip().splitlines()[-5:]
                print(f"process {rank} failed (exit {child.returncode}): " + " / ".join(tail),
                      file=sys.stderr)  # fmt: skip
        return status
    finally:
        for child in children:
            if child.poll() is None:
                child.kill()
                child.wait()
        for log in logs:
            log.close()


def _wait_all(children, timeout_s) -> int:
    """Wait for every child; the first non-zero status stops the others."""
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        codes = [c.poll() for c in children]
        failed = [c for c in codes if c not in (None, 0)]
        if failed or all(c == 0 for c in codes):
            return failed[0] if failed else 0
        if deadline is not None and time.monotonic() > deadline:
            print(f"stopped after {timeout_s:g} s", file=sys.stderr)
            return 124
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
    (`shard_map`, no communication; the other arguments replicated); plain `jit` on one
    device."""
    if devices == 1:
        return jax.jit(fn)
    mesh = Mesh(np.array(jax.local_devices()[:devices]), ("blocks",))

    def sharded(keys, *args):
        specs = (PartitionSpec("blocks"),) + (PartitionSpec(),) * len(args)
        # check_vma=False: the solvers start loops from constants (not device-varying)
        return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec("blocks"),
                             check_vma=False)(keys, *args)  # fmt: skip

    return jax.jit(sharded)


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
        locals_ = np.asarray(multihost_utils.process_allgather(np.array([local])))
        if np.any(locals_ != local):
            raise ValueError(f"every process needs the same local device count, got {locals_}")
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
