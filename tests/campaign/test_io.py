import os

import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.campaign.io.csv_files import MEASUREMENT_COLUMNS
from stewart_jax.campaign.io.writing import atomic_write_text


@pytest.fixture(scope="module")
def campaign(paper):
    truth = sj.perturb_geometry(jax.random.PRNGKey(1), paper, 0.03, 0.01)
    return sj.simulate_measurements(jax.random.PRNGKey(2), truth, configurations=8, noise="V")


@pytest.mark.slow
def test_measurements_round_trip_exactly(tmp_path, campaign):
    m = campaign.measurements
    sj.save_measurements(m, tmp_path / "m.csv")
    back = sj.load_measurements(tmp_path / "m.csv")
    np.testing.assert_array_equal(back.fixed_leg, m.fixed_leg)
    np.testing.assert_array_equal(back.commands, m.commands)
    np.testing.assert_array_equal(back.translation, m.translation)
    np.testing.assert_allclose(back.rotation, m.rotation, atol=2e-16)


def test_csv_tolerates_bom_crlf_blank_lines_and_column_order(tmp_path, campaign):
    sj.save_measurements(campaign.measurements, tmp_path / "m.csv")
    lines = (tmp_path / "m.csv").read_text().splitlines()
    order = list(reversed(range(len(MEASUREMENT_COLUMNS))))
    shuffled = [",".join(line.split(",")[i] for i in order) for line in lines]
    text = "\ufeff" + "\r\n".join(shuffled[:5] + ["", "  "] + shuffled[5:]) + "\r\n\r\n"
    (tmp_path / "odd.csv").write_bytes(text.encode())
    back = sj.load_measurements(tmp_path / "odd.csv")
    exact = sj.load_measurements(tmp_path / "m.csv")  # the same rows, as written
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(exact), strict=True):
        np.testing.assert_array_equal(a, b)  # every column, not only the commands


def test_geometry_round_trip(tmp_path, paper):
    sj.save_geometry(paper, tmp_path / "g.json", diagnostics={"note": "x"})
    back = sj.load_geometry(tmp_path / "g.json")
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(paper)):
        np.testing.assert_array_equal(a, b)


def test_offsets_default_to_zero(tmp_path):
    (tmp_path / "g.json").write_text(
        '{"base": [[1,0,0],[0,1,0],[-1,0,0],[0,-1,0],[1,1,0],[-1,-1,0]],'
        ' "plate": [[0.5,0,0],[0,0.5,0],[-0.5,0,0],[0,-0.5,0],[0.5,0.5,0],[-0.5,-0.5,0]]}'
    )
    np.testing.assert_array_equal(sj.load_geometry(tmp_path / "g.json").offsets, np.zeros(6))


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "out.json"
    target.write_text("old")

    def boom(src, dst):
        raise KeyboardInterrupt  # interrupted between writing and renaming

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(target, "new content")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_nan_measurements_are_never_written(tmp_path, campaign):
    m = campaign.measurements
    bad = sj.Measurements(m.fixed_leg, m.commands, m.rotation, np.asarray(m.translation).copy())
    bad.translation[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sj.save_measurements(bad, tmp_path / "m.csv")
    assert not (tmp_path / "m.csv").exists()


def test_atomic_write_gives_a_normal_file_mode(tmp_path):
    umask = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
        (tmp_path / "b.txt").write_text("old")
        os.chmod(tmp_path / "b.txt", 0o640)
        atomic_write_text(tmp_path / "b.txt", "new")
        assert (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(umask)
