"""Which method should `calibrate` use by default for full-pose measurements (issue 37)?

The joint method (leg-length residuals) against the output-error method (measured minus
FK-predicted poses) on the frame matrix's full-pose cells of `tests/calibration/test_frames.py`
(frame: {B}, a given {W} -> {B}, an estimated one; model: geometric, reading scales), with
pose noise, on machines centimetres off the paper's nominal: each trial calibrates 60 noisy
free poses and scores the result on 30 held-back readings by the TRUE pose error (the FK of
the truth against the FK of the calibration, noise-free: the machine's error, not the
instrument's). Writes `default_method_results.json` and `.md`.

    python benchmarks/default_method.py [TRIALS]
"""

import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from scipy.spatial.transform import Rotation

import stewart_jax as sj
from stewart_jax.campaign.frames import to_base
from stewart_jax.campaign.simulation import simulate_free_poses
from stewart_jax.campaign.tracker import invert_transform

HERE = Path(__file__).parent
WORLD = (Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix(), np.array([1.4, -0.6, 0.3]))  # W -> B
FRAMES = ("base", "given", "estimated")
MODELS = ("geometric", "leg-scale")
# Table II V (±0.2 mrad, ±0.02 mm) on every cell; a motion-capture room's noise (uniform ±2
# mrad, ±1.7 mm: about 1 mm RMS a position axis, the real campaign of issue 37) in {B}
NOISES = {"V": "V", "motion capture": (2e-3, 1.7e-3)}
CELLS = ([(f, m, "V") for f in FRAMES for m in MODELS]
         + [("base", m, "motion capture") for m in MODELS])  # fmt: skip


def _truth(key, nominal, scales):
    g = sj.perturb_geometry(key, nominal, 0.01, 0.005)
    s = np.asarray(jax.random.uniform(jax.random.fold_in(key, 1), (6,), minval=-1e-3,
                                      maxval=1e-3)) if scales else np.zeros(6)  # fmt: skip
    return sj.Geometry(g.base, g.plate, g.offsets, s)


def _true_error(truth, geometry, commands):
    """Mean and largest position error (m) and mean orientation error (rad) of `geometry`'s
    FK against the truth's at held-back readings."""
    e = sj.pose_errors(truth, geometry, commands)
    return float(np.mean(e.position_m)), float(np.max(e.position_m)), float(np.mean(e.rotation_rad))


def trial(k, nominal, frame, model, noise):
    key = jax.random.PRNGKey(1000 + k)
    truth = _truth(key, nominal, model == "leg-scale")
    campaign = jax.tree.map(np.asarray, simulate_free_poses(
        jax.random.fold_in(key, 2), truth, 60, noise=noise).measurements)  # fmt: skip
    held = np.asarray(simulate_free_poses(jax.random.fold_in(key, 3), truth, 30)
                      .measurements.commands)  # fmt: skip
    m, kw = campaign, {}
    if frame != "base":  # measured in {W}
        m = to_base(campaign, invert_transform(WORLD))
        kw = {"world_to_base": WORLD} if frame == "given" else {"world_frame": True}
    out = {}
    for method in ("joint", "output-error"):
        cal = sj.calibrate(nominal, m, method=method, leg_scale=model == "leg-scale",
                           predict=False, **kw)  # fmt: skip
        g = cal.geometry
        if frame == "estimated":  # the estimated {B} is the nominal-aligned one: compare
            # in the truth's {B} through the calibration's own world transform
            r, t = cal.world_to_base
            to_true = (WORLD[0] @ r.T, WORLD[1] - WORLD[0] @ r.T @ t)  # its {B} -> true {B}
            g = sj.Geometry(np.asarray(g.base) @ to_true[0].T + to_true[1], g.plate,
                            g.offsets, g.scale)  # fmt: skip
            # the plate frame is the same; the base frame moved by `to_true`
        out[method] = _true_error(truth, g, held)
    return out


def main(trials=6):
    nominal = sj.zhuang_roth_1993()
    rows = []
    t0 = time.perf_counter()
    for frame, model, noise_name in CELLS:
        per = [trial(k, nominal, frame, model, NOISES[noise_name]) for k in range(trials)]
        row = {"frame": frame, "model": model, "noise": noise_name, "trials": trials}
        for method in ("joint", "output-error"):
            row[method] = {
                "position_mean_m": float(np.mean([p[method][0] for p in per])),
                "position_max_m": float(np.mean([p[method][1] for p in per])),
                "rotation_mean_rad": float(np.mean([p[method][2] for p in per])),
            }
        row["ratio"] = row["output-error"]["position_mean_m"] / row["joint"]["position_mean_m"]
        rows.append(row)
        print(row, flush=True)
    meta = {"date": time.strftime("%Y-%m-%d"), "seconds": time.perf_counter() - t0,
            "jax": jax.__version__}  # fmt: skip
    (HERE / "default_method_results.json").write_text(json.dumps({"meta": meta, "rows": rows},
                                                                 indent=1) + "\n")  # fmt: skip
    lines = [f"Measured {meta['date']} ({trials} trials a cell, {meta['seconds']:.0f} s): the "
             "true mean position error on 30 held-back readings, output-error against joint.",
             "", "| frame | model | noise | joint | output-error | ratio |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['frame']} | {r['model']} | {r['noise']} | "
                     f"{r['joint']['position_mean_m'] * 1e6:.2f} um | "
                     f"{r['output-error']['position_mean_m'] * 1e6:.2f} um | {r['ratio']:.2f}x |")
    (HERE / "default_method_results.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 6)
