"""One BLAS thread for a stretch of work (`one_blas_thread`).

numpy's and scipy's OpenBLAS keep a thread per core that spins between calls. A
calibration's host work is on small matrices (at most a few thousand by a hundred), where a
second BLAS thread gains nothing, and where XLA computes beside it (the output-error fit's
folds run while the host checks the fit) the spinning threads take the cores XLA computes
on: the command line runs every command with one BLAS thread, and the output-error fit its
overlapped stretch."""

import functools

import threadpoolctl


@functools.cache
def _controller() -> threadpoolctl.ThreadpoolController:
    return threadpoolctl.ThreadpoolController()  # (the BLAS libraries loaded now: numpy's,
    # and scipy's, which `_config` loads for jaxlib's LAPACK kernels)


def one_blas_thread():
    """A context manager: the BLAS libraries on one thread inside it, as they were after
    (threadpoolctl's limit, which is the process's: other threads' BLAS calls meanwhile
    take one thread too)."""
    return _controller().limit(limits=1, user_api="blas")
