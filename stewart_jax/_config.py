"""The process settings every stewart_jax import makes first: float64 throughout
(`jax_enable_x64`) and, before JAX's CPU backend starts, the XLA:CPU scheduler flag.

Importing it before JAX's CPU backend starts also turns off XLA:CPU's concurrency-optimised
scheduler (`XLA_FLAGS`, unless the flag is already set). The reason is one jaxlib 0.10 bug,
seen three ways here: its CPU LAPACK kernels (SVD, eigh, solves) split a batched call over
XLA's intra-op thread pool (`ParallelBatchMap`) and block the calling pool thread until the
parts are done; the pool has one thread a core, so when every thread enters such a call at
once, each waits for parts queued behind the others, for ever (every thread idle, the result
never ready). The concurrency-optimised scheduler runs independent LAPACK calls of one
program at once: vmapped batches of the identification (calibrate_batch, 64 data sets and
more) and of the design's robust slacks stalled. Two CPU devices of one process running
their programs at once did the same to a study (a two-process study of two devices each,
seen in gdb: both pool threads in `lapack_dgesdd_ffi` -> `ParallelBatchMap`); a process's
CPU devices now run their blocks one after another (`studies.distributed`).
"""

import os

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
_XLA_FLAGS = os.environ.get("XLA_FLAGS", "")
if _FLAG not in _XLA_FLAGS:
    os.environ["XLA_FLAGS"] = f"{_XLA_FLAGS} {_FLAG}=false".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
