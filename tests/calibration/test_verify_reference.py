"""`verify`'s numbers and `pose_errors` against an independent computation: scipy's FK
(`tests/reference.py`, least squares on the leg equations) for every row of a held-back
campaign of each instrument, the errors then computed in numpy."""

import json

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.campaign.io.csv_files import save_distance_measurements, save_point_measurements
from stewart_jax.campaign.io.json_files import save_geometry
from stewart_jax.campaign.simulation import simulate_free_poses
from stewart_jax.cli import main
from tests import reference as ref

TARGETS = np.array([[0.06, -0.04, 0.03], [-0.07, -0.05, 0.02], [0.01, 0.08, 0.04]])  # {P}
PIVOT, TOOL = np.array([0.3, 0.2, 0.4]), np.array([0.02, 0.01, 0.05])  # {B}, {P}
W2B = (Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix(), np.array([1.4, -0.6, 0.3]))


def _arrays(g):
    return tuple(np.asarray(a, np.float64) for a in (g.base, g.plate, g.offsets, g.scale))


def _reference_fk(g, commands, starts, limits_deg=(45.0, 90.0)):
    """scipy FK of each row from its start `(rotvec, t)`: `(R (n,3,3), t (n,3))`, NaN where
    it finds no solution in the working mode of these tilt and joint-angle limits."""
    base, plate, offsets, scale = _arrays(g)
    R, t = np.full((len(commands), 3, 3), np.nan), np.full((len(commands), 3), np.nan)
    for j, (c, x0) in enumerate(zip(commands, starts)):
        r, tt, worst = ref.fk_scipy(base, plate, offsets, (1 + scale) * c, x0)
        if worst < 1e-10 and ref.in_working_mode(base, plate, r, tt, *limits_deg):
            R[j], t[j] = r, tt
    return R, t


def _angle(ra, rb):
    return Rotation.from_matrix(np.swapaxes(ra, -1, -2) @ rb).magnitude()


def _stats(x):
    x = x[np.isfinite(x)]
    return {"mean": x.mean(), "rms": np.sqrt(np.mean(x**2)), "p95": np.percentile(x, 95),
            "max": x.max()}  # fmt: skip


def _same_stats(ours, theirs, atol):
    for k in ("mean", "rms", "p95", "max"):
        assert abs(ours[k] - theirs[k]) <= atol, (k, ours[k], theirs[k])


@pytest.fixture(scope="module")
def machine(tmp_path_factory):
    d = tmp_path_factory.mktemp("verify_ref")
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(3), nominal, 0.01, 0.005)
    # a "calibrated" geometry a little off the truth, so the errors are not the noise alone
    cal = sj.perturb_geometry(jax.random.PRNGKey(4), truth, 2e-4, 1e-4)
    m = simulate_free_poses(jax.random.PRNGKey(5), truth, 24, noise="V").measurements
    paths = {"truth": d / "truth.json", "cal": d / "cal.json", "nominal": d / "nominal.json"}
    for name, g in (("truth", truth), ("cal", cal), ("nominal", nominal)):
        save_geometry(g, paths[name])
    sj.save_measurements(m, d / "poses.csv")
    # what a tracker in {W} reads (noise-free: the geometry's error is all there is)
    exact = simulate_free_poses(jax.random.PRNGKey(6), truth, 24).measurements
    r, t = np.asarray(exact.rotation), np.asarray(exact.translation)
    points = np.einsum("nij,kj->nki", r, TARGETS) + t[:, None, :]  # {B}
    points_w = (points - W2B[1]) @ W2B[0]  # {B} -> {W}
    noisy = points_w + np.random.default_rng(0).normal(0, 2e-5, points_w.shape)
    save_point_measurements(exact.fixed_leg, exact.commands, noisy, d / "points.csv")
    save_point_measurements(exact.fixed_leg, exact.commands, points_w[:, :1], d / "point1.csv")
    save_geometry(cal, d / "cal_target.json", extra={"targets": TARGETS[:1].tolist()})
    dist = np.linalg.norm(PIVOT - (np.einsum("nij,j->ni", r, TOOL) + t), axis=1)
    save_distance_measurements(exact.fixed_leg, exact.commands, dist, d / "distances.csv")
    (d / "targets.json").write_text(json.dumps({"targets": TARGETS.tolist()}))
    w2b = {"matrix": np.r_[np.c_[W2B[0], W2B[1]], [[0, 0, 0, 1]]].tolist()}
    (d / "w2b.json").write_text(json.dumps(w2b))
    (d / "setup.json").write_text(json.dumps({"pivot": PIVOT.tolist(), "tool": TOOL.tolist()}))
    return d, paths, {"truth": truth, "cal": cal, "nominal": nominal}, m, exact


@pytest.mark.slow
def test_verify_poses_equal_scipy_fk_from_the_measured_poses(machine, capsys):
    d, paths, geoms, m, _ = machine
    out = d / "verify_poses.json"
    assert main(["verify", "--geometry", str(paths["cal"]), "--measurements",
                 str(d / "poses.csv"), "--nominal", str(paths["nominal"]),
                 "--output", str(out)]) == 0  # fmt: skip
    capsys.readouterr()
    doc = json.loads(out.read_text())
    R_m, t_m = np.asarray(m.rotation), np.asarray(m.translation)
    starts = np.c_[Rotation.from_matrix(R_m).as_rotvec(), t_m]  # FK continued from the pose
    for key, section in (("cal", doc), ("nominal", doc["nominal"])):
        R, t = _reference_fk(geoms[key], np.asarray(m.commands), starts, (180.0, 180.0))
        position = np.linalg.norm(t - t_m, axis=1)
        rotation = _angle(R_m, R)
        assert np.isfinite(position).all()
        _same_stats(section["position_m"], _stats(position), 1e-10)
        _same_stats(section["rotation_rad"], _stats(rotation), 1e-10)
        if key == "cal":
            rows = doc["per_row"]
            np.testing.assert_allclose([r["position_m"] for r in rows], position, atol=1e-10)
            np.testing.assert_allclose([r["rotation_rad"] for r in rows], rotation, atol=1e-10)
            assert [r["row"] for r in rows] == list(range(2, len(rows) + 2))
    assert doc["nominal"]["position_m"]["mean"] > 10 * doc["position_m"]["mean"]


@pytest.mark.slow
def test_verify_of_three_target_points_equals_horn_fits_and_scipy_fk(machine, capsys):
    """Three targets a row: `verify` fits each row's pose to the points, then scores it as
    a pose; the reference fits by Horn's method and solves FK by scipy from that pose."""
    d, paths, geoms, _, exact = machine
    out = d / "verify_points.json"
    assert main(["verify", "--geometry", str(paths["cal"]), "--measurements",
                 str(d / "points.csv"), "--targets", str(d / "targets.json"),
                 "--world-to-base", str(d / "w2b.json"), "--output", str(out)]) == 0  # fmt: skip
    capsys.readouterr()
    doc = json.loads(out.read_text())
    rows = np.loadtxt(d / "points.csv", delimiter=",", skiprows=1)
    points_b = rows[:, 7:].reshape(-1, 3, 3) @ W2B[0].T + W2B[1]  # {W} -> {B}
    fits = [ref.horn_fit(TARGETS, p) for p in points_b]
    R_m, t_m = np.array([f[0] for f in fits]), np.array([f[1] for f in fits])
    starts = np.c_[Rotation.from_matrix(R_m).as_rotvec(), t_m]
    R, t = _reference_fk(geoms["cal"], rows[:, 1:7], starts, (180.0, 180.0))
    position, rotation = np.linalg.norm(t - t_m, axis=1), _angle(R_m, R)
    np.testing.assert_allclose([r["position_m"] for r in doc["per_row"]], position, atol=1e-10)
    np.testing.assert_allclose([r["rotation_rad"] for r in doc["per_row"]], rotation,
                               atol=1e-10)  # fmt: skip
    _same_stats(doc["position_m"], _stats(position), 1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["point1", "distances"])
def test_verify_points_and_distances_equal_scipy_fk_from_home(machine, capsys, kind):
    """One target a row (its position in the geometry JSON, as output-error writes it) or
    one distance a row: FK from the home pose, the predicted point or distance compared."""
    d, paths, geoms, _, exact = machine
    out = d / f"verify_{kind}.json"
    if kind == "point1":
        args = ["--geometry", str(d / "cal_target.json"), "--world-to-base", str(d / "w2b.json")]
    else:
        args = ["--geometry", str(paths["cal"]), "--distance-setup", str(d / "setup.json")]
    assert main(["verify", "--measurements", str(d / f"{kind}.csv"), "--output", str(out),
                 *args]) == 0  # fmt: skip
    capsys.readouterr()
    doc = json.loads(out.read_text())
    home = np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    R, t = _reference_fk(geoms["cal"], np.asarray(exact.commands), [home] * len(exact.commands))
    R_x, t_x = np.asarray(exact.rotation), np.asarray(exact.translation)
    if kind == "point1":
        err = np.linalg.norm((R - R_x) @ TARGETS[0] + t - t_x, axis=1)  # in {B}: a rigid map
    else:
        def distance(r, tt):
            return np.linalg.norm(PIVOT - (r @ TOOL + tt), axis=1)

        err = np.abs(distance(R, t) - distance(R_x, t_x))
    assert np.isfinite(err).all() and err.max() > 1e-5  # the geometry's error shows
    np.testing.assert_allclose([r["error_m"] for r in doc["per_row"]], err, atol=1e-10)
    _same_stats(doc["error_m"], _stats(err), 1e-10)


@pytest.mark.slow
def test_pose_errors_equal_scipy_fk_under_both_geometries(machine):
    _, _, geoms, _, exact = machine
    commands = np.asarray(exact.commands)
    err = sj.pose_errors(geoms["truth"], geoms["cal"], commands)
    home = [np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]] * len(commands)
    Ra, ta = _reference_fk(geoms["truth"], commands, home)
    Rb, tb = _reference_fk(geoms["cal"], commands, home)
    assert np.asarray(err.valid).all() and np.isfinite(ta).all() and np.isfinite(tb).all()
    np.testing.assert_allclose(err.position_m, np.linalg.norm(ta - tb, axis=1), atol=1e-11)
    np.testing.assert_allclose(err.rotation_rad, _angle(Ra, Rb), atol=1e-11)
    assert np.asarray(err.position_m).min() > 1e-6
