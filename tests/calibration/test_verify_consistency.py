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
from stewart_jax.campaign.io.csv_files import save_measurements
from stewart_jax.campaign.measurement import NOISE_TYPES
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
    e = report["expected_error"]
    assert e["position_rms_m"] >= report["consistency"]["position"]["measured_rms"] / 1.5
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
    c = report["consistency"]
    assert not c["consistent"] and "an unmodelled error of about" in out
    assert instrument["noise"]["source"] == "given (--pose-noise)"
    true_rms = float(np.sqrt(np.mean(np.asarray(true.position_m) ** 2)))
    assert true_rms > 3 * SIGMA_POS * np.sqrt(3)  # the bend is what the data carry most
    assert true_rms / 1.5 <= c["position"]["unmodelled_rms"] <= 1.5 * true_rms, (
        c["position"], true_rms)  # fmt: skip
    # and without the bend, the same noise given: consistent
    report, _, _ = _run(tmp_path, 0.0, method, pose_noise=True)
    assert report["consistency"]["consistent"], report["consistency"]["text"]
