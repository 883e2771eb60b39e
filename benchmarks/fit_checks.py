"""Do the fit checks of issue 54 hold: false alarms, power, uncertainty, sessions, cost?

Every `sj.calibrate` result carries `checks` (`calibration.verdict`): a chi2 test against a
stated noise (`goodness`) and a scan of the rows for a step or a drift (`row_order`). This
benchmark measures, on simulated campaigns of machines centimetres off the paper's nominal
(`perturb_geometry(key, nominal, 0.01, 0.005)`):

1. false alarms on clean data: the share of campaigns whose step test fails (a suspected
   step or a named drift: "row order" or "drift" in `checks["failed"]`) and, where a noise
   is stated, whose chi2 test fails, with the exact (Clopper-Pearson) upper 95 % bound;
   cells: free poses (110) and fixed-leg campaigns (18 a leg), Table II noise V and a
   motion-capture room's noise (uniform +-2 mrad, +-1.7 mm), output-error / joint /
   per-leg, with and without a stated pose noise (the standard deviation, a / sqrt(3));
2. power: a moved station (the rows from the step on re-expressed in a moved instrument
   frame, `R' = Rm R`, `t' = Rm t + tm`, random axis and direction) whose rotation or whose
   displacement of the platform's centre, the larger of the two, is 20-40 noise standard
   deviations (the other uniform below it), at a random row in 15-85 % of the file: the
   share named (a step of any model in `checks["row_order"]["steps"]` within +-2 rows of the
   true first row) and the share with the right model;
3. detection against the move's size (1-20 sigma) for each step model: a station move, a
   remounted tool (`R' = R Rt`, `t' = t + R tt`) and a bumped target (`t' = t + R tt`, 3
   parameters): named (a step) and significant (a step or a note: significant but too small
   to matter) at the right row, and the right model; `fit_checks_detection.png`;
4. uncertainty that holds: on the clean campaigns of 1, the predicted plate position error
   at the measured readings (`cal.predicted`, already scaled by max(1, S)) against the true
   one (the truth's FK against the calibration's at the same readings, `sj.pose_errors`):
   the mean over the rows of the error's norm on both sides, over the rows where both FK
   solves have a solution (the prediction recomputed on those where some have none), and
   the RMS beside it (a single near-singular row can dominate an RMS); median and quartiles
   of the ratio over the campaigns. For the joint cells, the same from the legs' own
   covariance blocks alone (`joint_blocks`), which `cal.predicted` used before it took the
   full covariance (`cal.full_covariance`: a row's six leg residuals share its pose's
   noise). Two misfits (a
   noise understated 3x, an unmodelled station move) show the prediction scaled and marked
   unreliable. With `folds=5`, the prediction check (`checks["prediction"]`) on clean
   per-leg and joint fits, the per-leg one also with the fold inflation `k/(k-1)` it had
   before `verdict.fold_inflation` (same campaigns);
5. `sessions="auto"`: on moved campaigns (output-error, stated noise), the true mean plate
   position error at 30 held-back readings of the auto-detected sessions' fit against the
   true session column's (and against no session);
6. cost: the time the checks add to a warm in-process `calibrate` of the shipped example
   (`stewart_jax/data/example`, `folds=5` as the CLI: joint from
   `cal.timings_s["checks"]`; output-error, the CLI's default for full poses with a
   nominal, timed with and without its checks, best of 5), against a warm CLI `stewart-jax
   calibrate` of it (the better of the second and third runs), with each method.

Choices: every study fit passes `folds=0` (the checks under test do not use the fit's own
cross-validation; the row-order test refits its linearisation on 5 folds itself); the
moved-campaign fits of 2 and 3 pass `confirm_steps=False` (the first scan's step is what is
scored; confirming it refits with a session). The campaigns run on two worker processes
(`ProcessPoolExecutor(2)`, spawned, each with the persistent compilation cache and one BLAS
thread; XLA keeps its pool), each campaign's outcome appended to `--raw` as it comes
(`--resume` keeps those done); the cost of 6 is timed afterwards in a fresh process with
the default threads. About 19 minutes on two cores. Writes `fit_checks_results.json`,
`fit_checks_results.md` and `fit_checks_detection.png`.

    python benchmarks/fit_checks.py [--scale F] [--raw FILE.jsonl] [--resume]

`--scale` multiplies every campaign count (0.05 for a smoke run).
"""

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script too
from benchmarks.fit_checks_tables import (  # noqa: E402
    AUTO_CAMPAIGNS,
    CLEAN_CELLS,
    CONFIGURATIONS,
    DETECTION_CAMPAIGNS,
    DETECTION_METHOD,
    FREE_POSES,
    HELD_BACK,
    HERE,
    MODELS,
    NOISES,
    POWER_ROWS,
    PREDICTION_CELLS,
    SIZES,
    _rms,
    figure,
    markdown,
    std_of,
    summarise,
)

EXAMPLE = HERE.parent / "stewart_jax" / "data" / "example"
# BLAS one thread a worker (the checks' numpy SVDs): two workers on two cores. XLA keeps its
# own pool: one intra-op thread deadlocks jaxlib's batched LAPACK kernels (see _config.py)
SINGLE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}



# --- workers ----------------------------------------------------------------------------


def _init():
    import stewart_jax as sj  # enables float64

    sj.use_compilation_cache()


def _key(*ints):
    import jax

    key = jax.random.PRNGKey(54)
    for i in ints:
        key = jax.random.fold_in(key, int(i))
    return key


def _campaign(seed, layout, noise):
    """`(truth, measurements numpy)` of one simulated campaign, or None if incomplete."""
    import jax

    import stewart_jax as sj
    from stewart_jax.campaign.simulation import simulate_free_poses

    key = _key(seed)
    nominal = sj.zhuang_roth_1993()
    truth = sj.perturb_geometry(key, nominal, 0.01, 0.005)
    half = NOISES[noise]
    if layout == "free":
        sim = simulate_free_poses(jax.random.fold_in(key, 1), truth, FREE_POSES, noise=half)
    else:
        sim = sj.simulate_measurements(jax.random.fold_in(key, 1), truth,
                                       configurations=CONFIGURATIONS, noise=half)  # fmt: skip
    if not bool(np.all(np.asarray(sim.complete))):
        return None
    return nominal, truth, jax.tree.map(np.asarray, sim.measurements)


def _rotvec_matrix(w):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(w).as_matrix()


def _unit(rng):
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def move(measurements, model, first, sizes, sigma, rng):
    """The measurements with the rows from `first` on moved by a step of `model`: `sizes`
    `(a_rot, a_pos)` in noise standard deviations `sigma (σ_rot, σ_pos)` (the rotation
    angle; the displacement of the platform's centre, the mean plate origin of the moved
    rows for a station move)."""
    import dataclasses

    rot = np.array(measurements.rotation, float)
    trans = np.array(measurements.translation, float)
    w = sizes[0] * sigma[0] * _unit(rng)
    d = sizes[1] * sigma[1] * _unit(rng)
    r = _rotvec_matrix(w)
    tail = slice(first, None)
    if model == "station":  # R' = Rm R, t' = Rm t + tm, the centre moved by d
        c = trans[tail].mean(0)
        tm = c + d - r @ c
        rot[tail] = r @ rot[tail]
        trans[tail] = trans[tail] @ r.T + tm
    elif model == "tool":  # R' = R Rt, t' = t + R tt
        trans[tail] = trans[tail] + np.einsum("nij,j->ni", rot[tail], d)
        rot[tail] = rot[tail] @ r
    else:  # target: t' = t + R tt
        trans[tail] = trans[tail] + np.einsum("nij,j->ni", rot[tail], d)
    return dataclasses.replace(measurements, rotation=rot, translation=trans)


def prediction_vs_truth(cal, truth, m) -> dict:
    """The predicted plate position error at the measured readings (`cal.predicted`, mean
    and RMS of its norm) and the true one there (the truth's FK against the calibration's),
    over the rows where both FK solves have a solution (the prediction recomputed on those
    rows where some have none)."""
    import stewart_jax as sj

    p = cal.predicted or {}
    true = np.asarray(sj.pose_errors(truth, cal.geometry, m.commands).position_m, float)
    ok = np.isfinite(true)
    out = {"true_mean_m": float(np.mean(true[ok])), "true_rms_m": _rms(true[ok]),
           "nan_rows": int((~ok).sum()), "scaled_by": p.get("scaled_by"),
           "reliable": p.get("reliable")}  # fmt: skip
    mean, rms = p.get("mean", p.get("pos_err_mean_m")), p.get("rms", p.get("pos_err_rms_m"))
    out |= {"pred_mean_all_m": mean, "pred_rms_all_m": rms}
    if out["nan_rows"]:
        mean, rms = _prediction_on(cal, m, ok)
    return out | {"pred_mean_m": mean, "pred_rms_m": rms}


def _prediction_on(cal, m, ok):
    """`(mean, RMS)` of the predicted position error's norm at the rows `ok` alone, as
    `cal.predicted` computes it (2000 Gaussian draws a row, fixed seed)."""
    if hasattr(cal, "kind"):  # output-error: the covariance of the predicted plate origin
        from stewart_jax.calibration.output_error.front import predict

        cov = predict(cal, np.asarray(m.commands)[ok])[1][:, :3, :3]
        w, v = np.linalg.eigh(cov)
        root = v * np.sqrt(np.maximum(w, 0.0))[..., None, :]
        z = np.random.default_rng(0).standard_normal((2000, 3))
        norms = np.linalg.norm(np.einsum("nab,sb->sna", root, z), axis=-1)
        return float(norms.mean()), float(np.sqrt(np.mean(norms**2)))
    from stewart_jax.calibration.uncertainty import predicted_pose_error

    q = predicted_pose_error(cal.geometry, cal.covariance, np.asarray(m.commands)[ok],
                             poses=(np.asarray(m.rotation)[ok],
                                    np.asarray(m.translation)[ok]))  # fmt: skip
    return q["pos_err_mean_m"], q["pos_err_rms_m"]


def joint_blocks(cal, truth, m) -> dict:
    """The joint fit's predicted mean plate position error at the measured readings from
    the legs' own covariance blocks alone (`cal.covariance`, as before issue 54), against
    `cal.predicted`'s full covariance (`cal.full_covariance`: a row's six leg residuals
    share its pose's noise), over the rows where the true error has a solution."""
    import stewart_jax as sj
    from stewart_jax.calibration.uncertainty import predicted_pose_error

    true = np.asarray(sj.pose_errors(truth, cal.geometry, m.commands).position_m, float)
    ok = np.isfinite(true)
    q = predicted_pose_error(cal.geometry, cal.covariance, np.asarray(m.commands)[ok],
                             poses=(np.asarray(m.rotation)[ok],
                                    np.asarray(m.translation)[ok]))  # fmt: skip
    return {"pred_mean_blocks_m": q["pos_err_mean_m"]}


def _job_campaign(job):
    """`(seed, noise, method, stated, campaign or None)` of a job."""
    seed, layout, noise = job["seed"], job["layout"], job["noise"]
    return seed, noise, job["method"], job["stated"], _campaign(seed, layout, noise)


def clean_job(job):
    """One clean campaign of a cell: its checks and its predicted against true error."""
    import stewart_jax as sj

    seed, noise, method, stated, got = _job_campaign(job)
    if got is None:
        return {**job, "skipped": "incomplete campaign"}
    nominal, truth, m = got
    import stewart_jax.calibration.verdict as verdict

    inflation = verdict.fold_inflation
    if job.get("legacy"):  # the prediction check as it was: k/(k-1)
        verdict.fold_inflation = lambda grad, informs, weights, k: k / (k - 1)
    clock = time.perf_counter()
    try:
        cal = sj.calibrate(nominal, m, method=method, folds=job.get("folds", 0),
                           pose_noise=std_of(noise) if stated else None)  # fmt: skip
    except ValueError as exc:
        return {**job, "error": str(exc)[:200]}
    finally:
        verdict.fold_inflation = inflation
    seconds = time.perf_counter() - clock
    extra = {}
    if method == "joint":
        extra = joint_blocks(cal, truth, m)
    ch = cal.checks
    ro, g = ch["row_order"], ch["goodness"]
    return {**job, "seconds": seconds, "failed": ch["failed"],
            "row_p": ro.get("p_value"), "drift_p": (ro.get("drift") or {}).get("p_value"),
            "chi2_p": g.get("p_value"), "birge": g.get("birge_ratio"),
            "prediction": ch.get("prediction"), **prediction_vs_truth(cal, truth, m),
            **extra}  # fmt: skip


def moved_job(job):
    """One campaign with a step: is it named, at the right row, with the right model?"""
    import stewart_jax as sj

    seed, noise, method, stated, got = _job_campaign(job)
    if got is None:
        return {**job, "skipped": "incomplete campaign"}
    nominal, truth, m = got
    rng = np.random.default_rng(seed)
    n = len(m.commands)
    first = int(rng.integers(math.ceil(0.15 * n), math.floor(0.85 * n) + 1))
    big = job["size"] if "size" in job else rng.uniform(20.0, 40.0)
    small = rng.uniform(0.0, big)
    if job["model"] == "target":
        sizes = (0.0, big)
    else:
        sizes = (big, small) if rng.random() < 0.5 else (small, big)
    moved = move(m, job["model"], first, sizes, std_of(noise), rng)
    clock = time.perf_counter()
    try:
        cal = sj.calibrate(nominal, moved, method=method, folds=0, confirm_steps=False,
                           pose_noise=std_of(noise) if stated else None)  # fmt: skip
    except ValueError as exc:
        return {**job, "first": first, "error": str(exc)[:200]}
    seconds = time.perf_counter() - clock
    ro = cal.checks["row_order"]

    def brief(e):
        return {
            "row_index": e["row_index"],
            "model": e["model"],
            "noise_sigmas": e.get("noise_sigmas"),
            "cv_reduction": e["cv_reduction"],
        }

    return {**job, "first": first, "sizes": sizes, "seconds": seconds,
            "failed": cal.checks["failed"], "p": ro.get("p_value"),
            "steps": [brief(e) for e in ro.get("steps", [])],
            "notes": [brief(e) for e in ro.get("notes", [])],
            "drift_named": bool((ro.get("drift") or {}).get("named"))}  # fmt: skip


def auto_job(job):
    """`sessions="auto"` against the true session column on a moved campaign: the true
    mean plate position error at held-back readings."""
    import jax

    import stewart_jax as sj
    from stewart_jax.campaign.simulation import simulate_free_poses

    seed = job["seed"]
    nominal, truth, m = _campaign(seed, "free", "V")
    rng = np.random.default_rng(seed)
    n = len(m.commands)
    first = int(rng.integers(math.ceil(0.15 * n), math.floor(0.85 * n) + 1))
    big = rng.uniform(20.0, 40.0)
    sizes = (big, rng.uniform(0, big)) if rng.random() < 0.5 else (rng.uniform(0, big), big)
    moved = move(m, "station", first, sizes, std_of("V"), rng)
    held = np.asarray(simulate_free_poses(jax.random.fold_in(_key(seed), 7), truth,
                                          HELD_BACK).measurements.commands)  # fmt: skip
    out = {**job, "first": first, "sizes": sizes}
    noise = std_of("V") if job["stated"] else None
    labels = ["a"] * first + ["b"] * (n - first)
    for name, sessions in (("auto", "auto"), ("true", labels), ("none", None)):
        clock = time.perf_counter()
        cal = sj.calibrate(nominal, moved, method=job["method"], folds=0, pose_noise=noise,
                           sessions=sessions, predict=False)  # fmt: skip
        out[f"{name}_seconds"] = time.perf_counter() - clock
        e = np.asarray(sj.pose_errors(truth, cal.geometry, held).position_m)
        out[f"{name}_error_m"] = float(np.nanmean(e))
        if name == "auto":
            det = (cal.checks or {}).get("detected_sessions") or {}
            out["auto_first_rows"] = det.get("first_rows", [])
    return out


def run_job(job):
    out = {"clean": clean_job, "moved": moved_job, "auto": auto_job}[job["kind"]](dict(job))
    return {**out, "job": job}


def _job_key(job):
    return json.dumps(job, sort_keys=True)


# --- the study --------------------------------------------------------------------------


def jobs(scale):
    out = []
    c = lambda k: max(int(round(k * scale)), 2)  # noqa: E731
    for i, (layout, noise, method, stated, k) in enumerate(CLEAN_CELLS):
        out += [dict(kind="clean", item="clean", cell=i, layout=layout, noise=noise,
                     method=method, stated=stated, seed=100_000 * (i + 1) + j)
                for j in range(c(k))]  # fmt: skip
    for i, (layout, noise, method, stated, k, legacy, base) in enumerate(PREDICTION_CELLS):
        out += [dict(kind="clean", item="prediction", cell=i, layout=layout, noise=noise,
                     method=method, stated=stated, folds=5, legacy=legacy,
                     seed=2_000_000 + 100_000 * base + j) for j in range(c(k))]  # fmt: skip
    for i, (method, stated, k) in enumerate(POWER_ROWS):
        out += [dict(kind="moved", item="power", row=i, layout="free", noise="V",
                     method=method, stated=stated, model="station",
                     seed=3_000_000 + 100_000 * i + j) for j in range(c(k))]  # fmt: skip
    method, stated = DETECTION_METHOD
    for mi, model in enumerate(MODELS):
        for si, size in enumerate(SIZES):
            out += [dict(kind="moved", item="detection", layout="free", noise="V",
                         method=method, stated=stated, model=model, size=float(size),
                         seed=5_000_000 + 100_000 * mi + 1000 * si + j)
                    for j in range(c(DETECTION_CAMPAIGNS))]  # fmt: skip
    out += [dict(kind="auto", item="auto", method="output-error", stated=True,
                 seed=7_000_000 + j) for j in range(c(AUTO_CAMPAIGNS))]  # fmt: skip
    return out










# --- in-process: misfits and cost ---------------------------------------------------------


def misfits():
    """Two misfits: the noise understated 3x (the scaling repairs it), an unmodelled
    station move (the scaling cannot: marked unreliable)."""
    import stewart_jax as sj

    out = []
    nominal, truth, m = _campaign(9_000_001, "free", "V")
    for name, data, stated in (
        ("noise understated 3x", m, tuple(s / 3 for s in std_of("V"))),
        ("station move of 30 sigma, no session column",
         move(m, "station", 60, (30.0, 10.0), std_of("V"), np.random.default_rng(1)),
         std_of("V")),
    ):  # fmt: skip
        cal = sj.calibrate(nominal, data, method="output-error", folds=0, pose_noise=stated,
                           confirm_steps=False)  # fmt: skip
        g = cal.checks["goodness"]
        v = prediction_vs_truth(cal, truth, m)
        out.append({"case": name, "failed": cal.checks["failed"],
                    "birge_ratio": g["birge_ratio"], "p_value": g["p_value"], **v,
                    "ratio": v["pred_mean_m"] / v["true_mean_m"]})  # fmt: skip
    return out


def cost(repeats=5):
    """The checks' time in a warm in-process calibrate of the example (best of `repeats`),
    and warm CLI runs of it (the default method, output-error, and the joint method)."""
    import stewart_jax as sj
    import stewart_jax.calibration.output_error.front as oe

    _init()
    nominal = sj.load_geometry(EXAMPLE / "nominal.json")
    m = sj.load_measurements(EXAMPLE / "measurements.csv")

    def best(fn):
        times = []
        for _ in range(repeats):
            clock = time.perf_counter()
            fn()
            times.append(time.perf_counter() - clock)
        return min(times)

    out = {"repeats": repeats}
    kw = dict(folds=5)  # the CLI's default
    joint = [sj.calibrate(nominal, m, method="joint", **kw) for _ in range(repeats + 1)][1:]
    out["joint_checks_s"] = min(c.timings_s["checks"] for c in joint)
    out["joint_calibrate_s"] = best(lambda: sj.calibrate(nominal, m, method="joint", **kw))
    oe_fit = lambda: sj.calibrate(nominal, m, method="output-error", **kw)  # noqa: E731
    oe_fit()
    out["output_error_calibrate_s"] = best(oe_fit)
    name = "fit_checks" if hasattr(oe, "fit_checks") else "_fit_checks"  # the front's name
    original = getattr(oe, name)
    setattr(oe, name, lambda *a, **k: {"goodness": {"scaled_by": 1.0, "reliable": True},
                                       "row_order": {"steps": []}, "prediction": None,
                                       "failed": []})  # fmt: skip
    try:
        oe_fit()
        out["output_error_without_checks_s"] = best(oe_fit)
    finally:
        setattr(oe, name, original)
    # (since 0.12.8 the folds run beside the checks, and the fit without them still waits
    # for the folds: this is what the checks add to the fit's wall time)
    out["output_error_checks_s"] = (out["output_error_calibrate_s"]
                                    - out["output_error_without_checks_s"])  # fmt: skip
    exe = shutil.which("stewart-jax") or str(Path(sys.executable).parent / "stewart-jax")
    cmd = [exe, "calibrate", "--nominal", str(EXAMPLE / "nominal.json"), "--measurements",
           str(EXAMPLE / "measurements.csv"), "--output", "/tmp/fit_checks_cost.json",
           "--overwrite"]  # fmt: skip
    for method, extra in (("output_error", []), ("joint", ["--method", "joint"])):
        runs = []
        for _ in range(3):  # the first warms the compilation cache
            clock = time.perf_counter()
            subprocess.run(cmd + extra, check=True, capture_output=True)
            runs.append(time.perf_counter() - clock)
        out[f"cli_{method}_runs_s"] = runs
        out[f"cli_{method}_warm_s"] = min(runs[1:])
        out[f"{method}_checks_share_of_cli"] = out[f"{method}_checks_s"] / min(runs[1:])
    out["output_error_checks_share_of_calibrate"] = (out["output_error_checks_s"]
                                                     / out["output_error_calibrate_s"])  # fmt: skip
    out["joint_checks_share_of_calibrate"] = out["joint_checks_s"] / out["joint_calibrate_s"]
    out["load_average"] = os.getloadavg()
    return out


# --- the report ---------------------------------------------------------------------------








def _commit() -> str:
    """The checkout's commit, "+" where it has uncommitted changes."""
    run = lambda *a: subprocess.run(["git", *a], cwd=HERE, capture_output=True, text=True)  # noqa: E731
    head = run("rev-parse", "--short", "HEAD").stdout.strip()
    return head + ("+" if run("status", "--porcelain", "--untracked-files=no").stdout else "")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="multiplies every campaign count")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--raw",
        default="/tmp/fit_checks_raw.jsonl",
        help="where each campaign's outcome is appended (JSON lines)",
    )
    ap.add_argument(
        "--resume", action="store_true", help="keep the outcomes already in --raw and run the rest"
    )
    ap.add_argument("--cost-only", action="store_true", help="print item 6's JSON and exit")
    args = ap.parse_args(argv)
    if args.cost_only:
        print(json.dumps(cost()))
        return
    t0 = time.perf_counter()
    commit = _commit()  # the code the workers import now
    todo = jobs(args.scale)
    # the slow ones first (output-error, moved), for the pool's balance
    todo.sort(key=lambda j: (j["kind"] != "auto", j["method"] != "output-error"))
    raw = Path(args.raw)
    done = {}
    if args.resume and raw.exists():
        for line in raw.read_text().splitlines():
            r = json.loads(line)
            done[_job_key(r["job"])] = r
    elif raw.exists():
        raw.unlink()
    results = [done[_job_key(j)] for j in todo if _job_key(j) in done]
    todo = [j for j in todo if _job_key(j) not in done]
    print(f"{len(results)} campaigns done before, {len(todo)} to run", flush=True)
    saved = {k: os.environ.get(k) for k in SINGLE_THREAD}
    os.environ.update(SINGLE_THREAD)
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn"),
                             initializer=_init) as pool, raw.open("a") as sink:  # fmt: skip
        futures = [pool.submit(run_job, j) for j in todo]
        for k, f in enumerate(as_completed(futures)):
            r = f.result()
            results.append(r)
            sink.write(json.dumps({"job": r["job"], **r}, default=float) + "\n")
            sink.flush()
            if k % 100 == 0 or k == len(todo) - 1:
                print(f"{k + 1}/{len(todo)} {time.perf_counter() - t0:.0f} s", flush=True)
    study_s = time.perf_counter() - t0
    for k, v in saved.items():  # this process's own settings for the cost's timings
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    import jax

    s = summarise(results)
    s["misfits"] = misfits()
    got = subprocess.run(
        [sys.executable, __file__, "--cost-only"], capture_output=True, text=True, check=True
    )  # a fresh process, the default threads
    s["cost"] = json.loads(got.stdout.strip().splitlines()[-1])
    meta = {"date": time.strftime("%Y-%m-%d"), "seconds": time.perf_counter() - t0,
            "study_seconds": study_s, "scale": args.scale, "cpus": os.cpu_count(),
            "jax": jax.__version__, "campaigns": len(results), "commit": commit}  # fmt: skip
    (HERE / "fit_checks_results.json").write_text(
        json.dumps({"meta": meta, **s}, indent=1, default=float) + "\n"
    )
    (HERE / "fit_checks_results.md").write_text(markdown(s, meta))
    figure(s["detection"], HERE / "fit_checks_detection.png")
    print(markdown(s, meta))


if __name__ == "__main__":
    main()
