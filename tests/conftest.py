import os
import shutil
import tempfile

# The suite compiles far more than it computes (most programs run a few times on small
# data), and LLVM's optimisation passes are most of XLA:CPU's compile time: at level 0 a
# study trial compiles in 10 s instead of 16 s and runs 1.4x slower. Subprocesses inherit
# the flag (tests that set XLA_FLAGS for a child append to it), so runs compared bitwise are
# compiled alike. Users' programs keep XLA's default level.
_FAST_COMPILE = "--xla_backend_optimization_level=0"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):  # unless set
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE}".strip()

import jax  # noqa: E402


def child_xla_flags(*extra: str) -> str:
    """`XLA_FLAGS` for a child process: this one's (the fast-compile level), less the
    scheduler flag that importing stewart_jax added here (the child's import decides it for
    its own device count), plus `extra`."""
    mine = [f for f in os.environ.get("XLA_FLAGS", "").split()
            if "concurrency_optimized_scheduler" not in f]  # fmt: skip
    return " ".join(mine + list(extra))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import stewart_jax as sj  # noqa: E402
from stewart_jax.numerics.cache import CACHE_MAX_BYTES, machine_key, user_cache_root  # noqa: E402

# One persistent compilation cache for the whole run, kept between runs on this machine:
# the controller picks the directory, and its xdist workers and every subprocess a test
# starts (CLI runs, notebooks, the documented examples) inherit it through the environment,
# so a program compiled by one test is loaded by the next test, module or process that
# builds it, and by the next run of the suite (CI after a developer's run is warm). The
# directory is `<user cache>/stewart_jax/suite/<machine key>` (`XDG_CACHE_HOME`, else
# `~/.cache`; the key names the JAX version and the processor's features, so another JAX or
# another CPU finds an empty directory: a miss, never a program built for other
# instructions). The store's entries are keyed by the package's source too, and both are
# bounded (least recently used evicted). `STEWART_JAX_SUITE_COLD=1`: a fresh directory,
# removed when the run ends (the cold suite of `python -m benchmarks --suite`). The cache
# is the CLI's own (`use_compilation_cache`: locked around each read and write, so two
# workers never read an entry half written). A developer's own cache is not touched. Tests
# of the cache itself set their own.
_SUITE_CACHE = "STEWART_JAX_SUITE_CACHE"
_MADE_HERE = False  # a fresh directory of this run's controller, removed at its end
if _SUITE_CACHE not in os.environ:  # the controller (or a plain run)
    if os.environ.get("STEWART_JAX_SUITE_COLD", "") not in ("", "0"):
        os.environ[_SUITE_CACHE] = tempfile.mkdtemp(prefix="stewart_jax_suite_cache_")
        _MADE_HERE = True
    else:
        os.environ[_SUITE_CACHE] = str(user_cache_root() / "suite" / machine_key())
os.environ["STEWART_JAX_CACHE_DIR"] = os.environ[_SUITE_CACHE]
os.environ.pop("STEWART_JAX_NO_CACHE", None)
if sj.use_compilation_cache() is None:  # an unwritable cache home: a fresh directory
    os.environ[_SUITE_CACHE] = os.environ["STEWART_JAX_CACHE_DIR"] = tempfile.mkdtemp(
        prefix="stewart_jax_suite_cache_")  # fmt: skip
    _MADE_HERE = True
    sj.use_compilation_cache()
# the same settings for children that never call it (Python blocks, notebook kernels)
os.environ.update(JAX_COMPILATION_CACHE_DIR=os.environ[_SUITE_CACHE],
                  JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                  JAX_COMPILATION_CACHE_MAX_SIZE=str(CACHE_MAX_BYTES))  # fmt: skip


def pytest_sessionfinish(session):
    if _MADE_HERE:  # the controller, once its workers are done
        shutil.rmtree(os.environ[_SUITE_CACHE], ignore_errors=True)


# The compile ledger's suite rows (`python -m benchmarks --ledger --suite-ledger DIR`): with
# `STEWART_JAX_LEDGER=DIR`, one JSON line per test (its wall seconds, setup and teardown
# included, and the tracing, lowering and backend compile seconds and programs inside it)
# in DIR/<worker>.jsonl.
_LEDGER = os.environ.get("STEWART_JAX_LEDGER")
if _LEDGER:

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        import json

        from stewart_jax.numerics.cache import CompilationWatch

        watch = CompilationWatch(None)  # the CLI's own counters (`--verbose`)
        yield
        c = watch.summary()
        line = {"test": item.nodeid, "wall_s": c["wall_s"], "tracing_s": c["traced_s"],
                "lowering_s": c["lowered_s"],  # compiled or loaded from the cache:
                "compile_s": c["compiled_s"] + c["executables_from_cache_s"],
                "programs": c["compiled"] + c["executables_from_cache"]}  # fmt: skip
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        os.makedirs(_LEDGER, exist_ok=True)
        with open(os.path.join(_LEDGER, f"{worker}.jsonl"), "a") as f:
            f.write(json.dumps(line) + "\n")


def ring(radius, degrees, z=0.0):
    a = np.radians(np.asarray(degrees, float))
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.full(a.shape, z)], -1)


def unseen_geometry(seed=11):
    """A platform unlike the paper's: other radii and joint angles, non-planar joints,
    non-zero offsets. Returns (nominal, truth, span, fixed_length)."""
    rng = np.random.default_rng(seed)
    base = ring(0.85, [-20, 20, 100, 140, 220, 260]) + rng.uniform(-0.004, 0.004, (6, 3))
    plate = ring(0.45, [-40, 40, 80, 160, 200, 280]) + rng.uniform(-0.004, 0.004, (6, 3))
    nominal = sj.Geometry(base=base, plate=plate, offsets=np.zeros(6))
    truth = sj.Geometry(
        base=base + rng.uniform(-0.01, 0.01, (6, 3)),
        plate=plate + rng.uniform(-0.01, 0.01, (6, 3)),
        offsets=rng.uniform(-0.02, 0.02, 6),
    )
    home = np.linalg.norm(base - plate - np.array([0, 0, 0.9]), axis=1).mean()
    return nominal, truth, (home - 0.08, home + 0.08), home - 0.04


# The modules that take longest (benchmarks/suite_profile.md), first and longest first:
# `--dist loadfile` (with `--no-loadscope-reorder`) hands a free worker the next module in
# this order, so no long module is left to run alone at the end while the other waits.
LONGEST_FIRST = (
    "planning/test_design.py", "test_docs_examples.py", "calibration/test_output_error.py",
    "cli/test_flags_studies.py", "calibration/test_real_machines.py", "cli/test_cli.py",
    "calibration/test_frames.py", "studies/test_studies.py",
    "calibration/test_verify_consistency.py", "model/test_kinematics.py",
    "cli/test_flags_calibrate.py", "calibration/test_identification.py",
    "cli/test_flags_other_verbs.py", "studies/test_platform_study.py", "test_release.py",
    "test_notebook_partial.py", "campaign/test_tracker.py", "calibration/test_joint.py",
    "studies/test_study_cli.py", "numerics/test_store.py", "test_linuxcnc.py",
    "test_notebooks.py",
)  # fmt: skip


def pytest_collection_modifyitems(config, items):
    rank = {f"tests/{m}": i for i, m in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables after each test module. One process compiling every
    test's shapes kept thousands of executables' code mapped; late in full local runs XLA
    then crashed while compiling (segfault or abort in `backend_compile_and_load`), in
    whatever test came next. Modules share few shapes, so little is recompiled."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="session")
def paper():
    return sj.zhuang_roth_1993()


@pytest.fixture(scope="session")
def unseen():
    return unseen_geometry()


@pytest.fixture(scope="session")
def unseen_campaigns(unseen):
    """Noise-free and noise-V campaigns (18 configurations a leg) on the unseen platform."""
    nominal, truth, span, fixed = unseen
    out = {}
    for noise in ("none", "V"):
        c = sj.simulate_measurements(
            jax.random.PRNGKey(42),
            truth,
            configurations=18,
            noise=noise,
            span=span,
            fixed_lengths=fixed,
        )
        assert np.all(c.complete)
        out[noise] = c
    return out
