"""The compiler options of the programs a command runs a few times (`numerics.cache`)."""

import os
import subprocess
import sys

import jaxlib

from stewart_jax.numerics import cache

CLASSIC = {"xla_cpu_use_fusion_emitters": False}


def test_the_classic_emitters_only_from_the_jaxlib_releases_they_were_checked_in():
    for version in ("0.7.0", "0.9.0.1", "0.10.2"):
        assert cache.classic_emitters(version) == CLASSIC, version
    # XLA removed the option later: a program compiled with an option XLA does not know fails
    for version in ("0.6.2", "0.10.3", "0.11.0", "1.0.0", "dev", ""):
        assert cache.classic_emitters(version) == {}, version
    assert cache.FEW_RUNS == cache.classic_emitters(jaxlib.__version__)
    assert cache.ONE_SHOT == {"xla_backend_optimization_level": 0, **cache.FEW_RUNS}


def test_a_one_shot_program_compiles_with_the_users_flags():
    """A fresh process with no XLA_FLAGS of the suite's: the options of `ONE_SHOT` are ones
    this jaxlib knows (an unknown one fails the compile), and the program computes."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    code = ("import jax, jax.numpy as jnp\n"
            "from stewart_jax.numerics.cache import ONE_SHOT\n"
            "f = jax.jit(lambda x: jnp.sin(x) * 2, compiler_options=ONE_SHOT)\n"
            "print(repr(float(f(1.0))), ONE_SHOT)")  # fmt: skip
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert abs(float(run.stdout.split()[0]) - 2 * 0.8414709848078965) < 1e-15


def test_lapack_starts_without_importing_scipy_linalg_and_scipy_still_works():
    """`_config`'s shortcut: jaxlib's CPU LAPACK gets its routines from the two extension
    modules alone (a fresh process: no `scipy.linalg` import for an SVD), and a later
    `import scipy.linalg` is the usual module, its capsules and routines included. The
    shortcut uses jax's private `initialize_lapack`: on a jax without it the first check
    fails, on purpose (the 0.3-0.4 s are back; see `_config.py`)."""
    code = (
        "import sys\n"
        "import numpy as np, jax.numpy as jnp\n"
        "import stewart_jax._config as c\n"
        "a = np.arange(12.0).reshape(4, 3) ** 1.5\n"
        "s = np.asarray(jnp.linalg.svd(jnp.asarray(a), compute_uv=False))\n"
        "q = np.asarray(jnp.linalg.eigh(jnp.asarray(a.T @ a))[0])\n"
        "before = 'scipy.linalg' in sys.modules\n"
        "import scipy.linalg\n"
        "lu, piv = scipy.linalg.lu_factor(a.T @ a + np.eye(3))\n"  # scipy's own Cython
        "ok = (np.allclose(s, scipy.linalg.svdvals(a), rtol=1e-13)\n"
        "      and np.allclose(q, np.linalg.eigvalsh(a.T @ a), rtol=1e-12)\n"
        "      and np.allclose(scipy.linalg.lu_solve((lu, piv), np.ones(3)),\n"
        "                      np.linalg.solve(a.T @ a + np.eye(3), np.ones(3)))\n"
        "      and 'dgesdd' in scipy.linalg.cython_lapack.__pyx_capi__)\n"
        "print(c.LAPACK_SHORTCUT, before, ok)\n"
    )  # fmt: skip
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split() == ["True", "False", "True"], run.stdout
