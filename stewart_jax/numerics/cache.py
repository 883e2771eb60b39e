"""JAX's persistent compilation cache for the package's users: the second run of a script or
command loads its compiled computations from disk instead of compiling them again."""

import os
from pathlib import Path

import jax

# The cache's bound on disk. Setting a bound also makes JAX lock the directory (a file lock,
# `filelock`) around every read and write: without it an entry is written in place, and a
# second process (a study's workers, the test suite's) can read an executable half
# written. The least recently used entries go first when the bound is reached.
CACHE_MAX_BYTES = 2 << 30


def use_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache (every compiled computation is kept, however
    fast it compiled) in `path`, default `STEWART_JAX_CACHE_DIR` or the user's cache
    directory (`$XDG_CACHE_HOME/stewart_jax`, `~/.cache/stewart_jax`). The command line does
    this for every command. The directory is bounded (`CACHE_MAX_BYTES`, least recently
    used entries evicted) and locked around each read and write, so processes may share
    it. Returns the directory, or None when `STEWART_JAX_NO_CACHE=1` turns the cache off or
    the directory cannot be created (then it runs without one).

    Conventions:
        - Frame: No frame.
        - Units: No units.
        - Shape: No shape.
        - Paper: No equation (a runtime setting).
    """
    if os.environ.get("STEWART_JAX_NO_CACHE", "") not in ("", "0"):
        return None
    default = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "stewart_jax"
    where = Path(path if path is not None else os.environ.get("STEWART_JAX_CACHE_DIR", default))
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:  # an unwritable home: run without the cache
        return None
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return where


# Compiler options of the programs a command compiles once and runs a few times on small
# data (one calibration's fit, cross-validation, predicted error, the output-error solve):
# LLVM's optimisation passes are most of XLA:CPU's compile time, and at level 0 these
# compile in about 0.6x the time and run in milliseconds still. Batched and long-running
# programs (calibrate_batch, studies, design) keep XLA's default.
ONE_SHOT = {"xla_backend_optimization_level": 0}
