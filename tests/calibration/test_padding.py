"""Issue 55: programs keyed by the bucket, the method and the options only. Campaigns of one
bucket share every compiled program whatever their groups' sizes or session labels, and
the padded programs give the unpadded results."""

import dataclasses
from importlib import resources

import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.calibration import cross_validation, kernel, uncertainty, verification
from stewart_jax.calibration.output_error.model import Model
from stewart_jax.campaign.measurement import take_rows
from stewart_jax.model.geometry import joint_parameters
from stewart_jax.numerics.cache import CompilationWatch

EXAMPLE = resources.files("stewart_jax") / "data" / "example"


@pytest.fixture(scope="module")
def example():
    nominal = sj.load_geometry(EXAMPLE / "nominal.json")
    return nominal, sj.load_measurements(EXAMPLE / "measurements.csv")


def _x(cal):
    return np.asarray(joint_parameters(cal.geometry))


def test_groups_below_the_lift_size_share_the_bucket_and_give_the_unpadded_fit(example,
                                                                               monkeypatch):
    """The first 102 rows leave leg 6 a group of 12, below the per-leg lift's 16: the
    traced gate gives the fit the exact stages give (compiled for those data alone)."""
    nominal, m = example
    first = take_rows(m, np.arange(102))
    sj.calibrate(nominal, m, method="joint", folds=0)  # the bucket's program
    watch = CompilationWatch(None)
    cal = sj.calibrate(nominal, first, method="joint", folds=0)
    assert watch.summary()["compiled"] == 0, "a group's size selected a program"
    # the stages as these data alone chose them before (no per-leg lift: a group of 12),
    # compiled for them
    monkeypatch.setattr(kernel, "_bucket_stages",
                        lambda method, have, per_leg, g, r: (per_leg, (False, True)))
    exact = sj.calibrate(nominal, first, method="joint", folds=0)
    assert exact.start == cal.start
    std = np.sqrt(np.diagonal(exact.covariance, axis1=-2, axis2=-1))
    assert np.all(np.abs(_x(cal) - _x(exact)) <= 1e-3 * std)
    assert np.all(np.abs(np.asarray(cal.diagnostics.iterations)
                         - np.asarray(exact.diagnostics.iterations)) <= 1)
    assert np.isnan(cal.lift_condition).all() == np.isnan(exact.lift_condition).all()
    # zero (padded) rows add no singular value: the rank decisions are the unpadded fit's
    np.testing.assert_array_equal(np.asarray(cal.diagnostics.rank),
                                  np.asarray(exact.diagnostics.rank))  # fmt: skip
    np.testing.assert_allclose(np.asarray(cal.diagnostics.singular_values),
                               np.asarray(exact.diagnostics.singular_values), rtol=1e-6)


@pytest.mark.parametrize("method", ["joint", "per-leg"])
def test_cross_validation_padded_is_the_unpadded(example, method, monkeypatch):
    nominal, m = example
    first = take_rows(m, np.arange(102))
    used = np.ones(102, bool)
    cal = sj.calibrate(nominal, first, method=method, folds=0)
    padded = cross_validation.cross_validate(cal.geometry, first, used, 5, method=method)
    monkeypatch.setattr(cross_validation, "padded_size", lambda n: n)
    plain = cross_validation.cross_validate(cal.geometry, first, used, 5, method=method)
    np.testing.assert_allclose(padded["fold_rms_m"], plain["fold_rms_m"], rtol=1e-9)
    assert padded["converged_folds"] == plain["converged_folds"]


def test_prediction_and_verification_padded_are_the_unpadded(example):
    nominal, m = example
    cal = sj.calibrate(nominal, m, method="joint", folds=0)
    rows = np.arange(37)  # bucket 40: three copies padded
    c, r, t = (np.asarray(a)[rows] for a in (m.commands, m.rotation, m.translation))
    key = np.zeros(2, np.uint32)
    got = sj.predicted_pose_error(cal.geometry, cal.full_covariance, c, poses=(r, t))
    valid, pos, rot = uncertainty._pose_error_draws_at.program(  # unpadded
        cal.geometry, cal.full_covariance, c, r, t, key, 2000)
    assert got["poses"] == int(np.sum(valid))
    np.testing.assert_allclose(got["pos_err_mean_m"], np.mean(np.asarray(pos)), rtol=1e-12)
    e = verification.verification_residuals(cal.geometry, c, r, t)
    plain = verification.verification_residuals.program(cal.geometry, c, r, t)  # unpadded
    assert e.position_m.shape == (37,)
    np.testing.assert_allclose(e.position_m, np.asarray(plain.position_m), rtol=1e-12)


def test_session_labels_are_no_part_of_a_program_key():
    a = Model("poses", 7, 0, False, 1, ("day2",))
    b = dataclasses.replace(a, session_labels=("B",))
    assert jax.tree.structure(a) == jax.tree.structure(b)
    assert a.names()[-6:] == tuple(f"session day2 {q}" for q in
                                   ("rot_x", "rot_y", "rot_z", "x", "y", "z"))  # fmt: skip
