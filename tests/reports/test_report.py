"""Reports (`--report DIR`, `sj.report`): the page parses, its images are valid PNGs, every
number it shows equals its JSON, outliers and poorly determined legs are verdict lines, and
bad report paths are one-line errors."""

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import jax
import matplotlib.image
import numpy as np
import pytest
from matplotlib.figure import Figure

import stewart_jax as sj
from stewart_jax.cli import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
VOID = {"meta", "img", "br", "hr", "link", "input"}
OUTLIER_ROW = 14  # spreadsheet row (the header is row 1) whose x is mistyped


class _Page(HTMLParser):
    """Collects the images, the tagged numbers and the verdict lines of a report page and
    checks that every element is closed in order."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack, self.images, self.numbers, self.verdicts, self.links = [], [], [], [], []
        self._num = self._verdict = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        if tag == "a":
            self.links.append(a["href"])
        if tag not in VOID:
            self.stack.append(tag)
        if tag == "span" and a.get("class") == "num":
            self._num = [a["data-key"], a["data-value"], ""]
        if tag == "li" and a.get("class") in ("problem", "warning", "ok", "note"):
            self._verdict = [a["class"], ""]

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, f"</{tag}> closes {self.stack[-1:]}"
        self.stack.pop()
        if tag == "span" and self._num is not None:
            self.numbers.append(tuple(self._num))
            self._num = None
        if tag == "li" and self._verdict is not None:
            self.verdicts.append(tuple(self._verdict))
            self._verdict = None

    def handle_data(self, data):
        if self._num is not None:
            self._num[2] += data
        if self._verdict is not None:
            self._verdict[1] += data


def _lookup(data, path):
    for part in path.split("."):
        data = data[int(part)] if isinstance(data, list) else data[part]
    return data


SHOWN = re.compile(r"[-+]?(\d+)(?:\.(\d*))?(?:e([-+]?\d+))?")


def _rounds_to(text, value):
    """`text` is `value` correctly rounded at its last shown digit, and that digit keeps the
    value to 0.5 % (a nonzero value shown as 0.000, or to one digit, fails) unless it is a
    length shown to the micrometre or finer (a joint coordinate of 7e-17 m is 0.000000)."""
    m = SHOWN.fullmatch(text)
    if m is None:
        return False
    unit = 10.0 ** (int(m.group(3) or 0) - len(m.group(2) or ""))
    err = abs(float(text) - value)
    return err <= 0.5 * unit * (1 + 1e-9) and (err <= 5e-3 * abs(value) or unit <= 1e-6)


def _shown_equals(text, value):
    """The displayed text is the value (rounded as the page shows it)."""
    if value is None:
        return text == "—"
    if isinstance(value, bool):
        return text == ("yes" if value else "no")
    if isinstance(value, list):
        parts = [] if text == "none" else text.split(", ")
        return len(parts) == len(value) and all(_shown_equals(t, v) for t, v in zip(parts, value))
    if isinstance(value, int):
        return text == str(value)
    if isinstance(value, float):
        return _rounds_to(text, value)
    return text == str(value)


def check_report(directory) -> tuple[dict, _Page]:
    """Parse `directory`'s report and check it against its JSON; returns both."""
    directory = Path(directory)
    data = json.loads((directory / "report.json").read_text())
    page = _Page()
    page.feed((directory / "index.html").read_text(encoding="utf-8"))
    page.close()
    assert page.stack == [], f"unclosed elements {page.stack}"
    assert page.images and sorted(page.images) == sorted(data["figures"].values())
    for src in page.images:
        blob = (directory / src).read_bytes()
        assert blob.startswith(PNG_SIGNATURE), src
        pixels = matplotlib.image.imread(directory / src)  # a real PNG decoder
        assert pixels.ndim == 3 and min(pixels.shape[:2]) > 200, (src, pixels.shape)
        assert pixels[..., :3].std() > 0.05, f"{src} is blank"
    assert "report.json" in page.links
    assert page.numbers
    for key, _, text in page.numbers:
        value = _lookup(data, key)
        assert _shown_equals(text, value), (key, text, value)
    shown = {key for key, _, _ in page.numbers}
    missing = [f"summary.{k}" for k in data["summary"] if isinstance(data["summary"][k],
               (int, float, list, str, type(None))) and f"summary.{k}" not in shown]  # fmt: skip
    assert not missing, f"summary values not on the page: {missing}"
    assert [v["text"] for v in data["verdicts"]] == [t for _, t in page.verdicts]
    return data, page


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    d = tmp_path_factory.mktemp("reports")
    for name, extra in (("cal", ["--configurations", "10", "--seed", "3"]),
                        ("held", ["--configurations", "5", "--seed", "4", "--truth",
                                  str(d / "cal" / "truth.json")])):  # fmt: skip
        assert main(["simulate", "--output-dir", str(d / name), "--noise", "V", *extra]) == 0
    csv = d / "cal" / "measurements.csv"
    lines = csv.read_text().splitlines()
    cells = lines[OUTLIER_ROW - 1].split(",")
    cells[7] = repr(float(cells[7]) + 0.01)  # the x of the row: 1 cm off
    lines[OUTLIER_ROW - 1] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    nominal = str(d / "cal" / "nominal.json")
    assert main(["calibrate", "--nominal", nominal, "--measurements", str(csv), "--output",
                 str(d / "cal.json"), "--report", str(d / "cal-report"),
                 "--method", "joint"]) == 0  # fmt: skip
    # the default for these full poses: output-error, with its own report
    assert main(["calibrate", "--nominal", nominal, "--measurements", str(csv), "--output",
                 str(d / "oe.json"), "--report", str(d / "oe-report"), "--folds", "3"]) == 0
    assert main(["verify", "--geometry", str(d / "cal.json"), "--measurements",
                 str(d / "held" / "measurements.csv"), "--nominal", nominal, "--output",
                 str(d / "verify.json"), "--report", str(d / "verify-report")]) == 0  # fmt: skip
    return d


@pytest.mark.slow
def test_an_output_error_report_parses_and_equals_its_json(reports):
    data, page = check_report(reports / "oe-report")
    written = json.loads((reports / "oe.json").read_text())["diagnostics"]
    s = data["summary"]
    assert s["method"] == written["method"] == "output-error"
    assert s["outlier_rows"] == written["outlier_rows"] == [OUTLIER_ROW]
    cv = written["cross_validation"]
    assert cv["folds"] == s["cross_validation_folds"] == 3
    assert s["cross_validated_error_rms_m"] == cv["rms_m"] > 0
    assert s["cross_validated_rotation_rms_rad"] == cv["rotation_rms_rad"] > 0
    p = written["predicted_error_at_measured_readings"]
    assert s["predicted_error_mean_m"] == p["mean"]
    assert s["predicted_rot_err_mean_rad"] == p["rot_mean_rad"] > 0
    assert any(f"row {OUTLIER_ROW}" in t for level, t in page.verdicts if level == "warning")


@pytest.mark.slow
def test_calibrate_report_parses_and_equals_its_json(reports):
    data, page = check_report(reports / "cal-report")
    assert sorted(p.name for p in (reports / "cal-report").iterdir()) == sorted(
        sj.reports.build.report_files("calibration"))
    written = json.loads((reports / "cal.json").read_text())["diagnostics"]
    s = data["summary"]
    assert s["rows"] == 60 and s["rows_used"] == written["rows_used"] == 60
    assert s["outlier_rows"] == written["outlier_rows"] == [OUTLIER_ROW]
    assert s["cross_validated_rms_m"] == written["cross_validation"]["rms_m"]
    p = written["predicted_pose_error_at_measured_commands"]
    assert s["predicted_pos_err_mean_m"] == p["pos_err_mean_m"]
    assert s["legs_converged"] == 6
    outlier = [t for level, t in page.verdicts if level == "warning" and "outlier" in t]
    assert outlier and outlier[0].startswith(f"row {OUTLIER_ROW} is an outlier: leg ")
    # per-leg tables: the JSON geometry, the nominal, 95 % intervals of the written std
    for i, leg in enumerate(data["legs"]):
        names = [q["name"] for q in leg["parameters"]]
        assert names == [f"b{i + 1}_x", f"b{i + 1}_y", f"b{i + 1}_z", f"p{i + 1}_x",
                         f"p{i + 1}_y", f"p{i + 1}_z", f"dl{i + 1}"]  # fmt: skip
        q = leg["parameters"][0]
        assert np.isclose(q["identified"], json.loads((reports / "cal.json").read_text())
                          ["base"][i][0], rtol=0, atol=1e-12)  # fmt: skip
        assert np.isclose(q["std"], written["legs"][i]["std_base_m"][0], rtol=1e-12)
        assert np.isclose(q["ci95"][1] - q["ci95"][0], 2 * 1.959964 * q["std"], rtol=1e-9)
        rho = np.asarray(leg["correlation"])
        cov = np.asarray(written["legs"][i]["covariance_m2"])
        sd = np.sqrt(np.diag(cov))
        np.testing.assert_allclose(rho, cov / np.outer(sd, sd), atol=1e-12)
    pairs = {(q["leg"], q["a"], q["b"]) for q in data["correlated_pairs"]}
    for i, leg in enumerate(data["legs"]):
        rho = np.asarray(leg["correlation"])
        names = [q["name"] for q in leg["parameters"]]
        hot = {(i + 1, names[a], names[b]) for a in range(7) for b in range(a + 1, 7)
               if abs(rho[a, b]) > 0.9}  # fmt: skip
        assert hot == {p for p in pairs if p[0] == i + 1}
    # residual panels: the outlier row is marked, the values are the leg residuals
    res = data["residuals"]
    assert res["outlier_rows"] == [OUTLIER_ROW] and len(res["panels"]) == 6
    k = res["rows"].index(OUTLIER_ROW)
    assert max(abs(p["values"][k]) / (p["limit"] / res["threshold"]) for p in res["panels"]) > 5
    # the fit checks: no noise stated, so no χ² test; the mistyped row is the largest residual
    # of the residual-size figure, circled there too
    fc = data["fit_checks"]
    assert fc["status"]["chi2"] == "untested" and fc["about"]["unit"] == "m"
    assert fc["outlier_rows"] == [OUTLIER_ROW]
    assert fc["rows"][int(np.nanargmax(np.asarray(fc["size"], float)))] == OUTLIER_ROW
    # the pose error map: positive, finite where IK is defined, on the grid it names
    m = data["pose_error_map"]
    pos = np.asarray(m["position_rms_m"], float)
    assert pos.shape == (len(m["y_m"]), len(m["x_m"])) and np.all(pos > 0)
    assert m["frame"] == "base frame {B}"
    assert set(data["timings_s"]) >= {"read the measurements", "calibrate", "report figures"}


@pytest.mark.slow
def test_verify_report_shows_calibrated_beside_nominal(reports):
    data, page = check_report(reports / "verify-report")
    written = json.loads((reports / "verify.json").read_text())
    s = data["summary"]
    assert s["error_m"] == written["position_m"]
    assert s["rotation_rad"] == written["rotation_rad"]
    assert s["nominal"]["error_m"] == written["nominal"]["position_m"]
    assert s["improvement_mean_error"] > 10
    per = {r["row"]: r["position_m"] for r in written["per_row"]}
    worst = data["worst_rows"]
    assert [w["row"] for w in worst] == sorted(per, key=lambda r: -(per[r] or -1))[:len(worst)]
    assert data["unreachable_rows"] == written["unreachable_rows"]
    assert any("reduces the mean plate position error" in t for _, t in page.verdicts)


@pytest.mark.slow
def test_python_report_returns_figures_and_names_poorly_determined_legs(tmp_path):
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(jax.random.PRNGKey(1), nominal, 0.01, 0.01)
    m = sj.simulate_free_poses(jax.random.PRNGKey(3), truth, 40, noise="V",
                               workspace=(0.05, 0.05, 0.03, 3.0)).measurements  # fmt: skip
    cal = sj.calibrate(nominal, m)
    poor = {u["leg"] for u in cal.undetermined if u["severity"] == "poorly determined"}
    assert poor, "the narrow workspace should leave legs poorly determined"
    r = sj.report(cal, tmp_path / "py", measurements=m, nominal=nominal)
    assert set(r.figures) == set(sj.reports.content.FIGURES["calibration"])
    assert all(isinstance(f, Figure) for f in r.figures.values())
    data, page = check_report(tmp_path / "py")
    assert data == json.loads(json.dumps(r.data))
    lines = [t for level, t in page.verdicts if level == "warning"]
    for leg in poor:
        assert any(t.startswith(f"leg {leg} poorly determined: b{leg}_x") and
                   "condition number" in t for t in lines), lines  # fmt: skip
    assert data["residuals"]["row_label"] == "measurement number (1-based)"
    # built only, nothing written
    r2 = sj.report(cal, measurements=m)
    assert r2.directory is None and r2.html.startswith("<!DOCTYPE html>")
    assert r2.data["legs"][0]["parameters"][0]["nominal"] is None
    with pytest.raises(ValueError, match="needs the measurements"):
        sj.report(cal)


@pytest.mark.slow
def test_pose_error_rms_equals_finite_differences_through_fk():
    """The map's first-order pose error against an independent sensitivity: central
    differences of FK (the iterative solver) in the parameters, propagated in numpy."""
    nominal = sj.zhuang_roth_1993()
    g = sj.perturb_geometry(jax.random.PRNGKey(2), nominal, 0.02, 0.01)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6 * 7, 6 * 7)) * 1e-4
    cov = a @ a.T
    rot = np.broadcast_to(np.eye(3), (3, 3, 3))
    trans = np.array([[0, 0, 0.95], [0.1, -0.05, 1.0], [-0.08, 0.06, 0.9]])
    pos, ang = sj.pose_error_rms(g, cov, rot, trans)
    cmds = np.asarray(sj.inverse_kinematics(g, rot, trans))
    x0 = np.asarray(sj.model.geometry.joint_parameters(g)).ravel()

    def fk(x):
        f = sj.forward_kinematics(sj.model.geometry.from_joint_parameters(x.reshape(6, 7)), cmds,
                                  (rot, trans))  # fmt: skip
        return np.asarray(f.rotation), np.asarray(f.translation)

    h = 1e-6
    sens = np.zeros((3, 6, 42))
    for k in range(42):
        e = np.zeros(42)
        e[k] = h
        (rp, tp), (rm, tm) = fk(x0 + e), fk(x0 - e)
        d = np.einsum("nij,nkj->nik", rp, rm)  # R+ R-ᵀ ~ exp(2h ω^)
        sens[:, :3, k] = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0],
                                   d[:, 1, 0] - d[:, 0, 1]], -1) / (4 * h)  # fmt: skip
        sens[:, 3:, k] = (tp - tm) / (2 * h)
    pose_cov = sens @ cov @ sens.transpose(0, 2, 1)
    np.testing.assert_allclose(pos, np.sqrt(np.trace(pose_cov[:, 3:, 3:], axis1=1, axis2=2)),
                               rtol=1e-5)  # fmt: skip
    np.testing.assert_allclose(ang, np.sqrt(np.trace(pose_cov[:, :3, :3], axis1=1, axis2=2)),
                               rtol=1e-5)  # fmt: skip
    block = np.stack([cov[7 * i:7 * i + 7, 7 * i:7 * i + 7] for i in range(6)])
    pos_b, _ = sj.pose_error_rms(g, block, rot, trans)  # per-leg blocks: legs independent
    bd = np.zeros_like(cov)
    for i in range(6):
        bd[7 * i:7 * i + 7, 7 * i:7 * i + 7] = block[i]
    np.testing.assert_allclose(pos_b, np.sqrt(np.trace((sens @ bd @ sens.transpose(0, 2, 1))
                                                       [:, 3:, 3:], axis1=1, axis2=2)),
                               rtol=1e-5)  # fmt: skip


def _bad(capsys, args, needle):
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert needle in err, err


def test_bad_report_paths_exit_2_with_one_line_before_any_output(tmp_path, capsys):
    """The paths are refused before anything is computed (the shipped example's files, its
    nominal as the geometry to verify)."""
    ex = tmp_path / "ex"
    assert main(["example", "--output-dir", str(ex)]) == 0
    capsys.readouterr()
    base = ["calibrate", "--nominal", str(ex / "nominal.json"), "--measurements",
            str(ex / "measurements.csv")]  # fmt: skip
    out = tmp_path / "out.json"
    existing = tmp_path / "a-file"
    existing.write_text("keep\n")
    _bad(capsys, base + ["--output", str(out), "--report", str(existing)],
         f"--report {existing}: exists and is not a directory")
    assert existing.read_text() == "keep\n"
    missing = tmp_path / "no" / "such"
    _bad(capsys, base + ["--output", str(out), "--report", str(missing)],
         f"parent directory {missing.parent} does not exist")
    _bad(capsys, base + ["--output", str(tmp_path / "report.json"), "--report", str(tmp_path)],
         "would overwrite")
    _bad(capsys, ["verify", "--geometry", str(ex / "nominal.json"), "--measurements",
                  str(ex / "holdout.csv"), "--report", str(existing)],
         "exists and is not a directory")  # fmt: skip
    assert not out.exists() and not missing.parent.exists()
    assert not (tmp_path / "report.json").exists() and not (tmp_path / "index.html").exists()
