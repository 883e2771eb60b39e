"""The pose residuals behind verify's noise estimate: numpy Newton from the measured pose
against the package's forward kinematics."""

import jax
import numpy as np

import stewart_jax as sj
from stewart_jax.calibration.consistency import pose_residual_vectors
from stewart_jax.campaign.simulation import simulate_free_poses


def test_pose_residuals_equal_the_forward_kinematics_from_the_measured_pose(paper):
    """Noisy poses (Table II noise V) of a machine 5 mm off the geometry used: the numpy
    Newton steps land on the FK pose that `sj.forward_kinematics` continues to from the
    measured pose, to 1e-12; an unreachable row is NaN and not valid."""
    truth = sj.perturb_geometry(jax.random.PRNGKey(7), paper, 0.005, 0.005)
    m = simulate_free_poses(jax.random.PRNGKey(8), truth, 20, noise="V").measurements
    commands = np.array(m.commands)
    commands[3, 0] += 10.0  # longer than the other legs and the joint spacings allow
    rot, trans = np.asarray(m.rotation), np.asarray(m.translation)
    pos, ang, valid = pose_residual_vectors(paper, commands, rot, trans)
    fk = sj.forward_kinematics(paper, commands, (rot, trans))
    ok = np.asarray(fk.valid)
    assert not valid[3] and np.isnan(pos[3]).all() and np.isnan(ang[3]).all()
    assert valid.sum() == 19 and np.array_equal(valid, ok)
    np.testing.assert_allclose(pos[ok], np.asarray(fk.translation)[ok] - trans[ok], rtol=0,
                               atol=1e-12)  # fmt: skip
    # the rotation vector of R_fk R_measᵀ, from scipy
    from scipy.spatial.transform import Rotation

    expected = Rotation.from_matrix(np.einsum("nij,nkj->nik", np.asarray(fk.rotation)[ok],
                                              rot[ok])).as_rotvec()  # fmt: skip
    np.testing.assert_allclose(ang[ok], expected, rtol=0, atol=1e-12)
    assert np.abs(pos[ok]).max() > 1e-4  # the machine is off the geometry: a real residual
