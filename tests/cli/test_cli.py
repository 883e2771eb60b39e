import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import stewart_jax as sj
from stewart_jax.cli import build_parser, main
from stewart_jax.numerics.cache import CACHE_MAX_BYTES, HOUSEKEEPING_PERIOD_S
from tests.conftest import child_xla_flags


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    assert (
        main(
            [
                "simulate",
                "--output-dir",
                str(d),
                "--noise",
                "V",
                "--configurations",
                "9",
                "--seed",
                "5",
            ]
        )
        == 0
    )
    return d


def _lines(path):
    return Path(path).read_text().splitlines()


def _write(path, lines):
    Path(path).write_text("\n".join(lines) + "\n")
    return str(path)


def _digest(paths):
    return {p: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths if Path(p).exists()}


def _run_bad(capsys, tmp_path, nominal, measurements, *needles, output=None, extra=()):
    out = output or str(tmp_path / "out.json")
    before = _digest([nominal, measurements])
    args = ["calibrate", "--nominal", nominal, "--measurements", measurements, "--output", out]
    rc = main(args + list(extra))
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]
    if out not in (nominal, measurements):
        assert not Path(out).exists()
    assert _digest([nominal, measurements]) == before
    return lines[0]


@pytest.mark.slow
def test_simulate_then_calibrate(data, tmp_path, capsys):
    out = tmp_path / "cal.json"
    rc = main(
        [
            "calibrate",
            "--nominal",
            str(data / "nominal.json"),
            "--measurements",
            str(data / "measurements.csv"),
            "--output",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert text.startswith("method output-error (full poses), geometric model")
    doc = json.loads(out.read_text())
    diag = doc["diagnostics"]
    assert diag["method"] == "output-error"  # the default for full poses with a nominal
    assert diag["converged"] and diag["identifiability"]["rank"] == 42
    assert diag["cross_validation"]["folds"] == 5 and diag["cross_validation"]["rms_m"] > 0
    cal = sj.load_geometry(out)  # an output is a valid geometry input
    truth = sj.load_geometry(data / "truth.json")
    nominal = sj.load_geometry(data / "nominal.json")

    def rms(g):
        d = np.r_[np.asarray(g.base) - truth.base, np.asarray(g.plate) - truth.plate]
        return np.sqrt(np.mean(d**2))

    assert rms(cal) * 80 < rms(nominal)  # 9 noisy configurations a leg: 106x better here


@pytest.mark.slow
def test_noise_free_cli_recovers_truth(tmp_path, capsys):
    assert main(["simulate", "--output-dir", str(tmp_path), "--seed", "9"]) == 0
    out = tmp_path / "cal.json"
    assert (
        main(
            [
                "calibrate",
                "--nominal",
                str(tmp_path / "nominal.json"),
                "--measurements",
                str(tmp_path / "measurements.csv"),
                "--output",
                str(out),
            ]
        )
        == 0
    )
    cal, truth = sj.load_geometry(out), sj.load_geometry(tmp_path / "truth.json")
    for a, b in ((cal.base, truth.base), (cal.plate, truth.plate), (cal.offsets, truth.offsets)):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_missing_and_empty_files(data, tmp_path, capsys):
    nominal = str(data / "nominal.json")
    _run_bad(capsys, tmp_path, nominal, str(tmp_path / "nope.csv"), "nope.csv", "not found")
    empty = _write(tmp_path / "empty.csv", [])
    _run_bad(capsys, tmp_path, nominal, empty, "empty.csv", "empty")
    _run_bad(
        capsys,
        tmp_path,
        str(tmp_path / "nope.json"),
        str(data / "measurements.csv"),
        "nope.json",
        "not found",
    )


def _edit(data, tmp_path, fn, name="bad.csv"):
    lines = _lines(data / "measurements.csv")
    rows = [line.split(",") for line in lines]
    fn(rows)
    return _write(tmp_path / name, [",".join(r) for r in rows])


@pytest.mark.parametrize(
    "edit, needles",
    [
        (lambda r: [row.pop() for row in r], ["missing column 'qz'"]),
        (lambda r: r[0].__setitem__(13, "qw"), ["duplicate column 'qw'"]),
        (lambda r: r[3].__setitem__(7, "abc"), ["row 4", "column x", "not a number"]),
        (lambda r: r[5].__setitem__(2, "nan"), ["row 6", "column l2", "finite"]),
        (lambda r: r[5].__setitem__(9, "-inf"), ["row 6", "column z", "finite"]),
        (lambda r: r[5].__setitem__(9, "1e400"), ["row 6", "column z", "finite"]),
        (lambda r: r[7].__setitem__(3, ""), ["row 8", "column l3", "empty"]),
        (lambda r: r[4].append("1.0"), ["row 5", "15 fields, expected 14"]),
        (lambda r: r[4].pop(), ["row 5", "13 fields, expected 14"]),
        (lambda r: r[2].__setitem__(0, "7"), ["row 3", "fixed_leg", "1-6"]),
        (lambda r: r[2].__setitem__(0, "-1"), ["row 3", "fixed_leg", "1-6"]),
        (lambda r: r[2].__setitem__(0, "1.5"), ["row 3", "fixed_leg", "1-6"]),
        (
            lambda r: r[3].__setitem__(1, repr(float(r[3][1]) + 1e-3)),
            ["leg 1", "varies within its group", "row 4"],
        ),
        (
            lambda r: r[6].__setitem__(10, repr(float(r[6][10]) * 1.001)),
            ["row 7", "qw,qx,qy,qz", "norm"],
        ),
    ],
)
def test_bad_measurements(data, tmp_path, capsys, edit, needles):
    bad = _edit(data, tmp_path, edit)
    _run_bad(capsys, tmp_path, str(data / "nominal.json"), bad, "bad.csv", *needles)


def test_per_leg_group_below_lemma1(data, tmp_path, capsys):
    bad = _edit(data, tmp_path, lambda r: [r.pop(i) for i in (30, 29, 28)])
    _run_bad(capsys, tmp_path, str(data / "nominal.json"), bad, "bad.csv", "leg 4",
             "6 configurations", "Lemma 1", extra=("--method", "per-leg"))  # fmt: skip


def test_joint_needs_eight_rows(data, tmp_path, capsys):
    bad = _edit(data, tmp_path, lambda r: r.__delitem__(slice(8, None)))
    _run_bad(capsys, tmp_path, str(data / "nominal.json"), bad, "bad.csv",
             "7 configurations", "at least 8", extra=("--method", "joint"))  # fmt: skip
    # the default for full poses with a nominal (output-error): 42 numbers for 42 unknowns
    _run_bad(capsys, tmp_path, str(data / "nominal.json"), bad, "bad.csv",
             "7 usable rows give 42 pose components for 42 unknowns",
             "needs at least 8 rows")  # fmt: skip


@pytest.mark.parametrize("method", [None, "joint", "per-leg", "verify"])
def test_one_orientation_in_every_row_is_refused_by_every_method(data, tmp_path, capsys, method):
    """A poses file whose orientation is the same in every row (placeholder quaternions
    from a position-only instrument) carries no orientation: every method, and verify,
    exits 2 with one line naming the file, the columns, the cause and the fix (`--targets`),
    writes nothing and leaves the inputs as they were. (Before, the output-error default
    calibrated such data with exit 0.)"""
    rng = np.random.default_rng(0)
    lines = ["fixed_leg,l1,l2,l3,l4,l5,l6,x,y,z,qw,qx,qy,qz"]
    for leg in range(1, 7):
        for _ in range(9):
            t = rng.uniform(-0.05, 0.05, 3) + [0, 0, 1.1]
            lines.append(f"{leg}," + ",".join(["1.2"] * 6) + ","
                         + ",".join(f"{v:.17g}" for v in t) + ",1,0,0,0")  # fmt: skip
    bad = _write(tmp_path / "translations.csv", lines)
    needles = ("translations.csv", "qw,qx,qy,qz", "same orientation (1,0,0,0)", "--targets")
    nominal = str(data / "nominal.json")
    if method != "verify":
        extra = ("--method", method) if method else ()
        _run_bad(capsys, tmp_path, nominal, bad, *needles, extra=extra)
        return
    out = tmp_path / "verify.json"
    before = _digest([nominal, bad])
    rc = main(["verify", "--geometry", nominal, "--measurements", bad, "--output", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and all(n in err[0] for n in needles), err
    assert not out.exists() and _digest([nominal, bad]) == before


@pytest.mark.parametrize(
    "text, needles",
    [
        ("{not json", ["invalid JSON", "line 1"]),
        ("[1, 2]", ["JSON object"]),
        ('{"base": [[0, 0, 0]], "plate": []}', ['"base"', "expected 6 points, got 1"]),
        ('{"plate": []}', ['missing key "base"']),
        ("BASE", ["expected 6 points"]),
        ("PLATE_NAN", ["invalid JSON", "NaN"]),
        ("PLATE_STR", ['"plate"[2][1]', "not a number"]),
        ("OFFSETS5", ['"offsets"', "expected 6 numbers, got 5"]),
        ("TYPO", ['unknown key "ofsets"']),
    ],
)
def test_bad_geometry(data, tmp_path, capsys, text, needles):
    good = json.loads((data / "nominal.json").read_text())
    if text == "BASE":
        good["base"] = good["base"][:5]
        text = json.dumps(good)
    elif text == "PLATE_NAN":
        text = json.dumps(good).replace(str(good["plate"][0][0]), "NaN", 1)
    elif text == "PLATE_STR":
        good["plate"][2][1] = "0.5"
        text = json.dumps(good)
    elif text == "OFFSETS5":
        good["offsets"] = [0.0] * 5
        text = json.dumps(good)
    elif text == "TYPO":
        good["ofsets"] = good.pop("offsets")
        text = json.dumps(good)
    bad = tmp_path / "geom.json"
    bad.write_text(text)
    _run_bad(capsys, tmp_path, str(bad), str(data / "measurements.csv"), "geom.json", *needles)


def test_output_directory_missing(data, tmp_path, capsys):
    _run_bad(
        capsys,
        tmp_path,
        str(data / "nominal.json"),
        str(data / "measurements.csv"),
        "does not exist",
        output=str(tmp_path / "no" / "such" / "out.json"),
    )


def test_output_equal_to_input(data, tmp_path, capsys):
    for target in ("measurements.csv", "nominal.json"):
        _run_bad(
            capsys,
            tmp_path,
            str(data / "nominal.json"),
            str(data / "measurements.csv"),
            "same as the input",
            output=str(data / target),
        )


def test_simulate_unreachable_writes_nothing(tmp_path, capsys):
    out = tmp_path / "campaign"
    rc = main(["simulate", "--output-dir", str(out), "--fixed-length", "0.2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "leg 1" in err[0] and "reachable" in err[0]
    assert not out.exists()


def test_simulate_parent_missing(tmp_path, capsys):
    rc = main(["simulate", "--output-dir", str(tmp_path / "a" / "b")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "does not exist" in err[0]


def test_argument_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        main(["calibrate", "--nominal", "x.json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "required" in err[0]


@pytest.mark.slow
def test_console_script_in_a_fresh_process(data, tmp_path):
    """The installed entry point: success, and a bad input with no traceback."""
    exe = Path(sys.executable).with_name("stewart-jax")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "stewart_jax"]

    def calibrate(measurements, output):
        args = ["calibrate", "--nominal", str(data / "nominal.json"),
                "--measurements", str(measurements), "--output", str(output)]  # fmt: skip
        return subprocess.run(cmd + args, capture_output=True, text=True)

    ok = calibrate(data / "measurements.csv", tmp_path / "c.json")
    assert ok.returncode == 0, ok.stderr
    # it ends at once (`cli.run`), its report flushed whole and its output written
    assert ok.stdout.rstrip().endswith(f"wrote {tmp_path / 'c.json'}"), ok.stdout[-300:]
    assert json.loads((tmp_path / "c.json").read_text())["base"]
    bad = calibrate(tmp_path / "missing.csv", tmp_path / "d.json")
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr
    assert not (tmp_path / "d.json").exists()


def test_a_process_joined_to_others_ends_as_usual(monkeypatch):
    """The console script ends at once (`os._exit`) except in a process of several, which
    must leave its peers in order."""
    from stewart_jax.cli import parser
    from stewart_jax.studies.distributed import ENV_COORDINATOR

    ended = []
    monkeypatch.setattr(parser, "main", lambda: 3)
    monkeypatch.setattr(parser.os, "_exit", ended.append)
    monkeypatch.setattr(parser.sys, "gettrace", lambda: None)  # (as without a debugger,
    monkeypatch.setattr(parser.sys, "getprofile", lambda: None)  # a profiler, coverage)
    monkeypatch.delenv(ENV_COORDINATOR, raising=False)
    assert not parser._joined_to_others()
    parser.run()
    assert ended == [3]
    monkeypatch.setenv(ENV_COORDINATOR, "127.0.0.1:1234")
    assert parser._joined_to_others()
    with pytest.raises(SystemExit) as e:
        parser.run()
    assert e.value.code == 3 and ended == [3]


@pytest.mark.slow
def test_joint_without_nominal_with_pose_noise(data, tmp_path, capsys):
    out = tmp_path / "cal.json"
    rc = main(["calibrate", "--measurements", str(data / "measurements.csv"), "--output",
               str(out), "--pose-noise", "1.15e-4", "1.15e-5"])  # fmt: skip
    text = capsys.readouterr().out
    # the data carry noise V, whose standard deviations these are: the verdict is "are"
    assert rc == 0 and "residuals are consistent with the given pose noise" in text
    assert "predicted pose error" in text
    d = json.loads(out.read_text())["diagnostics"]
    assert d["method"] == "joint" and d["noise_consistent"] is True
    leg = d["legs"][0]
    assert len(leg["std_base_m"]) == 3 and leg["std_offset_m"] > 0
    assert set(leg["observability"]) == {"O1", "O2", "O3", "O4"}
    assert d["predicted_pose_error_at_measured_commands"]["pos_err_mean_m"] > 0


def test_no_nominal_and_too_few_rows_for_the_lift(data, tmp_path, capsys):
    bad = _edit(data, tmp_path, lambda r: r.__delitem__(slice(13, None)))  # 12 rows
    out = tmp_path / "o.json"
    rc = main(["calibrate", "--measurements", bad, "--output", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "needs 17 configurations without a nominal" in err[0]
    assert not out.exists()


def test_bad_pose_noise(data, tmp_path, capsys):
    rc = main(["calibrate", "--measurements", str(data / "measurements.csv"), "--output",
               str(tmp_path / "o.json"), "--pose-noise", "-1", "nan"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--pose-noise" in err[0]


def test_use_compilation_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("STEWART_JAX_NO_CACHE", "1")
    assert sj.use_compilation_cache(tmp_path) is None
    monkeypatch.delenv("STEWART_JAX_NO_CACHE")
    before = (jax.config.jax_compilation_cache_dir,
              jax.config.jax_persistent_cache_min_compile_time_secs)  # fmt: skip
    try:
        (tmp_path / "c").mkdir()
        (tmp_path / "c" / "jit_f-0123-cache").write_bytes(b"an entry of an unbounded cache")
        assert sj.use_compilation_cache(tmp_path / "c") == tmp_path / "c"
        # adopted by the bounded cache: its last-access time beside it (JAX's eviction
        # reads one for every entry and writes nothing while one is missing)
        assert len((tmp_path / "c" / "jit_f-0123-atime").read_bytes()) == 8
        # the scans run at most hourly (a stamp file): a second entry is adopted only then
        (tmp_path / "c" / "jit_g-0123-cache").write_bytes(b"another")
        assert sj.use_compilation_cache(tmp_path / "c") == tmp_path / "c"
        assert not (tmp_path / "c" / "jit_g-0123-atime").exists()
        stamp = tmp_path / "c" / ".housekept"
        old = time.time() - 2 * HOUSEKEEPING_PERIOD_S
        os.utime(stamp, (old, old))
        assert sj.use_compilation_cache(tmp_path / "c") == tmp_path / "c"
        assert len((tmp_path / "c" / "jit_g-0123-atime").read_bytes()) == 8
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
        assert jax.config.jax_compilation_cache_max_size == CACHE_MAX_BYTES  # bounded, locked
        assert (tmp_path / "c").is_dir()
        blocked = tmp_path / "file"
        blocked.write_text("")
        assert sj.use_compilation_cache(blocked / "c") is None  # cannot be created
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
        jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)


def test_default_cache_is_keyed_by_jax_and_the_processor(tmp_path, monkeypatch):
    """The default directory is under the user's cache home, in a folder named by the JAX
    version and a hash of the processor's features: another JAX or CPU gets another folder
    (a miss, never another machine's program)."""
    from stewart_jax.numerics import cache

    before = jax.config.jax_compilation_cache_dir
    monkeypatch.delenv("STEWART_JAX_NO_CACHE", raising=False)
    monkeypatch.delenv("STEWART_JAX_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "home"))
    try:
        key = cache.machine_key()
        assert key.startswith(f"jax{jax.__version__}-") and len(key.rsplit("-", 1)[1]) == 12
        assert sj.use_compilation_cache() == tmp_path / "home" / "stewart_jax" / key
        cache.machine_key.cache_clear()
        monkeypatch.setattr(cache.platform, "machine", lambda: "another-architecture")
        assert cache.machine_key() != key
    finally:
        cache.machine_key.cache_clear()
        jax.config.update("jax_compilation_cache_dir", before)


def test_store_is_bounded_least_recently_used_first(tmp_path):
    from stewart_jax.numerics import store

    for i, name in enumerate(("old.program", "old-d.executable", "mid.program", "new.program",
                              "new-d.executable")):  # fmt: skip
        p = tmp_path / name
        p.write_bytes(bytes(100))
        os.utime(p, ns=(10**18 + i * 10**9, 10**18 + i * 10**9))
    (tmp_path / "other.txt").write_bytes(bytes(1000))  # not an entry: kept
    assert store.prune(tmp_path, max_bytes=250) == 3  # programs and executables alike
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new-d.executable", "new.program",
                                                          "other.txt"]  # fmt: skip
    assert store.prune(tmp_path, max_bytes=250) == 0
    assert store.prune(tmp_path / "missing") == 0


_SHARED_CACHE_CHILD = """
import sys, jax, jax.numpy as jnp, numpy as np, stewart_jax as sj
hits = []
jax.monitoring.register_event_listener(
    lambda e, **_: hits.append(e) if e == "/jax/compilation_cache/cache_hits" else None)
sj.use_compilation_cache(sys.argv[1])
f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) ** 2) @ jnp.cos(x))
print(repr(float(f(np.linspace(0.0, 1.0, 257)))), len(hits))
"""


def test_processes_share_one_compilation_cache(tmp_path):
    """Two processes compiling one program into one fresh cache at once both finish with the
    same result and leave one entry, written under the cache's lock; a third loads it."""
    cache = tmp_path / "cache"
    env = {**os.environ, "XLA_FLAGS": child_xla_flags()}
    env.pop("STEWART_JAX_NO_CACHE", None)
    cmd = [sys.executable, "-c", _SHARED_CACHE_CHILD, str(cache)]
    both = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) for _ in "ab"]
    outs = [p.communicate(timeout=300)[0].split() for p in both]
    assert [p.returncode for p in both] == [0, 0]
    third = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert third.returncode == 0, third.stderr
    value, hits = third.stdout.split()
    assert value == outs[0][0] == outs[1][0] and hits == "1"  # loaded, not compiled
    entries = [p.name for p in cache.iterdir() if p.name.endswith("-cache")]
    assert len(entries) == 1 and (cache / ".lockfile").exists(), sorted(os.listdir(cache))


def test_every_verb_takes_verbose(tmp_path, capsys):
    """`--verbose` is a flag of every verb (said on stderr after the verb's own output);
    without it nothing is said about compilation."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for verb, command in sub.choices.items():
        assert "--verbose" in command._option_string_actions, verb
    assert main(["example", "--output-dir", str(tmp_path / "a")]) == 0
    assert "compilation:" not in capsys.readouterr().err
    assert main(["example", "--output-dir", str(tmp_path / "b"), "--verbose"]) == 0
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("stewart-jax: compilation: ") and "functions traced" in line


@pytest.mark.slow
def test_verbose_says_what_the_caches_did_and_a_cache_that_never_hits_is_reported_once(
        tmp_path):  # fmt: skip
    """Fresh processes on one cache directory: the first run exports and compiles, the second
    loads every program from the store and compiles nothing, with the same output; with the
    cache's entries made unreadable (as when JAX rejects its own entries, jax#38445) the next
    run says so once, the one after says nothing. Without --verbose nothing is said."""
    exe = str(Path(sys.executable).with_name("stewart-jax"))
    env = {**os.environ, "XLA_FLAGS": child_xla_flags(), "STEWART_JAX_CACHE_DIR":
           str(tmp_path / "cache")}  # fmt: skip
    env.pop("STEWART_JAX_NO_CACHE", None)
    subprocess.run([exe, "example", "--output-dir", str(tmp_path / "ex")], env=env, check=True,
                   capture_output=True)  # fmt: skip

    def calibrate(n, *extra):
        out = tmp_path / f"cal{n}.json"
        run = subprocess.run([exe, "calibrate", "--nominal", str(tmp_path / "ex/nominal.json"),
                              "--measurements", str(tmp_path / "ex/measurements.csv"),
                              "--method", "per-leg", "--output", str(out), *extra],
                             env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
        assert run.returncode == 0, run.stderr
        lines = [s for s in run.stderr.splitlines() if s.startswith("stewart-jax: ")]
        return out.read_text(), lines

    first, said = calibrate(1, "--verbose")
    (line,) = said
    assert "compilation:" in line and " 0 programs from the store" in line
    assert " 0 exported" not in line and " 0 compiled" not in line
    warm, said = calibrate(2, "--verbose")
    (line,) = said
    assert " 0 exported" in line and " 0 compiled (" in line and " 0 programs from" not in line
    assert warm == first
    quiet, said = calibrate(3)
    assert said == [] and quiet == first

    # (the store's executables too: they would load without the cache)
    for entry in [*(tmp_path / "cache").glob("*-cache"),
                  *(tmp_path / "cache" / "programs").glob("*.executable")]:  # fmt: skip
        entry.write_bytes(b"not an executable")
    rejected, said = calibrate(4)
    assert len(said) == 1 and "is on but loaded nothing" in said[0] and "jax#38445" in said[0]
    assert rejected == first
    _, said = calibrate(5)
    assert said == []  # once a directory
