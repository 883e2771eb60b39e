"""`stewart-jax compensate` and `stewart-jax export`: success paths with every flag, and bad
input as one line on stderr with exit status 2 and nothing written."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.cli import main
from stewart_jax.model.rotations import abc_to_matrix

HEXAPOD_SIM = Path("/usr/share/doc/linuxcnc/examples/sample-configs/sim/axis/vismach/hexapod-sim")


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def machine(tmp_path_factory):
    d = tmp_path_factory.mktemp("machine")
    assert HEXAPOD_SIM.is_dir(), (f"{HEXAPOD_SIM}: LinuxCNC's example is missing; install "
                                  "Debian's linuxcnc-uspace (the README's test command does)")
    g = sj.zhuang_roth_1993()
    rng = np.random.default_rng(3)
    geometry = sj.Geometry(g.base + rng.uniform(-0.01, 0.01, (6, 3)), g.plate,
                           rng.uniform(-0.005, 0.005, 6), rng.uniform(-1e-3, 1e-3, 6))  # fmt: skip
    sj.save_geometry(geometry, d / "calibrated.json", leg_scale=True)
    return d, geometry


def _bad(capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("stewart-jax: error: "), err
    for n in needles:
        assert n in err[0], err[0]


def _world_poses(tmp_path):
    """Four desired poses written as `poses.csv` in a world frame {W}, quaternion columns in
    a shuffled order, in mm, with `w2b.json` ({W} -> {B}, mm): `(abc, xyz_b, r_wb, t_wb,
    xyz_w)`, the poses in {B} (deg, m), the transform and the positions in {W} (m)."""
    abc = np.array([[0, 0, 0], [2, -3, 5], [0, 0, 0], [1, 1, 1.0]])
    xyz_b = np.array([[0, 0, 1.0], [0.02, -0.01, 1.03], [0.4, 0, 1.0], [0, 0.01, 0.98]])
    # the poses given in a world frame {W}: x_W = R_bw^T (x_B - t) for {W} -> {B} = (R, t)
    r_wb, t_wb = abc_to_matrix(np.array([0.0, 0.0, 30.0])), np.array([0.1, -0.2, 0.05])
    rot_w = np.einsum("ji,njk->nik", r_wb, abc_to_matrix(abc))
    xyz_w = (xyz_b - t_wb) @ r_wb
    quat = np.stack([np.asarray(sj.model.rotations.matrix_to_quaternion(r)) for r in rot_w])
    lines = ["qx,qy,qz,qw,x,y,z"] + [",".join(f"{v:.17g}" for v in (*q[1:], q[0], *p * 1e3))
                                      for q, p in zip(quat, xyz_w)]  # fmt: skip
    (tmp_path / "poses.csv").write_text("\n".join(lines) + "\n")
    q_wb = np.asarray(sj.model.rotations.matrix_to_quaternion(r_wb))
    (tmp_path / "w2b.json").write_text(json.dumps({"quaternion": q_wb.tolist(),
                                                   "translation": (t_wb * 1e3).tolist(),
                                                   "units": "mm"}))  # fmt: skip
    return abc, xyz_b, r_wb, t_wb, xyz_w


def test_compensate_quaternion_poses_in_mm_from_a_world_frame(machine, tmp_path, capsys):
    d, geometry = machine
    abc, xyz_b, *_ = _world_poses(tmp_path)
    out = tmp_path / "commands.csv"
    assert main(["compensate", "--geometry", str(d / "calibrated.json"), "--poses",
                 str(tmp_path / "poses.csv"), "--pose-format", "quaternion", "--units", "mm",
                 "--world-to-base", str(tmp_path / "w2b.json"), "--stroke", "1050", "1250",
                 "--joint-angle", "85", "--max-tilt", "40", "--output", str(out)]) == 0
    text = capsys.readouterr().out
    rows = _rows(out)
    assert [r["pose_row"] for r in rows] == ["2", "3", "4", "5"]
    readings = np.array([[float(r[f"l{i}"]) for i in range(1, 7)] for r in rows]) * 1e-3
    expected = np.asarray(sj.compensate(sj.load_geometry(d / "calibrated.json"),
                                        abc_to_matrix(abc), xyz_b))  # fmt: skip
    np.testing.assert_allclose(readings, expected, atol=1e-12)
    struts = np.array([[float(r[f"strut{i}"]) for i in range(1, 7)] for r in rows]) * 1e-3
    np.testing.assert_allclose(struts, (1 + np.asarray(geometry.scale)) * expected
                               + np.asarray(geometry.offsets), atol=1e-12)  # fmt: skip
    bad = [r["pose_row"] for r in rows if r["ok"] == "0"]
    assert bad == ["4"] and rows[2]["out_of_stroke"] and rows[0]["out_of_stroke"] == ""
    assert "out of stroke: row 4 of" in text and "3 of 4 in the stroke" in text


def test_compensate_bad_input(machine, tmp_path, capsys):
    d, _ = machine
    g = str(d / "calibrated.json")
    poses = tmp_path / "poses.csv"
    poses.write_text("x,y,z\n0,0,1\n")
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--output",
                  str(tmp_path / "c.csv")], "poses.csv", "no pose columns")  # fmt: skip
    poses.write_text("X,Y,Z,A,B,C\n0,0,1,0,0,0\n0,0,1,0,zero,0\n")
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--output",
                  str(tmp_path / "c.csv")], "row 3", "column B")  # fmt: skip
    poses.write_text("x,y,z,qw,qx,qy,qz\n0,0,1,1,0,0,0.5\n")
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--output",
                  str(tmp_path / "c.csv")], "row 2", "quaternion norm")  # fmt: skip
    poses.write_text("X,Y,Z,A,B,C\n0,0,1,0,0,0\n")
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--stroke", "1.3",
                  "1.0", "--output", str(tmp_path / "c.csv")], "--stroke")  # fmt: skip
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--output",
                  str(poses)], "poses.csv", "same as the input")  # fmt: skip
    assert not (tmp_path / "c.csv").exists()
    # the corrected poses: both of --controller-geometry and --output-poses, another file
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses)], "--output-poses")
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--output-poses",
                  str(tmp_path / "p.csv")], "--output-poses: needs --controller-geometry")
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--controller-geometry",
                  g, "--output", str(tmp_path / "c.csv")], "needs --output-poses")
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--controller-geometry",
                  g, "--output", str(tmp_path / "c.csv"), "--output-poses",
                  str(tmp_path / "c.csv")], "the same file")  # fmt: skip
    _bad(capsys, ["compensate", "--geometry", g, "--poses", str(poses), "--controller-geometry",
                  str(tmp_path / "none.json"), "--output-poses", str(tmp_path / "p.csv")],
         "none.json")  # fmt: skip
    assert not (tmp_path / "c.csv").exists() and not (tmp_path / "p.csv").exists()


@pytest.mark.slow
def test_compensate_writes_corrected_poses_in_the_poses_own_columns(machine, tmp_path, capsys):
    """`--controller-geometry nominal --output-poses`: the poses file's own columns (its
    order, its quaternion convention, mm, a world frame), `ok`, the correction; through the
    nominal's own inverse kinematics each corrected pose gives the calibrated readings; a
    pose out of stroke has empty pose cells, is named, and its reason is in the CSV."""
    d, geometry = machine
    nominal = sj.zhuang_roth_1993()
    sj.save_geometry(nominal, tmp_path / "nominal.json")
    abc, xyz_b, r_wb, t_wb, xyz_w = _world_poses(tmp_path)
    out = tmp_path / "corrected.csv"
    assert main(["compensate", "--geometry", str(d / "calibrated.json"), "--controller-geometry",
                 str(tmp_path / "nominal.json"), "--poses", str(tmp_path / "poses.csv"),
                 "--units", "mm", "--world-to-base", str(tmp_path / "w2b.json"), "--stroke",
                 "1050", "1250", "--output-poses", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    with open(out, newline="") as f:
        header = next(csv.reader(f))
    assert header == ["qx", "qy", "qz", "qw", "x", "y", "z", "pose_row", "ok", "correction",
                      "correction_deg", "reason"]  # fmt: skip
    rows = _rows(out)
    assert [r["pose_row"] for r in rows] == ["2", "3", "4", "5"]
    assert [r["ok"] for r in rows] == ["1", "1", "0", "1"]
    assert all(rows[2][c] == "" for c in header[:7]) and "out of stroke: legs" in rows[2]["reason"]
    assert "not corrected (empty pose cells, the reason in the CSV): row 4 of" in text
    assert "3 of 4 ok" in text
    calibrated = sj.load_geometry(d / "calibrated.json")
    need = np.asarray(sj.compensate(calibrated, abc_to_matrix(abc), xyz_b))
    for k in (0, 1, 3):
        q = np.array([float(rows[k][c]) for c in ("qw", "qx", "qy", "qz")])
        r_w = sj.model.rotations.quaternion_to_matrix(q)
        x_w = np.array([float(rows[k][c]) for c in "xyz"]) * 1e-3
        r_b, x_b = r_wb @ r_w, r_wb @ x_w + t_wb  # in {B}, where the controller's model is
        struts = np.linalg.norm(np.asarray(nominal.base) - np.asarray(nominal.plate) @ r_b.T
                                - x_b, axis=-1)  # fmt: skip
        np.testing.assert_allclose(struts, need[k], atol=1e-12)  # nominal: no offset or scale
        assert float(rows[k]["correction"]) == pytest.approx(
            np.linalg.norm(x_w - xyz_w[k]) * 1e3, rel=1e-5)  # fmt: skip


def test_export_json_and_csv(machine, tmp_path, capsys):
    d, geometry = machine
    g = str(d / "calibrated.json")
    assert main(["export", "--geometry", g, "--format", "json", "--units", "mm",
                 "--output-dir", str(tmp_path / "j")]) == 0  # fmt: skip
    doc = json.loads((tmp_path / "j" / "joints.json").read_text())
    assert doc["units"] == "mm" and [leg["leg"] for leg in doc["legs"]] == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose([leg["base"] for leg in doc["legs"]],
                               np.asarray(geometry.base) * 1e3, rtol=1e-15)  # fmt: skip
    np.testing.assert_allclose([leg["scale"] for leg in doc["legs"]], geometry.scale, rtol=0)
    assert main(["export", "--geometry", g, "--format", "csv", "--output-dir",
                 str(tmp_path / "c")]) == 0  # fmt: skip
    rows = _rows(tmp_path / "c" / "joints.csv")
    np.testing.assert_allclose([float(r["offset"]) for r in rows], geometry.offsets, rtol=0)
    np.testing.assert_allclose([float(r["platform_z"]) for r in rows],
                               np.asarray(geometry.plate)[:, 2], atol=0)  # fmt: skip
    assert "joints.csv" in capsys.readouterr().out


def test_export_linuxcnc_without_and_with_the_machine_ini(machine, tmp_path, capsys):
    d, geometry = machine
    g = str(d / "calibrated.json")
    assert main(["export", "--geometry", g, "--units", "mm", "--output-dir",
                 str(tmp_path / "plain")]) == 0  # fmt: skip
    hal = (tmp_path / "plain" / "kinematics.hal").read_text()
    values = {}
    for line in hal.splitlines():
        if line.startswith("setp genhexkins."):
            name, value = line.split()[1:]
            values[name] = float(value)
    assert len(values) == 36
    assert values["genhexkins.base.2.y"] == float(np.asarray(geometry.base)[2, 1] * 1e3)
    assert values["genhexkins.platform.5.z"] == float(np.asarray(geometry.plate)[5, 2] * 1e3)
    fragment = (tmp_path / "plain" / "calibration.ini").read_text()
    assert fragment.count("[JOINT_") == 6
    assert "HOME_OFFSET = (1 + s) * HOME_OFFSET_before" in fragment
    # with the machine's INI: its units (inch), home pose, HOME_OFFSETs and HAL file
    config = tmp_path / "config"
    shutil.copytree(HEXAPOD_SIM, config)
    assert main(["export", "--geometry", g, "--ini", str(config / "hexapod.ini"),
                 "--tolerance", "1", "1", "--output-dir", str(tmp_path / "m")]) == 0
    out = capsys.readouterr().out
    assert "export (linuxcnc, inch)" in out and "fit for purpose: unknown" in out
    merged = (tmp_path / "m" / "hexapod.ini").read_text()
    assert "HOME_OFFSET= 29.7466" not in merged and merged.count("HOME_OFFSET=") == 6
    kept = (tmp_path / "m" / "kinematics.hal").read_text()
    assert "net tool-offset genhexkins.tool-offset motion.tooloffset.z" in kept
    apply = (tmp_path / "m" / "APPLY.txt").read_text()
    assert "Undo" in apply and "R = Rz(C) Ry(B) Rx(A)" in apply


def test_export_bad_input(machine, tmp_path, capsys):
    d, _ = machine
    g = str(d / "calibrated.json")
    config = tmp_path / "config"
    shutil.copytree(HEXAPOD_SIM, config)
    _bad(capsys, ["export", "--geometry", g, "--ini", str(config / "hexapod.ini"),
                  "--output-dir", str(config)], "kinematics.hal", "overwrite the input")
    _bad(capsys, ["export", "--geometry", g, "--ini", str(config / "hexapod.ini"), "--units",
                  "mm", "--output-dir", str(tmp_path / "o")], "--units mm", "inch")
    _bad(capsys, ["export", "--geometry", g, "--format", "json", "--ini",
                  str(config / "hexapod.ini"), "--output-dir", str(tmp_path / "o")], "--ini")
    ini = config / "hexapod.ini"
    ini.write_text(ini.read_text().replace("KINEMATICS = genhexkins", "KINEMATICS = trivkins"))
    _bad(capsys, ["export", "--geometry", g, "--ini", str(ini), "--output-dir",
                  str(tmp_path / "o")], "hexapod.ini", "[KINS] KINEMATICS")  # fmt: skip
    ini.write_text(ini.read_text().replace("KINEMATICS = trivkins", "KINEMATICS = genhexkins")
                   .replace("HOME_OFFSET= 29.7466", "HOME_OFFSET= far", 1))  # fmt: skip
    _bad(capsys, ["export", "--geometry", g, "--ini", str(ini), "--output-dir",
                  str(tmp_path / "o")], "[JOINT_0] HOME_OFFSET", "not a number")  # fmt: skip
    _bad(capsys, ["export", "--geometry", g, "--tolerance", "0", "1", "--output-dir",
                  str(tmp_path / "o")], "--tolerance")  # fmt: skip
    assert not (tmp_path / "o").exists()


def test_export_tolerance_reads_the_calibrations_predicted_error(machine, tmp_path, capsys):
    """`export --tolerance` judges the prediction the calibration's JSON holds: the pose error
    of the joint and per-leg methods, the position error of the output-error method."""
    _, geometry = machine
    cases = (("predicted_pose_error_at_measured_commands",
              {"pos_err_p95_m": 2e-4, "rot_err_p95_rad": 9e-4}, "NOT fit for purpose"),
             ("predicted_error_at_measured_readings", {"p95": 2e-4}, "FIT for purpose: "
              "predicted position error"))  # fmt: skip
    for k, (key, prediction, expected) in enumerate(cases):
        g = tmp_path / f"cal{k}.json"
        sj.save_geometry(geometry, g, diagnostics={key: prediction})
        assert main(["export", "--geometry", str(g), "--format", "csv", "--tolerance", "5e-4",
                     "1e-3", "--output-dir", str(tmp_path / f"o{k}")]) == 0  # fmt: skip
        assert expected in capsys.readouterr().out
