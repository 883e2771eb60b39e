import dataclasses

import jax
import numpy as np
import pytest

import stewart_jax as sj


def test_paper_leg1_matches_table1(paper):
    t1 = sj.table1_leg1()
    leg1 = np.r_[paper.base[0], paper.plate[0]]
    np.testing.assert_allclose(leg1, t1["nominal"], atol=5e-5)  # Table I has 4 decimals


def test_paper_radii_and_planarity(paper):
    np.testing.assert_allclose(np.linalg.norm(np.asarray(paper.base)[:, :2], axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(paper.plate)[:, :2], axis=1), 0.6)
    assert np.all(np.asarray(paper.base)[:, 2] == 0) and np.all(np.asarray(paper.plate)[:, 2] == 0)
    np.testing.assert_array_equal(paper.offsets, np.zeros(6))


def test_table1_actual_is_within_paper_perturbation():
    t1 = sj.table1_leg1()
    assert np.max(np.abs(t1["actual"] - t1["nominal"])) <= 0.03


def test_geometry_is_a_frozen_pytree(paper):
    leaves = jax.tree.leaves(paper)
    assert [leaf.shape for leaf in leaves] == [(6, 3), (6, 3), (6,), (6,)]
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper.base = None
    doubled = jax.jit(lambda g: jax.tree.map(lambda x: 2 * x, g))(paper)
    np.testing.assert_allclose(doubled.base, 2 * np.asarray(paper.base))


def test_perturb_is_deterministic_and_bounded(paper):
    key = jax.random.PRNGKey(3)
    a = sj.perturb_geometry(key, paper, 0.02, 0.01)
    b = sj.perturb_geometry(key, paper, 0.02, 0.01)
    c = sj.perturb_geometry(jax.random.PRNGKey(4), paper, 0.02, 0.01)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.base, c.base)
    d = np.abs(np.asarray(a.base) - np.asarray(paper.base))
    assert d.max() <= 0.02 and d.max() > 0.01  # bounded, and actually spread over the range
    assert np.abs(np.asarray(a.offsets)).max() <= 0.01


def test_float64_is_enabled():
    assert jax.numpy.zeros(1).dtype == np.float64


def test_wrong_shapes_are_a_clear_error(paper):
    bad = sj.Geometry(base=np.zeros((5, 3)), plate=paper.plate, offsets=paper.offsets)
    with pytest.raises(ValueError, match=r"Geometry.base must have shape \(6, 3\)"):
        sj.inverse_kinematics(bad, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="Geometry.offsets"):
        sj.forward_kinematics(sj.Geometry(paper.base, paper.plate, np.zeros(5)), np.ones(6))
