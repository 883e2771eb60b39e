"""The fit's tests of itself (issue 54, "never silently wrong"): chi2 against the stated
noise (poses, points, distances; output-error, joint, per-leg) with the Birge ratio's
scaling, the row-order scan (a moved station, a remounted tool, a drift; sessions, detected
sessions), the prediction against the cross-validation, and the verdict lines."""

import dataclasses
import json
import types

import jax
import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.calibration.goodness import chi_square_p_values, goodness_lines
from stewart_jax.calibration.row_order import step_lines
from stewart_jax.calibration.verdict import failed
from stewart_jax.campaign.frames import invert_transform, map_sessions
from stewart_jax.campaign.io.json_files import load_noise
from stewart_jax.campaign.io.parsing import InputError
from stewart_jax.campaign.measurement import (
    DistanceMeasurements,
    DistanceSetup,
    PointMeasurements,
    measured_distances,
    take_rows,
)
from stewart_jax.cli.checks import check_lines, determined_line
from stewart_jax.model.geometry import perturb_geometry
from tests import reference as ref

AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
SHIFT = np.array([0.025, -0.02, 0.018]) / np.linalg.norm([0.025, -0.02, 0.018])
# Table II's noise V is uniform U[-a, a] per axis: std a / sqrt(3)
SIGMA = (2e-4 / np.sqrt(3), 2e-5 / np.sqrt(3))  # (rad, m)
N = 60  # free poses; the station moves before row index HALF
HALF = 30
TARGETS = np.array([[0.05, -0.03, 0.02], [-0.1, 0.08, 0.0], [0.09, 0.1, 0.03]])  # {P}, m


def _so3(w):
    return Rotation.from_rotvec(w).as_matrix()


def _move(deg, mm):
    return _so3(np.radians(deg) * AXIS), 1e-3 * mm * SHIFT


def _moved(m, first, move):
    """`m` with the rows from `first` on measured from a station moved by `move` (R, t)."""
    index = (np.arange(len(np.asarray(m.commands))) >= first).astype(int)
    return map_sessions(m, index, [(np.eye(3), np.zeros(3)), invert_transform(move)])


@pytest.fixture(scope="module")
def campaign():
    """60 free poses with noise V on a platform millimetres off its nominal; the same rows
    with the station moved by 2 deg and 37 mm (and by 0.5 deg and 10 mm) from row index 30
    on."""
    nominal = sj.zhuang_roth_1993()
    truth = perturb_geometry(jax.random.PRNGKey(1), nominal)
    sim = sj.simulate_free_poses(jax.random.PRNGKey(2), truth, N, noise="V")
    m = sim.measurements
    labels = np.where(np.arange(N) >= HALF, "tuesday", "monday")
    return types.SimpleNamespace(nominal=nominal, truth=truth, clean=m, sim=sim,
                                 moved=_moved(m, HALF, _move(2.0, 37.0)),
                                 moved_small=_moved(m, HALF, _move(0.5, 10.0)),
                                 labels=labels)  # fmt: skip


@pytest.fixture(scope="module")
def fit(campaign):
    """`fit(data, method, **kw)`: `calibrate` of a named data set of `campaign`, each fit
    once a module (tests share them)."""
    done = {}

    def run(data, method, **kw):
        key = (data, method, json.dumps(kw, sort_keys=True, default=str))
        if key not in done:
            m = getattr(campaign, data)
            noise = kw.pop("pose_noise", None)
            done[key] = sj.calibrate(campaign.nominal, m, method=method,
                                     pose_noise=None if noise is None else tuple(noise),
                                     **kw)  # fmt: skip
        return done[key]

    return run


def _under(noise, k):
    return (noise[0] / k, noise[1] / k)


def _steps(cal):
    return cal.checks["row_order"]["steps"]


# --- the chi2 test ----------------------------------------------------------------------


def test_chi_square_p_values_match_scipy():
    """The hand-written incomplete gamma functions against scipy, both tails, from a few to
    thousands of degrees of freedom and far into the tails."""
    for dof in (1, 2, 5, 30, 318, 5000):
        for q in (1e-12, 1e-4, 0.01, 0.5, 0.99, 1 - 1e-4):
            x = float(stats.chi2.ppf(q, dof))
            upper, lower = chi_square_p_values(x, dof)
            np.testing.assert_allclose(upper, stats.chi2.sf(x, dof), rtol=1e-9, atol=1e-300)
            np.testing.assert_allclose(lower, stats.chi2.cdf(x, dof), rtol=1e-9, atol=1e-300)
        far = 3.0 * dof + 200.0  # p ~ 1e-50 and smaller: relative accuracy still
        np.testing.assert_allclose(chi_square_p_values(far, dof)[0], stats.chi2.sf(far, dof),
                                   rtol=1e-8)  # fmt: skip


def _fk(geometry, commands, rotation, translation):
    """Independent FK (scipy least squares, from the measured pose) at every row."""
    g = [np.asarray(a, float) for a in (geometry.base, geometry.plate, geometry.offsets)]
    out = []
    for c, r, t in zip(commands, rotation, translation, strict=True):
        x0 = np.r_[Rotation.from_matrix(r).as_rotvec(), t]
        rot, trans, worst = ref.fk_scipy(*g, np.asarray(c, float), x0)
        assert worst < 1e-11
        out.append((rot, trans))
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


def _pose_chi2(geometry, m, noise):
    """chi2 of output-error poses: ((FK - measured) / sigma)^2 over every row, position and
    rotation vector of R_FK R_measured^T (either side's error has the same norm)."""
    rot, trans = np.asarray(m.rotation), np.asarray(m.translation)
    r_fk, t_fk = _fk(geometry, np.asarray(m.commands), rot, trans)
    dw = Rotation.from_matrix(np.einsum("nij,nkj->nik", r_fk, rot)).as_rotvec()
    return float(np.sum(((t_fk - trans) / noise[1]) ** 2) + np.sum((dw / noise[0]) ** 2))


def test_output_error_chi2_equals_an_independent_computation(campaign, fit):
    """chi2 of output-error poses under the stated noise: the whitened sum of squares by an
    independent FK, 2 x the linear cost, dof = 6 N - rank, p against scipy; noise V passes
    (uniform noise: the test is conservative), nothing is scaled below S = 1."""
    cal = fit("clean", "output-error", pose_noise=SIGMA)
    g = cal.checks["goodness"]
    assert cal.converged and g["tested"] and g["noise"] == "stated" and g["what"] == "pose"
    want = _pose_chi2(cal.geometry, campaign.clean, SIGMA)
    # the FK solves to 1e-11 m: ~1e-6 of a residual of one noise std
    np.testing.assert_allclose(g["chi_square"], want, rtol=1e-6)
    np.testing.assert_allclose(g["chi_square"], 2 * cal.cost, rtol=1e-9)
    assert cal.rank == 42 and g["dof"] == 6 * N - cal.rank
    np.testing.assert_allclose(g["p_value"], stats.chi2.sf(want, g["dof"]), rtol=1e-5)
    np.testing.assert_allclose(g["birge_ratio"], np.sqrt(want / g["dof"]), rtol=1e-6)
    assert g["passed"] and not g["too_small"] and g["reliable"]
    assert g["scaled_by"] == max(1.0, g["birge_ratio"])
    assert cal.predicted["scaled_by"] == g["scaled_by"] and cal.predicted["reliable"]
    assert "chi2" not in cal.checks["failed"]
    info, warn = goodness_lines(g)
    assert warn == [] and "under the stated pose noise" in info[0]


@pytest.mark.slow
def test_robust_chi2_is_the_plain_weighted_residuals_of_the_rows_kept(campaign):
    """With a robust loss, chi2 is computed on the plain (not robust-weighted) whitened
    residuals of the rows the fit kept: one gross outlier row, rejected, is out of it (and
    of its dof); kept (Huber alone), it is in, and fails the test."""
    m = campaign.clean
    bad = dataclasses.replace(m, translation=np.asarray(m.translation).copy())
    bad.translation[17, 0] += 2e-3  # 2 mm: 170 noise standard deviations
    kept = sj.calibrate(campaign.nominal, bad, method="output-error", pose_noise=SIGMA,
                        loss="huber", reject_outliers=True, folds=0)  # fmt: skip
    g = kept.checks["goodness"]
    assert kept.rejected == (17,)
    rows = np.setdiff1d(np.arange(N), [17])
    want = _pose_chi2(kept.geometry, take_rows(bad, rows), SIGMA)
    np.testing.assert_allclose(g["chi_square"], want, rtol=1e-6)
    assert g["dof"] == 6 * (N - 1) - kept.rank and g["passed"]
    huber = sj.calibrate(campaign.nominal, bad, method="output-error", pose_noise=SIGMA,
                         loss="huber", folds=0)  # fmt: skip
    h = huber.checks["goodness"]
    np.testing.assert_allclose(h["chi_square"], _pose_chi2(huber.geometry, bad, SIGMA),
                               rtol=1e-6)  # fmt: skip
    assert h["dof"] == 6 * N - huber.rank and not h["passed"]
    assert "chi2" in huber.checks["failed"]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["output-error", "joint"])
def test_understated_pose_noise_fails_and_scales_the_uncertainty(fit, method):
    """The noise stated 5x too small: chi2 fails, S is 5x the honest fit's, one warning line
    names the Birge ratio and the likely causes; the covariance (so std) and the predicted
    error come out as the honest fit's (scaled by S^2 and S) and are marked unreliable."""
    honest = fit("clean", method, pose_noise=SIGMA)
    cal = fit("clean", method, pose_noise=_under(SIGMA, 5.0))
    g, h = cal.checks["goodness"], honest.checks["goodness"]
    assert not g["passed"] and g["p_value"] < 1e-3 and "chi2" in cal.checks["failed"]
    np.testing.assert_allclose(g["birge_ratio"], 5.0 * h["birge_ratio"], rtol=1e-4)
    assert g["scaled_by"] == g["birge_ratio"] and not g["reliable"]
    assert not cal.predicted["reliable"] and cal.predicted["scaled_by"] == g["scaled_by"]
    # unscaled, the covariance would be 1/25 of the honest one's: S^2 restores it
    ratio = h["birge_ratio"] ** 2 / max(1.0, h["birge_ratio"]) ** 2
    np.testing.assert_allclose(cal.covariance, ratio * np.asarray(honest.covariance),
                               rtol=1e-3, atol=1e-3 * np.abs(honest.covariance).max())  # fmt: skip
    np.testing.assert_allclose(cal.std, np.sqrt(ratio) * np.asarray(honest.std), rtol=1e-3,
                               atol=1e-3 * np.nanmax(honest.std))  # fmt: skip
    key = "mean" if method == "output-error" else "pos_err_mean_m"
    np.testing.assert_allclose(cal.predicted[key], np.sqrt(ratio) * honest.predicted[key],
                               rtol=1e-3)  # fmt: skip
    info, warn = goodness_lines(g)
    assert len(warn) == 1, warn
    assert f"residuals {g['birge_ratio']:.3g}x the stated pose noise" in warn[0]
    assert "likely causes" in warn[0] and "--sessions auto" in warn[0]
    assert "unreliable" in warn[0]


@pytest.mark.slow
def test_overstated_pose_noise_is_said_and_not_scaled(fit):
    """The noise stated 10x too large: chi2/dof ~ 0.01, the test passes its upper tail but
    says the stated noise is larger than the data show; nothing is scaled (S < 1)."""
    cal = fit("clean", "output-error", pose_noise=(10 * SIGMA[0], 10 * SIGMA[1]))
    g = cal.checks["goodness"]
    assert g["passed"] and g["too_small"] and g["reduced_chi_square"] < 0.02
    assert g["scaled_by"] == 1.0 and g["reliable"] and cal.checks["failed"] == []
    info, warn = goodness_lines(g)
    assert len(warn) == 1 and "the stated pose noise is larger than the data show" in warn[0]
    honest = fit("clean", "output-error", pose_noise=SIGMA)
    # 100x the variance the honest fit's covariance has before its own scaling
    s = max(1.0, honest.checks["goodness"]["birge_ratio"])
    want = 100 * np.asarray(honest.covariance) / s**2
    np.testing.assert_allclose(cal.covariance, want, rtol=1e-3, atol=1e-3 * np.abs(want).max())


def test_without_a_stated_noise_chi2_is_untested(fit):
    """No stated noise: only the dof, nothing tested or scaled; the line names the flag."""
    cal = fit("clean", "joint")
    g = cal.checks["goodness"]
    assert not g["tested"] and g["noise"] == "estimated" and g["scaled_by"] == 1.0
    assert g["dof"] == 6 * N - 42 and cal.checks["failed"] == []
    info, warn = goodness_lines(g)
    assert warn == [] and "no stated noise" in info[0] and "--pose-noise" in info[0]


@pytest.mark.slow
def test_the_joint_chi2_agrees_with_the_output_error_chi2(fit):
    """The joint method's chi2 (its leg residuals mapped to pose errors) is, to first order,
    the output-error fit's: within 2 %, the same dof."""
    oe = fit("clean", "output-error", pose_noise=SIGMA).checks["goodness"]
    joint = fit("clean", "joint", pose_noise=SIGMA).checks["goodness"]
    assert joint["dof"] == oe["dof"] and joint["passed"]
    np.testing.assert_allclose(joint["chi_square"], oe["chi_square"], rtol=0.02)


@pytest.fixture(scope="module")
def fixed_leg(campaign):
    """A fixed-leg campaign: 12 configurations a leg, noise V, rows sorted by leg."""
    sim = sj.simulate_measurements(jax.random.PRNGKey(3), campaign.truth, configurations=12,
                                   noise="V")  # fmt: skip
    assert np.all(sim.complete)
    return sim.measurements


def _per_leg_chi2(geometry, m, noise):
    """Each row's fixed-leg residual, centred per leg (the per-leg fit matches a group's
    mean length), over its first-order std under the pose noise."""
    base, plate = np.asarray(geometry.base), np.asarray(geometry.plate)
    rot, trans = np.asarray(m.rotation), np.asarray(m.translation)
    leg = np.asarray(m.fixed_leg) - 1
    rows = np.arange(len(leg))
    a = np.einsum("nij,nj->ni", rot, plate[leg])
    v = base[leg] - a - trans
    length = np.linalg.norm(v, axis=1)
    h = length - np.asarray(geometry.offsets)[leg] - np.asarray(m.commands)[rows, leg]
    for k in range(6):
        h[leg == k] -= h[leg == k].mean()
    u = v / length[:, None]
    sd = np.sqrt(noise[1] ** 2 + noise[0] ** 2 * np.sum(np.cross(a, u) ** 2, axis=1))
    return float(np.sum((h / sd) ** 2))


@pytest.mark.slow
def test_per_leg_chi2_against_its_own_residuals(campaign, fixed_leg):
    """The per-leg method's chi2: its fixed-leg residuals against their propagated std, N -
    42 dof; honest noise passes, noise stated 5x too small fails with S 5x."""
    nominal = campaign.nominal
    honest = sj.calibrate(nominal, fixed_leg, method="per-leg", pose_noise=SIGMA)
    g = honest.checks["goodness"]
    assert g["tested"] and g["passed"] and g["dof"] == 72 - 42
    np.testing.assert_allclose(g["chi_square"], _per_leg_chi2(honest.geometry, fixed_leg, SIGMA),
                               rtol=1e-9)  # fmt: skip
    np.testing.assert_allclose(g["p_value"], stats.chi2.sf(g["chi_square"], g["dof"]), rtol=1e-6)
    cal = sj.calibrate(nominal, fixed_leg, method="per-leg", pose_noise=_under(SIGMA, 5.0))
    bad = cal.checks["goodness"]
    assert not bad["passed"] and "chi2" in cal.checks["failed"] and not bad["reliable"]
    np.testing.assert_allclose(bad["birge_ratio"], 5 * g["birge_ratio"], rtol=1e-4)


@pytest.fixture(scope="module")
def points(campaign):
    """Three targets at the true poses of the free campaign, 0.01 mm Gaussian noise."""
    sim = campaign.sim
    rot, trans = np.asarray(sim.true_rotation), np.asarray(sim.true_translation)
    p = np.einsum("nij,kj->nki", rot, TARGETS) + trans[:, None]
    p = p + 1e-5 * np.random.default_rng(0).standard_normal(p.shape)
    m = campaign.clean
    return PointMeasurements(np.asarray(m.fixed_leg), np.asarray(m.commands), p)


@pytest.mark.slow
def test_point_chi2_under_the_stated_instrument_noise(campaign, points):
    """Output-error with target points and `instrument_noise`: chi2 = sum ((R q + t -
    measured) / sigma)^2 by an independent FK, dof = 3 K N - rank, p against scipy; the
    noise stated 4x too small fails; instrument_noise on poses is refused."""
    cal = sj.calibrate(campaign.nominal, points, method="output-error", targets=TARGETS,
                       instrument_noise=1e-5)  # fmt: skip
    g = cal.checks["goodness"]
    assert g["tested"] and g["what"] == "point" and g["passed"], g
    m = campaign.clean
    r_fk, t_fk = _fk(cal.geometry, np.asarray(m.commands), np.asarray(campaign.sim.true_rotation),
                     np.asarray(campaign.sim.true_translation))  # fmt: skip
    pred = np.einsum("nij,kj->nki", r_fk, TARGETS) + t_fk[:, None]
    want = float(np.sum(((pred - points.points) / 1e-5) ** 2))
    np.testing.assert_allclose(g["chi_square"], want, rtol=1e-6)
    assert g["dof"] == 3 * len(TARGETS) * N - cal.rank
    np.testing.assert_allclose(g["p_value"], stats.chi2.sf(want, g["dof"]), rtol=1e-5)
    assert cal.instrument_noise == (None, 1e-5)
    low = sj.calibrate(campaign.nominal, points, method="output-error", targets=TARGETS,
                       instrument_noise=2.5e-6)  # fmt: skip
    b = low.checks["goodness"]
    assert not b["passed"] and "chi2" in low.checks["failed"]
    np.testing.assert_allclose(b["birge_ratio"], 4 * g["birge_ratio"], rtol=1e-3)
    assert f"residuals {b['birge_ratio']:.3g}x the stated point noise" in goodness_lines(b)[1][0]
    with pytest.raises(ValueError, match="instrument_noise"):
        sj.calibrate(campaign.nominal, m, method="output-error", instrument_noise=1e-5)
    with pytest.raises(ValueError, match="instrument_noise"):
        sj.calibrate(campaign.nominal, m, method="joint", instrument_noise=1e-5)


@pytest.mark.slow
def test_distance_chi2_under_the_stated_instrument_noise(campaign):
    """Output-error with distances and `instrument_noise`: chi2 = sum ((|pivot - R tool -
    t| - measured) / sigma)^2 by an independent FK, dof = N - rank."""
    sim = sj.simulate_free_poses(jax.random.PRNGKey(4), campaign.truth, 100)
    m = sim.measurements
    setup = DistanceSetup(pivot=np.array([0.3, 0.2, 0.4]), tool=np.array([0.02, 0.01, 0.05]))
    d = np.asarray(measured_distances(setup, m.rotation, m.translation))
    d = d + 1e-5 * np.random.default_rng(1).standard_normal(d.shape)
    data = DistanceMeasurements(np.asarray(m.fixed_leg), np.asarray(m.commands), d)
    cal = sj.calibrate(campaign.nominal, data, method="output-error", distance_setup=setup,
                       instrument_noise=1e-5)  # fmt: skip
    g = cal.checks["goodness"]
    assert g["tested"] and g["what"] == "distance" and g["passed"], g
    r_fk, t_fk = _fk(cal.geometry, np.asarray(m.commands), np.asarray(m.rotation),
                     np.asarray(m.translation))  # fmt: skip
    pred = np.linalg.norm(setup.pivot - r_fk @ setup.tool - t_fk, axis=1)
    want = float(np.sum(((pred - d) / 1e-5) ** 2))
    np.testing.assert_allclose(g["chi_square"], want, rtol=1e-6)
    assert g["dof"] == 100 - cal.rank
    np.testing.assert_allclose(g["p_value"], stats.chi2.sf(want, g["dof"]), rtol=1e-5)


def test_load_noise_reads_the_optional_key_in_the_file_units(tmp_path):
    t = tmp_path / "t.json"
    t.write_text(json.dumps({"targets": [[10, 0, 0]], "units": "mm", "noise": 0.01}))
    assert load_noise(t, "points") == pytest.approx(1e-5, rel=1e-12)
    t.write_text(json.dumps({"targets": [[0.01, 0, 0]]}))
    assert load_noise(t, "points") is None
    s = tmp_path / "s.json"
    s.write_text(json.dumps({"pivot": [0.3, 0.2, 0.4], "tool": [0, 0, 0.05], "noise": 2e-6}))
    assert load_noise(s, "distances") == 2e-6
    for bad in ('"x"', "-1", "0", "true", "[1e-5]", "null"):
        t.write_text('{"targets": [[0.01, 0, 0]], "noise": ' + bad + "}")
        with pytest.raises(InputError, match='"noise"') as e:
            load_noise(t, "points")
        assert str(t) in str(e.value) and "\n" not in str(e.value)


# --- the row order ----------------------------------------------------------------------


def _assert_station_step(cal, first=HALF):
    steps = _steps(cal)
    assert len(steps) == 1, steps
    assert abs(steps[0]["row_index"] - first) <= 2 and steps[0]["model"] == "station", steps
    assert "row order" in cal.checks["failed"] and cal.checks["row_order"]["suspected"]
    return steps[0]


def test_a_moved_station_is_named_at_its_first_row(fit):
    """The rows from index 30 on measured from a station moved 2 deg and 37 mm: the joint
    fit names a station move from that row (within 2), confirmed by a refit whose frame is
    the move; its line gives the spreadsheet row and what to do."""
    cal = fit("moved", "joint")
    step = _assert_station_step(cal)
    assert step["confirmed"]
    np.testing.assert_allclose(step["refit"]["rotation_rad"], np.radians(2.0), rtol=0.05)
    np.testing.assert_allclose(step["refit"]["translation_m"], 0.037 * SHIFT, atol=2e-3)
    rows = np.arange(N) + 2  # a plain file: header row 1, the first data row 2
    lines = step_lines(cal.checks["row_order"], "joint", rows)
    assert len(lines) == 1
    assert lines[0].startswith(f"the rows change from row {step['row_index'] + 2} on")
    assert "moved instrument station" in lines[0] and "--sessions auto" in lines[0]


@pytest.mark.slow
@pytest.mark.parametrize("data, method, noise", [
    ("moved", "joint", SIGMA), ("moved", "output-error", None),
    ("moved_small", "output-error", SIGMA)])  # fmt: skip
def test_a_moved_station_is_named_by_every_method_and_noise(fit, data, method, noise):
    """The station move named by the output-error and the joint fits, with and without a
    stated noise (with it chi2 fails too, by a hundred noise std and more). With the noise
    stated the joint fit's first scan names a bumped target, which the confirming refit
    turns into the station; the output-error fit is given the smaller move (0.5 deg, 10 mm)
    there: the larger one takes it 275 iterations (35 s)."""
    cal = fit(data, method, pose_noise=noise)
    _assert_station_step(cal)
    if noise is not None:
        assert "chi2" in cal.checks["failed"] and cal.checks["goodness"]["birge_ratio"] > 100


@pytest.mark.slow
@pytest.mark.parametrize("method", ["joint", "output-error"])
@pytest.mark.parametrize("noise", [None, SIGMA])
def test_clean_data_has_no_step_and_no_drift(fit, method, noise):
    cal = fit("clean", method, pose_noise=noise)
    ro = cal.checks["row_order"]
    assert ro["tested"] and ro["rows"] == N and ro["p_value"] >= 1e-3
    assert ro["steps"] == [] and not ro["suspected"] and not ro["drift"]["named"]
    assert cal.checks["failed"] == []
    info, warn = check_lines(cal, np.arange(N) + 2, "x")
    assert warn == [] and any(x.startswith("row order: no step or drift") for x in info)


@pytest.mark.slow
@pytest.mark.parametrize("first, noise", [
    (30, None), (30, SIGMA),
    (40, None)])  # fmt: skip
def test_per_leg_names_the_step_and_points_to_the_other_methods(campaign, fixed_leg, first,
                                                                noise):  # fmt: skip
    """A fixed-leg campaign (rows sorted by leg, 12 a leg) whose station moved inside a
    leg's group: the per-leg fit names the station move; its line says that the per-leg
    method cannot fit sessions and names the methods that can."""
    moved = _moved(fixed_leg, first, _move(2.0, 37.0))
    cal = sj.calibrate(campaign.nominal, moved, method="per-leg", pose_noise=noise)
    assert not cal.problems()
    if first == 40:  # inside leg 4's group, legs 5-6 wholly moved: each of their legs
        # absorbs the move in its own base joint, so the step is leg 4's own, in its group
        steps = cal.checks["row_order"]["steps"]
        assert cal.checks["row_order"]["within_groups"] and len(steps) == 1
        assert steps[0]["model"] == "group level" and abs(steps[0]["row_index"] - 40) <= 2
    elif noise is not None:  # the per-leg linearisation, with no refit to confirm the
        # model, may name a large station move a target: the row and the pointer hold
        steps = cal.checks["row_order"]["steps"]
        assert len(steps) == 1 and abs(steps[0]["row_index"] - first) <= 2, steps
    else:
        _assert_station_step(cal, first=first)
    assert cal.sessions is None  # per-leg: never refitted with sessions
    lines = step_lines(cal.checks["row_order"], "per-leg", np.arange(72) + 2)
    assert len(lines) == 1 and "the per-leg method cannot fit sessions" in lines[0]
    assert "--method output-error or joint" in lines[0]
    assert "sorted by leg" not in lines[0]  # not at a group's start
    with pytest.raises(ValueError, match="per-leg"):
        sj.calibrate(campaign.nominal, moved, method="per-leg", sessions="auto")


@pytest.mark.slow
@pytest.mark.parametrize("method", ["joint", "output-error"])
def test_a_session_column_is_scanned_within_each_session(campaign, method):
    """Properly labelled moved data: no step (each session scanned alone), and the summary
    line says so."""
    cal = sj.calibrate(campaign.nominal, campaign.moved, method=method,
                       sessions=campaign.labels)  # fmt: skip
    ro = cal.checks["row_order"]
    assert ro["tested"] and ro["steps"] == [] and cal.checks["failed"] == []
    info, warn = check_lines(cal, np.arange(N) + 2, "x")
    assert warn == [] and any("scanned within each session" in x for x in info)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["joint", "output-error"])
def test_auto_sessions_calibrate_with_the_detected_session(campaign, method):
    """sessions="auto" on the unlabelled moved data: a session from the detected row on,
    marked detected, and a calibration as the session column's (the same rows: the same
    fit)."""
    auto = sj.calibrate(campaign.nominal, campaign.moved, method=method, sessions="auto")
    labelled = sj.calibrate(campaign.nominal, campaign.moved, method=method,
                            sessions=campaign.labels)  # fmt: skip
    assert list(auto.sessions) == ["s1", "s2"]
    assert all(s["detected"] for s in auto.sessions.values())
    det = auto.checks["detected_sessions"]
    assert len(det["first_rows"]) == 1 and abs(det["first_rows"][0] - HALF) <= 2
    assert auto.sessions["s2"]["rows"] == N - det["first_rows"][0]
    assert auto.checks["failed"] == [] and _steps(auto) == []
    # the geometry within 0.1 mm of the column's, the frame within 1e-3 (rad, m)
    for field in ("base", "plate", "offsets"):
        a, b = np.asarray(getattr(auto.geometry, field)), np.asarray(getattr(labelled.geometry,
                                                                              field))  # fmt: skip
        assert np.abs(a - b).max() < 1e-4, field
    ma, mb = (np.asarray(s["matrix"]) for s in (auto.sessions["s2"], labelled.sessions["tuesday"]))
    assert np.abs(ma[:3, :3] - mb[:3, :3]).max() < 1e-3
    assert np.abs(ma[:3, 3] - mb[:3, 3]).max() < 1e-3
    # without a move, "auto" is the plain fit
    plain = sj.calibrate(campaign.nominal, campaign.clean, method=method, sessions="auto")
    assert plain.sessions is None
    assert plain.checks["detected_sessions"] == {"steps": [], "first_rows": []}


def _drifting(m, deg, mm):
    """`m` measured from a frame that turns and shifts steadily, 0 at the first row to (deg,
    mm) at the last."""
    s = np.arange(len(np.asarray(m.commands))) / (len(np.asarray(m.commands)) - 1)
    rot = np.stack([_so3(np.radians(deg) * AXIS * f) for f in s])
    r = np.einsum("nij,njk->nik", rot, np.asarray(m.rotation))
    t = np.einsum("nij,nj->ni", rot, np.asarray(m.translation)) + 1e-3 * mm * SHIFT * s[:, None]
    return dataclasses.replace(m, rotation=r, translation=t)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["joint", "output-error"])
def test_a_slow_drift_is_named_a_drift_not_a_session(campaign, method):
    cal = sj.calibrate(campaign.nominal, _drifting(campaign.clean, 1.0, 20.0), method=method)
    ro = cal.checks["row_order"]
    assert ro["drift"]["named"] and ro["drift"]["p_value"] < 1e-3
    assert ro["steps"] == [] and cal.sessions is None
    assert "drift" in cal.checks["failed"] and "row order" not in cal.checks["failed"]
    lines = step_lines(ro, method, np.arange(N) + 2)
    assert len(lines) == 1 and "drift" in lines[0] and "not a session" in lines[0]
    auto = sj.calibrate(campaign.nominal, _drifting(campaign.clean, 1.0, 20.0), method=method,
                        sessions="auto")  # fmt: skip
    assert auto.sessions is None  # a drift is no session to detect


def _remounted_tool(m):
    """`m` with the measured plate frame another from row index 30 on: a marker set
    remounted by 1 deg and 10 mm, plate side (R -> R exp(w), t -> t + R tau)."""
    late = np.arange(N) >= HALF
    rot, trans = np.asarray(m.rotation).copy(), np.asarray(m.translation).copy()
    trans[late] += rot[late] @ (0.01 * SHIFT)
    rot[late] = rot[late] @ _so3(np.radians(1.0) * AXIS)
    return dataclasses.replace(m, rotation=rot, translation=trans)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["joint", "output-error"])
def test_the_scan_names_a_remounted_tool_a_tool(campaign, method):
    """The row-order scan itself (no confirming refit) names the plate-side move "tool",
    with its size."""
    cal = sj.calibrate(campaign.nominal, _remounted_tool(campaign.clean), method=method,
                       confirm_steps=False)  # fmt: skip
    steps = _steps(cal)
    assert len(steps) == 1 and steps[0]["model"] == "tool", steps
    assert abs(steps[0]["row_index"] - HALF) <= 2
    np.testing.assert_allclose(steps[0]["rotation_rad"], np.radians(1.0), rtol=0.05)
    np.testing.assert_allclose(steps[0]["translation_m"], 0.01, rtol=0.05)
    assert "marker set or tool" in step_lines(cal.checks["row_order"], method)[0]


@pytest.mark.slow
def test_a_remounted_tool_stays_a_tool_after_the_confirmation(campaign):
    cal = sj.calibrate(campaign.nominal, _remounted_tool(campaign.clean), method="joint")
    steps = _steps(cal)
    assert len(steps) == 1 and steps[0]["model"] == "tool", steps


# --- the prediction against the cross-validation ----------------------------------------


@pytest.mark.slow
def test_the_prediction_against_the_cross_validation_on_misfit_data(fit):
    """With a stated noise and folds: clean data pass; on the moved station the
    cross-validated leg residual is far beyond the stated noise and the unscaled prediction
    (chi2 fails), and the check compares it with both as the Birge ratio scales them (no
    second alarm for what chi2 already names)."""
    clean = fit("clean", "joint", pose_noise=SIGMA, folds=5)
    p = clean.checks["prediction"]
    assert p["passed"] and p["failed_folds"] == [] and "prediction" not in clean.checks["failed"]
    np.testing.assert_allclose(p["cross_validated_rms_m"], clean.cross_validation["rms_m"])
    cal = fit("moved", "joint", pose_noise=SIGMA, folds=5)
    p, s = cal.checks["prediction"], cal.checks["goodness"]["scaled_by"]
    assert "chi2" in cal.checks["failed"] and s > 100 and p["scaled_by"] == s
    assert p["cross_validated_rms_m"] > 10 * p["expected_rms_m"] / s
    assert p["passed"] == (p["cross_validated_rms_m"] <= 1.25 * p["expected_rms_m"]
                           or p["cross_validated_rms_m"] - p["expected_rms_m"]
                           <= 3 * p["fold_standard_error_m"])  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("method", ["output-error", "joint"])
def test_an_understated_noise_fails_chi2_alone(fit, method):
    """A noise stated 5x too small fails chi2 alone: the prediction check expects the
    cross-validated error from the noise and the prediction as the Birge ratio scales them."""
    honest = fit("clean", method, pose_noise=SIGMA, folds=5)
    assert honest.checks["failed"] == [] and honest.checks["prediction"]["passed"]
    cal = fit("clean", method, pose_noise=_under(SIGMA, 5.0), folds=5)
    assert cal.checks["failed"] == ["chi2"]


def _hand_made(checks, cv=None, method="joint"):
    checks = dict(checks)
    checks["failed"] = failed(checks)
    return types.SimpleNamespace(checks=checks, method=method, sessions=None,
                                 cross_validation=cv)  # fmt: skip


_GOOD = {"noise": "stated", "tested": True, "what": "pose", "chi_square": 300.0, "dof": 318,
         "reduced_chi_square": 300 / 318, "birge_ratio": (300 / 318) ** 0.5, "p_value": 0.7,
         "p_value_low": 0.3, "passed": True, "too_small": False, "scaled_by": 1.0,
         "reliable": True}  # fmt: skip
_ROW_ORDER = {"tested": True, "rows": 60, "draws": 199, "alpha": 1e-3, "steps": [],
              "notes": [], "drift": None, "suspected": False, "p_value": 0.5}  # fmt: skip


def test_check_lines_name_failed_folds_and_the_prediction():
    """`check_lines` on hand-made checks: a prediction that fails and folds that did not
    converge each give one warning line; the names in `failed`."""
    pred = {"cross_validated_rms_m": 1e-3, "expected_rms_m": 1e-4,
            "fold_standard_error_m": 1e-5, "passed": False, "failed_folds": [2, 4]}  # fmt: skip
    cal = _hand_made({"goodness": _GOOD, "row_order": _ROW_ORDER, "prediction": pred})
    assert cal.checks["failed"] == ["prediction", "folds"]
    info, warn = check_lines(cal, np.arange(60) + 2, "leg residual")
    assert len(warn) == 2, warn
    assert "cross-validated leg residual error 0.001 m is larger" in warn[0]
    assert "understates the real one" in warn[0]
    assert warn[1].startswith("cross-validation folds 2, 4 did not converge")
    assert any(x.startswith("goodness of fit: chi2 300") for x in info)
    assert any(x.startswith("row order: no step or drift") for x in info)
    # no prediction (no stated noise), but a fold that did not converge: still said
    cal = _hand_made({"goodness": _GOOD, "row_order": _ROW_ORDER, "prediction": None},
                     cv={"folds": 5, "failed_folds": [3]})  # fmt: skip
    warn = check_lines(cal, np.arange(60) + 2, "leg residual")[1]
    assert len(warn) == 1 and warn[0].startswith("cross-validation folds 3 did not converge")


def test_the_determined_verdict_never_stands_alone_beside_a_failed_check():
    plain = "every parameter combination beyond the gauge is determined"
    clean = _hand_made({"goodness": _GOOD, "row_order": _ROW_ORDER, "prediction": None})
    assert determined_line(clean) == plain
    bad_g = dict(_GOOD, passed=False, reliable=False, p_value=1e-9)
    steps = dict(_ROW_ORDER, suspected=True, steps=[{"row_index": 30, "model": "station"}])
    for checks, names in (
        ({"goodness": bad_g, "row_order": _ROW_ORDER}, "chi2 check "),
        ({"goodness": _GOOD, "row_order": steps}, "row order check "),
        ({"goodness": bad_g, "row_order": steps}, "chi2, row order checks"),
        ({"goodness": _GOOD, "row_order": dict(_ROW_ORDER, drift={"named": True})}, "drift"),
    ):
        line = determined_line(_hand_made(dict(checks, prediction=None)))
        assert line.startswith(plain + " by these rows, but the fit fails its " + names), line
        assert "determined is not accurate" in line
