"""Campaigns from several instrument sessions (issue 49): each later session's frame
estimated with the geometry, stored, used by verify; a moved instrument told from a bad
machine."""

import json

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.calibration.verification import frame_change, verify
from stewart_jax.campaign.frames import invert_transform, map_sessions, rotation_vector
from stewart_jax.campaign.io.csv_files import read_campaign, save_measurements
from stewart_jax.cli import main
from stewart_jax.model.geometry import perturb_geometry

AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
SHIFT = np.array([0.025, -0.02, 0.018]) / np.linalg.norm([0.025, -0.02, 0.018])
MOVE = (Rotation.from_rotvec(np.radians(2.0) * AXIS).as_matrix(), 0.037 * SHIFT)  # 2 deg, 37 mm


@pytest.fixture(scope="module")
def campaign():
    """120 free poses, noise V, on a platform millimetres off its nominal; the second 60
    measured from a station moved by 2 deg and 37 mm; 60 held-back poses in {B}."""
    nominal = sj.zhuang_roth_1993()
    truth = perturb_geometry(jax.random.PRNGKey(1), nominal)
    m = sj.simulate_free_poses(jax.random.PRNGKey(2), truth, 120, noise="V").measurements
    hold = sj.simulate_free_poses(jax.random.PRNGKey(3), truth, 60, noise="V").measurements
    index = np.r_[np.zeros(60, int), np.ones(60, int)]
    moved = map_sessions(m, index, [(np.eye(3), np.zeros(3)), invert_transform(MOVE)])
    labels = np.where(index == 0, "monday", "tuesday")
    return nominal, m, moved, labels, hold


def _rms(v):
    return float(np.sqrt(np.nanmean(np.asarray(v.error_m) ** 2)))


@pytest.mark.parametrize("method", ["output-error", "joint"])
def test_a_session_column_undoes_a_station_move(campaign, method):
    nominal, unmoved, moved, labels, hold = campaign
    plain = sj.calibrate(nominal, unmoved, method=method)
    cal = sj.calibrate(nominal, moved, method=method, sessions=labels)
    # the verification error within 1.2x of the unmoved data's
    assert _rms(verify(cal.geometry, hold)) <= 1.2 * _rms(verify(plain.geometry, hold))
    s = cal.sessions
    assert list(s) == ["monday", "tuesday"] and s["monday"]["rows"] == s["tuesday"]["rows"] == 60
    np.testing.assert_allclose(s["monday"]["matrix"], np.eye(4), atol=0)
    m = np.asarray(s["tuesday"]["matrix"])
    # the station's move recovered within 4 of its standard deviations, per component
    rot_error = rotation_vector(m[:3, :3] @ MOVE[0].T)
    assert np.all(np.abs(rot_error) <= 4 * np.asarray(s["tuesday"]["std_rotation_rad"]))
    assert np.all(np.abs(m[:3, 3] - MOVE[1]) <= 4 * np.asarray(s["tuesday"]["std_translation_m"]))
    assert np.max(s["tuesday"]["std_translation_m"]) < 2e-4  # and determined to 0.2 mm


def test_without_the_column_the_move_is_not_absorbed_silently(campaign):
    nominal, _, moved, _, hold = campaign
    try:
        cal = sj.calibrate(nominal, moved, method="output-error")
    except ValueError as e:  # the fit fails, and says where to look
        assert "session column" in str(e)
    else:
        assert cal.outliers or cal.warnings()
    cal = sj.calibrate(nominal, moved, method="joint")
    assert _rms(verify(cal.geometry, hold)) > 1e-3  # what a missing column costs
    assert cal.outliers or cal.warnings()  # and it is said


def test_the_output_error_fit_counts_the_session_frames(campaign):
    nominal, _, moved, labels, _ = campaign
    cal = sj.calibrate(nominal, moved, method="output-error", sessions=labels)
    assert len(cal.parameter_names) == 42 + 6 and cal.rank == 48
    assert "session tuesday rot_x" in cal.parameter_names
    few = labels.copy()
    few[:2] = "lone"  # a session of two rows is named
    with pytest.raises(ValueError, match="session 'lone' has 2 rows"):
        sj.calibrate(nominal, moved, method="output-error", sessions=few)
    with pytest.raises(ValueError, match="per-leg method cannot estimate"):
        sj.calibrate(nominal, moved, method="per-leg", sessions=labels)


def test_frame_change_recovers_a_move_and_leaves_unmoved_data_alone(campaign):
    nominal, unmoved, moved, labels, hold = campaign
    cal = sj.calibrate(nominal, unmoved, method="output-error")
    moved_hold = map_sessions(hold, np.ones(60, int), [None, invert_transform(MOVE)])
    change = frame_change(cal.geometry, moved_hold)
    np.testing.assert_allclose(change["rotation_rad"], np.radians(2.0), atol=1e-4)
    np.testing.assert_allclose(change["translation_m"], MOVE[1], atol=2e-4)
    assert change["folds"] == 5
    before = _rms(verify(cal.geometry, hold))
    after = frame_change(cal.geometry, hold)
    assert after["rotation_rad"] < 1e-4 and np.linalg.norm(after["translation_m"]) < 1e-4
    assert abs(float(np.sqrt(np.mean(after["position_m"] ** 2))) / before - 1) < 0.05


def test_sessions_through_the_cli(tmp_path, capsys):
    """simulate --sessions writes the column and the truth; calibrate estimates and stores
    each session's frame; verify maps a session column row by row, takes --session, fits
    --estimate-frame, and names a frame change when the rows come from a moved station."""
    d = tmp_path
    assert main(["simulate", "--output-dir", str(d / "cal"), "--free", "90", "--noise", "V",
                 "--sessions", "2", "--station-move", "1.5", "25", "--seed", "3"]) == 0
    truth = json.loads((d / "cal/sessions.json").read_text())["sessions"]
    read = read_campaign(d / "cal/measurements.csv")
    assert list(dict.fromkeys(read.sessions)) == ["s1", "s2"]
    assert main(["calibrate", "--measurements", str(d / "cal/measurements.csv"), "--nominal",
                 str(d / "cal/nominal.json"), "--output", str(d / "g.json")]) == 0
    out = capsys.readouterr().out
    assert "session 's2': 45 rows, frame change 1.5" in out
    doc = json.loads((d / "g.json").read_text())
    np.testing.assert_allclose(doc["sessions"]["s2"]["matrix"], truth["s2"]["matrix"],
                               atol=2e-4)  # fmt: skip
    assert doc["diagnostics"]["sessions"]["s2"]["rows"] == 45
    # held-back rows from the same stations, with their column
    assert main(["simulate", "--output-dir", str(d / "hold"), "--free", "40", "--noise", "V",
                 "--sessions", "2", "--station-move", "1.5", "25", "--seed", "3", "--truth",
                 str(d / "cal/truth.json")]) == 0
    capsys.readouterr()
    assert main(["verify", "--geometry", str(d / "g.json"), "--measurements",
                 str(d / "hold/measurements.csv")]) == 0
    out = capsys.readouterr().out
    assert "by its session's stored transform (s1, s2)" in out and "consistent:" in out
    # the second station's rows alone, without the column
    rows = (d / "hold/measurements.csv").read_text().splitlines()
    only = [rows[0].replace(",session", "")] + [r[:-3] for r in rows[1:] if r.endswith(",s2")]
    (d / "s2.csv").write_text("\n".join(only) + "\n")
    assert main(["verify", "--geometry", str(d / "g.json"), "--measurements",
                 str(d / "s2.csv")]) == 0
    out = capsys.readouterr().out
    assert "unmodelled error" in out and "a frame change of the rows explains most" in out
    assert "--estimate-frame" in out
    assert main(["verify", "--geometry", str(d / "g.json"), "--measurements",
                 str(d / "s2.csv"), "--session", "s2"]) == 0
    assert "consistent:" in capsys.readouterr().out
    assert main(["verify", "--geometry", str(d / "g.json"), "--measurements",
                 str(d / "s2.csv"), "--estimate-frame", "--output", str(d / "v.json")]) == 0
    v = json.loads((d / "v.json").read_text())
    assert abs(v["frame_change"]["rotation_rad"] - np.radians(1.5)) < 5e-4
    assert abs(v["frame_change"]["translation_norm_m"] - 0.025) < 5e-4
    assert v["before_frame_change"]["position_m"]["rms"] > 100 * v["position_m"]["rms"]
    assert v["consistency"]["consistent"]
    # refusals: one line each
    for argv, needle in (
        (["--session", "s9"], "not a session of"),
        (["--session", "s2", "--measurement-frame", "base"], "--session and"),
    ):
        assert main(["verify", "--geometry", str(d / "g.json"), "--measurements",
                     str(d / "s2.csv"), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0]


def test_a_session_column_is_read_and_written(tmp_path):
    m = sj.simulate_free_poses(jax.random.PRNGKey(5), sj.zhuang_roth_1993(), 12).measurements
    labels = np.array(["a"] * 6 + ["b b"] * 6, dtype=object)
    save_measurements(m, tmp_path / "m.csv", sessions=labels)
    got = read_campaign(tmp_path / "m.csv")
    assert list(got.sessions) == list(labels)
    np.testing.assert_array_equal(got.measurements.commands, m.commands)
    text = (tmp_path / "m.csv").read_text().replace(",a\n", ",\n", 1)
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(Exception, match="row 2, column session: empty"):
        read_campaign(tmp_path / "bad.csv")


@pytest.mark.slow
def test_a_twin_of_the_motion_capture_case_tells_the_same_story(tmp_path, capsys):
    """The real case of issue 49, simulated: 108 calibration poses, 60 validation poses
    measured after the motion capture's frame moved by 5 mrad and 2 mm, noise about +-1.7 mm
    and +-2 mrad. verify names the unmodelled error and the frame change that explains it;
    --estimate-frame recovers the change and scores the rows after it, in the summary, the
    JSON and the report."""
    nominal = sj.zhuang_roth_1993()
    truth = perturb_geometry(jax.random.PRNGKey(11), nominal, 0.005, 0.003)
    noise = (2e-3, 1.7e-3)  # half-widths: rad, m
    cal_m = sj.simulate_free_poses(jax.random.PRNGKey(12), truth, 108, noise=noise).measurements
    hold = sj.simulate_free_poses(jax.random.PRNGKey(13), truth, 60, noise=noise).measurements
    move = (Rotation.from_rotvec(5e-3 * AXIS).as_matrix(), 2e-3 * SHIFT)
    hold = map_sessions(hold, np.ones(60, int), [None, invert_transform(move)])
    sj.save_geometry(nominal, tmp_path / "nominal.json")
    save_measurements(cal_m, tmp_path / "cal.csv")
    save_measurements(hold, tmp_path / "val.csv")
    assert main(["calibrate", "--measurements", str(tmp_path / "cal.csv"), "--nominal",
                 str(tmp_path / "nominal.json"), "--output", str(tmp_path / "g.json")]) == 0
    capsys.readouterr()
    argv = ["verify", "--geometry", str(tmp_path / "g.json"), "--measurements",
            str(tmp_path / "val.csv")]
    assert main(argv + ["--output", str(tmp_path / "plain.json")]) == 0
    out = capsys.readouterr().out
    assert "unmodelled error" in out and "a frame change of the rows explains most" in out
    plain = json.loads((tmp_path / "plain.json").read_text())
    assert plain["consistency"]["frame_change_explains"]
    assert main(argv + ["--estimate-frame", "--output", str(tmp_path / "moved.json"),
                        "--report", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    assert "before the frame change:" in out and "after the frame change" in out
    v = json.loads((tmp_path / "moved.json").read_text())
    assert abs(v["frame_change"]["rotation_rad"] - 5e-3) < 1e-3
    assert abs(v["frame_change"]["translation_norm_m"] - 2e-3) < 5e-4
    assert v["position_m"]["mean"] < 0.7 * v["before_frame_change"]["position_m"]["mean"]
    report = (tmp_path / "rep/index.html").read_text()
    assert "before the frame change" in report and "frame change fitted on the rows" in report


def test_tracker_points_from_two_stations(campaign):
    """Three targets a row, the second station moved: the output-error fit places it."""
    from stewart_jax.campaign.measurement import PointMeasurements
    from stewart_jax.campaign.tracker import target_points

    nominal, m, _, labels, _ = campaign
    targets = np.array([[0.06, -0.04, 0.03], [-0.07, -0.05, 0.02], [0.01, 0.08, 0.04]])
    index = (labels == "tuesday").astype(int)
    truth_poses = (np.asarray(m.rotation), np.asarray(m.translation))  # with noise V
    moved = map_sessions(sj.Measurements(m.fixed_leg, m.commands, *truth_poses), index,
                         [None, invert_transform(MOVE)])  # fmt: skip
    points = target_points(targets, np.asarray(moved.rotation), np.asarray(moved.translation))
    cal = sj.calibrate(nominal, PointMeasurements(m.fixed_leg, m.commands, points),
                       method="output-error", targets=targets, sessions=labels)  # fmt: skip
    got = np.asarray(cal.sessions["tuesday"]["matrix"])
    sd = cal.sessions["tuesday"]
    assert np.all(np.abs(rotation_vector(got[:3, :3] @ MOVE[0].T))
                  <= 4 * np.asarray(sd["std_rotation_rad"]))  # fmt: skip
    assert np.all(np.abs(got[:3, 3] - MOVE[1]) <= 4 * np.asarray(sd["std_translation_m"]))
    assert cal.rank == len(cal.parameter_names) == 48
