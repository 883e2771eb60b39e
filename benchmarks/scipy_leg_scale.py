"""The script a user would otherwise run: one scipy `least_squares` fit of the leg-scale
model (48 parameters: per leg `[b, p, Δl, s]`) to a poses CSV, from a nominal JSON.

    python benchmarks/scipy_leg_scale.py NOMINAL.json MEASUREMENTS.csv

The baseline of issue 55's warm `--leg-scale` row (`benchmarks/warm_profile.py` times it as
a whole script, imports included). Residual of leg i at row j: `||b_i - R_j p_i - t_j|| -
(1 + s_i) l_ij - Δl_i`; no weighting, no robust loss, no uncertainty, no checks.
"""

import json
import sys

import numpy as np
from scipy.optimize import least_squares


def rotations(q):
    """`(n, 3, 3)` of unit quaternions `(n, 4)`, scalar first."""
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)  # fmt: skip


def main(nominal_path, csv_path):
    nominal = json.load(open(nominal_path))
    data = np.loadtxt(csv_path, delimiter=",", skiprows=1, usecols=range(14))
    readings, t, rot = data[:, 1:7], data[:, 7:10], rotations(data[:, 10:14])
    x0 = np.concatenate([np.asarray(nominal["base"]), np.asarray(nominal["plate"]),
                         np.zeros((6, 2))], 1).ravel()  # fmt: skip

    def residuals(x):
        x = x.reshape(6, 8)
        v = x[None, :, :3] - np.einsum("nij,kj->nki", rot, x[:, 3:6]) - t[:, None]
        return (np.linalg.norm(v, axis=-1) - (1 + x[:, 7]) * readings - x[:, 6]).ravel()

    fit = least_squares(residuals, x0, method="lm", xtol=1e-12, ftol=1e-12)
    print(f"cost {fit.cost:.6g} after {fit.nfev} evaluations")
    print(json.dumps(fit.x.reshape(6, 8).tolist()))


if __name__ == "__main__":
    main(*sys.argv[1:3])
