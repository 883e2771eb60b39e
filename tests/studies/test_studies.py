import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from conftest import child_xla_flags

from stewart_jax.cli import main
from stewart_jax.studies.paper_trials import (
    StudyPoint,
    StudySettings,
    run_study,
    run_trials,
    summarize,
    trial,
)

POINTS = (
    StudyPoint.of(18, "none", "clean"),
    StudyPoint.of(18, (2e-5, 2e-6), "V/10"),
    StudyPoint.of(18, "V", "V"),
    StudyPoint.of(6, "none", "m6"),
)
TRIALS = 8


@pytest.fixture(scope="module")
def batch(paper):
    keys = jax.random.split(jax.random.PRNGKey(0), TRIALS)
    return keys, jax.tree.map(np.asarray, run_trials(keys, paper, POINTS))


@pytest.mark.slow
def test_trial_is_deterministic_for_a_key(paper, batch):
    keys, _ = batch
    a = trial(keys[0], paper, POINTS)
    b = trial(keys[0], paper, POINTS)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    c = trial(keys[1], paper, POINTS)
    assert not np.allclose(a.parameters_m, c.parameters_m)


@pytest.mark.slow
def test_batch_equals_loop_of_trials(paper, batch):
    keys, out = batch
    for i in range(3):
        one = trial(keys[i], paper, POINTS)
        np.testing.assert_array_equal(one.valid, out.valid[i])
        ok = out.valid[i]  # rank-deficient (m = 6) solutions are not unique: not compared
        assert ok[:3].all()
        for name in ("parameters_m", "offsets_m", "pos_err_mean_m", "rot_err_mean_rad"):
            np.testing.assert_allclose(getattr(one, name)[ok], getattr(out, name)[i][ok],
                                       rtol=0, atol=1e-12, err_msg=name)  # fmt: skip
        np.testing.assert_allclose(one.nominal_pos_err_mean_m, out.nominal_pos_err_mean_m[i],
                                   rtol=0, atol=1e-12)  # fmt: skip


def test_noise_free_trials_recover_the_truth(batch):
    _, out = batch
    assert out.valid[:, 0].all()
    assert out.param_err_max_m[:, 0].max() <= 1e-9
    assert out.offset_err_max_m[:, 0].max() <= 1e-9
    assert out.pos_err_max_m[:, 0].max() <= 1e-9
    # ...while the uncalibrated nominal is centimetres off
    assert np.nanmean(out.nominal_pos_err_mean_m) > 1e-2


def test_error_scales_linearly_with_noise_amplitude(batch):
    _, out = batch
    for name in ("pos_err_mean_m", "rot_err_mean_rad", "param_err_rms_m"):
        ratio = np.mean(getattr(out, name)[:, 2]) / np.mean(getattr(out, name)[:, 1])
        assert 7 < ratio < 13, (name, ratio)


def test_invalid_trials_are_counted(paper, batch):
    _, out = batch
    s = summarize(out, 3)  # m = 6 < 7: Lemma 1
    assert s["trials"] == TRIALS and s["invalid"] == TRIALS
    assert s["invalid_causes"]["rank_deficient"] == TRIALS
    assert s["pos_err_mean_m"] is None  # no valid trial: no statistic, not a fake one
    ok = summarize(out, 2)
    assert ok["invalid"] == 0 and ok["pos_err_mean_m"] > 0
    assert ok["pos_err_mean_m_p5"] <= ok["pos_err_mean_m_median"] <= ok["pos_err_mean_m_p95"]


@pytest.mark.slow
def test_unreachable_campaigns_are_counted(paper):
    settings = StudySettings(fixed_length_m=0.2, draws_per_configuration=2, capacity=8)
    out = run_trials(jax.random.split(jax.random.PRNGKey(1), 2), paper,
                     [StudyPoint.of(8, "V")], settings=settings)  # fmt: skip
    s = summarize(out, 0)
    assert s["invalid"] == 2 and s["invalid_causes"]["campaign_unreachable"] == 2


@pytest.mark.slow
def test_study_chunks_do_not_change_results(paper, batch):
    # 9 trials in chunks of 8 (the last, of 1 trial, padded to 8) and of 1: the shapes that
    # `batch` and `trial` compiled, so no new compile
    a = run_study(jax.random.PRNGKey(5), paper, POINTS, TRIALS + 1, chunk=TRIALS)
    b = run_study(jax.random.PRNGKey(5), paper, POINTS, TRIALS + 1, chunk=1)
    assert a.valid.shape == (TRIALS + 1, len(POINTS))
    np.testing.assert_array_equal(a.valid, b.valid)
    ok = a.valid  # rank-deficient (m = 6) solutions are not unique: not compared
    assert ok[:, :3].all()
    for name in ("parameters_m", "pos_err_mean_m", "rot_err_mean_rad"):
        np.testing.assert_allclose(getattr(a, name)[ok], getattr(b, name)[ok], rtol=0,
                                   atol=1e-12, err_msg=name)  # fmt: skip


@pytest.mark.slow
def test_a_pooled_identification_gives_the_studys_results(paper, batch, monkeypatch):
    # the study's LM solves in a pool (IDENTIFY_POOL slots on a CPU; the batch's 8 trials
    # have fewer solves than 1024, so a pool of 10 is forced here) against the vmapped loop
    from stewart_jax.studies import paper_trials

    assert paper_trials.identify_pool() == paper_trials.IDENTIFY_POOL  # (a CPU)
    keys, vmapped = batch
    monkeypatch.setattr(paper_trials, "IDENTIFY_POOL", 10)
    pools, identify = [], paper_trials._identify_trials

    def spy(*args):  # the pool `run_trials` asks for (its last positional argument)
        pools.append(args[-1])
        return identify(*args)

    monkeypatch.setattr(paper_trials, "_identify_trials", spy)
    pooled = jax.tree.map(np.asarray, run_trials(keys, paper, POINTS))
    assert pools == [10]
    np.testing.assert_array_equal(pooled.valid, vmapped.valid)
    np.testing.assert_array_equal(pooled.rank, vmapped.rank)
    ok = vmapped.valid  # rank-deficient (m = 6) solutions are not unique: not compared
    for name in ("parameters_m", "pos_err_mean_m", "rot_err_mean_rad"):
        np.testing.assert_allclose(getattr(pooled, name)[ok], getattr(vmapped, name)[ok],
                                   rtol=0, atol=1e-12, err_msg=name)  # fmt: skip


@pytest.mark.slow
def test_the_sampler_program_gives_the_default_levels_bits(paper):
    # `_sample_trials` compiles at LLVM level 1 (`cache.SAMPLER_RUNS`) for its compile time,
    # on the measurement that it then draws the same bits as at XLA's default level (3;
    # named here, since this suite compiles at level 0 unless a program says otherwise)
    from stewart_jax.numerics.cache import SAMPLER_RUNS
    from stewart_jax.studies import paper_trials

    settings = StudySettings()
    keys = jax.random.split(jax.random.PRNGKey(4), 4)
    truths = paper_trials._truths_program(keys, paper, settings)
    lowered = jax.jit(paper_trials._sample_trials.__wrapped__, static_argnames=("settings",)
                      ).lower(keys, truths, settings)  # fmt: skip
    default = lowered.compile(compiler_options={"xla_backend_optimization_level": 3})(keys, truths)
    level_1 = lowered.compile(compiler_options=SAMPLER_RUNS)(keys, truths)
    assert SAMPLER_RUNS == {"xla_backend_optimization_level": 1}
    assert int(np.sum(default[1].found)) > 0
    for a, b in zip(jax.tree.leaves(default), jax.tree.leaves(level_1), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_the_identification_at_its_shipped_options_does_not_depend_on_the_batch(paper):
    # this suite compiles at LLVM level 0 (conftest); `_identify_trials` ships with the
    # classic emitters at LLVM level 1 (`cache.SEVERAL_RUNS`, named explicitly, so the
    # suite's level does not apply): 8 trials identified at once and as 5 + 3 (remainders
    # in every vectorised loop) agree as `run_study` promises, to 1e-12 m on the
    # well-posed points (m = 18) with the same iterations, convergence and rank
    from stewart_jax.numerics.cache import SEVERAL_RUNS
    from stewart_jax.studies import paper_trials

    settings = StudySettings()
    keys = jax.random.split(jax.random.PRNGKey(6), 8)
    truths = paper_trials._truths_program(keys, paper, settings)
    unit, draws, _ = paper_trials._sample_trials(keys, truths, settings)
    ms = np.array([p.configurations for p in POINTS])
    noises = np.array([p.noise for p in POINTS], np.float64)
    identify = jax.jit(paper_trials._identify_trials.__wrapped__,
                       static_argnames=("settings", "record_history"))  # fmt: skip
    options = paper_trials._identify_trials.compiler_options
    assert options == SEVERAL_RUNS and options["xla_backend_optimization_level"] == 1

    def run(a, b):
        u, d = unit[a:b], jax.tree.map(lambda x: x[6 * a : 6 * b], draws)
        lowered = identify.lower(u, d, paper, ms, noises, settings, False)
        out = lowered.compile(compiler_options=options)(u, d, paper, ms, noises)
        return jax.tree.map(lambda x: np.asarray(x)[:, :3], out)  # the m = 18 points

    whole = run(0, 8)
    parts = jax.tree.map(lambda *a: np.concatenate(a), run(0, 5), run(5, 8))
    (x, offsets, diag), (x2, offsets2, diag2) = whole, parts
    assert diag.converged.all() and (diag.rank == 6).all()
    np.testing.assert_allclose(x, x2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(offsets, offsets2, rtol=0, atol=1e-12)
    for name in ("iterations", "converged", "rank"):
        np.testing.assert_array_equal(getattr(diag, name), getattr(diag2, name), err_msg=name)


SHARDING_SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    import stewart_jax as sj
    from stewart_jax.studies import StudyPoint, local_mesh, run_study
    assert len(jax.devices()) == 4, jax.devices()
    points = [StudyPoint.of(12, "V")]
    g = sj.zhuang_roth_1993()
    mesh = local_mesh()
    sharded = run_study(jax.random.PRNGKey(3), g, points, 8, chunk=8, mesh=mesh)
    single = run_study(jax.random.PRNGKey(3), g, points, 8, chunk=8)
    for name in ("parameters_m", "pos_err_mean_m", "rot_err_mean_rad", "valid"):
        np.testing.assert_allclose(getattr(sharded, name), getattr(single, name), rtol=0,
                                   atol=1e-12, err_msg=name)
    print("SHARDED_OK")
    """
)


@pytest.mark.slow
def test_sharded_study_equals_single_device():
    flags = child_xla_flags("--xla_force_host_platform_device_count=4")
    env = dict(os.environ, XLA_FLAGS=flags)
    run = subprocess.run([sys.executable, "-c", SHARDING_SCRIPT], env=env, capture_output=True,
                         text=True, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "SHARDED_OK" in run.stdout


def test_reproduce_refuses_a_file_as_output_dir(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["reproduce", "--quick", "--output-dir", str(f)]) == 2
    assert "not a directory" in capsys.readouterr().err
