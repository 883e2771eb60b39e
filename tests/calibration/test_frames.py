"""One frame story for every method and instrument (issue 24): the matrix of method x
instrument x frame x model, each cell through the CLI (`calibrate`, then `verify` on a
held-back campaign of the same instrument and frame), on a machine centimetres off its
nominal; and the situation of the issue: full poses, output-error, no frame flag."""

import json
import time

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.campaign.frames import base_alignment, rotation_deg, to_base
from stewart_jax.campaign.io.csv_files import (
    save_distance_measurements,
    save_measurements,
    save_point_measurements,
)
from stewart_jax.campaign.measurement import measured_distances
from stewart_jax.campaign.simulation import simulate_free_poses
from stewart_jax.campaign.tracker import invert_transform
from stewart_jax.cli import main

METHODS = ("per-leg", "joint", "output-error")
INSTRUMENTS = ("poses", "points1", "points3", "points4", "distances")
FRAMES = ("base", "given", "estimated")
MODELS = ("geometric", "leg-scale")
TARGETS = np.array([[0.06, -0.04, 0.03], [-0.07, -0.05, 0.02], [0.01, 0.08, 0.04],
                    [0.03, 0.02, -0.05]])  # {P}, m  # fmt: skip
PIVOT, TOOL = np.array([0.3, 0.2, 0.4]), np.array([0.02, 0.01, 0.05])  # {B}, {P}
WORLD = (Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix(), np.array([1.4, -0.6, 0.3]))  # W -> B
NOISE_FREE_M = 1e-8


def _refusal(cell) -> str | None:
    """What the CLI must name when it refuses the cell, or None when it runs it."""
    method, instrument, frame, model = cell
    if instrument == "distances" and method != "output-error":
        return "--method output-error"
    if method == "per-leg" and model == "leg-scale":
        return "per-leg method cannot identify the reading scale"
    if instrument == "points1" and method != "output-error":
        return "--method output-error calibrates from any number of targets"
    if instrument == "distances" and frame == "estimated":
        return "holds distances, which have no frame"
    return None


def _write_campaign(d, name, instrument, frame, m):
    """The campaign `m` (poses in {B}) as the instrument reads it, in {B} or in {W}."""
    world = frame != "base"
    path = d / f"{name}.csv"
    rot, trans = np.asarray(m.rotation), np.asarray(m.translation)
    if instrument == "poses":
        save_measurements(to_base(m, invert_transform(WORLD)) if world else m, path)
    elif instrument == "distances":  # no frame: the pivot is placed in {W} by the setup file
        save_distance_measurements(m.fixed_leg, m.commands,
                                   measured_distances(sj.DistanceSetup(PIVOT, TOOL), rot, trans),
                                   path)  # fmt: skip
    else:
        k = int(instrument[-1])
        points = np.einsum("nij,kj->nki", rot, TARGETS[:k]) + trans[:, None]
        if world:
            points = (points - WORLD[1]) @ WORLD[0]  # x_W = Rᵀ (x_B - t)
        save_point_measurements(m.fixed_leg, m.commands, points, path)
    return path


def _free_and_held(key, truth, noise="none"):
    """60 free poses to calibrate on and 30 held back (one draw: one compiled sampler)."""
    m = jax.tree.map(np.asarray, simulate_free_poses(key, truth, 90, noise=noise).measurements)
    return jax.tree.map(lambda a: a[:60], m), jax.tree.map(lambda a: a[60:], m)


@pytest.fixture(scope="module")
def machines(tmp_path_factory):
    """The paper's nominal; two machines up to 4 cm (joints) and 1 cm (offsets) off it, one
    with reading scale errors; for each, noise-free, a campaign of 60 free poses (a
    fixed-leg one of 10 a leg for the per-leg method) and 30 held-back free poses, as every
    instrument in every frame reads them; the instrument files."""
    d = tmp_path_factory.mktemp("frames")
    nominal = sj.zhuang_roth_1993()
    sj.save_geometry(nominal, d / "nominal.json")
    r, t = WORLD
    (d / "world.json").write_text(json.dumps({"matrix": np.vstack([np.c_[r, t],
                                                                   [0, 0, 0, 1]]).tolist()}))
    for k in (1, 3, 4):
        (d / f"targets{k}.json").write_text(json.dumps({"targets": TARGETS[:k].tolist()}))
    (d / "setup_base.json").write_text(json.dumps({"pivot": PIVOT.tolist(),
                                                   "tool": TOOL.tolist()}))  # fmt: skip
    (d / "setup_world.json").write_text(json.dumps({
        "pivot": ((PIVOT - t) @ r).tolist(), "tool": TOOL.tolist(), "frame": "world"}))
    return d, nominal, _Files(d, nominal)


class _Files:
    """`files.path((model, instrument, frame), campaign)`: the path of a campaign's file as
    the instrument in the frame reads it. A machine's campaigns are simulated, and its files
    written, when a test first asks for one (a test of one cell simulates only that)."""

    def __init__(self, d, nominal):
        self.d, self.nominal, self.campaigns = d, nominal, {}

    def _campaign(self, model, name):
        if (model, name) not in self.campaigns:
            scale = {"geometric": 0.0, "leg-scale": 0.003}[model]
            truth = sj.perturb_geometry(jax.random.PRNGKey(24), self.nominal, 0.04, 0.01, scale)
            if name == "groups":
                m = sj.simulate_measurements(jax.random.PRNGKey(1), truth, configurations=10)
                self.campaigns[model, name] = m.measurements
            else:
                free, held = _free_and_held(jax.random.PRNGKey(2), truth)
                self.campaigns[model, "free"], self.campaigns[model, "held"] = free, held
        return self.campaigns[model, name]

    def path(self, cell, name):
        model, instrument, frame = cell
        path = self.d / f"{name}-{model}-{instrument}-{frame}.csv"
        if not path.exists():
            _write_campaign(self.d, path.stem, instrument, frame, self._campaign(model, name))
        return path


def _instrument_args(d, instrument, frame):
    args = []
    if instrument.startswith("points"):
        args += ["--targets", str(d / f"targets{instrument[-1]}.json")]
    if instrument == "distances":
        setup = "setup_base.json" if frame == "base" else "setup_world.json"
        args += ["--distance-setup", str(d / setup)]
    if frame == "given":
        args += ["--world-to-base", str(d / "world.json")]
    if frame == "estimated":
        args += ["--measurement-frame", "world"]
    return args


def _cell(machines, cell, tmp_path, capsys):
    """Run one cell; returns the verification's worst error (m), or the refusal's line."""
    d, nominal, files = machines
    method, instrument, frame, model = cell
    measured, held = (files.path((model, instrument, frame), name)
                      for name in ("groups" if method == "per-leg" else "free", "held"))
    out, report = tmp_path / "cal.json", tmp_path / "verify.json"
    args = ["calibrate", "--method", method, "--nominal", str(d / "nominal.json"),
            "--measurements", str(measured), "--folds", "0", "--output", str(out),
            *_instrument_args(d, instrument, frame)]  # fmt: skip
    if model == "leg-scale":
        args.append("--leg-scale")
    code = main(args)
    text, err = capsys.readouterr()
    expected = _refusal(cell)
    if expected is not None:
        assert code == 2 and not out.exists(), (cell, text)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (cell, err)
        assert expected in err, (cell, err)
        return err.strip()
    assert code == 0, (cell, err)
    doc = json.loads(out.read_text())
    frame_doc = doc["diagnostics"]["frame"]
    # the frame, said in the summary and the JSON, and the transform written with the geometry
    if instrument == "distances":  # no frame: the pivot is written in {B}
        assert "world_to_base" not in doc and frame_doc["measurements"] == "base"
        np.testing.assert_allclose(doc["pivot"], PIVOT, atol=1e-12)
    elif frame == "base":
        assert "world_to_base" not in doc and "frame: measurements in {B}" in text, cell
        assert frame_doc["measurements"] == "base", cell
    else:
        assert frame_doc["measurements"] == "world" and frame_doc["world_to_base"] == frame
        assert "frame: measurements in {W}" in text, cell
        m = np.asarray(doc["world_to_base"]["matrix"])
        if frame == "given":
            np.testing.assert_allclose(m[:3, :3], WORLD[0], atol=1e-12)
            np.testing.assert_allclose(m[:3, 3], WORLD[1], atol=1e-12)
        else:  # {B} where the identified base joints fit the nominal's: the gauge is fixed
            r, t = base_alignment(np.asarray(doc["base"]), np.asarray(nominal.base))
            assert rotation_deg(r) < 1e-7 and np.linalg.norm(t) < 1e-9, (cell, r, t)
    # verify on the held-back campaign of the same instrument, in the same frame: the
    # geometry JSON's own transform (and targets, pivot) is used, no flag needed
    verify = ["verify", "--geometry", str(out), "--measurements", str(held), "--output",
              str(report)]  # fmt: skip
    if instrument.startswith("points") and method != "output-error":
        verify += ["--targets", str(d / f"targets{instrument[-1]}.json")]
    assert main(verify) == 0, (cell, capsys.readouterr().err)
    capsys.readouterr()
    result = json.loads(report.read_text())
    scored_as_poses = instrument == "poses" or (
        instrument != "distances" and method != "output-error")  # pose fits of the points
    worst = result["position_m" if scored_as_poses else "error_m"]["max"]
    assert result["unreachable_rows"] == [], cell
    assert worst <= NOISE_FREE_M, (cell, worst)
    return worst


@pytest.mark.slow
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("instrument", INSTRUMENTS)
def test_calibrate_then_verify_across_the_frame_matrix(machines, instrument, model, tmp_path,
                                                       capsys):  # fmt: skip
    """Every method and frame of one instrument and model (cells of one shape share their
    compiled programs): noise-free, the held-back campaign verifies below 1e-8 m, or the
    CLI refuses the cell with one line naming why."""
    start = time.perf_counter()
    rows = []
    for method in METHODS:
        for frame in FRAMES:
            cell = (method, instrument, frame, model)
            (tmp_path / "-".join(cell)).mkdir()
            rows.append((cell, _cell(machines, cell, tmp_path / "-".join(cell), capsys)))
    with capsys.disabled():
        for cell, result in rows:
            shown = f"{result:.2e} m" if isinstance(result, float) else f"refused: {result}"
            print(f"\n  {' x '.join(cell)}: {shown}", end="")
        print(f"\n  ({time.perf_counter() - start:.1f} s)")


@pytest.mark.slow
def test_verify_refuses_an_ambiguous_frame(machines, tmp_path, capsys):
    """`verify --measurement-frame world` with a geometry calibrated in {B} and no transform,
    and `--measurement-frame base` with a transform, are refused with one line."""
    d, _, files = machines
    measured, held = (files.path(("geometric", "poses", "base"), k) for k in ("free", "held"))
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--nominal", str(d / "nominal.json"), "--measurements",
                 str(measured), "--folds", "0", "--output", str(out)]) == 0  # fmt: skip
    capsys.readouterr()
    for extra, needle in (
        (["--measurement-frame", "world"], "no {W} -> {B} transform"),
        (["--measurement-frame", "base", "--world-to-base", str(d / "world.json")],
         "give one of them"),
    ):  # fmt: skip
        assert main(["verify", "--geometry", str(out), "--measurements", str(held), *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, err


@pytest.mark.slow
def test_output_error_on_poses_keeps_the_users_frame(machines, tmp_path, capsys):
    """The issue's situation: full poses in {B} with Table II noise V, a nominal up to 5 cm
    off, reading scales, no frame flag. Output-error estimates no frame (the poses define
    {B}) and verifies on held-back poses within 1.5x of the joint method's error. (60 and
    30 poses, the matrix's shapes: its compiled programs serve.)"""
    d, nominal, _ = machines
    truth = sj.perturb_geometry(jax.random.PRNGKey(5), nominal, 0.05, 0.01, 0.003)
    free, held = _free_and_held(jax.random.PRNGKey(6), truth, noise="V")
    save_measurements(free, tmp_path / "measurements.csv")
    save_measurements(held, tmp_path / "held.csv")
    errors = {}
    for method in ("joint", "output-error"):
        out, report = tmp_path / f"{method}.json", tmp_path / f"{method}-verify.json"
        assert main(["calibrate", "--method", method, "--leg-scale", "--folds", "0",
                     "--nominal", str(d / "nominal.json"), "--measurements",
                     str(tmp_path / "measurements.csv"), "--output", str(out)]) == 0  # fmt: skip
        text = capsys.readouterr().out
        doc = json.loads(out.read_text())
        assert "frame: measurements in {B}" in text and "world_to_base" not in doc
        assert doc["diagnostics"]["frame"]["measurements"] == "base"
        assert main(["verify", "--geometry", str(out), "--measurements",
                     str(tmp_path / "held.csv"), "--output", str(report)]) == 0  # fmt: skip
        capsys.readouterr()
        errors[method] = json.loads(report.read_text())["position_m"]["mean"]
    nominal_error = np.nanmean(np.asarray(sj.pose_errors(truth, nominal, held.commands).position_m))
    with capsys.disabled():
        print(f"\n  mean position error on 30 held-back poses: joint {errors['joint']:.3e} m, "
              f"output-error {errors['output-error']:.3e} m, nominal {nominal_error:.3e} m")
    assert errors["output-error"] <= 1.5 * errors["joint"], errors
    assert errors["joint"] < 3e-4 < 0.01 < nominal_error, (errors, nominal_error)


def test_a_stored_transform_is_the_default_frame(machines, tmp_path, capsys):
    """A geometry JSON's stored transform is the default frame of later data: `calibrate
    --nominal` with it maps new {W} poses as `verify` does, and says so;
    `--measurement-frame base` overrides it (and the {W} data then verify centimetres off)."""
    d, _, files = machines
    measured, held = (files.path(("geometric", "poses", "given"), k) for k in ("free", "held"))
    first, again = tmp_path / "first.json", tmp_path / "again.json"
    assert main(["calibrate", "--nominal", str(d / "nominal.json"), "--measurements",
                 str(measured), "--world-to-base", str(d / "world.json"), "--folds", "0",
                 "--output", str(first)]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["calibrate", "--nominal", str(first), "--measurements", str(measured),
                 "--folds", "0", "--output", str(again)]) == 0  # fmt: skip
    assert f"mapped into {{B}} by the transform stored in {first}" in capsys.readouterr().out
    a, b = (json.loads(p.read_text()) for p in (first, again))
    assert b["diagnostics"]["frame"]["world_to_base"] == "given"
    np.testing.assert_allclose(b["world_to_base"]["matrix"], a["world_to_base"]["matrix"])
    np.testing.assert_allclose(b["base"], a["base"], atol=1e-9)
    report = tmp_path / "verify.json"
    assert main(["verify", "--geometry", str(again), "--measurements", str(held),
                 "--measurement-frame", "base", "--output", str(report)]) == 0  # fmt: skip
    capsys.readouterr()
    assert json.loads(report.read_text())["position_m"]["max"] > 1e-2
