"""Tracker campaigns: target-point pose fits, frames, units, verification, hostile inputs."""

import json
import os
import re

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import stewart_jax as sj
from stewart_jax.campaign.io.csv_files import Campaign, read_campaign, save_point_measurements
from stewart_jax.campaign.io.json_files import load_geometry, load_targets, load_transform
from stewart_jax.campaign.io.parsing import InputError
from stewart_jax.campaign.io.plans import load_plan, save_plan
from stewart_jax.campaign.tracker import fit_poses, target_layout_problem, target_points
from stewart_jax.cli import main
from tests import reference as ref

TARGETS_MM = [[400.0, 0.0, 20.0], [-200.0, 346.41, 20.0], [-200.0, -346.41, 20.0], [0.0, 0.0, 80.0]]
WORLD_MM = {  # {W} -> {B}: the tracker stands 2.9 m away, rotated 60 degrees
    "units": "mm",
    "quaternion": [0.8660254037844387, 0.0, 0.25, 0.4330127018922193],
    "translation": [1500.0, -2300.0, 800.0],
}


def test_kabsch_fit_matches_horn_and_the_exact_pose():
    rng = np.random.default_rng(0)
    targets = rng.normal(size=(5, 3)) * 0.3
    rot = ref.random_rotations(rng, 20, 3.0)
    trans = rng.normal(size=(20, 3))
    exact = target_points(targets, rot, trans)
    r, t, rms = fit_poses(targets, exact)  # noise-free: the exact pose
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, trans, atol=1e-12)
    assert rms.max() < 1e-12
    noisy = exact + rng.normal(size=exact.shape) * 1e-3
    r, t, rms = fit_poses(targets, noisy)
    for k in range(20):  # against an independent algorithm (Horn's quaternion method)
        rh, th = ref.horn_fit(targets, noisy[k])
        np.testing.assert_allclose(r[k], rh, atol=1e-10)
        np.testing.assert_allclose(t[k], th, atol=1e-10)
        res = noisy[k] - (targets @ rh.T + th)
        np.testing.assert_allclose(rms[k], np.sqrt(np.mean(np.sum(res**2, -1))), rtol=1e-9)


def test_reflection_guard_returns_a_rotation():
    """Points that are a mirror image of the targets: the unguarded SVD solution is a
    reflection (det -1); the fit must return the best proper rotation."""
    rng = np.random.default_rng(1)
    targets = rng.normal(size=(4, 3))
    mirrored = targets * np.array([1.0, 1.0, -1.0])
    r, t, rms = fit_poses(targets, mirrored[None])
    u, _, vt = np.linalg.svd((mirrored - mirrored.mean(0)).T @ (targets - targets.mean(0)))
    assert np.linalg.det(u @ vt) < 0  # the naive answer would be a reflection
    np.testing.assert_allclose(r[0] @ r[0].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r[0]) == pytest.approx(1.0)
    rh, _ = ref.horn_fit(targets, mirrored)  # Horn's method is a rotation by construction
    np.testing.assert_allclose(r[0], rh, atol=1e-9)
    assert rms[0] > 0.01


@pytest.mark.parametrize(
    "targets, message",
    [
        ([[0, 0, 0], [1, 0, 0]], "at least 3 non-collinear"),
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], "collinear"),
        ([[0.1, 0.2, 0.3]] * 3, "collinear"),
    ],
)
def test_too_few_or_collinear_targets_are_a_named_error(tmp_path, targets, message):
    assert target_layout_problem(np.asarray(targets, float))
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"targets": targets}))
    with pytest.raises(InputError, match=rf"t.json: \"targets\": .*{message}"):
        load_targets(path)


def test_tool_frame_targets_are_mapped_into_the_plate_frame(tmp_path):
    path = tmp_path / "t.json"
    tool = {"matrix": [[0, -1, 0, 10], [1, 0, 0, 0], [0, 0, 1, 5], [0, 0, 0, 1]]}
    path.write_text(json.dumps({"units": "mm", "targets": TARGETS_MM, "tool_to_plate": tool}))
    got = load_targets(path)
    r = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(got, (np.array(TARGETS_MM) @ r.T + [10, 0, 5]) * 1e-3)


@pytest.fixture(scope="module")
def tracker_campaign(tmp_path_factory):
    """A simulated tracker campaign: targets in {W}, millimetres, 0.01 mm point noise, and
    a held-back campaign on the same platform."""
    d = tmp_path_factory.mktemp("tracker")
    (d / "targets.json").write_text(json.dumps({"units": "mm", "targets": TARGETS_MM}))
    (d / "world.json").write_text(json.dumps(WORLD_MM))
    common = ["--targets", str(d / "targets.json"), "--world-to-base", str(d / "world.json"),
              "--units", "mm", "--tracker-noise", "1e-5"]  # fmt: skip
    assert main(["simulate", "--output-dir", str(d / "cal"), "--seed", "3", *common]) == 0
    assert main(["simulate", "--output-dir", str(d / "held"), "--seed", "4",
                 "--truth", str(d / "cal" / "truth.json"), *common]) == 0  # fmt: skip
    return d


@pytest.mark.slow
def test_tracker_campaign_calibrates_and_verifies_end_to_end(tracker_campaign, capsys):
    d = tracker_campaign
    frame = ["--targets", str(d / "targets.json"), "--units", "mm",
             "--world-to-base", str(d / "world.json")]  # fmt: skip
    header = (d / "cal" / "measurements.csv").read_text().splitlines()[0]
    assert header.endswith("t4_x,t4_y,t4_z")
    assert main(["calibrate", "--nominal", str(d / "cal" / "nominal.json"), "--measurements",
                 str(d / "cal" / "measurements.csv"), "--output", str(d / "cal.json"),
                 *frame]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "pose fits of 108 rows to 4 targets" in out
    cal, truth = sj.load_geometry(d / "cal.json"), sj.load_geometry(d / "cal" / "truth.json")
    assert json.loads((d / "cal.json").read_text())["units"] == "m"
    assert np.abs(np.asarray(cal.base) - np.asarray(truth.base)).max() < 2e-4
    report = d / "verify.json"
    held = str(d / "held" / "measurements.csv")
    assert main(["verify", "--geometry", str(d / "cal.json"), "--measurements", held,
                 "--output", str(report), *frame]) == 0  # fmt: skip
    rep = json.loads(report.read_text())
    assert rep["rows"] == 108 and not rep["unreachable_rows"] and len(rep["per_row"]) == 108
    assert rep["position_m"]["mean"] < 1e-4  # 10 µm point noise
    fit = json.loads((d / "cal.json").read_text())["diagnostics"]["pose_fit"]
    assert len(fit["rms_residual_m"]) == 108 and max(fit["rms_residual_m"]) < 5e-5
    assert rep["pose_fit"]["rows"][0] == 2 and not rep["pose_fit"]["rejected_rows"]
    # the uncalibrated nominal is centimetres off on the same held-back data
    assert main(["verify", "--geometry", str(d / "cal" / "nominal.json"), "--measurements",
                 str(d / "held" / "measurements.csv"), "--output", str(d / "v0.json"),
                 *frame]) == 0  # fmt: skip
    assert json.loads((d / "v0.json").read_text())["position_m"]["mean"] > 1e-2


@pytest.mark.slow
def test_world_frame_data_calibrate_to_base_points_in_the_world_frame(tracker_campaign):
    """Without a transform the data stay in {W}; the result is the {B} result moved by
    {W}->{B}^-1, to rounding (the model holds in any frame; the lift start needs no nominal
    in that frame)."""
    d = tracker_campaign
    pts = ["--measurements", str(d / "cal" / "measurements.csv"), "--targets",
           str(d / "targets.json"), "--units", "mm"]  # fmt: skip
    assert main(["calibrate", *pts, "--output", str(d / "w.json")]) == 0
    assert main(["calibrate", *pts, "--world-to-base", str(d / "world.json"),
                 "--output", str(d / "b.json")]) == 0  # fmt: skip
    r, t = load_transform(d / "world.json")
    in_w, in_b = sj.load_geometry(d / "w.json"), sj.load_geometry(d / "b.json")
    np.testing.assert_allclose(np.asarray(in_w.base) @ r.T + t, in_b.base, atol=1e-9)
    np.testing.assert_allclose(in_w.plate, in_b.plate, atol=1e-9)
    np.testing.assert_allclose(in_w.offsets, in_b.offsets, atol=1e-9)


@pytest.mark.slow
def test_millimetre_input_gives_the_metre_calibration(tmp_path, campaign_files):
    m_csv, nominal = campaign_files
    mm_csv = tmp_path / "mm.csv"
    lines = m_csv.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        v = line.split(",")
        scaled = [f"{float(x) * 1000:.17g}" for x in v[1:10]]
        out.append(",".join([v[0], *scaled, *v[10:]]))
    mm_csv.write_text("\n".join(out) + "\n")
    g = json.loads(nominal.read_text())
    mm_nominal = tmp_path / "nominal_mm.json"
    mm_nominal.write_text(json.dumps({
        "base": (np.array(g["base"]) * 1000).tolist(),
        "plate": (np.array(g["plate"]) * 1000).tolist(),
        "offsets": (np.array(g["offsets"]) * 1000).tolist(),
    }))  # fmt: skip
    assert main(["calibrate", "--nominal", str(nominal), "--measurements", str(m_csv),
                 "--output", str(tmp_path / "a.json")]) == 0  # fmt: skip
    assert main(["calibrate", "--nominal", str(mm_nominal), "--measurements", str(mm_csv),
                 "--units", "mm", "--output", str(tmp_path / "b.json")]) == 0  # fmt: skip
    a, b = sj.load_geometry(tmp_path / "a.json"), sj.load_geometry(tmp_path / "b.json")
    for x, y in ((a.base, b.base), (a.plate, b.plate), (a.offsets, b.offsets)):
        np.testing.assert_allclose(x, y, atol=1e-10)


@pytest.fixture(scope="module")
def campaign_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--output-dir", str(d), "--noise", "V", "--configurations", "9"]) == 0
    return d / "measurements.csv", d / "nominal.json"


@pytest.mark.slow
def test_rows_with_a_bad_pose_fit_are_rejected_by_number(tracker_campaign, tmp_path, capsys):
    d = tracker_campaign
    lines = (d / "cal" / "measurements.csv").read_text().splitlines()
    v = lines[5].split(",")
    v[7] = f"{float(v[7]) + 2.0:.17g}"  # row 6: one target 2 mm off
    lines[5] = ",".join(v)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    args = ["calibrate", "--measurements", str(bad), "--targets", str(d / "targets.json"),
            "--units", "mm", "--output", str(tmp_path / "g.json")]  # fmt: skip
    assert main([*args, "--max-fit-residual", "1e-4"]) == 0
    assert "rejected 1 rows with a pose-fit residual above 0.0001 m: rows 6" in (
        capsys.readouterr().out
    )
    assert main([*args, "--max-fit-residual", "1e-9", "--overwrite"]) == 2  # every row
    assert "every row's pose-fit residual exceeds" in capsys.readouterr().err


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]}, "not a rotation"),
        ({"matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}, "last row"),
        ({"quaternion": [1, 1, 0, 0], "translation": [0, 0, 0]}, "norm"),
        ({"quaternion": [1, 0, 0, 0]}, 'expected "matrix", or "quaternion" and "translation"'),
        ({"matrix": [[1, 0, 0]]}, "expected 4 points"),
        ({"units": "inch", "quaternion": [1, 0, 0, 0], "translation": [0, 0, 0]}, "units"),
    ],
)
def test_bad_transforms_are_one_line_errors(tmp_path, capsys, doc, message, campaign_files):
    path = tmp_path / "w.json"
    path.write_text(json.dumps(doc))
    m_csv, _ = campaign_files
    args = ["calibrate", "--measurements", str(m_csv), "--world-to-base", str(path),
            "--output", str(tmp_path / "out.json")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "w.json" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out.json").exists()


def test_point_file_without_targets_and_pose_file_with_targets_are_named(
    tracker_campaign, campaign_files, tmp_path, capsys
):
    d = tracker_campaign
    m_csv, _ = campaign_files
    out = str(tmp_path / "o.json")
    assert main(["calibrate", "--measurements", str(d / "cal" / "measurements.csv"),
                 "--output", out]) == 2  # fmt: skip
    assert "target-point columns (t1_x, ...) need a targets file" in capsys.readouterr().err
    assert main(["calibrate", "--measurements", str(m_csv), "--targets",
                 str(d / "targets.json"), "--output", out]) == 2  # fmt: skip
    assert "a targets file is for target-point measurements" in capsys.readouterr().err


# --- inputs that try to break it ------------------------------------------------------------

FUZZ_EXAMPLES = 1700  # per loader; six loaders: over 10^4 cases


def _valid_texts(campaign_files, tracker_campaign):
    m_csv, nominal = campaign_files
    d = tracker_campaign
    return {
        "measurements": m_csv.read_text(),
        "points": (d / "cal" / "measurements.csv").read_text().splitlines()[:30],
        "geometry": nominal.read_text(),
        "targets": (d / "targets.json").read_text(),
        "transform": (d / "world.json").read_text(),
        "plan": "fixed_leg,l1,l2,l3,l4,l5,l6\n"
        + "\n".join(",".join([str(1 + i // 7)] + ["1.1"] * 6) for i in range(42)),
    }


HOSTILE_NUMBERS = ["9" * 400, "-" + "9" * 30, "1e308", "1e999", "-1e999", "NaN", "Infinity",
                   "1e-320", "0", "-0.0", "true", "null", '"1"', "[1]", "0x10", "1_0"]  # fmt: skip
NUMBER = re.compile(r"-?\d+(\.\d+)?([eE][-+]?\d+)?")


def _replace_number(text, k, token):
    numbers = list(NUMBER.finditer(text))
    if not numbers:
        return text
    m = numbers[k % len(numbers)]
    return text[: m.start()] + token + text[m.end() :]


def _mutations(text: str):
    """Strategies that damage a valid file the ways real files are damaged."""
    lines = text if isinstance(text, list) else text.splitlines()
    joined = "\n".join(lines)
    cut = st.integers(0, len(joined))
    return st.one_of(
        st.binary(max_size=300).map(lambda b: b.decode("latin-1")),  # random bytes
        cut.map(lambda k: joined[:k]),  # truncated
        st.just(joined.replace(",", ";")),  # wrong delimiter
        st.just(joined.replace(",", "\t")),
        st.just("\ufeff" + joined),  # BOM
        st.just("\n\n" + "\n\n".join(lines) + "\n\n"),  # blank lines
        st.just(lines[0] + "\n" + joined if lines else ""),  # duplicate header
        st.tuples(
            cut,
            st.sampled_from(
                [
                    "1e308",
                    "-1e308",
                    "1e999",
                    "nan",
                    "inf",
                    "-0",
                    "",
                    '"',
                    "\x00",
                    "9" * 400,
                    "[]",
                    "{}",
                    "null",
                    "true",
                ]
            ),
        ).map(lambda a: joined[: a[0]] + a[1] + joined[a[0] :]),  # fmt: skip
        st.tuples(cut, cut).map(lambda a: joined[: min(a)] + joined[max(a) :]),  # a hole
        st.tuples(st.integers(0, 200), st.sampled_from(HOSTILE_NUMBERS)).map(
            lambda a: _replace_number(joined, *a)
        ),  # a number replaced by a hostile one
        st.tuples(cut, st.text(max_size=20)).map(lambda a: joined[: a[0]] + a[1] + joined[a[0] :]),
    )


LOADERS = {
    "measurements": lambda p, ctx: read_campaign(p),
    "points": lambda p, ctx: read_campaign(
        p, targets=ctx["targets"], units="mm"
    ),  # fmt: skip
    "geometry": lambda p, ctx: load_geometry(p),
    "targets": lambda p, ctx: load_targets(p),
    "transform": lambda p, ctx: load_transform(p),
    "plan": lambda p, ctx: load_plan(p),
}


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(LOADERS))
def test_loaders_never_fail_uncleanly(kind, campaign_files, tracker_campaign, tmp_path_factory):
    """Property: on any damaged input a loader either returns finite data or raises
    `InputError` with a one-line message naming the file; nothing else escapes."""
    texts = _valid_texts(campaign_files, tracker_campaign)
    ctx = {"targets": load_targets(tracker_campaign / "targets.json")}
    path = tmp_path_factory.mktemp(f"fuzz_{kind}") / f"input_{kind}"
    load = LOADERS[kind]
    seen = []

    @settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(_mutations(texts[kind]))
    def check(text):
        path.write_bytes(text.encode("utf-8", "surrogatepass"))
        seen.append(1)
        try:
            out = load(path, ctx)
        except InputError as e:
            msg = str(e)
            assert msg.startswith(str(path)) or msg.startswith("--units")
            assert "\n" not in msg and len(msg) < 400
            return
        leaves = jax.tree.leaves(out.measurements if isinstance(out, Campaign) else out)
        for leaf in leaves:
            arr = np.asarray(leaf)
            if arr.dtype.kind == "f":
                assert np.isfinite(arr).all()

    check()
    # the cases this loader really ran: over 10^4 over the six loaders
    assert len(LOADERS) == 6 and len(seen) * len(LOADERS) >= 10_000


def test_outputs_never_contain_nan(tmp_path):
    with pytest.raises(ValueError, match="NaN or infinite"):
        save_point_measurements([1], np.ones((1, 6)), np.full((1, 3, 3), np.nan),
                                   tmp_path / "p.csv")  # fmt: skip
    with pytest.raises(ValueError, match="NaN or infinite"):
        save_plan([1], np.full((1, 6), np.inf), tmp_path / "q.csv")
    assert not list(tmp_path.iterdir())


def test_interrupted_write_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "plan.csv"
    target.write_text("old\n")

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        save_plan([1], np.ones((1, 6)), target)
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["plan.csv"]
