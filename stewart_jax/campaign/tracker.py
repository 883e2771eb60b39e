"""Point measurements: a laser tracker or CMM measures target points fixed on the plate.

A real campaign does not measure the plate pose: it measures three or more targets whose
positions in {P} are known, in the tracker's own frame {W}. The pose of each row is the
rigid motion that best maps the targets onto their measured points, by the SVD
absolute-orientation solution (Kabsch 1976 / Umeyama 1991, without scaling) with the
reflection guard; the RMS of the fit residuals says how well the points agree with a rigid
plate, and the paper (section 4.2) notes that this fit adds error of its own.

Frames: poses fitted in {W} describe the plate in {W}. Calibrating them directly gives base
joint centres in {W} (the model `l + Δl = ||b - R p - t||` holds in any frame); with a known
{W}->{B} transform the poses are mapped into {B} first. See the README for the choice.
Numpy, at the input boundary.
"""

import numpy as np

COLLINEAR_RTOL = 1e-6  # second singular value of the centred targets, relative to the first


def target_layout_problem(targets: np.ndarray) -> str | None:
    """Why `targets (k, 3)` cannot define a pose (fewer than 3, or collinear), or None."""
    targets = np.asarray(targets, np.float64)
    if targets.ndim != 2 or targets.shape[1] != 3:
        return f"expected targets of shape (k, 3), got {targets.shape}"
    if len(targets) < 3:
        return f"{len(targets)} targets; at least 3 non-collinear targets are needed"
    s = np.linalg.svd(targets - targets.mean(axis=0), compute_uv=False)
    if s[1] <= COLLINEAR_RTOL * max(s[0], 1e-300):
        return f"the {len(targets)} targets are collinear (or coincide): they fix no rotation"
    return None


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation nearest to each matrix `(..., 3, 3)` in the Frobenius norm: `U diag(1, 1,
    d) Vᵀ` of its SVD `U S Vᵀ`, `d = sign det(U Vᵀ)` (a rotation, never a reflection)."""
    u, _, vt = np.linalg.svd(np.asarray(m, np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones(u.shape[:-1])
    fix[..., 2] = np.where(d == 0, 1.0, d)
    return (u * fix[..., None, :]) @ vt


def fit_poses(targets: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares rigid fits `w_k ≈ R p_k + t` of targets `p (k, 3)` in {P} to measured
    points `w (n, k, 3)`, one per row.

    Returns `(rotation (n, 3, 3), translation (n, 3), rms (n,))`, `rms` the root mean square
    of the residuals `|R p_k + t - w_k|`. Kabsch / Umeyama: centre both sets, take the SVD
    `U S Vᵀ` of the cross-covariance `Σ (w_k - w̄)(p_k - p̄)ᵀ`, and `R = U diag(1, 1, d) Vᵀ`
    with `d = sign det(U Vᵀ)`, so that R is a rotation, never a reflection.
    """
    targets = np.asarray(targets, np.float64)
    points = np.asarray(points, np.float64)
    p0 = targets.mean(axis=0)
    w0 = points.mean(axis=1)
    cov = np.einsum("nki,kj->nij", points - w0[:, None], targets - p0)
    rotation = nearest_rotation(cov)
    translation = w0 - rotation @ p0
    residual = points - (np.einsum("nij,kj->nki", rotation, targets) + translation[:, None])
    rms = np.sqrt(np.mean(np.sum(residual**2, axis=-1), axis=-1))
    return rotation, translation, rms


def target_points(targets: np.ndarray, rotation: np.ndarray, translation: np.ndarray):
    """Where targets `p (k, 3)` are for poses `(n, 3, 3)`, `(n, 3)`: `(n, k, 3)`."""
    return np.einsum("nij,kj->nki", rotation, targets) + np.asarray(translation)[:, None]


def apply_transform(
    transform: tuple[np.ndarray, np.ndarray], rotation: np.ndarray, translation: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Poses re-expressed through a rigid transform `(R_AB, t_AB)` (frame B to frame A):
    `R_A = R_AB R_B`, `t_A = R_AB t_B + t_AB`."""
    r, t = transform
    return np.einsum("ij,njk->nik", r, rotation), np.asarray(translation) @ r.T + t


def invert_transform(transform: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """`(R, t)` of frame B to A -> `(Rᵀ, -Rᵀ t)` of frame A to B."""
    r, t = transform
    return r.T, -r.T @ t
