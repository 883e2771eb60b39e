"""`verify` tells the instrument from the machine (issue 37): beside the measured error on
held-back full poses, the error expected from the instrument's noise and the predicted machine
error (what the calibration stored), and one line: consistent, or an unmodelled error of about
X. Simulated data of known noise (Table II V, uniform): consistent when the model is right;
with a bent leg (a reading the linear model cannot follow), the unmodelled part found within
1.5x of the machine's true error on the held-back readings."""

import json

import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.campaign.io.csv_files import (
    save_distance_measurements,
    save_measurements,
    save_point_measurements,
)
from stewart_jax.campaign.measurement import NOISE_TYPES, measured_distances
from stewart_jax.campaign.simulation import add_pose_noise, simulate_free_poses
from stewart_jax.cli import main

pytestmark = pytest.mark.slow  # two calibrations and verifications through the CLI a test
SIGMA_ROT, SIGMA_POS = (a / np.sqrt(3) for a in NOISE_TYPES["V"])  # uniform ±a: σ = a / √3
BEND_PER_M = 0.05  # leg 1's reading off by BEND (l - 1.15 m)^2: a bent leg, up to ~0.5 mm


def _campaign(key, truth, count, bend):
    """`count` free poses of `truth` with noise V, leg 1's reading bent by `bend` per m²;
    with the noise-free poses (for the true error)."""
    clean = jax.tree.map(np.asarray, simulate_free_poses(key, truth, count).measurements)
    keys = jax.random.split(jax.random.fold_in(key, 9), count)
    rot, trans = jax.vmap(lambda k, r, t: add_pose_noise(k, r, t, *NOISE_TYPES["V"]))(
        keys, clean.rotation, clean.translation)  # fmt: skip
    commands = clean.commands.copy()
    commands[:, 0] -= bend * (commands[:, 0] - 1.15) ** 2
    noisy = sj.Measurements(fixed_leg=clean.fixed_leg, commands=commands,
                            rotation=np.asarray(rot), translation=np.asarray(trans))  # fmt: skip
    return noisy, clean


def _run(tmp_path, bend, method, pose_noise):
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(21), nominal, 0.01, 0.005)
    cal_m, _ = _campaign(jax.random.PRNGKey(22), truth, 60, bend)
    held_m, held_clean = _campaign(jax.random.PRNGKey(23), truth, 30, bend)
    sj.save_geometry(nominal, tmp_path / "nominal.json")
    save_measurements(cal_m, tmp_path / "cal.csv")
    save_measurements(held_m, tmp_path / "held.csv")
    extra = ["--pose-noise", str(SIGMA_ROT), str(SIGMA_POS)] if pose_noise else []
    assert main(["calibrate", "--nominal", str(tmp_path / "nominal.json"), "--measurements",
                 str(tmp_path / "cal.csv"), "--method", method, *extra, "--output",
                 str(tmp_path / "g.json"), "--overwrite"]) == 0  # fmt: skip
    assert main(["verify", "--geometry", str(tmp_path / "g.json"), "--measurements",
                 str(tmp_path / "held.csv"), "--output", str(tmp_path / "v.json"),
                 "--overwrite"]) == 0  # fmt: skip
    geometry = sj.load_geometry(tmp_path / "g.json")
    true = sj.pose_errors_from(held_clean.rotation, held_clean.translation, geometry,
                               held_m.commands)  # fmt: skip
    doc = json.loads((tmp_path / "g.json").read_text())["diagnostics"]["instrument"]
    return json.loads((tmp_path / "v.json").read_text()), doc, true


@pytest.mark.parametrize("method", ["joint", "output-error"])
def test_a_right_model_is_consistent_with_the_instrument_and_the_prediction(
    tmp_path, capsys, method
):
    report, instrument, _ = _run(tmp_path, 0.0, method, pose_noise=False)
    out = capsys.readouterr().out
    assert report["consistency"]["consistent"], report["consistency"]["text"]
    assert "expected on held-back rows" in out and "consistent: the measured error" in out
    e = report["expected_error"]["quantities"]["position"]
    measured = report["consistency"]["quantities"]["position"]["measured_rms"]
    assert e["expected_rms"] >= measured / 1.5
    if method == "output-error":  # its residuals are the poses': the noise itself, per axis
        noise = instrument["noise"]
        np.testing.assert_allclose(noise["rotation_std_rad"], SIGMA_ROT, rtol=0.35)
        np.testing.assert_allclose(noise["position_std_m"], SIGMA_POS, rtol=0.6)


@pytest.mark.parametrize("method", ["joint", "output-error"])
def test_a_bent_leg_is_found_as_an_unmodelled_error_within_1_5x(tmp_path, capsys, method):
    """The instrument's noise given (`--pose-noise`, its data sheet's), a bent leg 1: verify
    says an unmodelled error, of about the machine's true RMS error at the held-back
    readings (noise-free), within 1.5x."""
    report, instrument, true = _run(tmp_path, BEND_PER_M, method, pose_noise=True)
    out = capsys.readouterr().out
    c = report["consistency"]["quantities"]["position"]
    assert not report["consistency"]["consistent"] and "an unmodelled error of about" in out
    assert instrument["noise"]["source"] == "given (--pose-noise)"
    true_rms = float(np.sqrt(np.mean(np.asarray(true.position_m) ** 2)))
    assert true_rms > 3 * SIGMA_POS * np.sqrt(3)  # the bend is what the data carry most
    assert true_rms / 1.5 <= c["unmodelled_rms"] <= 1.5 * true_rms, (c, true_rms)
    # and without the bend, the same noise given: consistent
    report, _, _ = _run(tmp_path, 0.0, method, pose_noise=True)
    assert report["consistency"]["consistent"], report["consistency"]["text"]


TARGETS = np.array([[0.06, -0.04, 0.03], [-0.07, -0.05, 0.02], [0.01, 0.08, 0.04]])  # {P}, m
SETUP = sj.DistanceSetup(np.array([0.3, 0.2, 0.4]), np.array([0.02, 0.01, 0.05]))
POINT_NOISE_M = 2e-5  # uniform ±a per axis (a tracker's point, an interferometer's distance)


def _partial(tmp_path, kind, bend, given):
    """Calibrate (output-error) on free poses of a machine measured as `kind` (80 with 3
    tracker targets, or 200 distances from a pivot: one number a row, so about four rows a
    parameter), verify on 40 held back; the true error from the noise-free held-back data."""
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(31), nominal, 0.01, 0.005)
    rng = np.random.default_rng(32)
    sj.save_geometry(nominal, tmp_path / "nominal.json")
    (tmp_path / "targets.json").write_text(json.dumps({"targets": TARGETS.tolist()}))
    (tmp_path / "setup.json").write_text(json.dumps({"pivot": SETUP.pivot.tolist(),
                                                     "tool": SETUP.tool.tolist()}))  # fmt: skip
    held = {}
    for name, count, key in (("cal", 80 if kind == "points" else 200, 33), ("held", 40, 34)):
        clean = jax.tree.map(np.asarray, simulate_free_poses(jax.random.PRNGKey(key), truth,
                                                             count).measurements)  # fmt: skip
        commands = clean.commands.copy()
        commands[:, 0] -= bend * (commands[:, 0] - 1.15) ** 2
        if kind == "points":
            true = np.einsum("nij,kj->nki", clean.rotation, TARGETS) + clean.translation[:, None]
            noisy = true + rng.uniform(-POINT_NOISE_M, POINT_NOISE_M, true.shape)
            save_point_measurements(clean.fixed_leg, commands, noisy, tmp_path / f"{name}.csv")
            held["clean"] = sj.PointMeasurements(clean.fixed_leg, commands, true)
        else:
            true = np.asarray(measured_distances(SETUP, clean.rotation, clean.translation))
            noisy = true + rng.uniform(-POINT_NOISE_M, POINT_NOISE_M, true.shape)
            save_distance_measurements(clean.fixed_leg, commands, noisy, tmp_path / f"{name}.csv")
            held["clean"] = sj.DistanceMeasurements(clean.fixed_leg, commands, true)
    instrument = (["--targets", str(tmp_path / "targets.json")] if kind == "points"
                  else ["--distance-setup", str(tmp_path / "setup.json")])  # fmt: skip
    assert main(["calibrate", "--method", "output-error", "--nominal",
                 str(tmp_path / "nominal.json"), "--measurements", str(tmp_path / "cal.csv"),
                 *instrument, "--output", str(tmp_path / "g.json"), "--overwrite"]) == 0
    extra = ["--instrument-noise", str(POINT_NOISE_M / np.sqrt(3))] if given else []
    assert main(["verify", "--geometry", str(tmp_path / "g.json"), "--measurements",
                 str(tmp_path / "held.csv"), *extra, "--output", str(tmp_path / "v.json"),
                 "--overwrite"]) == 0  # fmt: skip
    geometry = sj.load_geometry(tmp_path / "g.json")
    kw = {"targets": TARGETS} if kind == "points" else {"distance_setup": SETUP}
    ver = sj.verify(geometry, held["clean"], **kw)
    true_errors = ver.target_errors_m if kind == "points" else ver.error_m
    true_rms = float(np.sqrt(np.nanmean(np.asarray(true_errors) ** 2)))
    return json.loads((tmp_path / "v.json").read_text()), true_rms


@pytest.mark.parametrize("kind", ["points", "distances"])
def test_points_and_distances_tell_the_instrument_from_the_machine(tmp_path, capsys, kind):
    """Consistent with the noise the fit estimated when the model is right; a bent leg, the
    instrument's noise given (`--instrument-noise`), found within 1.5x of the true error."""
    name = "target position" if kind == "points" else "distance"
    report, _ = _partial(tmp_path, kind, 0.0, given=False)
    assert report["consistency"]["consistent"], report["consistency"]["text"]
    assert "expected on held-back rows" in capsys.readouterr().out
    # a distance is one number a row: its bend must be larger to stand out of the noise
    bend = BEND_PER_M if kind == "points" else 4 * BEND_PER_M
    report, true_rms = _partial(tmp_path, kind, bend, given=True)
    c = report["consistency"]
    assert not c["consistent"] and "an unmodelled error of about" in c["text"]
    assert report["expected_error"]["noise_source"] == "given (--instrument-noise)"
    assert true_rms > 3 * POINT_NOISE_M / np.sqrt(3)
    got = c["quantities"][name]["unmodelled_rms"]
    assert true_rms / 1.5 <= got <= 1.5 * true_rms, (got, true_rms)
    # a pose's pair (ROT_RAD POS_M) for points or distances: one line, exit 2, nothing written
    capsys.readouterr()
    assert main(["verify", "--geometry", str(tmp_path / "g.json"), "--measurements",
                 str(tmp_path / "held.csv"), "--instrument-noise", "1e-5", "1e-5", "--output",
                 str(tmp_path / "none.json")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--instrument-noise" in err[0] and "POS_M" in err[0]
    assert not (tmp_path / "none.json").exists()
