"""The exported-program store (`numerics/store.py`): a later process calls the stored
programs without tracing them, anything that does not match is traced again, and the
results are the same with the store on, off and after a fallback."""

import collections
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.numerics import executables, store

# the calibration's stored programs, by the name their tracing is recorded under
CALIBRATE_PROGRAMS = {"_fit_kernel", "_joint_solves", "_pose_error_draws_at"}
TRACED = collections.Counter()
COMPILED = collections.Counter()
LOWERED = collections.Counter()


def _hit(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        HITS.append(1)


HITS = []
jax.monitoring.register_event_listener(_hit)


def _count(event, seconds, fun_name=None, **_):
    if event == "/jax/core/compile/jaxpr_trace_duration":
        TRACED[fun_name] += 1
    if event == "/jax/core/compile/backend_compile_duration":
        COMPILED[fun_name] += 1
    if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        LOWERED[fun_name] += 1


jax.monitoring.register_event_duration_secs_listener(_count)


@pytest.fixture(scope="module")
def campaign():
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(1), nominal, 0.01, 0.005)
    m = sj.simulate_measurements(jax.random.PRNGKey(2), truth, configurations=8,
                                 noise="V").measurements  # fmt: skip
    return nominal, m


@pytest.fixture
def fresh_store(tmp_path, monkeypatch):
    """A store of its own in `tmp_path/programs` (the process's compilation cache stays the
    suite's), nothing loaded yet."""
    monkeypatch.setattr(store, "store_directory", lambda: tmp_path / "programs")
    store.forget_loaded()
    yield tmp_path / "programs"
    store.forget_loaded()


def _as_fresh_process():
    store.forget_loaded()
    jax.clear_caches()
    TRACED.clear()
    LOWERED.clear()


def _calibrate(nominal, m):
    r = sj.calibrate(nominal, m, folds=3)
    return (np.asarray(sj.model.geometry.joint_parameters(r.geometry)),
            np.asarray(r.covariance), r.predicted, r.cross_validation)  # fmt: skip


def _truncate(paths):
    """Cut each file to half its length (a disk full mid-write, a copy cut short)."""
    for path in paths:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _same(a, b):
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2] and a[3] == b[3]


def test_a_later_process_calls_the_stored_programs_without_tracing_them(campaign,
                                                                       fresh_store):  # fmt: skip
    nominal, m = campaign
    before = store.ACTIVITY.exported
    TRACED.clear()
    first = _calibrate(nominal, m)
    assert store.ACTIVITY.exported - before == len(CALIBRATE_PROGRAMS)
    assert CALIBRATE_PROGRAMS <= set(TRACED)  # traced once, to be exported
    assert len(list(fresh_store.glob("*.program"))) == len(CALIBRATE_PROGRAMS)

    _as_fresh_process()
    loaded = store.ACTIVITY.loaded
    warm = _calibrate(nominal, m)
    assert store.ACTIVITY.loaded - loaded == len(CALIBRATE_PROGRAMS)
    assert not CALIBRATE_PROGRAMS & set(TRACED), TRACED  # none of them traced
    _same(warm, first)


def test_a_later_process_loads_the_executables_and_one_from_a_cache_hit_runs(
        campaign, fresh_store, monkeypatch):  # fmt: skip
    """Beside each program its executable: a later process loads it and lowers nothing. One
    written from a compilation-cache hit is the cache entry's own bytes (XLA:CPU cannot
    serialize an executable it deserialized: that copy fails when run), and runs; a
    truncated one is not used (the program instead) and is written again."""
    nominal, m = campaign
    first = _calibrate(nominal, m)
    written_first = sorted(fresh_store.glob("*.executable"))
    assert len(written_first) == len(CALIBRATE_PROGRAMS), written_first

    # the executables gone: the programs load, their compiles are hits of the suite's
    # compilation cache, and the executables are written from the cache's bytes
    for path in written_first:
        path.unlink()
    _as_fresh_process()
    written, hits = store.ACTIVITY.executables_written, len(HITS)
    _same(_calibrate(nominal, m), first)
    assert store.ACTIVITY.executables_written - written == len(CALIBRATE_PROGRAMS)
    assert len(HITS) - hits >= len(CALIBRATE_PROGRAMS)  # written from cache hits, the bug's case
    assert LOWERED["jit(call)"] >= len(CALIBRATE_PROGRAMS)  # (the name the lowering is under)

    _as_fresh_process()
    loaded = store.ACTIVITY.executables
    _same(_calibrate(nominal, m), first)  # they run: the bug would fail here
    assert store.ACTIVITY.executables - loaded == len(CALIBRATE_PROGRAMS)
    assert not LOWERED["jit(call)"] and not CALIBRATE_PROGRAMS & set(TRACED), (LOWERED, TRACED)

    _truncate(fresh_store.glob("*.executable"))
    _as_fresh_process()
    fallbacks, loaded = store.ACTIVITY.executable_fallbacks, store.ACTIVITY.loaded
    _same(_calibrate(nominal, m), first)
    assert store.ACTIVITY.executable_fallbacks - fallbacks == len(CALIBRATE_PROGRAMS)
    assert store.ACTIVITY.loaded - loaded == len(CALIBRATE_PROGRAMS)  # from the programs
    assert not CALIBRATE_PROGRAMS & set(TRACED), TRACED
    _as_fresh_process()
    loaded = store.ACTIVITY.executables
    _same(_calibrate(nominal, m), first)
    assert store.ACTIVITY.executables - loaded == len(CALIBRATE_PROGRAMS)

    # executables that load but fail when run (written as the bug wrote them: serialized
    # again from a cache hit's deserialized copy): each is removed on its first run, the
    # program compiled instead, with the same results, and a sound executable written
    from jax.experimental import serialize_executable

    for path in fresh_store.glob("*.executable"):
        path.unlink()
    _as_fresh_process()
    with monkeypatch.context() as patch:
        patch.setattr(executables, "serialized",
                      lambda compiled, seen: serialize_executable.serialize(compiled))
        _same(_calibrate(nominal, m), first)
    assert len(list(fresh_store.glob("*.executable"))) == len(CALIBRATE_PROGRAMS)
    _as_fresh_process()
    fallbacks = store.ACTIVITY.executable_fallbacks
    _same(_calibrate(nominal, m), first)
    assert store.ACTIVITY.executable_fallbacks - fallbacks == len(CALIBRATE_PROGRAMS)
    _as_fresh_process()
    fallbacks = store.ACTIVITY.executable_fallbacks
    _same(_calibrate(nominal, m), first)
    assert store.ACTIVITY.executable_fallbacks == fallbacks


@pytest.mark.slow
def test_the_output_error_programs_are_stored(campaign, fresh_store):
    """The output-error fit's programs (its start, the solve) are exported, none is left
    to plain jit, and a later process traces none of them."""
    nominal, m = campaign
    unstorable = store.ACTIVITY.unstorable
    first = sj.calibrate(nominal, m, method="output-error")
    assert store.ACTIVITY.unstorable == unstorable
    names = {p.name.split("-")[0] for p in fresh_store.glob("*.program")}
    assert {"solve", "fit_kernel"} <= names, names
    _as_fresh_process()
    again = sj.calibrate(nominal, m, method="output-error")
    assert not {"solve", "_fit_kernel", "forward_kinematics"} & set(TRACED), TRACED
    np.testing.assert_array_equal(np.asarray(again.x), np.asarray(first.x))


@pytest.mark.slow
def test_results_are_identical_with_the_store_off(campaign, fresh_store, monkeypatch):
    nominal, m = campaign
    on = _calibrate(nominal, m)
    monkeypatch.setattr(store, "store_directory", lambda: None)  # as STEWART_JAX_NO_CACHE=1
    _as_fresh_process()
    off = _calibrate(nominal, m)
    assert CALIBRATE_PROGRAMS <= set(TRACED)  # the plain programs, traced
    _same(off, on)


@pytest.mark.slow
def test_another_source_or_a_truncated_entry_is_traced_again(campaign, fresh_store,
                                                             monkeypatch):  # fmt: skip
    nominal, m = campaign
    first = _calibrate(nominal, m)
    entries = sorted(fresh_store.glob("*.program"))

    # another source (an edited package): other keys, traced and stored beside the old ones
    real = store.source_hash()
    monkeypatch.setattr(store, "source_hash", lambda: "edited")
    _as_fresh_process()
    exported = store.ACTIVITY.exported
    _same(_calibrate(nominal, m), first)
    assert store.ACTIVITY.exported - exported == len(CALIBRATE_PROGRAMS)
    assert CALIBRATE_PROGRAMS <= set(TRACED)
    assert len(list(fresh_store.glob("*.program"))) == 2 * len(CALIBRATE_PROGRAMS)
    monkeypatch.setattr(store, "source_hash", lambda: real)

    # a truncated entry (a disk full mid-write elsewhere, a copy cut short): traced again
    _truncate(entries + sorted(fresh_store.glob("*.executable")))
    _as_fresh_process()
    fallbacks, exported = store.ACTIVITY.fallbacks, store.ACTIVITY.exported
    _same(_calibrate(nominal, m), first)
    assert store.ACTIVITY.fallbacks - fallbacks == len(CALIBRATE_PROGRAMS)
    assert store.ACTIVITY.exported - exported == len(CALIBRATE_PROGRAMS)  # and written again
    _as_fresh_process()
    loaded = store.ACTIVITY.loaded
    _same(_calibrate(nominal, m), first)
    assert store.ACTIVITY.loaded - loaded == len(CALIBRATE_PROGRAMS)
    assert not list(fresh_store.glob("*.tmp"))  # atomic writes leave no temporary files


@store.stored_jit(static_argnames=("power",))
def _toy(x, y=None, *, power):
    return {"sum": jnp.sum(x**power) + (0.0 if y is None else y), "x": x}


def test_a_stored_program_is_its_jit_inside_transformations_and_keys_its_statics(fresh_store):
    x = jnp.arange(4.0)
    out = _toy(x, power=2)
    assert float(out["sum"]) == 14.0 and np.array_equal(out["x"], x)
    assert float(_toy(x, 1.0, power=3)["sum"]) == 37.0  # another static, an optional array
    assert len(list(fresh_store.glob("*.program"))) == 2
    batched = jax.vmap(lambda v: _toy(v, power=2)["sum"])(jnp.stack([x, 2 * x]))
    np.testing.assert_array_equal(batched, [14.0, 56.0])
    np.testing.assert_array_equal(jax.grad(lambda v: _toy(v, power=2)["sum"])(x), 2 * x)
    assert len(list(fresh_store.glob("*.program"))) == 2  # tracers: the plain jit


@store.stored_jit
def _toy_step(x, y):
    return x + 1.0, y * 2.0


def test_a_stored_program_compiles_once_for_fresh_arrays_and_its_own_outputs(fresh_store):
    """Called first with fresh arrays (numpy, uncommitted) and then with its own outputs
    (committed to their device), a stored program is one program: one compile, one
    entry (its callable once lowered both placements and compiled twice)."""
    x, y = np.arange(3.0), jnp.arange(3.0)  # numpy, and a jax array not yet committed
    COMPILED.clear()
    for _ in range(3):
        x, y = _toy_step(x, y)
    np.testing.assert_array_equal(x, [3.0, 4.0, 5.0])
    np.testing.assert_array_equal(y, [0.0, 8.0, 16.0])
    assert COMPILED["jit(call)"] == 1, COMPILED
    assert len(list(fresh_store.glob("toy_step-*.program"))) == 1


@store.stored_jit
def _toy_next(x):
    return jnp.cumsum(x) * 3.0


def test_a_later_process_loads_ahead_what_the_last_one_used_after_its_first(fresh_store):
    """The executables a process used after its first are named in the first one's trail;
    a later process that begins with the same executable loads them in a thread while it
    runs the first, with the same results. A trail only guesses: a process that goes
    another way writes its own, and a name that is truncated, gone, of another device or
    outside the store is not used (a truncated one is replaced as without a trail)."""
    x, y = np.arange(3.0), np.arange(4.0)
    first = (_toy_step(x, y), _toy_next(x))
    trails = list(fresh_store.glob("*.trail"))
    assert [p.name.split("-")[0] for p in trails] == ["toy_step"], trails
    names = json.loads(trails[0].read_text())
    assert len(names) == 1 and names[0].startswith("toy_next-"), names
    assert (fresh_store / names[0]).exists()

    def again():
        store.forget_loaded()
        ahead, fallbacks = store.ACTIVITY.executables_ahead, store.ACTIVITY.executable_fallbacks
        out = (_toy_step(x, y), _toy_next(x))
        jax.tree.map(np.testing.assert_array_equal, out, first)
        return (store.ACTIVITY.executables_ahead - ahead,
                store.ACTIVITY.executable_fallbacks - fallbacks)  # fmt: skip

    assert again() == (1, 0)
    assert again() == (1, 0)
    _truncate(fresh_store.glob("toy_next-*.executable"))
    assert again() == (0, 1)  # loaded ahead, not usable: the program, its executable again
    assert again() == (1, 0)

    # another way from the same first executable: the trail is this process's
    store.forget_loaded()
    _toy_step(x, y), _toy(x, power=2)
    assert json.loads(trails[0].read_text())[0].startswith("toy-")
    store.forget_loaded()
    ahead = store.ACTIVITY.executables_ahead
    _toy_step(x, y), _toy_next(x)
    assert store.ACTIVITY.executables_ahead == ahead  # (toy was loaded ahead, not asked for)

    device_key = names[0].rsplit("-", 1)[1].removesuffix(".executable")
    other = names[0].replace(device_key, "0" * len(device_key))
    (fresh_store / other).write_bytes((fresh_store / names[0]).read_bytes())
    for trail in (["../" + names[0], other, "toy_next-gone-" + device_key + ".executable"],
                  {"not": "a list"}, "[truncat", "[" * 100_000):  # fmt: skip (deep: raises)
        trails[0].write_text(trail if isinstance(trail, str) else json.dumps(trail))
        assert again() == (0, 0), trail


_SCIPY_FIRST = """
import sys
import scipy.linalg  # before stewart_jax: its own start of jaxlib's LAPACK kernels is skipped
from stewart_jax.cli import main
from stewart_jax.numerics import store
code = main(sys.argv[1:])
print("executables", store.ACTIVITY.executables)
sys.exit(code)
"""


def test_executables_run_in_a_process_that_imported_scipy_first(tmp_path):
    """A process that lowers nothing never starts jaxlib's LAPACK kernels by lowering; with
    scipy imported before stewart_jax (a notebook's order) `_config` does not start them
    either: the store starts them before it loads an executable (run without, its first
    LAPACK call was a segfault)."""
    import subprocess
    import sys
    from pathlib import Path

    from tests.conftest import child_xla_flags

    example = Path(sj.__file__).parent / "data" / "example"
    env = {**__import__("os").environ, "XLA_FLAGS": child_xla_flags()}
    args = ["calibrate", "--nominal", str(example / "nominal.json"), "--measurements",
            str(example / "measurements.csv"), "--method", "per-leg", "--output"]  # fmt: skip
    for n in (1, 2):  # the second loads what the first (or the suite) kept
        run = subprocess.run([sys.executable, "-c", _SCIPY_FIRST, *args,
                              str(tmp_path / f"c{n}.json")], env=env, capture_output=True,
                             text=True, timeout=600)  # fmt: skip
        assert run.returncode == 0, (run.returncode, run.stderr[-2000:])
    assert int(run.stdout.split("executables")[-1]) > 0, run.stdout[-500:]


def test_no_executable_is_kept_under_a_jax_it_was_not_checked_in(fresh_store, monkeypatch):
    """The executables read jax's compilation cache through its module functions: under a
    jax outside the releases that was checked in, the store keeps programs only."""
    x, y = np.arange(3.0), np.arange(3.0)
    _toy_step(x, y)
    assert len(list(fresh_store.glob("toy_step-*.executable"))) == 1
    store.forget_loaded()
    for p in fresh_store.iterdir():
        p.unlink()
    monkeypatch.setattr(executables, "EXECUTABLES_JAX", ((99, 0, 0), (99, 0, 0)))
    np.testing.assert_array_equal(_toy_step(x, y)[0], x + 1.0)
    assert len(list(fresh_store.glob("toy_step-*.program"))) == 1
    assert not list(fresh_store.glob("*.executable"))


def _toy_partial_target(x, *, power):
    return jnp.sum(x**power)


def test_a_partial_is_keyed_by_its_keywords_and_a_closure_is_refused(fresh_store):
    """A partial's bound keywords are static arguments (two powers: two entries, each
    loaded by a later process without tracing); a closure (what it captures would be in
    no key) is refused."""
    x = jnp.arange(4.0)
    square = store.stored_jit(functools.partial(_toy_partial_target, power=2))
    cube = store.stored_jit(functools.partial(_toy_partial_target, power=3))
    assert (float(square(x)), float(cube(x))) == (14.0, 36.0)
    assert len(list(fresh_store.glob("toy_partial_target-*.program"))) == 2
    _as_fresh_process()
    loaded = store.ACTIVITY.loaded
    assert (float(square(x)), float(cube(x))) == (14.0, 36.0)
    assert store.ACTIVITY.loaded - loaded == 2
    assert "_toy_partial_target" not in TRACED
    k = 2.0
    with pytest.raises(TypeError, match="closure"):
        store.stored_jit(lambda v: v * k)
    with pytest.raises(TypeError, match="keywords only"):
        store.stored_jit(functools.partial(_toy_partial_target, x))


@pytest.mark.slow
def test_a_study_trial_batch_is_stored(fresh_store):
    """A platform study's trial batch (`block_function`: a partial of the trials function
    with the study and its point groups) and the paper study's are loaded by a later
    process without tracing, with the same numbers."""
    from stewart_jax.studies import platform_trials as ps
    from stewart_jax.studies.paper_trials import StudyPoint, run_trials

    paper = sj.zhuang_roth_1993()
    # the shapes of tests/studies (test_platform_study's free-pose case, test_studies' batch)
    study = ps.CalibrationStudy(campaign="free", free_poses=30, leg_scale=True,
                                scale_perturbation=1e-3)  # fmt: skip
    points = [StudyPoint.of(8, "V"), StudyPoint.of(12, (4e-4, 4e-5))]
    keys = ps.trial_keys(jax.random.PRNGKey(5), 0, 2)
    paper_points = (StudyPoint.of(18, "none", "clean"), StudyPoint.of(18, (2e-5, 2e-6), "V/10"),
                    StudyPoint.of(18, "V", "V"), StudyPoint.of(6, "none", "m6"))  # fmt: skip
    paper_keys = jax.random.split(jax.random.PRNGKey(0), 8)

    def run():
        return (jax.tree.map(np.asarray, ps.calibration_trials(keys, paper, points, study)),
                jax.tree.map(np.asarray, run_trials(paper_keys, paper, paper_points)))  # fmt: skip

    first = run()
    names = {p.name.split("-")[0] for p in fresh_store.glob("*.program")}
    programs = {"calibration_trials", "sample_trials", "identify_trials", "score_trials"}
    assert programs <= names, names
    _as_fresh_process()
    again = run()
    assert not {f"_{p}" for p in programs} & set(TRACED), TRACED
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
