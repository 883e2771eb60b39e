"""The process settings every stewart_jax import makes first: float64 throughout
(`jax_enable_x64`), before JAX's CPU backend starts the XLA:CPU scheduler flag, and jaxlib's
CPU LAPACK started without importing `scipy.linalg` (`_lapack_without_scipy_linalg`).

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


def _lapack_without_scipy_linalg() -> bool:
    """Give jaxlib's CPU LAPACK kernels their LAPACK without importing all of `scipy.linalg`.

    jaxlib takes its LAPACK and BLAS routines from scipy's Cython capsules
    (`scipy.linalg.cython_lapack`, `cython_blas`), importing them on the first program that
    holds a LAPACK call (an SVD, QR, eigh, solve). That import runs `scipy.linalg`'s
    `__init__`, 0.3-0.4 s on this project's machines: a third of a warm `calibrate` beyond
    the import (`benchmarks/warm_profile_results.md`). Here the two extension modules are
    loaded directly, jaxlib's kernels initialised from them, and the entries removed from
    `sys.modules` again (jaxlib reads the capsules once; a later `import scipy.linalg` finds
    the loaded modules and works as ever). Anything unexpected (another layout of scipy, a
    jax without the private `initialize_lapack`) leaves it to jaxlib's own import: slower,
    never different. Returns whether the shortcut was taken."""
    import importlib.machinery
    import importlib.util
    import sys

    if "scipy.linalg" in sys.modules:  # already imported: nothing to save
        return False
    loaded = []
    try:
        from jax._src.lax.linalg import initialize_lapack

        folder = os.path.join(importlib.util.find_spec("scipy").submodule_search_locations[0],
                              "linalg")  # fmt: skip
        for name in ("cython_blas", "cython_lapack"):
            path = next(p for suffix in importlib.machinery.EXTENSION_SUFFIXES
                        if os.path.exists(p := os.path.join(folder, name + suffix)))  # fmt: skip
            spec = importlib.util.spec_from_file_location(f"scipy.linalg.{name}", path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[spec.name] = module
            loaded.append(spec.name)
            spec.loader.exec_module(module)
        initialize_lapack()
        return True
    except Exception:  # noqa: BLE001 (an optimisation only: jaxlib imports scipy itself)
        return False
    finally:
        for name in loaded:
            sys.modules.pop(name, None)


LAPACK_SHORTCUT = _lapack_without_scipy_linalg()
