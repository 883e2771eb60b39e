"""A calibration on a real controller: LinuxCNC 2.9 (Debian's `linuxcnc-uspace`, which
`.ci/run` installs) runs its `hexapod-sim` example headless with the exported calibration,
and its genhexkins kinematics must agree with `stewart-jax compensate` and with our FK.

The machine: the example's geometry is the nominal, the truth is far from it (joint centres
off by up to 0.4 inch, leg offsets up to 0.2 inch, reading scales up to 0.2 %). A noise-free
free-pose campaign of the truth is calibrated (`stewart-jax calibrate --leg-scale`), exported
into a copy of the example (`stewart-jax export --ini`, its files copied in as a machine owner
would), and LinuxCNC, started with `linuxcnc_display.py` as its display, moves by MDI to 24
poses across the workspace (translations and all three rotations) and reports its strut
lengths, then jogs its joints to 6 sets of strut lengths and reports its poses.
"""

import csv
import json
import os
import pwd
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.cli import main
from stewart_jax.model.rotations import abc_to_matrix, matrix_to_abc

pytestmark = pytest.mark.slow  # the full suite only (python -m pytest)

HEXAPOD_SIM = Path("/usr/share/doc/linuxcnc/examples/sample-configs/sim/axis/vismach/hexapod-sim")
DISPLAY = Path(__file__).with_name("linuxcnc_display.py")
INCH = 0.0254
HOME = np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0])  # the example's [TRAJ] HOME, inch and deg
STRUT_TOLERANCE = 1e-9  # inch: the bound for LinuxCNC's struts against compensate's
POSE_TOLERANCE = 1e-7  # inch and deg: genhexkins' FK stops at strut residuals of 1e-9 inch


def _example_geometry() -> sj.Geometry:
    """The hexapod-sim example's joint centres (its kinematics.hal, inch) in metres."""
    text = (HEXAPOD_SIM / "kinematics.hal").read_text()
    v = {(k, int(n), a): float(x) for k, n, a, x in re.findall(
        r"setp genhexkins\.(base|platform)\.(\d)\.([xyz])\s+(\S+)", text)}  # fmt: skip
    base = np.array([[v[("base", n, a)] for a in "xyz"] for n in range(6)]) * INCH
    plate = np.array([[v[("platform", n, a)] for a in "xyz"] for n in range(6)]) * INCH
    return sj.Geometry(base=base, plate=plate)


def _poses(rng, count, reach_inch, tilt_deg) -> np.ndarray:
    """Controller poses X Y Z A B C (inch, deg) around the home pose."""
    lo = np.array([-reach_inch, -reach_inch, -reach_inch, -tilt_deg, -tilt_deg, -tilt_deg])
    return HOME + rng.uniform(lo, -lo, size=(count, 6))


def _columns(path: Path) -> dict:
    """A CSV's columns by name, numeric where every value is a number."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    columns = {}
    for k, name in enumerate(rows[0]):
        values = [r[k] for r in rows[1:]]
        try:
            columns[name] = np.array([float(v) for v in values])
        except ValueError:
            columns[name] = values
    return columns


def _headless(config: Path) -> None:
    """The example's INI run without its GUI: our display script, no GUI-only HAL lines."""
    ini = config / "hexapod.ini"
    lines = []
    for line in ini.read_text().splitlines():
        key = line.split("=")[0].strip()
        if key in ("PYVCP", "INTRO_GRAPHIC", "INTRO_TIME", "POSTGUI_HALFILE") or (
                key == "HALCMD" and "hexagui" in line):  # fmt: skip
            continue
        if key == "DISPLAY" and line.lstrip().startswith("DISPLAY"):
            line = f"DISPLAY = {config / 'display.py'}"
        lines.append(line)
    ini.write_text("\n".join(lines) + "\n")
    shutil.copy(DISPLAY, config / "display.py")
    (config / "display.py").chmod(0o755)


def _run_linuxcnc(config: Path, job: dict, timeout_s: float = 300) -> dict:
    (config / "job.json").write_text(json.dumps(job))
    # rtapi_app's socket: a short path in a directory its fallback uid can write to
    fifo = Path(tempfile.mkdtemp(prefix="sj-rtapi-"))
    fifo.chmod(0o777)
    env = dict(os.environ, STEWART_JAX_LINUXCNC_JOB=str(config / "job.json"),
               STEWART_JAX_LINUXCNC_RESULT=str(config / "result.json"),
               RTAPI_FIFO_PATH=str(fifo / "fifo"))  # fmt: skip
    if os.getuid() == 0:  # LinuxCNC's rtapi_app runs as root only with a fallback uid
        env["RTAPI_UID"] = str(pwd.getpwnam("nobody").pw_uid)
    env.pop("PYTHONPATH", None)  # the display runs under the system's Python
    t0 = time.perf_counter()
    try:
        run = subprocess.run(["linuxcnc", str(config / "hexapod.ini")], cwd=config, env=env,
                             capture_output=True, text=True, timeout=timeout_s)  # fmt: skip
    finally:
        shutil.rmtree(fifo, ignore_errors=True)
    logs = [Path.home() / "linuxcnc_print.txt", Path.home() / "linuxcnc_debug.txt"]
    log = "".join(p.read_text(errors="replace")[-3000:] for p in logs if p.exists())
    assert (config / "result.json").exists(), f"LinuxCNC wrote no result: {run.stdout}{log}"
    result = json.loads((config / "result.json").read_text())
    result["seconds"] = time.perf_counter() - t0
    assert result["errors"] == [], result["errors"]
    return result


@pytest.fixture(scope="module")
def machine(tmp_path_factory):
    work = tmp_path_factory.mktemp("linuxcnc")
    assert HEXAPOD_SIM.is_dir(), (f"{HEXAPOD_SIM}: LinuxCNC's example is missing; install "
                                  "Debian's linuxcnc-uspace (the README's test command does)")
    nominal = _example_geometry()
    truth = sj.perturb_geometry(jax.random.PRNGKey(7), nominal, 0.4 * INCH, 0.2 * INCH)
    truth = sj.Geometry(truth.base, truth.plate, truth.offsets,
                        np.random.default_rng(8).uniform(-2e-3, 2e-3, 6))  # fmt: skip
    rng = np.random.default_rng(9)
    campaign = _poses(rng, 80, 1.5, 8.0)
    rotation, translation = abc_to_matrix(campaign[:, 3:]), campaign[:, :3] * INCH
    readings = np.asarray(sj.inverse_kinematics(truth, rotation, translation))
    measurements = sj.Measurements(fixed_leg=np.zeros(len(campaign), int), commands=readings,
                                   rotation=rotation, translation=translation)  # fmt: skip
    sj.save_geometry(nominal, work / "nominal.json")
    sj.save_measurements(measurements, work / "measurements.csv")
    assert main(["calibrate", "--nominal", str(work / "nominal.json"), "--measurements",
                 str(work / "measurements.csv"), "--leg-scale", "--output",
                 str(work / "calibrated.json")]) == 0  # fmt: skip
    config = work / "hexapod-sim"
    shutil.copytree(HEXAPOD_SIM, config)
    assert main(["export", "--format", "linuxcnc", "--geometry", str(work / "calibrated.json"),
                 "--ini", str(config / "hexapod.ini"), "--output-dir",
                 str(work / "export")]) == 0  # fmt: skip
    for name in ("kinematics.hal", "hexapod.ini"):  # apply, as APPLY.txt says
        shutil.copy(work / "export" / name, config / name)
    _headless(config)
    poses = _poses(np.random.default_rng(10), 24, 1.5, 8.0)
    poses[:6] = HOME + np.diag([1.5, -1.5, 1.5, 8.0, -8.0, 8.0])  # one axis at a time
    np.savetxt(work / "poses.csv", poses, delimiter=",", header="X,Y,Z,A,B,C", comments="",
               fmt="%.17g")  # fmt: skip
    assert main(["compensate", "--geometry", str(work / "calibrated.json"), "--poses",
                 str(work / "poses.csv"), "--units", "inch", "--output",
                 str(work / "commands.csv")]) == 0  # fmt: skip
    commands = _columns(work / "commands.csv")
    struts = np.stack([commands[f"strut{i}"] for i in range(1, 7)], axis=-1)
    # joint targets: the struts of other poses, reached joint by joint in joint mode
    targets = np.asarray(sj.inverse_kinematics(
        sj.Geometry(truth.base, truth.plate), abc_to_matrix(_poses(rng, 6, 0.5, 3.0)[:, 3:]),
        _poses(np.random.default_rng(11), 6, 0.5, 3.0)[:, :3] * INCH)) / INCH  # fmt: skip
    result = _run_linuxcnc(config, {"poses": poses.tolist(), "joints": targets.tolist(),
                                    "jog_velocity": 5.0})  # fmt: skip
    geometry = sj.load_geometry(work / "calibrated.json")
    return {"work": work, "truth": truth, "geometry": geometry, "poses": poses,
            "struts": struts, "commands": commands, "result": result}  # fmt: skip


def test_linuxcnc_struts_equal_compensate(machine):
    """After each MDI move, LinuxCNC's strut lengths (its genhexkins inverse kinematics of the
    commanded pose, with the exported joint centres) equal `compensate`'s strut columns."""
    got = np.array([p["joints"] for p in machine["result"]["poses"]])
    reached = np.array([p["position"] for p in machine["result"]["poses"]])
    assert len(got) == 24
    assert np.abs(reached - machine["poses"]).max() < 1e-9  # LinuxCNC is at the pose asked
    assert np.abs(got - machine["struts"]).max() < STRUT_TOLERANCE
    assert np.all(machine["commands"]["ok"] == 1)
    # and the readings are the struts with the identified offsets and scales taken out
    g = machine["geometry"]
    readings = np.stack([machine["commands"][f"l{i}"] for i in range(1, 7)], axis=-1)
    expected = (machine["struts"] - np.asarray(g.offsets) / INCH) / (1 + np.asarray(g.scale))
    assert np.abs(readings - expected).max() < 1e-12


def test_linuxcnc_poses_after_joint_moves_equal_our_fk(machine):
    """After joint moves, the pose LinuxCNC's forward kinematics reports equals our FK of
    its strut lengths (the geometry's joint centres, no offset: struts, not readings)."""
    g = machine["geometry"]
    struts_only = sj.Geometry(g.base, g.plate)
    for entry in machine["result"]["joints"]:
        joints = np.array(entry["joints"]) * INCH
        fk = sj.forward_kinematics(struts_only, joints)
        ours = np.concatenate([np.asarray(fk.translation) / INCH,
                               matrix_to_abc(np.asarray(fk.rotation))])  # fmt: skip
        assert bool(fk.valid)
        assert np.abs(ours - np.array(entry["position"])).max() < POSE_TOLERANCE
    assert len(machine["result"]["joints"]) == 6


def test_the_export_changes_the_joint_settings_as_written(machine):
    """The merged INI's HOME_OFFSET is (1 + s) * before + dl and HOME the home pose's strut
    length, as calibration.ini's arithmetic says; LinuxCNC homed to that pose."""
    text = (machine["work"] / "export" / "hexapod.ini").read_text()
    homes = [float(v) for v in re.findall(r"^HOME\s*=\s*(\S+)$", text, re.M)]
    offsets = [float(v) for v in re.findall(r"^HOME_OFFSET\s*=\s*(\S+)$", text, re.M)]
    g = machine["geometry"]
    expected_offsets = (1 + np.asarray(g.scale)) * 29.7466 + np.asarray(g.offsets) / INCH
    assert np.abs(np.array(offsets) - expected_offsets).max() < 1e-12
    r, t = abc_to_matrix(HOME[3:]), HOME[:3] * INCH
    home_struts = np.linalg.norm(np.asarray(g.base) - np.asarray(g.plate) @ r.T - t, axis=1)
    assert np.abs(np.array(homes) - home_struts / INCH).max() < 1e-12
    assert "HOME_OFFSET" in (machine["work"] / "export" / "calibration.ini").read_text()


@pytest.fixture(scope="module")
def nominal_controller(machine, tmp_path_factory):
    """LinuxCNC with the example's own (nominal) geometry, as a controller that keeps its
    factory model: driven by MDI to the corrected poses of `compensate --controller-geometry`
    for the same 24 desired poses."""
    work, d = machine["work"], tmp_path_factory.mktemp("linuxcnc-nominal")
    config = d / "hexapod-sim"
    shutil.copytree(HEXAPOD_SIM, config)
    _headless(config)
    assert main(["compensate", "--geometry", str(work / "calibrated.json"),
                 "--controller-geometry", str(work / "nominal.json"), "--poses",
                 str(work / "poses.csv"), "--units", "inch", "--output",
                 str(d / "commands.csv"), "--output-poses", str(d / "corrected.csv")]) == 0
    corrected = _columns(d / "corrected.csv")
    poses = np.stack([corrected[c] for c in "XYZABC"], axis=-1)
    result = _run_linuxcnc(config, {"poses": poses.tolist(), "joints": [], "jog_velocity": 5.0})
    return {"corrected": corrected, "poses": poses, "commands": _columns(d / "commands.csv"),
            "result": result}  # fmt: skip


def test_a_controller_with_its_own_model_commanded_corrected_poses_drives_the_needed_legs(
    machine, nominal_controller
):
    """LinuxCNC keeps the NOMINAL geometry; commanded the corrected poses, the leg readings
    it commands (its joints: the nominal's struts, no offset or scale) are those the
    calibrated machine needs for the desired poses (`compensate`'s l columns), within 1e-9
    inch, over 24 poses that move every axis (the first six one axis at a time)."""
    c, result = nominal_controller, nominal_controller["result"]
    assert np.all(c["corrected"]["ok"] == 1) and len(c["poses"]) == 24
    desired = machine["poses"]
    moved = np.abs(desired[:6] - HOME) > 0
    assert np.array_equal(moved, np.eye(6, dtype=bool))  # one axis at a time, all six
    reached = np.array([p["position"] for p in result["poses"]])
    assert np.abs(reached - c["poses"]).max() < 1e-9  # at the corrected pose asked
    got = np.array([p["joints"] for p in result["poses"]])
    need = np.stack([c["commands"][f"l{i}"] for i in range(1, 7)], axis=-1)
    assert np.abs(got - need).max() < STRUT_TOLERANCE
    # the correction matters: the desired poses commanded as they are would miss by far more
    nominal = _example_geometry()
    uncorrected = np.asarray(sj.inverse_kinematics(nominal, abc_to_matrix(desired[:, 3:]),
                                                   desired[:, :3] * INCH)) / INCH  # fmt: skip
    assert np.abs(uncorrected - need).max() > 1e-2
    assert c["corrected"]["correction"].max() > 1e-2  # inch
