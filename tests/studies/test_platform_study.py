"""Platform studies (`platform_study`): a trial is what `calibrate` does on its campaign,
the campaign is measured on the trial's true platform, and the campaign defaults follow the
nominal."""

import json

import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.cli import main
from stewart_jax.studies import platform_trials as ps
from stewart_jax.studies.paper_trials import StudyPoint

KEY = jax.random.PRNGKey(5)


def _joint_error(geometry, truth):
    x = np.concatenate([np.asarray(geometry.base), np.asarray(geometry.plate)], axis=-1)
    t = np.concatenate([np.asarray(truth.base), np.asarray(truth.plate)], axis=-1)
    return np.sqrt(np.mean((x - t) ** 2))


def _legs_numpy(truth, m):
    """Leg residuals ||b - R p - t|| - ((1 + s) l + dl) (N, 6), in numpy."""
    b, p = np.asarray(truth.base), np.asarray(truth.plate)
    v = b[None] - np.einsum("nij,kj->nki", np.asarray(m.rotation), p) - np.asarray(
        m.translation)[:, None]  # fmt: skip
    actual = (1 + np.asarray(truth.scale)) * np.asarray(m.commands) + np.asarray(truth.offsets)
    return np.linalg.norm(v, axis=-1) - actual


# (the fixed-leg joint case is checked in test_study_cli.py, on the CLI run's shapes)
CASES = {
    "free poses, reading scale": (
        ps.CalibrationStudy(campaign="free", free_poses=30, leg_scale=True,
                            scale_perturbation=1e-3),  # fmt: skip
        None,
    ),
    # a platform 5 mm off the plan's nominal reaches nearly every planned row
    "plan, per-leg": (ps.CalibrationStudy(campaign="plan", method="per-leg", perturbation_m=0.005,
                                          offset_perturbation_m=0.002), "plan"),  # fmt: skip
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_trial_is_calibrate_on_its_campaign(paper, case):
    """Each trial's identified geometry is `calibrate`'s on the trial's own campaign (the
    rows `trial_campaign` returns), at every point, to 1e-9 relative."""
    study, plan = CASES[case]
    if plan:
        c = sj.simulate_measurements(KEY, paper, configurations=10).measurements
        plan = (np.asarray(c.fixed_leg), np.asarray(c.commands))
    points = [StudyPoint.of(8, "V"), StudyPoint.of(12, (4e-4, 4e-5))]
    r = ps.calibration_trials(ps.trial_keys(KEY, 0, 2), paper, points, study, plan=plan)
    assert np.asarray(r.valid).all()
    for i in range(2):
        for p, pt in enumerate(points):
            truth, m = ps.trial_campaign(KEY, i, paper, pt, study, plan=plan)
            assert len(m.fixed_leg) == int(r.rows_used[i, p])
            cal = sj.calibrate(paper, m, method=study.method, leg_scale=study.leg_scale,
                               predict=False)  # fmt: skip
            want = _joint_error(cal.geometry, truth)
            assert float(r.param_err_rms_m[i, p]) == pytest.approx(want, rel=1e-9)
            if study.leg_scale:
                err = np.max(np.abs(np.asarray(cal.geometry.scale) - truth.scale))
                assert float(r.scale_err_max[i, p]) == pytest.approx(err, rel=1e-6)


@pytest.mark.slow
def test_campaign_is_measured_on_the_true_platform(paper):
    """Noise-free, every row's readings are the true platform's leg lengths (numpy); the
    fixed leg holds the fixed length; the moving legs are in the span; the first m rows of
    each group are the m-configuration campaign."""
    study = ps.CalibrationStudy(capacity=12, scale_perturbation=2e-3)
    truth, m = ps.trial_campaign(KEY, 3, paper, StudyPoint.of(10, "none"), study)
    assert np.max(np.abs(_legs_numpy(truth, m))) < 1e-9
    fixed = np.asarray(m.fixed_leg)
    assert np.array_equal(np.bincount(fixed, minlength=7)[1:], [10] * 6)
    cmds = np.asarray(m.commands)
    held = cmds[np.arange(len(fixed)), fixed - 1]
    assert np.allclose(held, study.fixed_length_m)
    moving = np.where(np.arange(6) == (fixed - 1)[:, None], np.nan, cmds)
    assert np.nanmin(moving) >= study.span_m[0] and np.nanmax(moving) <= study.span_m[1]
    _, m12 = ps.trial_campaign(KEY, 3, paper, StudyPoint.of(12, "none"), study)
    first = np.concatenate([np.flatnonzero(np.asarray(m12.fixed_leg) == i)[:10]
                            for i in range(1, 7)])  # fmt: skip
    assert np.array_equal(np.asarray(m12.commands)[first], cmds)


@pytest.mark.slow
def test_campaign_defaults_follow_the_nominal(paper, tmp_path, capsys):
    d = ps.campaign_defaults(paper)
    assert d["fixed_length_m"] == pytest.approx(1.0, abs=1e-12)
    assert d["span_m"] == pytest.approx([1.075, 1.325], abs=1e-12)
    assert np.allclose(d["home_readings_m"], 1.2)
    small = sj.Geometry(base=0.75 * np.asarray(paper.base), plate=0.75 * np.asarray(paper.plate))
    d = ps.campaign_defaults(small)
    assert d["fixed_length_m"] == pytest.approx(0.75) and np.allclose(d["home_readings_m"], 0.9)
    assert d["span_m"] == pytest.approx([0.75 * 1.075, 0.75 * 1.325])
    # simulate samples the small platform in its own span, and says where it came from
    sj.save_geometry(small, tmp_path / "small.json")
    assert main(["simulate", "--nominal", str(tmp_path / "small.json"), "--configurations",
                 "8", "--output-dir", str(tmp_path / "sim")]) == 0  # fmt: skip
    assert "scaled to the nominal's home pose" in capsys.readouterr().out
    m = sj.load_measurements(tmp_path / "sim" / "measurements.csv")
    fixed, cmds = np.asarray(m.fixed_leg), np.asarray(m.commands)
    assert np.allclose(cmds[np.arange(len(fixed)), fixed - 1], 0.75)
    moving = np.where(np.arange(6) == (fixed - 1)[:, None], np.nan, cmds)
    assert 0.75 * 1.075 <= np.nanmin(moving) and np.nanmax(moving) <= 0.75 * 1.325
    # --home-height moves them
    d2 = ps.campaign_defaults(small, home_height_m=1.0)
    assert d2["fixed_length_m"] > d["fixed_length_m"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--method", "per-leg", "--free", "30"], "free poses have no fixed-leg groups"),
        (["--method", "per-leg", "--configurations", "5"], "needs at least 7 a leg"),
        (["--free", "30", "--configurations", "8"], "give one campaign"),
        (["--leg-scale", "--method", "per-leg"], "needs the joint method"),
        (["--noise-scale", "1", "1"], "--noise-scale: expected distinct numbers"),
        (["--span", "1.3", "1.1"], "--span: expected 0 < LOW < HIGH"),
        (["--trials", "0"], "--trials: must be at least 1"),
    ],
)
def test_bad_study_arguments_exit_2_with_one_line(tmp_path, capsys, extra, message):
    args = ["study", "--noise", "V", "--trials", "4", "--output-dir", str(tmp_path / "s")]
    assert main(args + extra) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "s").exists()


def test_a_different_study_in_the_directory_is_refused(tmp_path, capsys):
    out = tmp_path / "s"
    out.mkdir()
    manifest = {"block": 64, "seed": 99}
    (out / "study.json").write_text(json.dumps(manifest))
    args = ["study", "--noise", "V", "--trials", "4", "--output-dir", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "holds a different study" in err and err.count("\n") == 1
    assert json.loads((out / "study.json").read_text()) == manifest
    assert sorted(p.name for p in out.iterdir()) == ["study.json"]
