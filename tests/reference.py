"""Independent numpy/scipy references for the tests (no stewart_jax code used here)."""

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation


def ik(base, plate, offsets, R, t):
    """Eq. (2): l_i0 = ||b_i - R p_i - t|| - Δl_i, for one pose."""
    v = base - (R @ plate.T).T - t
    return np.sqrt(np.sum(v**2, axis=1)) - offsets


def f_values(x, Rs, ts):
    """f_j = ||b - R_j p - t_j||^2 for one leg, by an explicit loop."""
    b, p = x[:3], x[3:]
    return np.array([np.sum((b - R @ p - t) ** 2) for R, t in zip(Rs, ts)])


def eq10(x, Rs, ts):
    """h_a = f_j - f_k, j < k, in the order (0,1), (0,2), ..., (1,2), ..."""
    f = f_values(x, Rs, ts)
    m = len(f)
    return np.array([f[j] - f[k] for j in range(m) for k in range(j + 1, m)])


def eq7(x, Rs, ts):
    return float(np.sum(eq10(x, Rs, ts) ** 2))


def eq13(x, Rs, ts):
    """The paper's analytic identification Jacobian, rows as in `eq10`."""
    b, p = x[:3], x[3:]
    rows = []
    m = len(Rs)
    for j in range(m):
        for k in range(j + 1, m):
            db = -2 * (Rs[j] - Rs[k]) @ p - 2 * (ts[j] - ts[k])
            dp = -2 * Rs[j].T @ (b - ts[j]) + 2 * Rs[k].T @ (b - ts[k])
            rows.append(np.concatenate([db, dp]))
    return np.array(rows)


def quat_to_matrix(q):
    return Rotation.from_quat(q, scalar_first=True).as_matrix()


def random_rotations(rng, n, max_angle):
    w = rng.normal(size=(n, 3))
    w *= (rng.uniform(0, max_angle, n) / np.linalg.norm(w, axis=1))[:, None]
    return Rotation.from_rotvec(w).as_matrix()


def per_leg_scipy(base0, plate0, fixed_leg, commands, Rs, ts):
    """The paper's per-leg method by scipy least_squares on the full eq. (10) residual."""
    base, plate, offsets = base0.copy(), plate0.copy(), np.zeros(6)
    for i in range(6):
        sel = fixed_leg == i + 1
        R, t = Rs[sel], ts[sel]
        sol = least_squares(
            eq10,
            np.r_[base0[i], plate0[i]],
            args=(R, t),
            method="lm",
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
        )
        base[i], plate[i] = sol.x[:3], sol.x[3:]
        lengths = np.sqrt(f_values(sol.x, R, t))
        offsets[i] = np.mean(lengths - commands[sel, i])
    return base, plate, offsets


def fk_scipy(base, plate, offsets, lengths, x0):
    """FK by scipy least squares from x0 = (rotvec, t); returns (R, t, max residual)."""

    def res(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return ik(base, plate, offsets, R, x[3:]) - lengths

    sol = least_squares(res, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return Rotation.from_rotvec(sol.x[:3]).as_matrix(), sol.x[3:], np.max(np.abs(sol.fun))


def horn_fit(targets, points):
    """Absolute orientation by Horn's (1987) unit-quaternion method, an algorithm
    independent of the SVD one: `points ≈ R targets + t` for one row."""
    p0, w0 = targets.mean(0), points.mean(0)
    s = (targets - p0).T @ (points - w0)  # s[a, b] = sum p_a w_b
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = s
    n = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])  # fmt: skip
    q = np.linalg.eigh(n)[1][:, -1]
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    return r, w0 - r @ p0


def robust_weight(loss, r, f):
    """IRLS weight rho'(z), z = (r / f)^2, of scipy's robust losses, written out by case."""
    z = (np.asarray(r, float) / f) ** 2
    if loss == "linear":
        return np.ones_like(z)
    if loss == "huber":
        return np.array([1.0 if zi <= 1.0 else zi**-0.5 for zi in z.ravel()]).reshape(z.shape)
    if loss == "soft-l1":
        return (1.0 + z) ** -0.5
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    raise ValueError(loss)


def joint8_fit(x0, R, t, cmds, loss="linear", f_scale=1.0):
    """Joint identification with a reading scale, 8 parameters a leg:
    ||b - R_j p - t_j|| = (1 + s) l_j + dl, by scipy least_squares per leg."""
    out = []
    for i in range(6):

        def r(x, i=i):
            v = x[:3] - np.einsum("nij,j->ni", R, x[3:6]) - t
            return np.linalg.norm(v, axis=1) - (1 + x[7]) * cmds[:, i] - x[6]

        f = f_scale[i] if np.ndim(f_scale) else f_scale
        method = "lm" if loss == "linear" else "trf"
        out.append(least_squares(r, x0[i], method=method, loss=loss.replace("-", "_"),
                                 f_scale=f, xtol=1e-15, ftol=1e-15, gtol=1e-15).x)  # fmt: skip
    return np.array(out)


def central_difference(f, x, eps=1e-6):
    """Jacobian of `f` at `x` by central differences, `(*f.shape, *x.shape)` flattened over x."""
    x = np.asarray(x, np.float64)
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d.flat[i] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps))
    return np.stack(cols, axis=-1)


def in_working_mode(base, plate, R, t, max_tilt_deg=45.0, max_joint_deg=90.0):
    """The working mode as the package defines it, in numpy: plate origin above the base
    plane, plate normal tilted at most `max_tilt_deg`, every leg within `max_joint_deg` of
    the base normal at its base joint and of the plate normal at its plate joint."""
    z_plate = R[:, 2]
    legs = (R @ plate.T).T + t - base  # base joint -> plate joint
    legs /= np.linalg.norm(legs, axis=1, keepdims=True)
    cos_joint = np.cos(np.radians(max_joint_deg))
    return bool(t[2] >= 0 and z_plate[2] >= np.cos(np.radians(max_tilt_deg))
                and np.all(legs[:, 2] >= cos_joint) and np.all(legs @ z_plate >= cos_joint))
