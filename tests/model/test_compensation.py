"""Problem 4 on a machine: `leg_commands` against an independent numpy computation, and the
controller angle convention (X Y Z A B C) against scipy's extrinsic x-y-z Euler angles."""

import csv

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.model.rotations import abc_to_matrix, matrix_to_abc


def test_abc_is_extrinsic_xyz_and_round_trips():
    rng = np.random.default_rng(0)
    abc = rng.uniform([-170, -89, -170], [170, 89, 170], size=(50, 3))
    ours = abc_to_matrix(abc)
    # scipy's lowercase "xyz": about the fixed x, then y, then z axes: R = Rz(C) Ry(B) Rx(A)
    np.testing.assert_allclose(ours, Rotation.from_euler("xyz", abc, degrees=True).as_matrix(),
                               atol=1e-15)  # fmt: skip
    np.testing.assert_allclose(matrix_to_abc(ours), abc, atol=1e-9)
    np.testing.assert_allclose(abc_to_matrix(abc[3]), ours[3], atol=0)  # one pose, numpy
    # gimbal lock: B = +-90 deg; the matrix still round-trips
    for b in (90.0, -90.0):
        locked = abc_to_matrix(np.array([20.0, b, -35.0]))
        np.testing.assert_allclose(abc_to_matrix(matrix_to_abc(locked)), locked, atol=1e-12)


def test_pi_uvw_is_intrinsic_xyz_and_round_trips(tmp_path):
    """PI's U -> V -> W about axes that move with the platform: scipy's intrinsic "XYZ";
    a poses file in PI's columns reads as such and writes back to the same angles."""
    from stewart_jax.campaign.io.poses import read_poses, save_corrected_poses
    from stewart_jax.model.rotations import matrix_to_uvw, uvw_to_matrix

    rng = np.random.default_rng(4)
    uvw = rng.uniform([-170, -89, -170], [170, 89, 170], size=(30, 3))
    want = Rotation.from_euler("XYZ", uvw, degrees=True).as_matrix()
    np.testing.assert_allclose(uvw_to_matrix(uvw), want, atol=1e-15)
    np.testing.assert_allclose(matrix_to_uvw(want), uvw, atol=1e-9)
    xyz = rng.uniform(-5, 5, size=(30, 3))
    lines = ["W,V,U,Z,Y,X"] + [",".join(f"{v:.17g}" for v in (*a[::-1], *p[::-1]))
                               for a, p in zip(uvw, xyz)]  # fmt: skip
    (tmp_path / "pi.csv").write_text("\n".join(lines) + "\n")
    poses = read_poses(tmp_path / "pi.csv", units="mm")
    assert poses.pose_format == "xyzuvw" and poses.columns == ("W", "V", "U", "Z", "Y", "X")
    np.testing.assert_allclose(poses.rotation, want, atol=1e-15)
    np.testing.assert_allclose(poses.translation, xyz * 1e-3, atol=1e-18)
    n = len(xyz)
    save_corrected_poses(tmp_path / "out.csv", poses.rotation, poses.translation,
                         np.ones(n, bool), np.zeros(n), np.zeros(n), [""] * n,
                         poses.row_numbers, "xyzuvw", "mm", poses.columns)  # fmt: skip
    with open(tmp_path / "out.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:6] == list(poses.columns)
    np.testing.assert_allclose([[float(r[c]) for c in "UVW"] for r in rows], uvw, atol=1e-9)
    np.testing.assert_allclose([[float(r[c]) for c in "XYZ"] for r in rows], xyz, atol=1e-12)


@pytest.fixture(scope="module")
def machine():
    g = sj.zhuang_roth_1993()
    rng = np.random.default_rng(1)
    return sj.Geometry(g.base + rng.uniform(-0.02, 0.02, (6, 3)),
                       g.plate + rng.uniform(-0.02, 0.02, (6, 3)),
                       rng.uniform(-0.01, 0.01, 6), rng.uniform(-2e-3, 2e-3, 6))  # fmt: skip


def test_leg_commands_match_numpy(machine):
    rng = np.random.default_rng(2)
    abc = rng.uniform(-8, 8, size=(40, 3))
    rotation = abc_to_matrix(abc)
    translation = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.05, 0.05, size=(40, 3))
    c = sj.leg_commands(machine, rotation, translation)
    base, plate = np.asarray(machine.base), np.asarray(machine.plate)
    struts = np.linalg.norm(base[None] - np.einsum("nij,kj->nki", rotation, plate)
                            - translation[:, None], axis=-1)  # fmt: skip
    readings = (struts - np.asarray(machine.offsets)) / (1 + np.asarray(machine.scale))
    np.testing.assert_allclose(c.struts, struts, atol=1e-14)
    np.testing.assert_allclose(c.readings, readings, atol=1e-14)
    assert bool(np.all(c.ok)) and bool(np.all(c.in_stroke)) and bool(np.all(c.in_mode))
    assert float(np.max(c.round_trip_m)) < 1e-12 and float(np.max(c.round_trip_rad)) < 1e-12
    # the commands are those of problem 4 (compensate) exactly
    np.testing.assert_array_equal(c.readings, sj.compensate(machine, rotation, translation))


def test_leg_commands_flag_stroke_mode_and_round_trip(machine):
    rotation = abc_to_matrix(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [60.0, 0.0, 0.0]]))
    translation = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, 0.0, 1.0]])
    c = sj.leg_commands(machine, rotation, translation, (1.05, 1.2))
    readings = np.asarray(c.readings)
    np.testing.assert_array_equal(np.asarray(c.in_stroke), (readings >= 1.05) & (readings <= 1.2))
    assert np.asarray(c.in_stroke)[0].all() and not np.asarray(c.in_stroke)[1].all()
    assert list(np.asarray(c.in_mode)) == [True, True, False]  # 60 degrees of tilt: not the mode
    assert list(np.asarray(c.ok)) == [True, False, False]


def test_corrected_poses_match_an_independent_solve_of_the_controller_model(machine):
    """The pose to command a controller that keeps the nominal model: scipy's solve of the
    nominal's leg equations for the readings the calibrated machine needs (numpy), from
    the desired pose; through the nominal's inverse kinematics it gives those readings."""
    from tests import reference as ref

    nominal = sj.zhuang_roth_1993()
    rng = np.random.default_rng(3)
    rotation = abc_to_matrix(rng.uniform(-8, 8, size=(20, 3)))
    translation = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.05, 0.05, size=(20, 3))
    c = sj.corrected_poses(machine, nominal, rotation, translation)
    assert bool(np.all(c.ok)) and float(np.max(c.residual_m)) < 1e-12
    base, plate = np.asarray(machine.base), np.asarray(machine.plate)
    nb, nplate = np.asarray(nominal.base), np.asarray(nominal.plate)
    for k in range(20):
        need = ((ref.ik(base, plate, np.zeros(6), rotation[k], translation[k])
                 - np.asarray(machine.offsets)) / (1 + np.asarray(machine.scale)))  # fmt: skip
        np.testing.assert_allclose(c.needed.readings[k], need, atol=1e-13)
        x0 = np.concatenate([Rotation.from_matrix(rotation[k]).as_rotvec(), translation[k]])
        r, t, residual = ref.fk_scipy(nb, nplate, np.asarray(nominal.offsets), need, x0)
        assert residual < 1e-12
        np.testing.assert_allclose(c.translation[k], t, atol=1e-9)
        np.testing.assert_allclose(c.rotation[k], r, atol=1e-9)
        # the controller's own IK of the commanded pose: the needed readings
        np.testing.assert_allclose(ref.ik(nb, nplate, np.asarray(nominal.offsets),
                                          np.asarray(c.rotation[k]), np.asarray(c.translation[k])),
                                   need, atol=1e-12)  # fmt: skip
        assert float(c.correction_m[k]) == pytest.approx(np.linalg.norm(t - translation[k]))
    assert float(np.min(c.correction_m)) > 1e-3  # the machine is a few cm off the nominal


def test_a_corrected_pose_that_fails_is_flagged_not_passed_through(machine):
    nominal = sj.zhuang_roth_1993()
    rotation = abc_to_matrix(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [60.0, 0.0, 0.0]]))
    translation = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, 0.0, 1.0]])
    c = sj.corrected_poses(machine, nominal, rotation, translation, (1.05, 1.2))
    assert list(np.asarray(c.ok)) == [True, False, False]  # out of stroke; outside the mode
    assert np.isfinite(np.asarray(c.translation[0])).all()
    assert np.isnan(np.asarray(c.translation[1:])).all()
    assert np.isnan(np.asarray(c.rotation[1:])).all()
    np.testing.assert_array_equal(np.asarray(c.needed.ok), [True, False, False])
