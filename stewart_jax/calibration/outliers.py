"""Robust residual statistics: the noise scale, suspected outlier rows and the robust
loss's default margin, shared by every identification method (numpy, at the boundary).

`robust_std` and `default_f_scale` also run on jax arrays, inside a jitted fit.

Residuals come as `(N, c)`: N rows (configurations), c columns (legs, or the components of a
measured quantity); NaN marks an entry a method does not use.
"""

import jax
import jax.numpy as jnp
import numpy as np

MAD_TO_STD = 1.4826  # robust standard deviation of Gaussian residuals from their MAD
# Default robust margin f = factor * robust std of the least-squares residuals. Not the
# Gaussian 95 %-efficiency constants (Huber 1.345, Cauchy 2.385): pose noise is often bounded
# (Table II's is uniform), and on noise-V campaigns Huber at 1.345 sigma lost 14 % (up to
# 41 %) of the least-squares accuracy on clean data, at 2 sigma 2 %; Cauchy was best at 3-5.
F_SCALE_FACTORS = {"huber": 2.0, "soft-l1": 2.0, "cauchy": 3.0}
RESIDUAL_FLOOR_M = 1e-9  # robust std floor: noise-free data's rounding is no noise scale
MAX_REJECT_FRACTION = 0.10  # reject_outliers refuses to drop more rows than this


def _nanmedian(xp, a):
    """Median of each column of `a (N, c)` over its finite entries (NaN when none): a sort
    puts NaN last, then the middle of the k finite values (10x numpy's nanmedian, which
    goes through masked arrays)."""
    k = xp.sum(xp.isfinite(a), axis=0)
    s = xp.sort(a, axis=0)
    lo = xp.take_along_axis(s, xp.maximum((k - 1) // 2, 0)[None], axis=0)[0]
    hi = xp.take_along_axis(s, (k // 2)[None], axis=0)[0]  # k = 0: any entry, masked
    return xp.where(k > 0, 0.5 * (lo + hi), np.nan)


def robust_std(residuals: np.ndarray, used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(std (c,), median (c,))`: 1.4826 MAD and median of each column of `residuals (N, c)`
    over the `used` rows (NaN entries ignored), the std floored at `RESIDUAL_FLOOR_M`.
    numpy arrays in, numpy out; jax arrays (inside a jitted fit), jax out."""
    xp = jnp if isinstance(residuals, jax.Array) else np
    r = xp.where(used[:, None], residuals, np.nan)
    have = xp.isfinite(r).any(axis=0)
    r = xp.where(have, r, 0.0)  # a column with no residual at all: std at the floor
    med = _nanmedian(xp, r)
    mad = _nanmedian(xp, xp.abs(r - med))
    return xp.maximum(MAD_TO_STD * mad, RESIDUAL_FLOOR_M), med


def find_outliers(residuals: np.ndarray, used: np.ndarray, threshold: float) -> np.ndarray:
    """Indices of the `used` rows with a residual more than `threshold` robust standard
    deviations (`robust_std`) from its column's median."""
    return np.flatnonzero(used & (row_scores(residuals, used) > threshold))


def row_scores(residuals: np.ndarray, used: np.ndarray) -> np.ndarray:
    """`(N,)` each row's largest `|r_ij - median_j| / σ_j` over columns j, with the median and
    robust std `σ_j` of `robust_std` over the `used` rows (-inf for a row with no residual)."""
    std, med = robust_std(residuals, used)
    score = np.abs(residuals - med) / std
    return np.nanmax(np.where(np.isfinite(score), score, -np.inf), axis=1)


def default_f_scale(loss: str, residuals: np.ndarray, used: np.ndarray) -> np.ndarray:
    """`(c,)` the robust margin per column: `F_SCALE_FACTORS[loss]` times the robust std of the
    least-squares residuals."""
    return F_SCALE_FACTORS[loss] * robust_std(residuals, used)[0]
