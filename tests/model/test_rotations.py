import jax
import numpy as np
from scipy.spatial.transform import Rotation

from stewart_jax.model.rotations import (
    matrix_to_quaternion,
    quaternion_to_matrix,
    rotation_angle,
    so3_exp,
)


def _rotations(n=200, seed=0):
    return Rotation.random(n, random_state=seed)


def test_quaternion_to_matrix_matches_scipy():
    r = _rotations()
    q = r.as_quat(scalar_first=True)
    np.testing.assert_allclose(jax.vmap(quaternion_to_matrix)(q), r.as_matrix(), atol=1e-14)


def test_matrix_to_quaternion_round_trip_including_half_turns():
    r = _rotations()
    half = Rotation.from_rotvec(
        np.pi
        * np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]])
        / np.linalg.norm([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]], axis=1)[:, None]
    )
    mats = np.concatenate([r.as_matrix(), half.as_matrix(), np.eye(3)[None]])
    q = np.asarray(jax.vmap(matrix_to_quaternion)(mats))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(jax.vmap(quaternion_to_matrix)(q), mats, atol=1e-14)


def test_so3_exp_matches_scipy_at_all_scales():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(50, 3))
    for scale in (1e-9, 1e-5, 0.1, 1.0, 3.0):
        v = w / np.linalg.norm(w, axis=1, keepdims=True) * scale
        np.testing.assert_allclose(
            jax.vmap(so3_exp)(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-15
        )


def test_rotation_angle_is_accurate_at_small_angles():
    for angle in (1e-12, 1e-9, 1e-6, 0.3, 3.0):
        axis = np.array([0.3, -0.5, 0.81])
        R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        np.testing.assert_allclose(rotation_angle(R), angle, rtol=1e-9)
